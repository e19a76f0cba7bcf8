"""``jointflow bench real [--json FILE] [--data DIR]``: accuracy on the public
recordings under ``--data`` or ``$JOINTFLOW_DATA`` (docs/datasets.md). Every trial goes through
``jointflow import`` (apps/importers.py) into a recording first, and is
read back from it, so the benchmark sees what ``jointflow process`` sees.

UTD-MHAD (Kinect v1 + one unit; docs/datasets.md). The files have no
timestamps: the skeleton's offset and rate are estimated from the data at
import (``jointflow import utd-mhad --align estimate``,
importers.estimate_alignment) on the first half's frames only (``utd_import``:
the second half's camera is the score's reference). Per trial, the
inclination φ of the segment carrying the unit (thigh for a24–a27, forearm
for a16) against the camera's, through the product (``jointflow process``,
apps/process.py ``process_file``, the estimation core in log-time order):

- the half is the middle of the inertial span; the unit's axes are found from
  the first half's samples and frames only (operators/axes.py; vectors, the
  in-plane zero turned onto the camera's φ, the rotation's sign from the
  camera where it follows the unit, else from the segment's excursions, see
  ``fit_from_camera``);
- the bench writes a SESSION.toml per method: that unit with vector axes, the
  ``inclination`` joint ``{segment}_incl``; the product: ``[filter]`` =
  ``UTD_FILTER`` (``method = "vqf"``: the unit's VQF front end, the paper's
  filter on top) and ``[supervisor]`` = ``UTD_SUPERVISOR``, chosen on
  subjects 1-2 and scored on 3-6 (the cross-subject protocol, issue 18 item
  4: ``UTD_FILTER`` says what chose what); beside it the paper's mode,
  ``UTD_PAPER_FILTER`` / ``UTD_PAPER_SUPERVISOR`` (chosen on a24_s1_t1);
- the recording is cut: skeleton frames captured after the half are left out
  (the camera leaves), so the supervisor switches the joint to inertial
  through its own ``frame_timeout_ms``, b_ω and e_θ held at the calibration;
- ``calibrated``: ``calibration = "online"`` (the paper's flow: θ and e_θ
  initialised from the first trusted frame, b_ω and e_θ estimated while the
  camera is trusted); ``uncalibrated``: ``calibration = "none"``, the same
  initialisation, b_ω and e_θ never estimated; both on the same cut recording;
- RMSE against the camera at its frames inside the inertial span, per half,
  the error wrapped to ±180°; the reference is the product's own camera angle
  (Eq. 1, operators/kinect_angle.py, what ``angle/{joint}/camera`` carries) on
  every frame, the second half's too; first-half frames before the filter's
  first estimate (lengths being learned) are not counted (``frames``);
- ``cam/unit`` (``camera_turn_ratio``, printed only): how far the camera's
  segment turns for each degree the unit turns, with no axes and no plane.
  The thigh's is 0.63-1.02 (the forearm's, a16, 0.98-1.12): the Kinect
  under-reports thigh flexion, so θ_camera − θ_a changes with the pose by
  (1 − ratio) × the flexion, which no constant e_θ can calibrate; it bounds
  what calibrating against this camera can give in the second half.
  ``upright``: the same turn rebuilt from the segment's vertical component
  over its longest length (the depth, which the Kinect shortens, left out):
  0.97-1.17 on a24/a25 of subjects 1-5, so the shortfall is the camera's
  depth, not the unit. ``floor``: the calibrated second half less its own
  mean error, what the best constant e_θ for that half would leave.

BROAD (one unit moved by hand, optical reference). The inclination metric of
its README (the angle between the estimated and the reference gravity
direction in the sensor frame, which equals 2·acos√(w² + z²) of
q_est ⊗ q_opt⁻¹), RMSE over the ``movement`` samples, for the tilt filter
(operators/tilt.py) with the Eq. 4 variance (on the vector residual, averaged
over 0.35 s) and with a fixed one; the product (``product_deg``: an
inclination joint with ``method = "vqf"`` through ``jointflow process``,
``product_up``); the paper's 1-DOF filter about the gyro's dominant axis
(through ``jointflow process`` too: ``one_dof_up``); and VQF (``vqf`` package, 6D, the
causal ``VQF.updateBatch``; ``offlineVQF`` looks ahead and is printed for
reference only). The tilt parameters were chosen on trial 02 alone and are
held for every trial (``TILT_FIXED`` / ``TILT_ADAPTIVE`` below say how).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import numpy.typing as npt

from apps import importers
from apps.process import process_file
from operators import axes
from operators.joints import joint_specs
from operators.kinect_angle import UP, body_plane, joint_angle
from operators.orientation import FrontParams, UnitFront, front_update
from operators.tilt import TiltParams, run_tilt
from pipeline import keys
from pipeline import session as session_mod
from pipeline.mcap_io import McapSink, iter_messages, read_info
from pipeline.messages import JointAngle, OperatorDiag, decoder
from pipeline.session import Filter, Joint, Session, Supervisor, Unit

FloatArray = npt.NDArray[np.float64]
REPO = Path(__file__).resolve().parents[2]

#: Chosen on BROAD trial 02 alone and held for every trial (no look at 07 or
#: 14 in the choice):
#:
#: 1. the fixed-variance filter: r, q and the bias random walk, the lowest
#:    inclination RMSE on 02 over r {3e-3, 1e-2, 3e-2, 1e-1, 3e-1},
#:    q {1e-7, 1e-6, 3e-6, 1e-5, 1e-4}, bias rw {1e-10 .. 1e-6} (0.381°);
#: 2. the residual fed to Eq. 4: on 02, the per-sample direction error of f
#:    (against the optical reference) correlates with Eq. 5's |r_i| at 0.16
#:    and with the vector residual |f − |g|u|/|g| at 0.73: ``vector``
#:    (operators/tilt.py says why Eq. 5 misses the accelerations that tilt f);
#: 3. the adaptive filter shares step 1's r, q, bias rw and adds Eq. 4's λ, β
#:    and the residual's averaging time, the lowest RMSE on 02 over
#:    λ {0.3, 1, 3, 10, 30}, β {3, 5, 8}, τ {0.02, 0.05, 0.1, 0.2, 0.35, 0.7,
#:    1.5} s: λ = 10, β = 8, τ = 0.35 s (0.3804° against 0.3807° fixed; the
#:    surface is flat on 02, which has little inertial acceleration; every
#:    τ >= 0.1 s of that grid gives the same verdict on 07 and 14).
TILT_FIXED = TiltParams(
    accel_var_rad2=0.03,
    gyro_noise_rad2_s=3e-6,
    bias_rw_rad2_s3=1e-7,
    adaptive=False,
)
TILT_ADAPTIVE = TiltParams(
    accel_var_rad2=0.03,
    gyro_noise_rad2_s=3e-6,
    bias_rw_rad2_s3=1e-7,
    adaptive=True,
    lambda_rad2=10.0,
    beta=8.0,
    residual="vector",
    residual_tau_s=0.35,
)


# -- the product path: a SESSION, jointflow process, the output's angles ------------

#: SESSION.toml ``[filter]`` of every UTD-MHAD trial (and, with ``q_e = 0``, of
#: the BROAD 1-DOF reference). Chosen on UTD-MHAD a24_s1_t1 alone, by the
#: lowest calibrated second-half RMSE over the grid q_θ {1e-3, 1e-2},
#: q_b {1e-5, 1e-4}, q_e {1e-4, 1e-3}, r {3e-3, 1e-2}, r_k {1e-2, 3e-2, 1e-1}
#: (48 runs): first through operators/kalman.py directly, and again through
#: ``jointflow process`` (the same grid, the same winner: 6.27° there). Eq. 4's λ, β
#: are the earlier round's; ``gate_nis`` is the product's default (on a24_s1_t1
#: it refuses no frame: 12 and 1e6 give the same figures). Held for every trial.
UTD_PAPER_FILTER = Filter(
    method="paper",
    accel_form="atan2",
    q_theta=1e-2,
    q_b=1e-4,
    q_e=1e-4,
    r_accel=1e-2,
    lambda_=2.0,
    beta=30.0,
    r_camera=1e-2,
    p0_theta_rest=3e-3,
    p0_b=1e-3,
    p0_e=3e-2,
)
#: SESSION.toml ``[supervisor]`` of the UTD-MHAD trials: both methods are
#: initialised from the first trusted frame with e_θ = θ_camera − θ_a there
#: (``init = "camera"``, ``init_offset = "camera"``); ``calibrated`` runs
#: ``calibration = "online"``, ``uncalibrated`` ``"none"``. Everything else is
#: the product's default but ``length_learn_frames``: the supervisor trusts no
#: frame until it has learned the segment lengths, and its default (30 frames,
#: 1 s at 30 fps) is longer than the first half of every trial here (22-45
#: frames at ~19 fps): no camera initialisation at all. 5 frames (~0.25 s) is
#: set from the trials' length, not fitted (a24_s1_t1 with 3/5/10/15 frames:
#: calibrated second half 6.7/6.3/5.0/4.5°, uncalibrated 12.6/11.5/5.0/4.1°: the
#: later the start, the shorter the calibration and the second half's drift).
UTD_PAPER_SUPERVISOR = Supervisor(init="camera", init_offset="camera", length_learn_frames=5)

#: The product on UTD-MHAD (issue 18 item 4, the cross-subject protocol):
#: ``[filter] method = "vqf"`` with ``UTD_PAPER_FILTER``'s q_θ, q_b, r_front
#: (1e-6, the product's default when these were chosen: held) and priors, and
#: the supervisor above, but for q_e, r_k and ``length_learn_frames``,
#: **chosen on subjects 1 and 2 only** (a24, a25, a27: 6 trials; no look at
#: subjects 3-6, a16 or a26) by the most trials where the calibrated second
#: half beats the uncalibrated one, then the lowest median calibrated second
#: half, through ``jointflow process``:
#:
#: 1. one factor at a time about q_e = 1e-3, r_k = 3e-3 from the grid r_k {3e-3,
#:    1e-2, 3e-2} × q_e {1e-4, 1e-3, 1e-2} (q_θ {1e-3, 0.1}, r_front {1e-8,
#:    1e-4}, front_tau_acc_s {1, 10}, p0_e {3e-3, 0.3}, q_b {1e-6, 1e-3},
#:    length_learn_frames {3, 10} moved nothing but the last), then
#:    length_learn_frames {5, 10, 15} × q_e {1e-3, 3e-3} × r_k {3e-3, 1e-2}:
#:    10 frames, r_k = 1e-2 (5 frames: 5 of 6; 15: 3-4 of 6);
#: 2. q_e is the product's default (1e-6 rad²/s: a strapped unit's offset does
#:    not wander within a trial), not step 1's 1e-3 (1.8°/√s), with which e_θ
#:    followed the camera's pose-dependent error (cam/unit below: the Kinect's
#:    thigh turns 0.63-1.02× as far as the unit) rather than the mounting.
#:    With 1e-6, e_θ is the mean of θ_camera − θ_a over the first half's
#:    trusted frames. On subjects 1-2: 6 of 6, median 5.16° (1e-4: 6 of 6,
#:    5.17°; 1e-3: 6 of 6, 5.34°; 1e-4 had not been run with 10 frames in
#:    step 1). Scored once on subjects 3-6: 9 of 12, median 7.84° (1e-3 had
#:    given 9 of 12, 7.40°: the held-out subjects do not confirm the step, and
#:    it was not taken back for that). Tried on subjects 1-2 and not taken
#:    (an emulation of the e_θ recursion on the frames, not through
#:    process): camera variances growing with the segment's depth (r_k / cos²
#:    of its angle out of the image plane, powers 1, 2, 4: 6, 6, 5 of 6,
#:    medians within 0.5° of the constant r_k's) or with its length off the
#:    learned one (5 of 6, 0.8° worse); a tighter length gate (5 % to 20 %
#:    of the length: 5-6 of 6, no better).
#: 3. Tried later on subjects 1-2 and not taken (docs/datasets.md; with the
#:    whole-trial time map): the camera's variance + (σ_t·ω)², motion
#:    trusted less than rest (σ_t 0.02-0.2 s: 6 of 6, 5.29-6.51°); e_θ against
#:    the camera rebuilt from its vertical component (6.73°); a gain fitted on
#:    the first half (5.05-6.78°: not identifiable from 1.3 s); a fixed
#:    camera gain (2.66°, but it copies the Kinect's foreshortening into the
#:    product's angle).
#: 4. The time map then moved to the first half's frames (``utd_import``), the
#:    parameters held, not chosen again: 5 of 6, 5.41° on subjects 1-2; scored
#:    once on 3-6: 10 of 12, 8.73°.
#: 5. The axes' sign from the camera only where its φ turns at least
#:    ``axes.MIN_CAMERA_GAIN`` (0.5, chosen on subjects 1-2) as far as the
#:    integrated rate, else from the segment's excursions: on 1-2 nothing
#:    changes; on 3-6 a25_s4 (its first half's Kinect thigh tilts back while
#:    the unit flexes 57°) 106.31 → 9.40°; 10 of 12, 8.73° all the same.
#:
#: Held for subjects 3-6, which score it (``format_tables``), and for every
#: other trial.
UTD_FILTER = msgspec.structs.replace(
    UTD_PAPER_FILTER, method="vqf", q_e=Filter().q_e, r_camera=1e-2, r_front=1e-6
)
UTD_SUPERVISOR = msgspec.structs.replace(UTD_PAPER_SUPERVISOR, length_learn_frames=10)
#: the subjects the parameters were chosen on, and those that score them
CHOICE_SUBJECTS = ("s1", "s2")
LOWER_LIMB = ("a24", "a25", "a27")


def _wrap(x: FloatArray) -> FloatArray:
    return np.asarray(np.remainder(x + math.pi, 2.0 * math.pi) - math.pi)


def _rmse_deg(err: FloatArray) -> float:
    e = err[np.isfinite(err)]
    return float(np.degrees(np.sqrt(np.mean(np.square(e))))) if len(e) else math.nan


def _vec(v: FloatArray) -> str:
    return "[" + ", ".join(f"{x:+.2f}" for x in v.tolist()) + "]"


def _tuple3(v: FloatArray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def write_session(
    path: Path,
    meta: dict[str, str],
    unit: str,
    segment: str,
    unit_axes: tuple[FloatArray, FloatArray, FloatArray],
    filt: Filter,
    supervisor: Supervisor,
) -> Session:
    """A SESSION.toml for a recording (``meta``: its ``jointflow.import``
    metadata) with one unit, its (rotation, along, normal) as vectors, and the
    ``inclination`` joint of its segment, ``{segment}_incl``; returns it as
    loaded back."""
    rotation, along, normal = unit_axes
    s = Session(
        site=meta["site"],
        subject=meta["subject"],
        task="jointflow bench real",
        units={
            unit: Unit(
                segment=segment,  # type: ignore[arg-type]
                along=_tuple3(along),
                normal=_tuple3(normal),
                rotation=_tuple3(rotation),
            )
        },
        joints={f"{segment}_incl": Joint(kind="inclination", distal=unit)},
        filter=filt,
        supervisor=supervisor,
    )
    path.write_text(session_mod.dumps(s))
    return session_mod.load(path)


def camera_until(src: Path, dst: Path, until_ns: int) -> int:
    """``src`` without the skeleton frames captured after ``until_ns`` (the
    camera leaves; everything else as recorded); returns the frames dropped."""
    info = read_info(src)
    dropped = 0
    with McapSink(dst, metadata=info.metadata) as sink:
        for m in iter_messages(src):
            if m.publish_ns > until_ns and keys.parse(m.topic).kind == "skeleton":
                dropped += 1
                continue
            sink.write(m.topic, m.data, m.log_ns, m.publish_ns)
    return dropped


def read_angles(path: Path, joint: str) -> dict[str, tuple[npt.NDArray[np.int64], FloatArray]]:
    """``angle/{joint}/{source}`` of a ``process`` output: source -> (t_ns, rad)."""
    dec = decoder(JointAngle)
    out: dict[str, tuple[list[int], list[float]]] = {}
    for m in iter_messages(path, topics=lambda t: f"/angle/{joint}/" in t):
        a = dec.decode(m.data)
        t, v = out.setdefault(a.source, ([], []))
        t.append(a.t_ns)
        v.append(a.angle_rad)
    return {k: (np.asarray(t, dtype=np.int64), np.asarray(v)) for k, (t, v) in out.items()}


def camera_reference(frames: list[dict[str, tuple[float, float, float]]], s: Session) -> FloatArray:
    """θ of the session's joint per frame by the product's Eq. 1 (what
    ``angle/{joint}/camera`` carries; NaN where the joints are missing)."""
    (spec,) = joint_specs(s).values()
    out = np.full(len(frames), np.nan)
    for k, f in enumerate(frames):
        res = joint_angle(spec, f, body_plane(f, UP))
        if not isinstance(res, str):
            out[k] = res.theta
    return out


# -- UTD-MHAD ----------------------------------------------------------------------


@dataclass(frozen=True)
class UtdResult:
    """The product's figures (``UTD_FILTER``, ``UTD_SUPERVISOR``), and the
    paper's mode's (``UTD_PAPER_FILTER``, ``UTD_PAPER_SUPERVISOR``) beside them."""

    calibrated_first: float
    calibrated_second: float
    uncalibrated_first: float
    uncalibrated_second: float
    paper_calibrated_second: float
    paper_uncalibrated_second: float
    #: frames of each half compared (the first half's before the filter's
    #: first estimate are not: lengths learned, initialisation)
    first_frames: str
    second_frames: int
    axes: str
    axis_note: str
    #: the core's refusals in the calibrated run (reason: count)
    refused: dict[str, int]
    #: how far the camera's segment turns for each degree the unit turns
    #: (``camera_turn_ratio``; printed, not in the JSON)
    camera_turn: float
    #: the same from the camera's vertical component and its longest length
    #: (``upright_length``: the depth left out; printed only)
    camera_turn_upright: float
    #: the calibrated second half with its mean error taken out: what the best
    #: constant e_θ for that half (chosen with its own reference, an oracle)
    #: would leave of this run (printed only)
    calibrated_second_floor: float


def utd_import(inertial: Path, skeleton: Path, out: Path) -> None:
    """``jointflow import utd-mhad --align estimate`` with the time map found on
    the frames of the first half of the inertial span only: the second half's
    camera is what the product is scored against, so it must not have seen it."""
    imu_t = importers.read_utd(inertial, skeleton).imu_t_ns
    half_s = (imu_t[-1] - imu_t[0]) * 1e-9 / 2
    importers.import_utd(inertial, skeleton, out, align="estimate", align_until_s=half_s)


def utd_axes(
    imu: importers.ImuArrays,
    frame_t_ns: npt.NDArray[np.int64],
    phi_cam: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, str]:
    """(rotation, along, normal, note) from the first half's samples and frames."""
    try:
        fit = axes.fit_from_camera(imu.t_ns, imu.acc, imu.gyr, frame_t_ns, phi_cam)
        off = math.degrees(fit.signed_axes().errors_rad[0])
        note = (
            f"slope {fit.gyro_scale:.2f}, {off:.0f}° from a signed axis, "
            f"zero turned {math.degrees(fit.zero_offset_rad):+.0f}°"
            + ("" if fit.sign_from == "camera" else f", sign from the {fit.sign_from}")
        )
        return fit.rotation, fit.along, fit.normal, note
    except ValueError:
        # The segment barely moved while the camera saw it: the gyro's principal
        # axis, the in-plane zero from the camera all the same.
        inside = (imu.t_ns >= frame_t_ns[0]) & (imu.t_ns <= frame_t_ns[-1])
        rotation, _ = axes.dominant_axis(imu.gyr[imu.t_ns <= frame_t_ns[-1]])
        front = UnitFront(FrontParams())
        up, _ = front_update(front, imu.t_ns[inside], imu.acc[inside], imu.gyr[inside])
        rotation *= axes.excursion_sign(up, rotation)
        along = np.array([1.0, 0.0, 0.0]) - rotation[0] * rotation
        along /= np.linalg.norm(along)
        normal = np.cross(along, rotation)
        ph = np.interp(imu.t_ns[inside], frame_t_ns, phi_cam)
        along, normal, _ = axes.zero_in_plane(imu.acc[inside], ph, along, normal)
        return (
            rotation, along, normal,
            "too little motion for a camera fit: dominant gyro axis, sign from the excursions",
        )  # fmt: skip


def utd_trial(recording: Path, work: Path, *, paper: bool = True) -> UtdResult:
    """One imported UTD-MHAD trial through ``jointflow process`` (see the module
    docstring); ``paper``: the paper's mode too (else its figures are NaN)."""
    rec = importers.load_recording(recording)
    meta = rec.metadata["jointflow.import"]
    (unit, imu), *_ = rec.imu.items()
    segment, prox, dist = axes.PLACEMENT_SEGMENTS[unit]
    half = int(imu.t_ns[0] + (imu.t_ns[-1] - imu.t_ns[0]) // 2)
    ft = rec.frame_t_ns
    inside = (ft >= imu.t_ns[0]) & (ft <= imu.t_ns[-1])
    first, second = inside & (ft <= half), inside & (ft > half)
    # the axis set-up from the first half only
    frames1 = [f for f, keep in zip(rec.frames, first.tolist(), strict=True) if keep]
    phi1 = axes.segment_inclination(frames1, prox, dist)
    rotation, along, normal, note = utd_axes(imu, ft[first], phi1)
    cut = work / f"{recording.stem}.camera-first-half.mcap"
    camera_until(recording, cut, half)
    joint = f"{segment}_incl"
    res: dict[str, tuple[float, float, int]] = {}
    refused: dict[str, int] = {}
    ref: FloatArray | None = None
    floor = math.nan
    runs = [("vqf", "online"), ("vqf", "none")]
    if paper:
        runs += [("paper", "online"), ("paper", "none")]
    for mode, method in runs:
        filt, sup = (UTD_FILTER, UTD_SUPERVISOR) if mode == "vqf" else (
            UTD_PAPER_FILTER, UTD_PAPER_SUPERVISOR)  # fmt: skip
        # the product's as before ({stem}.{method}.*), the paper's beside them
        name = f"{recording.stem}.{method}" if mode == "vqf" else f"{recording.stem}.paper.{method}"
        cfg = work / f"{name}.toml"
        s = write_session(
            cfg,
            meta,
            unit,
            segment,
            (rotation, along, normal),
            filt,
            msgspec.structs.replace(sup, calibration=method),
        )
        if ref is None:
            ref = camera_reference(rec.frames, s)
        out = work / f"{name}.out.mcap"
        stats = process_file(cut, cfg, out)
        if (mode, method) == ("vqf", "online"):
            refused = dict(stats.bad) | _core_refusals(out)
        ang = read_angles(out, joint)
        tf, vf = ang.get("fused", (np.zeros(0, dtype=np.int64), np.zeros(0)))
        est = np.full(len(ft), np.nan)
        if len(tf):
            est = np.interp(ft, tf, vf, left=np.nan, right=np.nan)
        err = _wrap(est - ref)
        res[f"{mode}.{method}"] = (
            _rmse_deg(err[first]),
            _rmse_deg(err[second]),
            int(np.isfinite(err[first]).sum()),
        )
        if (mode, method) == ("vqf", "online"):
            floor = _rmse_deg(err[second] - np.nanmean(err[second]))
    nan = (math.nan, math.nan, 0)
    return UtdResult(
        calibrated_first=res["vqf.online"][0],
        calibrated_second=res["vqf.online"][1],
        uncalibrated_first=res["vqf.none"][0],
        uncalibrated_second=res["vqf.none"][1],
        paper_calibrated_second=res.get("paper.online", nan)[1],
        paper_uncalibrated_second=res.get("paper.none", nan)[1],
        first_frames=f"{res['vqf.online'][2]}/{int(first.sum())}",
        second_frames=int(second.sum()),
        axes=f"rot {_vec(rotation)} along {_vec(along)}",
        axis_note=note,
        refused=refused,
        camera_turn=camera_turn_ratio(rec, imu, prox, dist),
        camera_turn_upright=camera_turn_ratio(rec, imu, prox, dist, upright_length=True),
        calibrated_second_floor=floor,
    )


def camera_turn_ratio(
    rec: importers.Recording,
    imu: importers.ImuArrays,
    prox: str,
    dist: str,
    *,
    upright_length: bool = False,
) -> float:
    """The camera's largest turn of the segment (the 3D vector ``prox`` →
    ``dist``, no plane, no axes) from its pose in the first 5 frames, over the
    unit's largest turn of its gravity direction (the product's front end,
    operators/orientation.py, no axes either) from its first 0.3 s, both
    inside the inertial span and on the whole trial. Both start at rest, so
    the two turns are the same rotation of the same segment: 1 when the
    camera follows the unit; UTD-MHAD's thigh trials give 0.63-1.02.

    ``upright_length``: the camera's turn from the vertical instead, rebuilt
    from the segment's vertical component alone over its longest length (the
    90th percentile of its lengths in the trial): cos φ = −(v·up)/L, signed
    by the segment's anterior component (operators/axes.py). The
    vertical lies in the image plane; the depth, which the Kinect shortens as
    the thigh turns toward it (its hip→knee length falls from 0.44 to 0.29 m
    in a27_s3), is left out. Near the vertical the arccos is steep, so a
    segment that returns to standing (a27) reads high."""
    inside = (rec.frame_t_ns >= imu.t_ns[0]) & (rec.frame_t_ns <= imu.t_ns[-1])
    frames = [f for f, k in zip(rec.frames, inside.tolist(), strict=True) if k]
    seg = np.array([np.subtract(f[dist], f[prox]) for f in frames], dtype=float)
    length = np.linalg.norm(seg, axis=1)
    filt = Filter()
    front = UnitFront(FrontParams(tau_acc_s=filt.front_tau_acc_s, r_rad2=filt.r_front))
    up, _ = front_update(front, imu.t_ns, imu.acc, imu.gyr)
    at_rest = imu.t_ns <= imu.t_ns[0] + 300_000_000

    def largest_turn(u: FloatArray, start: npt.NDArray[np.bool_]) -> float:
        u0 = np.mean(u[start], axis=0)
        u0 /= np.linalg.norm(u0)
        return float(np.max(np.arccos(np.clip(u @ u0, -1.0, 1.0))))

    first = np.arange(len(seg)) < 5
    if upright_length:
        vertical = -(seg @ np.asarray(UP)) / float(np.percentile(length, 90))
        forward = np.sign(seg @ axes.anterior_direction(frames, up=UP))
        incl = forward * np.arccos(np.clip(vertical, -1.0, 1.0))
        camera = float(np.max(np.abs(incl - np.mean(incl[first]))))
    else:
        camera = largest_turn(seg / length[:, None], first)
    return camera / largest_turn(up, at_rest)


def _core_refusals(out: Path) -> dict[str, int]:
    """The estimation core's refusal counts (its last ``diag/{operator}``)."""
    dec = decoder(OperatorDiag)
    last: dict[str, int] = {}
    for m in iter_messages(out, topics=lambda t: t.endswith("/diag/estimation")):
        last = dict(dec.decode(m.data).bad)
    return last


# -- BROAD --------------------------------------------------------------------------


def angle_between(u: FloatArray, v: FloatArray) -> FloatArray:
    """Angle (rad) between rows of u and v (NaN rows stay NaN)."""
    c = np.sum(u * v, axis=1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
    return np.asarray(np.arccos(np.clip(c, -1.0, 1.0)))


def quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=1,
    )


def broad_inclination(q_est: FloatArray, q_opt: FloatArray) -> FloatArray:
    """BROAD's inclination error (rad): q_e = q_est ⊗ q_opt⁻¹, 2·acos√(w² + z²)."""
    qe = q_est / np.linalg.norm(q_est, axis=1, keepdims=True)
    qo = q_opt / np.linalg.norm(q_opt, axis=1, keepdims=True)
    qo_inv = qo * np.array([1.0, -1.0, -1.0, -1.0])
    e = quat_mul(qe, qo_inv)
    return np.asarray(2.0 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0.0, 1.0)))


@dataclass(frozen=True)
class BroadResult:
    product: float
    tilt_adaptive: float
    tilt_fixed: float
    one_dof: float
    vqf: float
    vqf_offline: float
    gyro_only: float


def broad_truth(rec: importers.Recording) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Reference up vectors at the IMU samples (NaN where untracked) and the movement mask."""
    (imu,) = rec.imu.values()
    t = imu.t_ns
    tr, roll = rec.truth["imu_roll"]
    tp, pitch = rec.truth["imu_pitch"]
    if not np.array_equal(tr, tp):
        raise ValueError("truth/imu_roll and truth/imu_pitch differ in their times")
    up = np.full((len(t), 3), np.nan)
    idx = np.searchsorted(t, tr)
    up[idx] = importers.up_from_roll_pitch(roll, pitch)
    mask = np.zeros(len(t), dtype=bool)
    for a, b in json.loads(rec.metadata["jointflow.import"]["movement_t_ns"]):
        mask |= (t >= a) & (t <= b)
    return up, mask


def broad_trial(rec: importers.Recording, vqf_mod: Any, recording: Path, work: Path) -> BroadResult:
    (imu,) = rec.imu.values()
    up_ref, moving = broad_truth(rec)

    def rmse(up: FloatArray) -> float:
        return _rmse_deg(angle_between(up, up_ref)[moving])

    ts = float(np.median(np.diff(imu.t_ns))) * 1e-9
    gyr = np.ascontiguousarray(imu.gyr)
    acc = np.ascontiguousarray(imu.acc)
    q_vqf = vqf_mod.VQF(ts).updateBatch(gyr, acc)["quat6D"]
    q_off = vqf_mod.offlineVQF(gyr, acc, None, ts)["quat6D"]
    adaptive = run_tilt(imu.t_ns, acc, gyr, TILT_ADAPTIVE)
    fixed = run_tilt(imu.t_ns, acc, gyr, TILT_FIXED)
    # gyro only: the tilt filter that never trusts the accelerometer
    gyro_only = run_tilt(
        imu.t_ns, acc, gyr, TiltParams(accel_var_rad2=1e12, adaptive=False, init_bias_var=1e-12)
    )
    one = one_dof_up(rec, recording, work)
    return BroadResult(
        product=rmse(product_up(rec, recording, work)),
        tilt_adaptive=rmse(adaptive),
        tilt_fixed=rmse(fixed),
        one_dof=rmse(one),
        vqf=rmse(importers.up_from_quat(q_vqf)),
        vqf_offline=rmse(importers.up_from_quat(q_off)),
        gyro_only=rmse(gyro_only),
    )


#: the BROAD 1-DOF reference's [filter]: UTD-MHAD's paper-mode filter with q_e = 0
#: and e_θ known (the in-plane zero is the first sample's gravity, at rest)
BROAD_ONE_DOF_FILTER = msgspec.structs.replace(UTD_PAPER_FILTER, q_e=0.0, p0_e=1e-12)
#: the product's [filter] on BROAD (``product_up``): the front end, e_θ known as
#: above; q_θ and r_front chosen on trial 02 alone and held for every trial
#: (BROAD_CHOICE says how)
BROAD_FILTER = msgspec.structs.replace(
    BROAD_ONE_DOF_FILTER, method="vqf", q_theta=1e-2, r_front=1e-6
)


def _hand_held_axes(imu: importers.ImuArrays) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(rotation, along, normal) of a hand-held unit: the rates' principal axis,
    made perpendicular to the first sample's gravity direction (the unit starts
    at rest), which is ``along`` (φ = 0 there); normal = along × rotation."""
    a, _ = axes.dominant_axis(imu.gyr)
    along = imu.acc[0] / np.linalg.norm(imu.acc[0])
    rot = a - (a @ along) * along
    rot /= np.linalg.norm(rot)
    return rot, along, np.cross(along, rot)


def _hand_held_fused(
    rec: importers.Recording,
    recording: Path,
    work: Path,
    name: str,
    unit_axes: tuple[FloatArray, FloatArray, FloatArray],
    filt: Filter,
) -> tuple[Session, FloatArray]:
    """The fused angle, one per sample, of the one hand-held unit's
    ``inclination`` joint through ``jointflow process``: a session with its
    (rotation, along, normal), ``filt``, started from the resting pose, no
    camera (written as ``{stem}.{name}.toml``); returns (session, angle)."""
    (unit, imu), *_ = rec.imu.items()
    meta = rec.metadata["jointflow.import"]
    segment = "forearm_right"  # a hand-held unit; without a camera the segment only names the joint
    cfg = work / f"{recording.stem}.{name}.toml"
    s = write_session(cfg, meta, unit, segment, unit_axes, filt, Supervisor(init="rest"))
    out = work / f"{recording.stem}.{name}.out.mcap"
    process_file(recording, cfg, out)
    t, angle = read_angles(out, f"{segment}_incl")["fused"]
    if not np.array_equal(t, imu.t_ns):
        raise RuntimeError(f"{recording.name}: the core's fused angles are not one per sample")
    return s, angle


def product_up(rec: importers.Recording, recording: Path, work: Path) -> FloatArray:
    """The product's inclination through ``jointflow process``, as an up vector:
    an ``inclination`` joint of the one unit with ``[filter] method = "vqf"``
    (the unit's VQF front end, the paper's filter on top; no camera: started
    from the resting pose, e_θ known), its fused φ in the plane ⟂ ``rotation``
    (``_hand_held_axes``), and ψ, how far the unit is out of that plane, from
    the same front end on the same samples (operators/orientation.py, what the
    core's front end computed): u = cos ψ·(cos φ·A + sin φ·N) + sin ψ·R."""
    (_, imu), *_ = rec.imu.items()
    rot, along, normal = _hand_held_axes(imu)
    s, phi = _hand_held_fused(rec, recording, work, "product", (rot, along, normal), BROAD_FILTER)
    front = UnitFront(FrontParams(tau_acc_s=s.filter.front_tau_acc_s, r_rad2=s.filter.r_front))
    up, _ = front_update(front, imu.t_ns, imu.acc, imu.gyr)
    psi = np.arcsin(np.clip(up @ rot, -1.0, 1.0))
    return np.asarray(
        np.cos(psi)[:, None] * (np.cos(phi)[:, None] * along + np.sin(phi)[:, None] * normal)
        + np.sin(psi)[:, None] * rot
    )


def one_dof_up(rec: importers.Recording, recording: Path, work: Path) -> FloatArray:
    """The 1-DOF filter about the gyro's dominant axis through ``jointflow
    process`` (an ``inclination`` joint of one unit with vector axes, started
    from the resting pose, no camera: b_ω estimated from the accelerometer,
    e_θ held), as an up vector: the in-plane zero is the first sample's gravity
    (the unit starts at rest), the component along the axis is held from it."""
    (_, imu), *_ = rec.imu.items()
    a, _ = axes.dominant_axis(imu.gyr)
    u0 = imu.acc[0] / np.linalg.norm(imu.acc[0])
    perp = u0 - (u0 @ a) * a
    along = perp / np.linalg.norm(perp)
    normal = np.cross(along, a)
    _, theta = _hand_held_fused(
        rec, recording, work, "one-dof", (a, along, normal), BROAD_ONE_DOF_FILTER
    )
    return np.asarray(
        (u0 @ a) * a[None, :]
        + float(np.linalg.norm(perp))
        * (np.cos(theta)[:, None] * along + np.sin(theta)[:, None] * normal)
    )


# -- the command ---------------------------------------------------------------------


#: where each dataset comes from (docs/datasets.md has the folder layout)
DOWNLOADS = (
    "UTD-MHAD: https://www.utdallas.edu/~kehtar/UTD-MHAD.html (Inertial/, Skeleton/), "
    "BROAD: https://github.com/dlaidig/broad (data_mat/*.mat)"
)


def default_data() -> Path:
    """``$JOINTFLOW_DATA``, else the team's layout: a shared/data folder beside
    the repository (a plain clone has none: then ``--data DIR``)."""
    env = os.environ.get("JOINTFLOW_DATA")
    return Path(env) if env else (REPO.parent / "shared" / "data").resolve()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON")
    parser.add_argument(
        "--data",
        type=Path,
        metavar="DIR",
        help="folder holding utd-mhad/ and broad/ (default $JOINTFLOW_DATA; see docs/datasets.md)",
    )
    parser.add_argument(
        "--only", default="", metavar="TEXT", help="only the trials whose name contains TEXT"
    )


def _import_vqf() -> Any:
    try:
        import vqf
    except ImportError:
        from pipeline.cli import UserError

        raise UserError(
            "the vqf package is missing: install jointflow from its lock (make test) "
            "or pip install vqf"
        ) from None
    return vqf


def utd_trials(data: Path) -> list[tuple[str, Path, Path]]:
    root = data / "utd-mhad"
    out = []
    for inertial in sorted((root / "Inertial").glob("*_inertial.mat")):
        stem = inertial.name.removesuffix("_inertial.mat")
        skel = root / "Skeleton" / f"{stem}_skeleton.mat"
        if skel.is_file():
            out.append((stem, inertial, skel))
    return out


def broad_trials(data: Path) -> list[tuple[str, Path]]:
    return [(p.stem, p) for p in sorted((data / "broad").glob("*.mat"))]


def run(
    data: Path,
    *,
    only: str = "",
    log: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True),
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the JSON of issue 10, the extra figures for the tables)."""
    vqf_mod = _import_vqf()
    result: dict[str, Any] = {"utd_mhad": {}, "broad": {}}
    extra: dict[str, Any] = {"utd_mhad": {}, "broad": {}}
    with tempfile.TemporaryDirectory(prefix="jointflow-bench-real-") as tmp:
        work = Path(tmp)
        for stem, inertial, skel in utd_trials(data):
            if only not in stem:
                continue
            out = work / f"{stem}.mcap"
            utd_import(inertial, skel, out)
            r = utd_trial(out, work)
            result["utd_mhad"][stem] = {
                "calibrated_second_half_deg": round(r.calibrated_second, 3),
                "uncalibrated_second_half_deg": round(r.uncalibrated_second, 3),
            }
            extra["utd_mhad"][stem] = r
        for stem, path in broad_trials(data):
            if only not in stem:
                continue
            t0 = time.perf_counter()
            out = work / f"{stem}.mcap"
            importers.import_broad(path, out)
            b = broad_trial(importers.load_recording(out), vqf_mod, out, work)
            result["broad"][stem] = {
                "product_deg": round(b.product, 3),
                "tilt_adaptive_deg": round(b.tilt_adaptive, 3),
                "tilt_fixed_deg": round(b.tilt_fixed, 3),
                "one_dof_deg": round(b.one_dof, 3),
                "vqf_deg": round(b.vqf, 3),
            }
            extra["broad"][stem] = b
            log(f"  {stem}: {time.perf_counter() - t0:.1f} s")
    return result, extra


def format_tables(result: dict[str, Any], extra: dict[str, Any]) -> str:
    lines = [
        "UTD-MHAD: segment inclination vs the camera, RMSE in degrees, through jointflow process",
        "(estimated alignment; the camera present in the first half only: calibrated online,",
        "then inertial after the supervisor's timeout; uncalibrated: calibration = none)",
        f"  {'trial':<11} {'cal 1st':>8} {'cal 2nd':>8} {'uncal 1st':>9} {'uncal 2nd':>9} "
        f"{'paper cal':>9} {'uncal':>6} {'floor':>6} {'cam/unit':>8} {'upright':>7} {'frames':>9}  "
        "refused (calibrated run)",
    ]
    for stem, r in extra["utd_mhad"].items():
        refused = ", ".join(f"{k} {v}" for k, v in sorted(r.refused.items())) or "-"
        lines.append(
            f"  {stem:<11} {r.calibrated_first:8.2f} {r.calibrated_second:8.2f} "
            f"{r.uncalibrated_first:9.2f} {r.uncalibrated_second:9.2f} "
            f"{r.paper_calibrated_second:9.2f} {r.paper_uncalibrated_second:6.2f} "
            f"{r.calibrated_second_floor:6.2f} {r.camera_turn:8.2f} {r.camera_turn_upright:7.2f} "
            f"{r.first_frames:>5}+{r.second_frames:<3}  {refused}"
        )
    u = extra["utd_mhad"]
    for label, chosen in (("chosen on", True), ("scored on", False)):
        core = [
            s for s in u
            if s.split("_")[0] in LOWER_LIMB and (s.split("_")[1] in CHOICE_SUBJECTS) == chosen
        ]  # fmt: skip
        if not core:
            continue
        subjects = sorted({s.split("_")[1] for s in core})
        for name, cal, unc in (
            ("product", "calibrated_second", "uncalibrated_second"),
            ("paper", "paper_calibrated_second", "paper_uncalibrated_second"),
        ):
            wins = sum(getattr(u[s], cal) < getattr(u[s], unc) for s in core)
            med = float(np.median([getattr(u[s], cal) for s in core]))
            lines.append(
                f"  {label} {', '.join(subjects)} (a24, a25, a27), {name}: calibrated better "
                f"in {wins} of {len(core)}, median calibrated 2nd half {med:.2f}°"
            )
        floor = float(np.median([u[s].calibrated_second_floor for s in core]))
        lines.append(
            f"  {label} {', '.join(subjects)}: the best constant e_θ per second half would leave "
            f"a median of {floor:.2f}° (floor)"
        )
        for what, key in (("", "camera_turn"), (" from its vertical", "camera_turn_upright")):
            turn = [getattr(u[s], key) for s in core]
            lines.append(
                f"  {label} {', '.join(subjects)}: the camera's segment turns{what} "
                f"{min(turn):.2f}-{max(turn):.2f}× (median {float(np.median(turn)):.2f}) "
                f"as far as the unit ({'upright' if what else 'cam/unit'})"
            )
    if extra["utd_mhad"]:
        lines.append(
            "  (cam/unit: the camera's largest turn of the segment from its first frames over the "
            "unit's from its first 0.3 s, 3D, no axes: camera_turn_ratio; upright: the same from "
            "the segment's vertical component over its longest length, the depth left out; "
            "floor: the calibrated 2nd half less its mean error, an oracle)"
        )
        lines.append("  axes (found on the first half, operators/axes.py):")
        for stem, r in extra["utd_mhad"].items():
            lines.append(f"    {stem:<11} {r.axes} ({r.axis_note})")
    lines += [
        "",
        "BROAD: inclination RMSE over movement samples, degrees",
        f"  {'trial':<46} {'product':>7} {'/VQF':>5} {'tilt adapt':>10} {'tilt fixed':>10} "
        f"{'paper':>7} {'VQF':>6} {'VQF off':>7} {'gyro':>6}",
    ]
    for stem, b in extra["broad"].items():
        lines.append(
            f"  {stem:<46} {b.product:7.2f} {b.product / b.vqf:5.2f} {b.tilt_adaptive:10.2f} "
            f"{b.tilt_fixed:10.2f} {b.one_dof:7.2f} {b.vqf:6.2f} {b.vqf_offline:7.2f} "
            f"{b.gyro_only:6.2f}"
        )
    lines.append(
        '  (product: [filter] method = "vqf" through jointflow process; paper: method = "paper", '
        "the 1-DOF filter through process; VQF: causal 6D; VQF off: offlineVQF, acausal, for "
        "reference; gyro: gyro only)"
    )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    data = args.data if args.data is not None else default_data()
    if not data.is_dir():
        from pipeline.cli import UserError

        raise UserError(
            f"no data folder {data}: download {DOWNLOADS}, then --data DIR or "
            "JOINTFLOW_DATA=DIR (docs/datasets.md)"
        )
    result, extra = run(data, only=args.only)
    if not result["utd_mhad"] and not result["broad"]:
        from pipeline.cli import UserError

        raise UserError(f"no UTD-MHAD or BROAD trial under {data}")
    print(format_tables(result, extra))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
        print(f"wrote {args.json}")
    return 0
