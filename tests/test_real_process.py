"""jointflow bench real's UTD-MHAD part through the product path: import ->
SESSION.toml -> jointflow process (apps/bench/real.py), and the in-plane
zero of the fitted axes (operators/axes.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from apps import importers
from apps.bench import real
from operators import axes
from pipeline import keys
from pipeline import session as session_mod
from pipeline.mcap_io import iter_messages
from pipeline.messages import CalibState, decoder


def _utd(shared_data: Path, stem: str, tmp_path: Path) -> Path:
    root = shared_data / "utd-mhad"
    out = tmp_path / f"{stem}.mcap"
    real.utd_import(
        root / "Inertial" / f"{stem}_inertial.mat", root / "Skeleton" / f"{stem}_skeleton.mat", out
    )
    return out


def test_zero_in_plane_turns_along_onto_the_camera() -> None:
    """A plane known, its zero 150° off: turned so that atan2(f·N, f·A) = φ."""
    rng = np.random.default_rng(3)
    phi = rng.uniform(-0.3, 0.5, 200)
    c = math.radians(150)
    A, N = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])  # rotation +y: N = A × rot
    acc = 9.81 * (np.cos(phi + c)[:, None] * A + np.sin(phi + c)[:, None] * N)
    along, normal, off = axes.zero_in_plane(acc, phi, A, N)
    assert off == pytest.approx(c, abs=1e-9)
    np.testing.assert_allclose(np.arctan2(acc @ normal, acc @ along), phi, atol=1e-9)
    np.testing.assert_allclose(np.cross(along, np.array([0.0, 1.0, 0.0])), normal, atol=1e-12)


def test_fitted_along_reads_gravity_at_zero_on_a27_s2(shared_data: Path, tmp_path: Path) -> None:
    """a27_s2's first half moves the thigh ~35°: the regression's zero was 154° off."""
    rec = importers.load_recording(_utd(shared_data, "a27_s2_t1", tmp_path))
    imu = rec.imu["thigh_right"]
    half = imu.t_ns[0] + (imu.t_ns[-1] - imu.t_ns[0]) // 2
    keep = (rec.frame_t_ns >= imu.t_ns[0]) & (rec.frame_t_ns <= half)
    frames = [f for f, k in zip(rec.frames, keep.tolist(), strict=True) if k]
    phi = axes.segment_inclination(frames, "hip_right", "knee_right")
    fit = axes.fit_from_camera(imu.t_ns, imu.acc, imu.gyr, rec.frame_t_ns[keep], phi)
    assert abs(fit.zero_offset_rad) > math.radians(90)
    ct = rec.frame_t_ns[keep]
    inside = (imu.t_ns >= ct[0]) & (imu.t_ns <= ct[-1])
    ph = np.interp(imu.t_ns[inside], ct, phi)
    ta = np.arctan2(imu.acc[inside] @ fit.normal, imu.acc[inside] @ fit.along)
    d = ta - ph
    assert abs(math.atan2(np.mean(np.sin(d)), np.mean(np.cos(d)))) < 1e-9
    assert float(np.max(np.abs(ta))) < math.radians(90)  # far from ±180°


def test_utd_trial_goes_through_process(shared_data: Path, tmp_path: Path) -> None:
    rec_path = _utd(shared_data, "a25_s1_t1", tmp_path)
    r = real.utd_trial(rec_path, tmp_path)
    assert r.calibrated_second < r.uncalibrated_second
    assert all(
        math.isfinite(x) for x in (r.calibrated_first, r.calibrated_second, r.uncalibrated_first)
    )
    rec = importers.load_recording(rec_path)
    imu = rec.imu["thigh_right"]
    half = int(imu.t_ns[0] + (imu.t_ns[-1] - imu.t_ns[0]) // 2)
    # the sessions the bench wrote: vector axes, the thigh's inclination, the two methods
    on = session_mod.load(tmp_path / "a25_s1_t1.online.toml")
    off = session_mod.load(tmp_path / "a25_s1_t1.none.toml")
    assert isinstance(on.units["thigh_right"].rotation, tuple)
    assert on.joints["thigh_right_incl"].kind == "inclination"
    assert (on.supervisor.calibration, off.supervisor.calibration) == ("online", "none")
    assert on.supervisor.init == off.supervisor.init == "camera"
    assert on.supervisor.init_offset == "camera" and on.filter == off.filter
    # the camera leaves at the half
    cut = importers.load_recording(tmp_path / "a25_s1_t1.camera-first-half.mcap")
    assert cut.frame_t_ns.max() <= half < rec.frame_t_ns.max()
    # the reference is the product's camera angle: what process published, frame for frame
    out = tmp_path / "a25_s1_t1.online.out.mcap"
    cam_t, cam = real.read_angles(out, "thigh_right_incl")["camera"]
    ref = real.camera_reference(rec.frames, on)
    idx = np.searchsorted(rec.frame_t_ns, cam_t)
    np.testing.assert_allclose(cam, ref[idx], atol=1e-12)
    # the supervisor itself switched the calibrated run to inertial once the frames stopped
    dec = decoder(CalibState)
    modes = [
        (c.t_ns, c.mode)
        for c in (
            dec.decode(m.data)
            for m in iter_messages(out, topics=lambda t: keys.parse(t).kind == "calib")
        )
    ]
    assert any(m == "calibrating" for t, m in modes if t <= half)
    timeout = int(on.supervisor.frame_timeout_ms * 1e6)
    assert all(m == "inertial" for t, m in modes if t > int(cut.frame_t_ns.max()) + timeout)
    assert modes[-1][1] == "inertial"


@pytest.mark.parametrize("camera_share", [1.0, 0.8])
def test_camera_turn_ratio_is_the_camera_turn_over_the_unit_turn(camera_share: float) -> None:
    """A unit that turns 0° → 70° → 0° about its x axis (rest before and after)
    and a camera whose thigh turns ``camera_share`` as far: the ratio is that share."""
    t = np.arange(0.0, 4.0, 0.02)
    swing = np.clip((t - 0.5) / 3.0, 0.0, 1.0)
    phi = math.radians(70.0) * np.sin(math.pi * swing) ** 2
    rate = np.gradient(phi, t)
    g = 9.80665
    # the specific force of a unit turned by φ about x, in its own frame
    acc = np.column_stack([np.zeros_like(t), g * np.sin(phi), g * np.cos(phi)])
    gyr = np.column_stack([rate, np.zeros_like(t), np.zeros_like(t)])
    t_ns = (t * 1e9).astype(np.int64)
    imu = importers.ImuArrays(t_ns, acc, gyr)
    ft = t_ns[::2]
    psi = camera_share * phi[::2]
    frames = [
        {
            "hip_right": (0.1, 0.9, 3.0),
            "knee_right": (0.1, 0.9 - 0.4 * math.cos(p), 3.0 - 0.4 * math.sin(p)),
        }
        for p in psi.tolist()
    ]
    rec = importers.Recording({}, {"thigh_right": imu}, ft, frames, {})
    ratio = real.camera_turn_ratio(rec, imu, "hip_right", "knee_right")
    assert ratio == pytest.approx(camera_share, abs=0.02)


def test_camera_turn_upright_leaves_out_the_shortened_depth() -> None:
    """A camera that reads the thigh's depth at 0.6 of its length (the Kinect's
    hip→knee shrinks as the thigh turns toward it) turns short in 3D; rebuilt
    from its vertical component over the longest length it turns as the unit."""
    t = np.arange(0.0, 4.0, 0.02)
    swing = np.clip((t - 0.5) / 3.0, 0.0, 1.0)
    phi = math.radians(70.0) * np.sin(math.pi * swing) ** 2
    g = 9.80665
    acc = np.column_stack([np.zeros_like(t), g * np.sin(phi), g * np.cos(phi)])
    gyr = np.column_stack([np.gradient(phi, t), np.zeros_like(t), np.zeros_like(t)])
    t_ns = (t * 1e9).astype(np.int64)
    imu = importers.ImuArrays(t_ns, acc, gyr)
    # the subject faces the camera (−z forward): its right hip at +x
    frames = [
        {
            "hip_left": (-0.1, 0.9, 3.0),
            "hip_right": (0.1, 0.9, 3.0),
            "knee_right": (0.1, 0.9 - 0.4 * math.cos(p), 3.0 - 0.6 * 0.4 * math.sin(p)),
        }
        for p in phi[::2].tolist()
    ]
    rec = importers.Recording({}, {"thigh_right": imu}, t_ns[::2], frames, {})
    shortened = real.camera_turn_ratio(rec, imu, "hip_right", "knee_right")
    upright = real.camera_turn_ratio(rec, imu, "hip_right", "knee_right", upright_length=True)
    top = math.radians(70.0)  # the 3D turn of the shortened segment at the unit's 70°
    seen = math.atan2(0.6 * math.sin(top), math.cos(top))
    assert shortened == pytest.approx(seen / top, abs=0.02)
    assert shortened < 0.9
    assert upright == pytest.approx(1.0, abs=0.02)


def test_the_time_map_is_found_without_the_second_half() -> None:
    """The bench's alignment (``utd_import``: ``until_s`` at the half): the
    camera's frames after the half, the score's reference, change nothing."""
    t = np.arange(0.0, 4.0, 0.02)
    angle = 0.8 * np.sin(2 * math.pi * 0.7 * t) + 0.3 * np.sin(2 * math.pi * 1.9 * t)
    gyr = np.column_stack([np.gradient(angle, t), np.zeros_like(t), np.zeros_like(t)])
    t_ns = (t * 1e9).astype(np.int64)
    scale, offset = 1.05, -0.1  # the skeleton's true map
    tc = offset + scale * np.linspace(0.0, t[-1], 60)
    phi = np.interp(tc, t, angle)
    later = tc > t[-1] / 2
    other = phi.copy()
    other[later] = np.random.default_rng(5).uniform(-1.0, 1.0, int(later.sum()))
    seen = importers.estimate_alignment(t_ns, gyr, phi, until_s=t[-1] / 2)
    assert (seen.scale, seen.offset_s) == pytest.approx((scale, offset), abs=0.011)
    assert importers.estimate_alignment(t_ns, gyr, other, until_s=t[-1] / 2) == seen
    assert importers.estimate_alignment(t_ns, gyr, other) != seen
