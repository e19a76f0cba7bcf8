"""``jointflow import``: public datasets into recordings in the message contract.

    jointflow import utd-mhad INERTIAL.mat SKELETON.mat -o FILE.mcap
    jointflow import broad TRIAL.mat -o FILE.mcap

The output is an ordinary jointflow recording (docs/contract.md §5, written with
``pipeline.mcap_io.McapSink``): one channel per key, JSON messages with
jsonschema schemas, log time = publish time = ``t_ns`` (the sample reached
"the bus" when it was taken: the datasets carry no arrival times). A metadata
record ``jointflow.import`` states the source files (SHA-256), the unit
conversions and every assumption, so a reader of the file knows what is
measured and what is made up. Where each dataset comes from and how to point
jointflow at it: docs/datasets.md.

UTD-MHAD (Chen, Jafari, Kehtarnavaz, ICIP 2015): ``d_iner`` N×6 (g, deg/s) and
``d_skel`` 20×3×T (Kinect v1 joints, metres). Neither file has timestamps.
The inertial stream is taken at its nominal 50 Hz; the skeleton frames are
spread evenly over the same span as the inertial samples ("span alignment":
first frame at the first sample, last frame at the last sample), which is
what the streams' claimed synchronisation implies and what the data support
(docs/datasets.md). ``--align estimate`` instead finds the skeleton's
offset and rate from the data (``estimate_alignment``: the time map under
which the integrated gyro rate explains the camera's inclination of the
unit's segment best); on the thigh trials it finds the skeleton spanning
5–10 % more time than the inertial stream, centred on it. Frames that fall
outside the inertial span are kept. ``--skeleton-offset-ms`` shifts the
skeleton if a user knows better.

  keys: ``jf/{site}/{subject}/imu/{unit}`` (ImuSample; unit ``thigh_right``
  for actions 22–27, ``wrist_right`` for 1–21, the dataset's placements) and
  ``jf/{site}/{subject}/skeleton/kinect`` (SkeletonFrame, the 20 joints under
  their docs/contract.md §3 names).

BROAD (Laidig et al., Data 2021): ``imu_acc`` (m/s²), ``imu_gyr`` (rad/s) at
``sampling_rate``, and the optical orientation ``opt_quat`` (sensor to ENU).
The reference goes on ``truth/`` as JointAngle (source ``truth``): a
JointAngle is one angle, so the reference's gravity direction in the sensor
frame u = R_optᵀ·e_z is carried exactly by two angles, ``imu_roll`` =
atan2(u_y, u_z) and ``imu_pitch`` = atan2(−u_x, √(u_y²+u_z²)) (so
u = (−sin p, sin r·cos p, cos r·cos p)), plus ``imu_incl`` = acos(u_z), the
inclination of the sensor z axis, for display. The heading is not carried
(6D filters cannot observe it). Rows where the optical system lost track
(NaN) have no truth message. The samples BROAD counts in its errors
(``movement``) are stated in the metadata as ``t_ns`` intervals. The
magnetometer is not imported (ImuSample has no field for it).
"""

from __future__ import annotations

import argparse
import faulthandler
import hashlib
import json
import math
import os
import pickle
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

import pipeline
from pipeline import keys
from pipeline.mcap_io import McapSink
from pipeline.messages import ImuSample, JointAngle, SkeletonFrame, encode

G_STANDARD = 9.80665  # m/s² per g (the unit of UTD-MHAD's accelerometer)
UTD_IMU_RATE_HZ = 50.0
DEFAULT_T0_NS = 1_000_000_000  # the datasets have no clock: times start here

#: UTD-MHAD's joint order (Skeleton_joint_order.txt, 1-based there) as docs/contract.md §3 names
UTD_JOINTS: tuple[str, ...] = (
    "head",
    "shoulder_center",
    "spine",
    "hip_center",
    "shoulder_left",
    "elbow_left",
    "wrist_left",
    "hand_left",
    "shoulder_right",
    "elbow_right",
    "wrist_right",
    "hand_right",
    "hip_left",
    "knee_left",
    "ankle_left",
    "foot_left",
    "hip_right",
    "knee_right",
    "ankle_right",
    "foot_right",
)

UTD_ACTIONS: dict[int, str] = {
    16: "arm curl (two arms)",
    22: "jogging in place",
    23: "walking in place",
    24: "sit to stand",
    25: "stand to sit",
    26: "forward lunge (left foot forward)",
    27: "squat (two arms stretched out)",
}

_UTD_NAME = re.compile(r"^a(\d+)_s(\d+)_t(\d+)")
_BROAD_NAME = re.compile(r"^(\d+)_")

FloatArray = npt.NDArray[np.float64]


class ImportError_(ValueError):
    """A dataset file that is not what the importer expects."""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _loadmat(path: Path, variables: tuple[str, ...]) -> dict[str, Any]:
    if not path.is_file():
        raise FileNotFoundError(2, "No such file", str(path))
    data = _loadmat_isolated(path)
    missing = [v for v in variables if v not in data]
    if missing:
        raise ImportError_(f"{path}: no variable {', '.join(missing)} (is it the right file?)")
    return data


def _loadmat_isolated(path: Path) -> dict[str, Any]:
    """scipy's ``loadmat`` of ``path`` in a forked child, its result sent back.

    On a corrupted file scipy (1.17) can die of SIGSEGV inside its MATLAB 5
    reader: one changed byte of a variable's header is enough (found by the
    thorough fuzz run, docs/reliability.md). In a child, that is an
    ``ImportError_`` naming the file, like any other file that is not .mat,
    and not the end of ``jointflow import`` (or of whatever imported it). The
    variables come back pickled (a dataset's .mat files are small). Where
    there is no ``fork``, the reader runs in this process."""
    from scipy.io import loadmat

    if not hasattr(os, "fork"):
        try:
            return dict(loadmat(str(path)))
        except Exception as e:  # scipy raises several types for a file that is not .mat
            raise ImportError_(f"{path}: not a MATLAB .mat file ({e})") from None
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: only the reader, then out without any clean-up
        try:
            os.close(r)
            faulthandler.disable()  # its crash is reported by the parent, in one line
            try:
                out: tuple[str, Any] = ("ok", dict(loadmat(str(path))))
            except Exception as e:  # scipy raises several types for a file that is not .mat
                out = ("error", str(e))
            try:
                blob = pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as e:
                blob = pickle.dumps(("error", f"its variables cannot be passed on: {e}"))
            with os.fdopen(w, "wb") as f:
                f.write(blob)
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        blob = f.read()
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        raise ImportError_(
            f"{path}: not a MATLAB .mat file (the reader died of signal "
            f"{os.WTERMSIG(status)} on it)"
        )
    try:
        kind, value = pickle.loads(blob)
    except Exception:
        raise ImportError_(f"{path}: not a MATLAB .mat file (the reader gave no result)") from None
    if kind != "ok":
        raise ImportError_(f"{path}: not a MATLAB .mat file ({value})")
    data: dict[str, Any] = value
    return data


# -- UTD-MHAD ------------------------------------------------------------------


@dataclass(frozen=True)
class UtdTrial:
    """One UTD-MHAD trial in the contract's units, times already assigned."""

    stem: str
    action: int
    subject: str
    unit: str
    imu_t_ns: list[int]
    acc_m_s2: list[tuple[float, float, float]]
    gyr_rad_s: list[tuple[float, float, float]]
    skel_t_ns: list[int]
    joints: list[dict[str, tuple[float, float, float]]]


def utd_placement(action: int) -> str:
    """The unit's placement in UTD-MHAD: right wrist for actions 1–21, right thigh for 22–27."""
    return "thigh_right" if action >= 22 else "wrist_right"


def span_times(n: int, *, t0_ns: int, span_ns: int) -> list[int]:
    """``n`` instants spread evenly from ``t0_ns`` to ``t0_ns + span_ns`` inclusive."""
    if n == 1:
        return [t0_ns]
    return [t0_ns + round(k * span_ns / (n - 1)) for k in range(n)]


@dataclass(frozen=True)
class Alignment:
    """Skeleton time map: frame k at t0 + offset_s + scale·k·span/(T − 1) (span
    alignment is scale 1, offset 0), with the fit's residual (rad) and the
    slope of the camera's angle on the integrated gyro rate."""

    scale: float
    offset_s: float
    residual_rad: float
    slope: float


def estimate_alignment(
    imu_t_ns: npt.NDArray[np.int64],
    gyr: FloatArray,
    frame_phi: FloatArray,
    *,
    scales: FloatArray | None = None,
    offsets_s: FloatArray | None = None,
    min_coverage: float = 0.9,
    until_s: float | None = None,
) -> Alignment:
    """The skeleton's offset and rate against the inertial stream (files without
    timestamps). For each candidate map (scale 0.85–1.15 of the span, offset
    ±0.3 s, at least ``min_coverage`` of the frames inside the inertial span),
    the camera's segment angle φ is regressed on the integrated rate about the
    gyro's principal axis (Eq. 2) plus an offset and a drift; the map with the
    smallest residual wins. The slope is left free: the Kinect's thigh angle
    moves 0.65–1.05× the unit's on these trials, which no time map explains.
    ``until_s``: only the frames a map places at most that long after the
    first sample count (a later camera that must stay unseen)."""
    from operators.axes import dominant_axis

    t = (np.asarray(imu_t_ns) - imu_t_ns[0]).astype(float) * 1e-9
    axis, _ = dominant_axis(gyr)
    rate = np.asarray(gyr) @ axis
    angle = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(t))])
    frames = len(frame_phi)
    base = np.linspace(0.0, t[-1], frames)
    sc = np.arange(0.85, 1.1501, 0.01) if scales is None else scales
    of = np.arange(-0.3, 0.3001, 0.01) if offsets_s is None else offsets_s
    best: Alignment | None = None
    for scale in sc.tolist():
        for off in of.tolist():
            tc = off + scale * base
            inside = (tc >= 0.0) & (tc <= t[-1])
            if inside.sum() < max(3, min_coverage * frames):
                continue
            if until_s is not None:
                inside &= tc <= until_s
            g = np.interp(tc[inside], t, angle)
            design = np.column_stack([g, np.ones_like(g), tc[inside]])
            sol, *_ = np.linalg.lstsq(design, frame_phi[inside], rcond=None)
            res = float(np.sqrt(np.mean((design @ sol - frame_phi[inside]) ** 2)))
            if best is None or res < best.residual_rad:
                best = Alignment(float(scale), float(off), res, abs(float(sol[0])))
    if best is None:
        raise ImportError_("estimate_alignment: no candidate time map covers the frames")
    return best


def read_utd(
    inertial: Path,
    skeleton: Path,
    *,
    t0_ns: int = DEFAULT_T0_NS,
    skeleton_offset_ns: int = 0,
    align: str = "span",
    align_until_s: float | None = None,
) -> UtdTrial:
    """Read a UTD-MHAD pair: convert units, assign times (``align``: ``span``,
    or ``estimate`` with ``estimate_alignment``)."""
    stem = inertial.name.removesuffix(".mat").removesuffix("_inertial")
    stem_s = skeleton.name.removesuffix(".mat").removesuffix("_skeleton")
    if stem != stem_s:
        raise ImportError_(f"{inertial.name} and {skeleton.name} are not the same trial")
    m = _UTD_NAME.match(stem)
    if m is None:
        raise ImportError_(f"{inertial.name}: not a UTD-MHAD name (a<action>_s<subject>_t<trial>)")
    action, subject = int(m.group(1)), f"s{int(m.group(2))}"
    d = np.asarray(_loadmat(inertial, ("d_iner",))["d_iner"], dtype=float)
    k = np.asarray(_loadmat(skeleton, ("d_skel",))["d_skel"], dtype=float)
    if d.ndim != 2 or d.shape[1] != 6 or len(d) < 2:
        raise ImportError_(f"{inertial}: d_iner has shape {d.shape}, expected N×6 with N >= 2")
    if k.ndim != 3 or k.shape[:2] != (20, 3) or k.shape[2] < 1:
        raise ImportError_(f"{skeleton}: d_skel has shape {k.shape}, expected 20×3×T")
    if not (np.isfinite(d).all() and np.isfinite(k).all()):
        raise ImportError_(f"{stem}: the data hold NaN or infinite values")
    n, frames = len(d), k.shape[2]
    period_ns = round(1e9 / UTD_IMU_RATE_HZ)
    imu_t = [t0_ns + i * period_ns for i in range(n)]
    with np.errstate(over="ignore"):  # a finite but absurd value: refused below
        acc = d[:, :3] * G_STANDARD
        gyr = np.radians(d[:, 3:])
    if not (np.isfinite(acc).all() and np.isfinite(gyr).all()):
        # found by the thorough fuzz run: 1e308 g is finite, in m/s² it is not
        raise ImportError_(f"{inertial}: d_iner holds values too large for m/s² or rad/s")
    span_ns = (n - 1) * period_ns
    skel_t = span_times(frames, t0_ns=t0_ns + skeleton_offset_ns, span_ns=span_ns)
    joints = [
        {
            name: (float(x), float(y), float(z))
            for name, (x, y, z) in zip(UTD_JOINTS, k[:, :, f], strict=True)
        }
        for f in range(frames)
    ]
    if align == "estimate":
        from operators import axes

        _, prox, dist = axes.PLACEMENT_SEGMENTS[utd_placement(action)]
        phi = axes.segment_inclination(joints, prox, dist)
        a = estimate_alignment(np.asarray(imu_t, dtype=np.int64), gyr, phi, until_s=align_until_s)
        skel_t = [
            t0_ns + skeleton_offset_ns + round(a.offset_s * 1e9 + a.scale * (t - t0_ns))
            for t in span_times(frames, t0_ns=t0_ns, span_ns=span_ns)
        ]
    elif align != "span":
        raise ImportError_(f"align must be span or estimate, got {align!r}")
    return UtdTrial(
        stem=stem,
        action=action,
        subject=subject,
        unit=utd_placement(action),
        imu_t_ns=imu_t,
        acc_m_s2=[(a[0], a[1], a[2]) for a in acc.tolist()],
        gyr_rad_s=[(g[0], g[1], g[2]) for g in gyr.tolist()],
        skel_t_ns=skel_t,
        joints=joints,
    )


def utd_messages(
    trial: UtdTrial, *, site: str, camera: str = "kinect"
) -> Iterator[tuple[str, bytes, int]]:
    """(key, payload, t_ns) of a trial, in time order (IMU first on a tie)."""
    imu_key = keys.imu(site, trial.subject, trial.unit)
    skel_key = keys.skeleton(site, trial.subject, camera)
    items: list[tuple[int, int, int, str, bytes]] = []
    for i, t in enumerate(trial.imu_t_ns):
        msg = ImuSample(t, i, trial.unit, trial.acc_m_s2[i], trial.gyr_rad_s[i])
        items.append((t, 0, i, imu_key, encode(msg)))
    for f, t in enumerate(trial.skel_t_ns):
        frame = SkeletonFrame(t, f, camera, trial.joints[f])
        items.append((t, 1, f, skel_key, encode(frame)))
    items.sort(key=lambda it: it[:3])
    for t, _, _, key, payload in items:
        yield key, payload, t


def import_utd(
    inertial: Path,
    skeleton: Path,
    out: Path,
    *,
    site: str = "utd-mhad",
    t0_ns: int = DEFAULT_T0_NS,
    skeleton_offset_ms: float = 0.0,
    align: str = "span",
    align_until_s: float | None = None,
) -> dict[str, Any]:
    """Write one UTD-MHAD trial as a recording; returns the import metadata
    (``align_until_s``: ``estimate_alignment``'s ``until_s``)."""
    trial = read_utd(
        inertial,
        skeleton,
        t0_ns=t0_ns,
        skeleton_offset_ns=round(skeleton_offset_ms * 1e6),
        align=align,
        align_until_s=align_until_s,
    )
    n, frames = len(trial.imu_t_ns), len(trial.skel_t_ns)
    span_s = (trial.imu_t_ns[-1] - trial.imu_t_ns[0]) * 1e-9
    cam_s = (trial.skel_t_ns[-1] - trial.skel_t_ns[0]) * 1e-9
    if align == "span":
        alignment = (
            "span: skeleton frames spread evenly over the inertial span "
            f"(first frame at the first sample, last at the last, {span_s:.3f} s), offset "
            f"{skeleton_offset_ms:g} ms; implied camera rate {(frames - 1) / span_s:.2f} fps "
            "(nominal 30 fps: frames are dropped or the rates differ; assumed even)"
        )
    else:
        alignment = (
            "estimate: skeleton frames evenly spaced, offset and rate found from the data "
            "(importers.estimate_alignment: integrated gyro rate against the camera's "
            f"segment angle); first frame at {(trial.skel_t_ns[0] - t0_ns) * 1e-9:+.3f} s, "
            f"camera span {cam_s:.3f} s against the inertial {span_s:.3f} s, "
            f"{(frames - 1) / cam_s:.2f} fps; extra offset {skeleton_offset_ms:g} ms"
            + ("" if align_until_s is None else f"; from the frames up to {align_until_s:.3f} s")
        )
    meta = {
        "dataset": "UTD-MHAD (C. Chen, R. Jafari, N. Kehtarnavaz, ICIP 2015)",
        "trial": trial.stem,
        "action": f"a{trial.action}: {UTD_ACTIONS.get(trial.action, 'unknown')}",
        "inertial_file": inertial.name,
        "inertial_sha256": _sha256(inertial),
        "skeleton_file": skeleton.name,
        "skeleton_sha256": _sha256(skeleton),
        "site": site,
        "subject": trial.subject,
        "unit": trial.unit,
        "unit_placement": "right thigh" if trial.unit == "thigh_right" else "right wrist",
        "camera": "kinect",
        "imu_samples": str(n),
        "skeleton_frames": str(frames),
        "units": f"acc: g x {G_STANDARD} -> m/s^2; gyr: deg/s x pi/180 -> rad/s; "
        "skeleton: metres in the Kinect v1 camera frame (y up, z depth), unchanged",
        "timestamps": "none in the source files; t_ns assigned, starting at "
        f"{t0_ns} ns (no wall-clock meaning)",
        "imu_timing": f"nominal {UTD_IMU_RATE_HZ:g} Hz, evenly spaced (assumed)",
        "alignment": alignment,
        "log_time": "log time = publish time = t_ns (no arrival times in the source)",
        "sensor_axes": "not documented by the dataset; see operators/axes.py to find them",
        "joints": "the 20 Kinect v1 joints of the source, renamed to docs/contract.md section 3",
        "importer": f"jointflow {pipeline.__version__} apps/importers.py",
    }
    with McapSink(out, metadata={"jointflow": _writer_meta(), "jointflow.import": meta}) as sink:
        for key, payload, t in utd_messages(trial, site=site):
            sink.write(key, payload, t, t)
    return meta


# -- BROAD ---------------------------------------------------------------------


@dataclass(frozen=True)
class BroadTrial:
    stem: str
    subject: str
    rate_hz: float
    t_ns: list[int]
    acc_m_s2: FloatArray
    gyr_rad_s: FloatArray
    quat: FloatArray  # N×4 [w x y z], NaN rows where the reference lost track
    movement: npt.NDArray[np.bool_]


#: the sampling rates a BROAD file may state (the dataset's is 286 Hz)
MIN_RATE_HZ, MAX_RATE_HZ = 0.1, 100_000.0


def read_broad(path: Path, *, t0_ns: int = DEFAULT_T0_NS) -> BroadTrial:
    data = _loadmat(path, ("imu_acc", "imu_gyr", "opt_quat", "sampling_rate", "movement"))
    stem = path.name.removesuffix(".mat")
    m = _BROAD_NAME.match(stem)
    subject = (
        f"trial{m.group(1)}" if m else keys.chunk(re.sub(r"[^A-Za-z0-9_.-]", "_", stem), "subject")
    )
    acc = np.asarray(data["imu_acc"], dtype=float)
    gyr = np.asarray(data["imu_gyr"], dtype=float)
    quat = np.asarray(data["opt_quat"], dtype=float)
    movement = np.asarray(data["movement"]).ravel().astype(bool)
    rate = float(np.asarray(data["sampling_rate"]).ravel()[0])
    n = len(acc)
    if acc.shape != (n, 3) or gyr.shape != (n, 3) or quat.shape != (n, 4) or len(movement) != n:
        raise ImportError_(f"{path}: imu_acc, imu_gyr, opt_quat, movement differ in length")
    if not (np.isfinite(acc).all() and np.isfinite(gyr).all()):
        raise ImportError_(f"{path}: imu_acc or imu_gyr holds NaN")
    if not (math.isfinite(rate) and MIN_RATE_HZ <= rate <= MAX_RATE_HZ):
        # a rate of 1e-300 Hz is finite and > 0, and its sample times are not
        raise ImportError_(
            f"{path}: sampling_rate = {rate!r}, not in [{MIN_RATE_HZ}, {MAX_RATE_HZ}] Hz"
        )
    t = [t0_ns + round(i * 1e9 / rate) for i in range(n)]
    return BroadTrial(stem, subject, rate, t, acc, gyr, quat, movement)


def up_from_quat(quat: FloatArray) -> FloatArray:
    """Earth "up" (ENU z) in the sensor frame, R(q)ᵀ·e_z, for sensor-to-earth [w x y z] rows."""
    w, x, y, z = quat.T
    return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)


def roll_pitch_from_up(up: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The two angles that carry an up vector exactly (see the module docstring)."""
    roll = np.arctan2(up[:, 1], up[:, 2])
    pitch = np.arctan2(-up[:, 0], np.hypot(up[:, 1], up[:, 2]))
    return roll, pitch


def up_from_roll_pitch(roll: FloatArray, pitch: FloatArray) -> FloatArray:
    cp = np.cos(pitch)
    return np.stack([-np.sin(pitch), np.sin(roll) * cp, np.cos(roll) * cp], axis=1)


def intervals(t_ns: list[int], mask: npt.NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Inclusive [first, last] ``t_ns`` of each run of True in ``mask``."""
    out: list[tuple[int, int]] = []
    start: int | None = None
    for i, flag in enumerate(mask.tolist()):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            out.append((t_ns[start], t_ns[i - 1]))
            start = None
    if start is not None:
        out.append((t_ns[start], t_ns[-1]))
    return out


BROAD_TRUTH = ("imu_roll", "imu_pitch", "imu_incl")


def import_broad(
    path: Path, out: Path, *, site: str = "broad", t0_ns: int = DEFAULT_T0_NS
) -> dict[str, Any]:
    """Write one BROAD trial as a recording; returns the import metadata."""
    trial = read_broad(path, t0_ns=t0_ns)
    unit = "imu"
    q = trial.quat
    valid: npt.NDArray[np.bool_] = np.asarray(np.isfinite(q).all(axis=1))
    qn = q / np.linalg.norm(np.where(valid[:, None], q, 1.0), axis=1, keepdims=True)
    up = up_from_quat(np.where(valid[:, None], qn, np.array([1.0, 0.0, 0.0, 0.0])))
    roll, pitch = roll_pitch_from_up(up)
    incl = np.arccos(np.clip(up[:, 2], -1.0, 1.0))
    meta = {
        "dataset": "BROAD (D. Laidig, M. Caruso, A. Cereatti, T. Seel, Data 6(7):72, 2021), "
        "CC BY 4.0",
        "trial": trial.stem,
        "file": path.name,
        "sha256": _sha256(path),
        "site": site,
        "subject": trial.subject,
        "unit": unit,
        "samples": str(len(trial.t_ns)),
        "rate_hz": repr(trial.rate_hz),
        "units": "acc m/s^2 and gyr rad/s as in the source (unchanged)",
        "timestamps": f"t_ns = t0 + i/rate, t0 = {t0_ns} ns (no wall-clock meaning); IMU and "
        "reference are synchronised in the source",
        "log_time": "log time = publish time = t_ns",
        "truth": "opt_quat (sensor to ENU) as the gravity direction in the sensor frame "
        "u = R^T e_z, carried exactly by truth/imu_roll = atan2(u_y, u_z) and "
        "truth/imu_pitch = atan2(-u_x, hypot(u_y, u_z)); truth/imu_incl = acos(u_z). "
        "Heading not carried. No truth where opt_quat is NaN "
        f"({int((~valid).sum())} of {len(valid)} rows)",
        "movement_t_ns": json.dumps(intervals(trial.t_ns, trial.movement)),
        "movement": "BROAD's error metric counts the samples whose t_ns lies in "
        "movement_t_ns (inclusive intervals)",
        "magnetometer": "not imported (ImuSample has no magnetometer field)",
        "importer": f"jointflow {pipeline.__version__} apps/importers.py",
    }
    imu_key = keys.imu(site, trial.subject, unit)
    truth_keys = [keys.truth(site, trial.subject, j) for j in BROAD_TRUTH]
    acc, gyr = trial.acc_m_s2.tolist(), trial.gyr_rad_s.tolist()
    angles = np.stack([roll, pitch, incl], axis=1).tolist()
    valid_l: list[bool] = valid.tolist()
    with McapSink(out, metadata={"jointflow": _writer_meta(), "jointflow.import": meta}) as sink:
        for i, t in enumerate(trial.t_ns):
            a, g = acc[i], gyr[i]
            sample = ImuSample(t, i, unit, (a[0], a[1], a[2]), (g[0], g[1], g[2]))
            sink.write(imu_key, encode(sample), t, t)
            if valid_l[i]:
                for key, joint, value in zip(truth_keys, BROAD_TRUTH, angles[i], strict=True):
                    sink.write(key, encode(JointAngle(t, joint, "truth", value)), t, t)
    return meta


# -- reading a recording back into arrays ---------------------------------------


@dataclass
class ImuArrays:
    """One unit's samples: ``t_ns`` (N,), ``acc`` and ``gyr`` (N×3, SI)."""

    t_ns: npt.NDArray[np.int64]
    acc: FloatArray
    gyr: FloatArray


@dataclass
class Recording:
    """What a recording holds, as arrays (for axis fits and benchmarks)."""

    metadata: dict[str, dict[str, str]]
    imu: dict[str, ImuArrays]
    frame_t_ns: npt.NDArray[np.int64]
    frames: list[dict[str, tuple[float, float, float]]]
    #: truth joint -> (t_ns, angle_rad)
    truth: dict[str, tuple[npt.NDArray[np.int64], FloatArray]]


def load_recording(path: str | Path) -> Recording:
    """Read a recording's IMU, skeleton and truth topics (log-time order),
    decoding every message with its contract type; batches (``imu/{unit}/batch``,
    ``truth/{joint}/batch``) column by column into the same arrays."""
    from pipeline.mcap_io import iter_messages, read_info
    from pipeline.messages import ImuBatch, JointAngleBatch, decoder

    info = read_info(path)
    imu: dict[str, tuple[list[int], list[tuple[float, ...]], list[tuple[float, ...]]]] = {}
    frame_t: list[int] = []
    frames: list[dict[str, tuple[float, float, float]]] = []
    truth: dict[str, tuple[list[int], list[float]]] = {}
    dec_imu, dec_skel, dec_angle = decoder(ImuSample), decoder(SkeletonFrame), decoder(JointAngle)
    dec_imu_b, dec_angle_b = decoder(ImuBatch), decoder(JointAngleBatch)
    for m in iter_messages(path):
        try:
            parsed = keys.parse(m.topic)
        except keys.KeyError_:
            continue
        kind = parsed.kind
        if kind == "imu" and parsed.batch:
            b = dec_imu_b.decode(m.data)
            ts, acc, gyr = imu.setdefault(b.unit, ([], [], []))
            ts += b.ts_ns.tolist()
            acc += b.acc_m_s2.tolist()
            gyr += b.gyr_rad_s.tolist()
        elif kind == "imu":
            s = dec_imu.decode(m.data)
            ts, acc, gyr = imu.setdefault(s.unit, ([], [], []))
            ts.append(s.t_ns)
            acc.append(s.acc_m_s2)
            gyr.append(s.gyr_rad_s)
        elif kind == "skeleton":
            f = dec_skel.decode(m.data)
            frame_t.append(f.t_ns)
            frames.append(dict(f.joints))
        elif kind == "truth" and parsed.batch:
            ab = dec_angle_b.decode(m.data)
            tt, vv = truth.setdefault(ab.joint, ([], []))
            tt += ab.ts_ns.tolist()
            vv += ab.angle_rad.tolist()
        elif kind == "truth":
            a = dec_angle.decode(m.data)
            tt, vv = truth.setdefault(a.joint, ([], []))
            tt.append(a.t_ns)
            vv.append(a.angle_rad)
    return Recording(
        metadata=info.metadata,
        imu={
            u: ImuArrays(np.asarray(t, dtype=np.int64), np.asarray(a), np.asarray(g))
            for u, (t, a, g) in imu.items()
        },
        frame_t_ns=np.asarray(frame_t, dtype=np.int64),
        frames=frames,
        truth={
            j: (np.asarray(t, dtype=np.int64), np.asarray(v, dtype=float))
            for j, (t, v) in truth.items()
        },
    )


def _writer_meta() -> dict[str, str]:
    return {"version": pipeline.__version__, "writer": "jointflow import"}


# -- command line ----------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="dataset", metavar="DATASET", required=True)
    u = sub.add_parser(
        "utd-mhad",
        help="a UTD-MHAD trial (inertial + skeleton .mat pair)",
        description="Convert one UTD-MHAD trial (a<action>_s<subject>_t<trial>_inertial.mat "
        "and _skeleton.mat) into a recording. The files have no timestamps: the skeleton is "
        "spread over the inertial span (see docs/datasets.md).",
    )
    u.add_argument("inertial", type=Path, metavar="INERTIAL.mat")
    u.add_argument("skeleton", type=Path, metavar="SKELETON.mat")
    u.add_argument("-o", "--output", type=Path, required=True, metavar="FILE.mcap")
    u.add_argument("--site", default="utd-mhad", help="site of the keys (default utd-mhad)")
    u.add_argument(
        "--skeleton-offset-ms",
        type=float,
        default=0.0,
        help="shift the skeleton frames by this much after span alignment (default 0)",
    )
    u.add_argument(
        "--align",
        choices=("span", "estimate"),
        default="span",
        help="skeleton timing: spread over the inertial span (default), or offset and rate "
        "estimated from the data (gyro against the camera's segment angle)",
    )
    u.add_argument(
        "--axes",
        action="store_true",
        help="also find the unit's axes from the camera (operators/axes.py) and print the "
        "[units] entry for SESSION.toml",
    )
    b = sub.add_parser(
        "broad",
        help="a BROAD trial (.mat with IMU and optical reference)",
        description="Convert one BROAD trial into a recording with the optical reference "
        "on truth/ topics.",
    )
    b.add_argument("trial", type=Path, metavar="TRIAL.mat")
    b.add_argument("-o", "--output", type=Path, required=True, metavar="FILE.mcap")
    b.add_argument("--site", default="broad", help="site of the keys (default broad)")


def main(args: argparse.Namespace) -> int:
    keys.chunk(args.site, "site")
    if args.dataset == "utd-mhad":
        meta = import_utd(
            args.inertial,
            args.skeleton,
            args.output,
            site=args.site,
            skeleton_offset_ms=args.skeleton_offset_ms,
            align=args.align,
        )
        print(
            f"{args.output}: {meta['imu_samples']} IMU samples on "
            f"{keys.imu(args.site, meta['subject'], meta['unit'])}, "
            f"{meta['skeleton_frames']} skeleton frames ({args.align} alignment)"
        )
        if args.axes:
            print(describe_recording(args.output))
        return 0
    meta = import_broad(args.trial, args.output, site=args.site)
    print(
        f"{args.output}: {meta['samples']} IMU samples at {float(meta['rate_hz']):.3f} Hz on "
        f"{keys.imu(args.site, meta['subject'], meta['unit'])}, optical reference on truth/"
    )
    return 0


def describe_recording(path: str | Path, *, fraction: float = 1.0) -> str:
    """The axis set-up of each unit of a recording with a camera (the first
    ``fraction`` of the camera's span), as a SESSION.toml ``[units]`` entry
    (vectors, then the signed-axis rounding as a comment) with the fit's
    figures: what ``jointflow import utd-mhad --axes`` prints."""
    from operators import axes

    rec = load_recording(path)
    out: list[str] = []
    if not rec.frames:
        return f"{path}: no skeleton frames: use dominant_axis() or joint_axes_from_gyros()"
    for unit, imu in rec.imu.items():
        seg, prox, dist = axes.PLACEMENT_SEGMENTS.get(unit, (unit, "hip_right", "knee_right"))
        phi = axes.segment_inclination(rec.frames, prox, dist)
        end = rec.frame_t_ns[0] + fraction * (rec.frame_t_ns[-1] - rec.frame_t_ns[0])
        keep = rec.frame_t_ns <= end
        fit = axes.fit_from_camera(imu.t_ns, imu.acc, imu.gyr, rec.frame_t_ns[keep], phi[keep])
        signed = fit.signed_axes()
        out.append(
            f"# {unit}: rotation {np.round(fit.rotation, 3).tolist()}, "
            f"along {np.round(fit.along, 3).tolist()}, normal {np.round(fit.normal, 3).tolist()}\n"
            f"# gyro/camera slope {fit.gyro_scale:.2f}, residuals gyro "
            f"{math.degrees(fit.gyro_residual_rad):.1f}° accel "
            f"{math.degrees(fit.accel_residual_rad):.1f}°, gyro vs accel axis "
            f"{math.degrees(fit.axis_disagreement_rad):.0f}°, {fit.samples} samples\n"
            + fit.toml(unit, seg)
            + "# or rounded to signed sensor axes:\n"
            + "\n".join("# " + line for line in signed.toml(unit, seg).splitlines())
            + "\n"
        )
    return "\n".join(out)
