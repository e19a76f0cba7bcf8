"""Axis set-up from data (operators/axes.py): synthetic known answers, then UTD-MHAD."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from apps import importers
from operators import axes


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.asarray(np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K)


def _mounted_unit(seed: int) -> tuple[np.ndarray, ...]:
    """A segment swinging about a hinge, a unit strapped on at a random orientation."""
    rng = np.random.default_rng(seed)
    M = _rot(rng.normal(size=3), rng.uniform(0.5, 2.5))  # segment frame -> sensor frame
    t = np.arange(400) * 0.02
    phi = 0.6 * np.sin(2 * np.pi * 0.4 * t) + 0.3
    dphi = np.gradient(phi, t)
    # segment frame: x along (proximal, up at φ=0), y the hinge, z normal
    g = 9.80665
    f_seg = np.stack([g * np.cos(phi), np.zeros_like(phi), g * np.sin(phi)], axis=1)
    w_seg = np.stack([np.zeros_like(phi), dphi, np.zeros_like(phi)], axis=1)
    acc = f_seg @ M.T + rng.normal(0, 0.05, size=f_seg.shape)
    gyr = w_seg @ M.T + rng.normal(0, 0.01, size=w_seg.shape)
    t_ns = (t * 1e9).astype(np.int64)
    return t_ns, acc, gyr, phi, M


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fit_from_camera_recovers_a_random_mounting(seed: int) -> None:
    t_ns, acc, gyr, phi, M = _mounted_unit(seed)
    cam = slice(0, None, 3)  # a slower camera
    fit = axes.fit_from_camera(t_ns, acc, gyr, t_ns[cam], phi[cam])
    assert float(fit.rotation @ M[:, 1]) > math.cos(math.radians(2))
    assert float(fit.along @ M[:, 0]) > math.cos(math.radians(3))
    assert float(fit.normal @ M[:, 2]) > math.cos(math.radians(3))
    assert abs(fit.gyro_scale - 1.0) < 0.03
    assert fit.accel_residual_rad < math.radians(1.5)


def _flexing_unit(start_deg: float, end_deg: float) -> tuple[np.ndarray, ...]:
    """A segment at rest at ``start_deg``, turning to ``end_deg`` in 1 s, at rest
    again (a sit or a stand, 1.5 s at 50 Hz); the unit at a random mounting."""
    rng = np.random.default_rng(5)
    M = _rot(rng.normal(size=3), 1.7)  # segment frame -> sensor frame
    t = np.arange(75) * 0.02
    s = np.clip((t - 0.25) / 1.0, 0.0, 1.0)
    phi = np.radians(start_deg + (end_deg - start_deg) * (3 * s**2 - 2 * s**3))
    g = 9.80665
    f_seg = np.stack([g * np.cos(phi), np.zeros_like(phi), g * np.sin(phi)], axis=1)
    w_seg = np.stack([np.zeros_like(phi), np.gradient(phi, t), np.zeros_like(phi)], axis=1)
    acc = f_seg @ M.T + rng.normal(0, 0.05, size=f_seg.shape)
    gyr = w_seg @ M.T + rng.normal(0, 0.01, size=w_seg.shape)
    return (t * 1e9).astype(np.int64), acc, gyr, phi, M


def test_a_camera_that_does_not_follow_the_unit_does_not_sign_its_axis() -> None:
    """UTD-MHAD a25_s4's first half: the Kinect's thigh tilts back a little
    while the unit turns 57° forward. The sign comes from the segment's
    excursions from rest (it flexes), not from the camera's slope."""
    t_ns, acc, gyr, phi, M = _flexing_unit(0.0, 60.0)
    backwards = -0.2 * phi - 0.2  # turns a fifth as far, the other way
    fit = axes.fit_from_camera(t_ns, acc, gyr, t_ns[::3], backwards[::3])
    assert fit.sign_from == "excursions"
    assert abs(fit.gyro_scale + 0.2) < 0.02  # the camera's slope, against the signed axis
    assert float(fit.rotation @ M[:, 1]) > math.cos(math.radians(2))
    follows = axes.fit_from_camera(t_ns, acc, gyr, t_ns[::3], 0.8 * phi[::3])
    assert follows.sign_from == "camera" and abs(follows.gyro_scale - 0.8) < 0.02
    assert float(follows.rotation @ M[:, 1]) > math.cos(math.radians(2))


def test_a_camera_that_follows_signs_a_segment_that_starts_flexed() -> None:
    """A stand from sitting (a24): the excursions from rest are an extension,
    so they would sign the axis wrongly; the camera that follows decides."""
    t_ns, acc, gyr, phi, M = _flexing_unit(80.0, 0.0)
    fit = axes.fit_from_camera(t_ns, acc, gyr, t_ns[::3], 0.85 * phi[::3])
    assert fit.sign_from == "camera"
    assert float(fit.rotation @ M[:, 1]) > math.cos(math.radians(2))
    up = acc / np.linalg.norm(acc, axis=1, keepdims=True)
    assert axes.excursion_sign(up, M[:, 1]) == -1.0  # what the fallback alone would say


def test_imu_arrays_from_samples_or_batches_fit_alike() -> None:
    """The same unit's samples as ImuSample or as ImuBatch (imu/{unit}/batch)
    give the same arrays, so the same fit."""
    from drivers.imu import Batcher
    from pipeline.messages import ImuBatch, ImuSample

    t_ns, acc, gyr, phi, _ = _mounted_unit(2)
    samples = [
        ImuSample(int(t), k, "u", (*map(float, a),), (*map(float, g),))  # type: ignore[arg-type]
        for k, (t, a, g) in enumerate(zip(t_ns, acc, gyr, strict=True))
    ]
    batcher = Batcher("u", 100_000_000)  # 100 ms: 5 samples at 50 Hz
    batches: list[ImuBatch] = [b for s in samples if (b := batcher.add(s, 0)) is not None]
    last = batcher.flush()
    assert last is not None
    batches.append(last)
    assert len(batches) == 80
    one = axes.imu_arrays(samples)
    many = axes.imu_arrays(batches)
    for x, y, z in zip(one, many, (t_ns, acc, gyr), strict=True):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    fa = axes.fit_from_camera(*one, t_ns, phi)
    fb = axes.fit_from_camera(*many, t_ns, phi)
    for v, w in ((fa.rotation, fb.rotation), (fa.along, fb.along), (fa.normal, fb.normal)):
        np.testing.assert_array_equal(v, w)
    assert (fa.gyro_scale, fa.samples) == (fb.gyro_scale, fb.samples)
    empty = axes.imu_arrays([])
    assert [x.shape for x in empty] == [(0,), (0, 3), (0, 3)]


def test_fit_refuses_too_little_motion() -> None:
    t_ns, acc, gyr, _, _ = _mounted_unit(1)
    with pytest.raises(ValueError, match="at least 10°"):
        axes.fit_from_camera(t_ns, acc, gyr, t_ns, np.full(len(t_ns), 0.2))


def test_nearest_signed_axes() -> None:
    s = axes.nearest_signed_axes(
        np.array([0.1, 0.2, -0.97]), np.array([-0.9, 0.3, 0.1]), np.array([0.3, 0.95, 0.1])
    )
    assert (s.rotation, s.along, s.normal) == ("-z", "-x", "+y")
    assert all(e < math.radians(30) for e in s.errors_rad)


def test_joint_axes_from_two_gyros() -> None:
    rng = np.random.default_rng(7)
    n = 600
    t = np.arange(n) * 0.01
    j = np.array([0.0, 1.0, 0.0])  # hinge in the world, segments also turn together
    w_common = np.stack([np.sin(0.7 * t), 0.5 * np.cos(0.3 * t), np.sin(1.1 * t + 1)], 1)
    w_hinge = 2.0 * np.sin(2 * np.pi * 0.5 * t)[:, None] * j
    R1 = _rot(rng.normal(size=3), 1.0)
    R2 = _rot(rng.normal(size=3), 2.0)
    gyr1 = w_common @ R1  # world -> unit 1 frame (R1ᵀ applied per row)
    gyr2 = (w_common + w_hinge) @ R2
    j1, j2, res = axes.joint_axes_from_gyros(gyr1, gyr2)
    assert abs(float(j1 @ (R1.T @ j))) > math.cos(math.radians(2))
    assert abs(float(j2 @ (R2.T @ j))) > math.cos(math.radians(2))
    assert res < 1e-3


def test_utd_thigh_axis_from_camera(shared_data: Path, tmp_path: Path) -> None:
    root = shared_data / "utd-mhad"
    out = tmp_path / "a24.mcap"
    importers.import_utd(
        root / "Inertial" / "a24_s2_t1_inertial.mat",
        root / "Skeleton" / "a24_s2_t1_skeleton.mat",
        out,
    )
    rec = importers.load_recording(out)
    imu = rec.imu["thigh_right"]
    phi = axes.segment_inclination(rec.frames, "hip_right", "knee_right")
    assert math.radians(40) < float(np.ptp(phi)) < math.radians(80)  # sit to stand
    fit = axes.fit_from_camera(imu.t_ns, imu.acc, imu.gyr, rec.frame_t_ns, phi)
    assert 0.85 < fit.gyro_scale < 1.15  # span alignment makes the gyro explain the camera
    assert fit.signed_axes().rotation == "-z"
    assert fit.gyro_residual_rad < math.radians(3)
    text = importers.describe_recording(out)
    assert '# rotation = "-z"' in text and "[units.thigh_right]" in text
    assert "rotation = [" in text  # the vectors themselves, for SESSION.toml
