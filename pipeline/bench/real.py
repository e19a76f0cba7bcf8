"""``jointflow bench real [--json FILE] [--data DIR]``: accuracy on the public
recordings in ../shared/data (issue 10). Every trial goes through
``jointflow import`` (pipeline/importers.py) into a recording first, and is
read back from it, so the benchmark sees what ``jointflow process`` sees.

UTD-MHAD (Kinect v1 + one unit; docs/datasets.md). The files have no
timestamps: the skeleton's offset and rate are estimated from the data at
import (``jointflow import utd-mhad --align estimate``,
importers.estimate_alignment, over the whole trial); frames outside the
inertial span are left out. Per trial, the inclination φ of the segment
carrying the unit (thigh for a24–a27, forearm for a16) against the camera's:

- the unit's axes are found from data while the camera is present, in the
  first half only (operators/axes.py), and used as vectors (rounding them to
  signed sensor axes costs 10–40° on these trials); the in-plane zero of the
  accelerometer angle is left to e_θ (it is not taken from the camera);
- ``calibrated``: the paper's 1-DOF filter [θ, b_ω, e_θ] (Eq. 3–6),
  initialised from the first camera frame, calibrated online against the
  camera in the first half (camera corrections, b_ω and e_θ estimated), then
  inertial only in the second half with b_ω and e_θ held (Fig. 5 protocol);
- ``uncalibrated``: the same filter initialised from the first camera frame
  (θ from it, e_θ = θ − θ_a at that instant, b_ω = 0), then inertial only:
  b_ω and e_θ never estimated;
- RMSE against the camera at the camera's frames, per half.

BROAD (one unit moved by hand, optical reference). The inclination metric of
its README (the angle between the estimated and the reference gravity
direction in the sensor frame, which equals 2·acos√(w² + z²) of
q_est ⊗ q_opt⁻¹), RMSE over the ``movement`` samples, for the tilt filter
(operators/tilt.py) with the Eq. 4 variance (on the vector residual, averaged
over 0.35 s) and with a fixed one, the 1-DOF
filter about the gyro's dominant axis, and VQF (``vqf`` package, 6D, the
causal ``VQF.updateBatch``; ``offlineVQF`` looks ahead and is printed for
reference only). The tilt parameters were chosen on trial 02 alone and are
held for every trial (``TILT_FIXED`` / ``TILT_ADAPTIVE`` below say how).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from operators import axes
from operators.accel_angle import eq4_variance
from operators.kalman import CALIBRATING, INERTIAL, INERTIAL_UNCALIBRATED, JointFilter
from operators.tilt import TiltParams, run_tilt
from pipeline import importers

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


# -- the paper's 1-DOF filter (the product's: operators/kalman.py) ---------------


@dataclass(frozen=True)
class OneDofParams:
    """Variances in rad² (densities per second), Eq. 4 constants: the fields
    of SESSION.toml's ``[filter]`` that the 1-DOF filter uses. Chosen on
    UTD-MHAD a24_s1_t1 alone (lowest calibrated second-half RMSE over the grid
    q_θ {1e-3, 1e-2}, q_b {1e-5, 1e-4}, q_e {1e-4, 1e-3}, r {3e-3, 1e-2},
    r_k {1e-2, 3e-2, 1e-1}), held for every trial."""

    q_theta: float = 1e-2
    q_b: float = 1e-4
    q_e: float = 1e-4
    r_accel: float = 1e-2
    lambda_: float = 2.0
    beta: float = 30.0
    r_camera: float = 1e-2
    gravity: float = 9.80665
    p0_theta: float = 3e-3
    p0_b: float = 1e-3
    p0_e: float = 3e-2
    gate_nis: float = 1e9


def run_one_dof(
    t_ns: npt.NDArray[np.int64],
    omega: FloatArray,
    theta_a: FloatArray,
    f_norm: FloatArray,
    params: OneDofParams,
    *,
    theta0: float,
    e0: float,
    cam_t_ns: npt.NDArray[np.int64] | None = None,
    cam_theta: FloatArray | None = None,
    calibrate_until_ns: int | None = None,
    estimate_bias: bool = False,
) -> FloatArray:
    """θ after each sample through the product's filter (``JointFilter``),
    initialised at the first sample with θ = ``theta0``, e_θ = ``e0``,
    b_ω = 0. Up to ``calibrate_until_ns`` it calibrates (b_ω, e_θ estimated;
    camera frames fused at their capture time); after that, and throughout
    when None, it is inertial with b_ω and e_θ held (Eq. 4 for r(f));
    ``estimate_bias``: inertial with e_θ held but b_ω estimated from the
    accelerometer (the product's mode for a joint never calibrated)."""
    p = params
    f = JointFilter(q_theta=p.q_theta, q_b=p.q_b, q_e=p.q_e, q_b_inertial=0.0, gate_nis=p.gate_nis)
    frames: list[tuple[int, float]] = []
    if cam_t_ns is not None and cam_theta is not None:
        frames = list(zip(cam_t_ns.tolist(), cam_theta.tolist(), strict=True))
    until = -1 if calibrate_until_ns is None else calibrate_until_ns
    inertial = INERTIAL_UNCALIBRATED if estimate_bias else INERTIAL
    f.set_mode(CALIBRATING if int(t_ns[0]) <= until else inertial)
    f.initialise(
        int(t_ns[0]),
        theta=theta0,
        p_theta=p.p0_theta,
        b=0.0,
        p_b=p.p0_b,
        e=e0,
        p_e=p.p0_e,
        w=float(omega[0]),
    )
    out = np.empty(len(t_ns))
    k = 0
    ts, ws, zs, fs = t_ns.tolist(), omega.tolist(), theta_a.tolist(), f_norm.tolist()
    for i, t in enumerate(ts):
        while k < len(frames) and frames[k][0] <= t:
            tf, th = frames[k]
            k += 1
            if tf <= until:
                f.camera(tf, th, p.r_camera)
        if t > until and f.mode != inertial:
            f.set_mode(inertial)
        r = eq4_variance(p.r_accel, p.lambda_, p.beta, eq5_ratio(fs[i], p.gravity))
        # the wrapped accelerometer angle nearest the filter's θ − e_θ
        z = zs[i] + 2.0 * math.pi * round((f.th - f.e - zs[i]) / (2.0 * math.pi))
        f.step(t, ws[i], z, r)
        out[i] = f.th
    return out


def eq5_ratio(f_norm: float, gravity: float) -> float:
    """r_i(f) of Eq. 5 from |f|."""
    return (gravity - f_norm) / gravity


# -- UTD-MHAD ----------------------------------------------------------------------


@dataclass(frozen=True)
class UtdResult:
    calibrated_first: float
    calibrated_second: float
    uncalibrated_first: float
    uncalibrated_second: float
    axes: str
    axis_note: str


def _rmse_deg(err: FloatArray) -> float:
    return float(np.degrees(np.sqrt(np.nanmean(np.square(err)))))


def _vec(v: FloatArray) -> str:
    return "[" + ", ".join(f"{x:+.2f}" for x in v.tolist()) + "]"


def utd_trial(rec: importers.Recording, params: OneDofParams) -> UtdResult:
    (unit, imu), *_ = rec.imu.items()
    _seg, prox, dist = axes.PLACEMENT_SEGMENTS[unit]
    # the frames inside the inertial span (estimated alignment may put a few outside)
    inside = (rec.frame_t_ns >= imu.t_ns[0]) & (rec.frame_t_ns <= imu.t_ns[-1])
    frames = [f for f, keep in zip(rec.frames, inside.tolist(), strict=True) if keep]
    phi_cam = axes.segment_inclination(frames, prox, dist)
    ft = rec.frame_t_ns[inside]
    half = int(imu.t_ns[0] + (imu.t_ns[-1] - imu.t_ns[0]) // 2)
    first = ft <= half
    try:
        fit = axes.fit_from_camera(imu.t_ns, imu.acc, imu.gyr, ft[first], phi_cam[first])
        rotation, along, normal = fit.rotation, fit.along, fit.normal
        off = math.degrees(fit.signed_axes().errors_rad[0])
        note = f"slope {fit.gyro_scale:.2f}, {off:.0f}° from a signed axis"
    except ValueError:
        # The segment barely moved while the camera saw it: the gyro's principal axis.
        rotation, _ = axes.dominant_axis(imu.gyr[imu.t_ns <= half])
        along = np.array([1.0, 0.0, 0.0]) - rotation[0] * rotation
        along /= np.linalg.norm(along)
        normal = np.cross(along, rotation)
        note = "too little motion for a camera fit: dominant gyro axis"
    omega = imu.gyr @ rotation
    theta_a = np.unwrap(np.arctan2(imu.acc @ normal, imu.acc @ along))
    f_norm = np.linalg.norm(imu.acc, axis=1)
    theta0 = float(phi_cam[0])
    # e_θ = θ − θ_a at the first frame (the accelerometer's angle there)
    ta0 = float(np.interp(ft[0], imu.t_ns, theta_a))
    e0 = theta0 - ta0
    cal = run_one_dof(
        imu.t_ns,
        omega,
        theta_a,
        f_norm,
        params,
        theta0=theta0,
        e0=e0,
        cam_t_ns=ft,
        cam_theta=phi_cam,
        calibrate_until_ns=half,
    )
    unc = run_one_dof(imu.t_ns, omega, theta_a, f_norm, params, theta0=theta0, e0=e0)
    cal_at = np.interp(ft, imu.t_ns, cal)
    unc_at = np.interp(ft, imu.t_ns, unc)
    second = ~first
    return UtdResult(
        calibrated_first=_rmse_deg(cal_at[first] - phi_cam[first]),
        calibrated_second=_rmse_deg(cal_at[second] - phi_cam[second]),
        uncalibrated_first=_rmse_deg(unc_at[first] - phi_cam[first]),
        uncalibrated_second=_rmse_deg(unc_at[second] - phi_cam[second]),
        axes=f"rot {_vec(rotation)} along {_vec(along)}",
        axis_note=note,
    )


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


def broad_trial(rec: importers.Recording, vqf_mod: Any) -> BroadResult:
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
    one = one_dof_up(imu.t_ns, acc, gyr)
    return BroadResult(
        tilt_adaptive=rmse(adaptive),
        tilt_fixed=rmse(fixed),
        one_dof=rmse(one),
        vqf=rmse(importers.up_from_quat(q_vqf)),
        vqf_offline=rmse(importers.up_from_quat(q_off)),
        gyro_only=rmse(gyro_only),
    )


def one_dof_up(t_ns: npt.NDArray[np.int64], acc: FloatArray, gyr: FloatArray) -> FloatArray:
    """The 1-DOF filter about the gyro's dominant axis, as an up vector: the
    in-plane zero is the first sample's gravity (the unit starts at rest),
    the component along the axis is held from it."""
    a, _ = axes.dominant_axis(gyr)
    u0 = acc[0] / np.linalg.norm(acc[0])
    perp = u0 - (u0 @ a) * a
    along = perp / np.linalg.norm(perp)
    normal = np.cross(along, a)
    theta_a = np.unwrap(np.arctan2(acc @ normal, acc @ along))
    theta = run_one_dof(
        t_ns,
        gyr @ a,
        theta_a,
        np.linalg.norm(acc, axis=1),
        OneDofParams(q_e=0.0),
        theta0=float(theta_a[0]),
        e0=0.0,
        calibrate_until_ns=int(t_ns[-1]),
    )
    return np.asarray(
        (u0 @ a) * a[None, :]
        + float(np.linalg.norm(perp))
        * (np.cos(theta)[:, None] * along + np.sin(theta)[:, None] * normal)
    )


# -- the command ---------------------------------------------------------------------


def default_data() -> Path:
    """../shared/data from the working directory, else beside the repository."""
    for base in (Path.cwd(), REPO):
        cand = (base / ".." / "shared" / "data").resolve()
        if cand.is_dir():
            return cand
    return (REPO / ".." / "shared" / "data").resolve()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON")
    parser.add_argument(
        "--data",
        type=Path,
        metavar="DIR",
        help="folder holding utd-mhad/ and broad/ (default ../shared/data, from the "
        "working directory or beside the repository)",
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
            "the vqf package is missing (a benchmark-only dependency): "
            "pip install 'jointflow[bench]' or pip install vqf"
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
    params = OneDofParams()
    with tempfile.TemporaryDirectory(prefix="jointflow-bench-real-") as tmp:
        for stem, inertial, skel in utd_trials(data):
            if only not in stem:
                continue
            out = Path(tmp) / f"{stem}.mcap"
            importers.import_utd(inertial, skel, out, align="estimate")
            r = utd_trial(importers.load_recording(out), params)
            result["utd_mhad"][stem] = {
                "calibrated_second_half_deg": round(r.calibrated_second, 3),
                "uncalibrated_second_half_deg": round(r.uncalibrated_second, 3),
            }
            extra["utd_mhad"][stem] = r
        for stem, path in broad_trials(data):
            if only not in stem:
                continue
            t0 = time.perf_counter()
            out = Path(tmp) / f"{stem}.mcap"
            importers.import_broad(path, out)
            b = broad_trial(importers.load_recording(out), vqf_mod)
            result["broad"][stem] = {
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
        "UTD-MHAD: segment inclination vs the camera, RMSE in degrees (estimated alignment;",
        "calibrated online in the first half, inertial only in the second)",
        f"  {'trial':<11} {'cal 1st':>8} {'cal 2nd':>8} {'uncal 1st':>9} {'uncal 2nd':>9}  axes",
    ]
    for stem, r in extra["utd_mhad"].items():
        lines.append(
            f"  {stem:<11} {r.calibrated_first:8.2f} {r.calibrated_second:8.2f} "
            f"{r.uncalibrated_first:9.2f} {r.uncalibrated_second:9.2f}  {r.axes} ({r.axis_note})"
        )
    core = [s for s in extra["utd_mhad"] if s.split("_")[0] in ("a24", "a25", "a27")]
    if core:
        wins = sum(
            extra["utd_mhad"][s].calibrated_second < extra["utd_mhad"][s].uncalibrated_second
            for s in core
        )
        med = float(np.median([extra["utd_mhad"][s].calibrated_second for s in core]))
        lines.append(
            f"  sit-to-stand, stand-to-sit, squat: calibrated better in {wins} of {len(core)}, "
            f"median calibrated 2nd half {med:.2f}°"
        )
    lines += [
        "",
        "BROAD: inclination RMSE over movement samples, degrees",
        f"  {'trial':<46} {'tilt adapt':>10} {'tilt fixed':>10} {'1-DOF':>7} {'VQF':>6} "
        f"{'VQF off':>7} {'gyro':>6}",
    ]
    for stem, b in extra["broad"].items():
        lines.append(
            f"  {stem:<46} {b.tilt_adaptive:10.2f} {b.tilt_fixed:10.2f} {b.one_dof:7.2f} "
            f"{b.vqf:6.2f} {b.vqf_offline:7.2f} {b.gyro_only:6.2f}"
        )
    lines.append("  (VQF: causal 6D; VQF off: offlineVQF, acausal, for reference; gyro: gyro only)")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    data = args.data if args.data is not None else default_data()
    if not data.is_dir():
        from pipeline.cli import UserError

        raise UserError(f"no data folder {data} (see docs/datasets.md; --data DIR)")
    result, extra = run(data, only=args.only)
    if not result["utd_mhad"] and not result["broad"]:
        from pipeline.cli import UserError

        raise UserError(f"no UTD-MHAD or BROAD trial under {data}")
    print(format_tables(result, extra))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
        print(f"wrote {args.json}")
    return 0
