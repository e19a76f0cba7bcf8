"""A synthetic squat session written as an MCAP recording in the docs/contract.md §5
layout (channel per zenoh key, JSON, jsonschema schemas, log time = receive
time), for the report and viewer tests (its own tests: tests/test_report_synth.py).

The truth is a known squat (rest, then repetitions of known depth); each source
is the truth plus the error the paper describes: the gyro drifts (Eq. 2), the
accelerometer is noisy with inertial spikes (Eq. 3), the camera is noisy, 30 Hz,
late, and absent for a while; the fused angle is close to the truth with a
variance. Skeleton frames come from a planar leg model of the same truth.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.writer import Writer
from msgspec import Struct

from pipeline import keys
from pipeline.messages import (
    CalibState,
    FilterDiag,
    ImuSample,
    JointAngle,
    SkeletonFrame,
    encode,
    json_schema,
)

SITE, SUBJECT = "clinic-a", "s01"


JOINTS = ("knee_left", "knee_right", "ankle_left", "ankle_right")


L_THIGH, L_SHANK, L_FOOT = 0.45, 0.43, 0.15


@dataclass(frozen=True)
class Squat:
    depths_knee_deg: tuple[float, ...] = (70.0, 85.0, 92.0, 80.0, 75.0)
    ankle_ratio: float = 0.3
    right_scale: float = 0.95
    rest_s: float = 2.0
    rep_s: float = 3.0
    pause_s: float = 1.5
    rate_hz: float = 200.0
    camera_hz: float = 30.0
    camera_gap: tuple[float, float] = (14.0, 19.0)  # seconds without camera
    calibrating_until_s: float = 12.0
    camera_late_ms: float = 60.0
    fused_noise_deg: float = 0.6
    lost_samples: int = 7

    @property
    def duration_s(self) -> float:
        n = len(self.depths_knee_deg)
        return 2 * self.rest_s + n * self.rep_s + (n - 1) * self.pause_s


def truth_deg(sq: Squat, t: np.ndarray, joint: str) -> np.ndarray:
    out = np.zeros_like(t)
    start = sq.rest_s
    for depth in sq.depths_knee_deg:
        sel = (t >= start) & (t <= start + sq.rep_s)
        phase = (t[sel] - start) / sq.rep_s
        out[sel] = depth * 0.5 * (1 - np.cos(2 * math.pi * phase))
        start += sq.rep_s + sq.pause_s
    if joint.startswith("ankle"):
        out *= sq.ankle_ratio
    if joint.endswith("right"):
        out *= sq.right_scale
    return out


def _dir(phi: float) -> np.ndarray:
    """Direction at inclination φ from the downward vertical, positive anterior
    (the subject faces −z, up is +y)."""
    return np.array([0.0, -math.cos(phi), -math.sin(phi)])


def skeleton_joints(
    knee: dict[str, float], ankle: dict[str, float]
) -> dict[str, tuple[float, float, float]]:
    """The 20 Kinect joints of a squatting subject, from knee and ankle angles (rad)."""
    joints: dict[str, np.ndarray] = {}
    for side, x in (("left", -0.1), ("right", 0.1)):
        phi_shank = -ankle[side]
        phi_thigh = knee[side] + phi_shank
        a = np.array([x, 0.08, 2.5])
        k = a - L_SHANK * _dir(phi_shank)
        h = k - L_THIGH * _dir(phi_thigh)
        joints[f"ankle_{side}"], joints[f"knee_{side}"], joints[f"hip_{side}"] = a, k, h
        joints[f"foot_{side}"] = a + L_FOOT * _dir(math.pi / 2)
    hc = (joints["hip_left"] + joints["hip_right"]) / 2
    up = np.array([0.0, 1.0, 0.0])
    joints["hip_center"] = hc
    joints["spine"] = hc + 0.25 * up
    joints["shoulder_center"] = hc + 0.5 * up
    joints["head"] = hc + 0.68 * up
    for side, x in (("left", -0.18), ("right", 0.18)):
        s = hc + 0.48 * up + np.array([x, 0, 0])
        joints[f"shoulder_{side}"] = s
        joints[f"elbow_{side}"] = s - 0.28 * up
        joints[f"wrist_{side}"] = s - 0.52 * up
        joints[f"hand_{side}"] = s - 0.6 * up
    return {n: (float(p[0]), float(p[1]), float(p[2])) for n, p in joints.items()}


Record = tuple[int, str, Struct]  # (log time ns, key, message)


def squat_messages(
    sq: Squat = Squat(), *, seed: int = 0, t0_ns: int = 1_700_000_000 * 10**9, with_imu: bool = True
) -> list[Record]:
    rng = np.random.default_rng(seed)
    dt = 1.0 / sq.rate_hz
    t = np.arange(0.0, sq.duration_s, dt)
    ns = (t0_ns + np.round(t * 1e9)).astype(np.int64)
    out: list[Record] = []
    truths = {j: np.radians(truth_deg(sq, t, j)) for j in JOINTS}
    for j in JOINTS:
        th = truths[j]
        bias = math.radians(0.8)  # rad/s of gyro bias
        gyro = th + bias * t
        accel = th + rng.normal(0, math.radians(3.0), len(t))
        spikes = rng.choice(len(t), size=len(t) // 100, replace=False)
        accel[spikes] += rng.normal(0, math.radians(12.0), len(spikes))
        noise = np.convolve(rng.normal(0, 1, len(t) + 9), np.ones(10) / math.sqrt(10), "valid")
        fused = th + math.radians(sq.fused_noise_deg) * noise
        var = math.radians(0.9) ** 2
        for i in range(len(t)):
            tn = int(ns[i])
            out.append(
                (
                    tn + 200_000,
                    keys.truth(SITE, SUBJECT, j),
                    JointAngle(tn, j, "truth", float(th[i])),
                )
            )
            out.append(
                (
                    tn + 300_000,
                    keys.angle(SITE, SUBJECT, j, "gyro"),
                    JointAngle(tn, j, "gyro", float(gyro[i])),
                )
            )
            out.append(
                (
                    tn + 300_000,
                    keys.angle(SITE, SUBJECT, j, "accel"),
                    JointAngle(tn, j, "accel", float(accel[i])),
                )
            )
            out.append(
                (
                    tn + 400_000,
                    keys.angle(SITE, SUBJECT, j, "fused"),
                    JointAngle(tn, j, "fused", float(fused[i]), var_rad2=var),
                )
            )
        for k in range(0, len(t), int(sq.rate_hz / 10)):
            tn = int(ns[k])
            calibrating = bool(t[k] < sq.calibrating_until_s)
            frac = float(min(1.0, t[k] / sq.calibrating_until_s))
            out.append(
                (
                    tn + 500_000,
                    keys.calib(SITE, SUBJECT, j),
                    CalibState(
                        t_ns=tn,
                        subject=SUBJECT,
                        joint=j,
                        mode="calibrating" if calibrating else "inertial",
                        gyro_bias_rad_s=bias * frac,
                        gyro_bias_var=1e-6,
                        accel_offset_rad=math.radians(2.0) * frac,
                        accel_offset_var=1e-5,
                    ),
                )
            )
    # camera: 30 Hz with jitter, late, absent during camera_gap
    tc = 0.0
    seq = 0
    while tc < sq.duration_s:
        if not (sq.camera_gap[0] <= tc < sq.camera_gap[1]):
            tn = int(t0_ns + tc * 1e9)
            ang = {j: float(np.radians(truth_deg(sq, np.array([tc]), j))[0]) for j in JOINTS}
            frame = SkeletonFrame(
                tn,
                seq,
                "kinect0",
                skeleton_joints(
                    {"left": ang["knee_left"], "right": ang["knee_right"]},
                    {"left": ang["ankle_left"], "right": ang["ankle_right"]},
                ),
            )
            late = int(sq.camera_late_ms * 1e6 + rng.uniform(0, 20e6))
            out.append((tn + late, keys.skeleton(SITE, SUBJECT, "kinect0"), frame))
            for j in JOINTS:
                cam = ang[j] + float(rng.normal(0, math.radians(2.0)))
                out.append(
                    (
                        tn + late + 1000,
                        keys.angle(SITE, SUBJECT, j, "camera"),
                        JointAngle(tn, j, "camera", cam, var_rad2=math.radians(2.0) ** 2),
                    )
                )
                out.append(
                    (
                        tn + late + 2000,
                        keys.diag(SITE, SUBJECT, "est", "filter", j),
                        FilterDiag(
                            tn,
                            j,
                            "camera",
                            "calibrating",
                            0.01,
                            0.5,
                            1e-3,
                            rejected=(seq % 97 == 13),
                        ),
                    )
                )
            seq += 1
        tc += 1.0 / sq.camera_hz + float(rng.uniform(-0.004, 0.004))
    if with_imu:
        lost = set(rng.choice(np.arange(10, len(t) - 10), size=sq.lost_samples, replace=False))
        for unit in ("thigh_left", "shank_left", "foot_left"):
            for i in range(len(t)):
                if unit == "shank_left" and i in lost:
                    continue
                tn = int(ns[i])
                out.append(
                    (
                        tn + 100_000,
                        keys.imu(SITE, SUBJECT, unit),
                        ImuSample(tn, i, unit, (9.81, 0.0, 0.0), (0.0, 0.0, 0.0)),
                    )
                )
    out.sort(key=lambda r: r[0])
    return out


def write_mcap(
    path: Path, records: Iterable[Record], metadata: dict[str, dict[str, str]] | None = None
) -> Path:
    """Write records in the docs/contract.md §5 layout, with metadata records."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="jointflow-tests")
        for name, record in (metadata or {}).items():
            w.add_metadata(name, record)
        schemas: dict[type, int] = {}
        channels: dict[str, int] = {}
        for log_ns, key, msg in records:
            if key not in channels:
                cls = type(msg)
                if cls not in schemas:
                    schemas[cls] = w.register_schema(
                        cls.__name__, "jsonschema", json.dumps(json_schema(cls)).encode()
                    )
                channels[key] = w.register_channel(key, "json", schemas[cls])
            t_ns = getattr(msg, "t_ns", log_ns)
            w.add_message(channels[key], log_time=log_ns, data=encode(msg), publish_time=t_ns)
        w.finish()  # type: ignore[no-untyped-call]
    return path


def squat_recording(
    path: Path, sq: Squat = Squat(), *, seed: int = 0, with_imu: bool = True
) -> Path:
    return write_mcap(path, squat_messages(sq, seed=seed, with_imu=with_imu))
