"""The walking task (drivers/sim/walk.py): curves, path, kinematics, mountings,
camera."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim import CameraErrors, Displacement, Simulation, simulate
from drivers.sim.walk import GAIT_CURVES, STRAIGHT_M, Gait, WalkBody, unit_readings
from pipeline import keys
from pipeline.messages import (
    ImuBatch,
    ImuSample,
    JointAngle,
    JointAngleBatch,
    SkeletonFrame,
    decoder,
    encode,
)
from pipeline.session import Unit, dumps, loads

G = 9.80665


@pytest.fixture(scope="module")
def sim() -> Simulation:
    return simulate("walk", 2, 60.0)


def _body(sim: Simulation) -> WalkBody:
    assert isinstance(sim.body, WalkBody)
    return sim.body


@pytest.mark.slow
def test_curves_are_the_cited_ranges(sim: Simulation) -> None:
    """Schwartz et al. 2008, free speed: knee ~5° at heel strike, ~19° in loading
    response, ~59° peak in swing near 72 %; ankle ~-20° at toe off, ~+12° late
    stance; hip ~+37° flexion late swing, ~-6° extension at ~52 %. The
    simulated truth follows the table (its Fourier series within 0.3°)."""
    knee, ankle, hip = (
        np.array(GAIT_CURVES[k]) for k in ("knee_flexion", "ankle_dorsiflexion", "hip_flexion")
    )
    pct = np.arange(50) * 2
    assert 55 <= knee.max() <= 65 and 66 <= pct[knee.argmax()] <= 76
    assert 15 <= knee[(pct >= 8) & (pct <= 20)].max() <= 25
    assert -25 <= ankle.min() <= -15 and 58 <= pct[ankle.argmin()] <= 68
    assert 8 <= ankle[pct < 55].max() <= 15
    assert 33 <= hip.max() <= 40 and -10 <= hip.min() <= 0 and 46 <= pct[hip.argmin()] <= 58

    body = _body(sim)
    # one cruising cycle of the right leg, heel strike to heel strike
    t = np.arange(20.0, 35.0, 0.001)
    ph, _, ramp = body.phase(t)
    _, v, *_ = body.path.motion(t)
    k0 = int(np.argmax((np.diff(np.floor(ph)) > 0) & (np.abs(v[1:] - body.speed) < 1e-9))) + 1
    k1 = k0 + int(np.argmax(np.diff(np.floor(ph[k0:])) > 0)) + 1
    assert np.all(ramp[0][k0:k1] == 1.0)
    cycle = np.mod(ph[k0:k1], 1.0) * 100
    truth_knee = np.degrees(
        sim.truth_at("knee_right", sim.start_ns + np.round(t[k0:k1] * 1e9).astype(np.int64))
    )
    assert 55 <= truth_knee.max() <= 65 and 66 <= cycle[truth_knee.argmax()] <= 76
    table = np.interp(cycle, pct, knee, period=100)
    assert np.max(np.abs(truth_knee - table)) < 0.3 + 0.2  # the series, and linear interpolation
    # the left leg half a cycle later
    truth_left = np.degrees(
        sim.truth_at("knee_left", sim.start_ns + np.round(t[k0:k1] * 1e9).astype(np.int64))
    )
    assert np.max(np.abs(truth_left - np.interp(cycle + 50, pct, knee, period=100))) < 0.5


def test_path_walks_10_m_turns_180_deg_within_60_deg_s() -> None:
    for seed in (1, 2, 3):
        body = WalkBody(np.random.default_rng(seed), Gait(), 1.55 + 0.1 * seed, 120.0)
        t = np.arange(0.0, 120.0, 0.002)
        s, v, _, psi, psi1, _, _ = body.path.motion(t)
        assert np.max(np.abs(np.degrees(psi1))) <= 60.0
        assert np.max(np.abs(np.degrees(psi1))) >= 35.0
        turning = np.abs(psi1) > 1e-9
        edges = np.flatnonzero(np.diff(turning.astype(int)))
        starts, ends = edges[::2] + 1, edges[1::2] + 1
        assert len(ends) >= 3  # several laps in 2 minutes
        for a, b in zip(starts, ends, strict=False):
            assert abs(abs(np.degrees(psi[b] - psi[a])) - 180.0) < 0.5
        # the stretches between turns: 10 m straight (the pelvis's path; the
        # first from the start), the floor position as the walked distance says
        pos = body.path.position(t)
        for a, b in zip(np.concatenate([[0], ends]), starts, strict=False):
            assert abs(s[b] - s[a] - STRAIGHT_M) < 0.01
            assert abs(np.linalg.norm(pos[b] - pos[a]) - STRAIGHT_M) < 0.01
        # the return passes: parallel, back the other way
        assert abs(abs(np.degrees(psi[ends[0]] - psi[0])) - 180.0) < 0.5
        assert 1.0 <= body.speed <= 1.6 and np.max(v) <= body.speed + 1e-9


@pytest.mark.slow
def test_stance_foot_stands_still(sim: Simulation) -> None:
    body = _body(sim)
    t = np.arange(4.0, 55.0, 0.002)
    st = body.state(t)
    ph, _, _ = body.phase(t)
    _, v, *_ = body.path.motion(t)
    cruise = np.abs(v - body.speed) < 1e-9
    for side, shift in (("right", 0.0), ("left", 0.5)):
        q = np.mod(ph + shift, 1.0)
        vel = np.gradient(st.points[side]["ankle"].p, t, axis=0)
        speed = np.linalg.norm(vel[:, [0, 2]], axis=1)
        single = (q > 0.15) & (q < 0.45) & cruise
        swing = (q > 0.65) & (q < 0.9) & cruise
        assert np.median(speed[single]) < 0.03 and np.max(speed[single]) < 0.06
        assert np.median(speed[swing]) > 2.0


@pytest.mark.slow
def test_accelerometer_and_gyro_are_the_kinematics(sim: Simulation) -> None:
    """f = R_sᵀ(a + g↑) and ω from finite differences of the units' poses (world
    position and orientation): the simulator's ω̇×r + ω×(ω×r) + a_joint and ω."""
    body = _body(sim)
    t = np.linspace(3.0, 58.0, 300)
    h = 1e-3
    for name, ut in sim.units.items():
        assert ut.mounting is not None and ut.lever_arm_m is not None
        mount, lever = np.array(ut.mounting), np.array(ut.lever_arm_m)
        f, w, r, p = unit_readings(body, body.state(t), ut.segment, mount, lever)
        _, _, r_m, p_m = unit_readings(body, body.state(t - h), ut.segment, mount, lever)
        _, _, r_p, p_p = unit_readings(body, body.state(t + h), ut.segment, mount, lever)
        a_fd = (p_p - 2 * p + p_m) / h**2
        f_fd = np.einsum("nji,nj->in", r, a_fd + np.array([0.0, G, 0.0]))
        assert np.max(np.abs(f - f_fd)) < 0.02, name
        skew = (r_p - r_m) / (2 * h) @ np.transpose(r, (0, 2, 1))
        w_world = np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], axis=1)
        assert np.max(np.abs(w - np.einsum("nji,nj->in", r, w_world))) < 2e-3, name
        assert np.max(np.linalg.norm(f, axis=0)) > 2 * G  # walking is not gravity alone
        # the samples are those readings through the error model (scale, noise, bias)
        samples = sim.imu[name]
        ts = np.array([x.t_ns for x in samples])
        tt = (ts - sim.start_ns) * 1e-9
        f_all, w_all, _, _ = unit_readings(body, body.state(tt), ut.segment, mount, lever)
        acc = np.array([x.acc_m_s2 for x in samples]).T
        resid = acc - np.array(ut.accel_scale)[:, None] * f_all
        sigma = 300e-6 * G * math.sqrt(ut.rate_hz / 2)
        assert np.all(np.abs(np.std(resid, axis=1) / sigma - 1) < 0.05)
        gyr = np.array([x.gyr_rad_s for x in samples]).T
        bias = np.mean(gyr[:, :200] - np.array(ut.gyro_scale)[:, None] * w_all[:, :200], axis=1)
        assert np.max(np.abs(bias - np.array(ut.gyro_bias_rad_s))) < math.radians(0.1)


@pytest.mark.slow
def test_mountings_drawn_per_seed_and_not_in_the_session() -> None:
    a, b = simulate("walk", 5, 6.0), simulate("walk", 6, 6.0)
    assert simulate("walk", 5, 6.0).imu == a.imu
    for name, ua in a.units.items():
        ub = b.units[name]
        assert ua.mounting != ub.mounting and ua.lever_arm_m != ub.lever_arm_m
        assert 0.04 - 1e-9 <= ua.skin_offset_m <= 0.10 + 1e-9
        assert 0.3 <= ua.mount_fraction <= 0.7
        # the unit's x axis is within 30° of the segment's long axis
        m = np.array(ua.mounting)
        long_axis = np.array([-1.0, 0, 0]) if name.startswith("foot") else np.array([0, 1.0, 0])
        assert math.degrees(math.acos(np.clip(m[:, 0] @ long_axis, -1, 1))) <= 30.0 + 1e-6
        assert np.allclose(m @ m.T, np.eye(3)) and np.isclose(np.linalg.det(m), 1.0)
        # the session says the segment and nothing else
        assert a.session.units[name] == Unit(segment=ua.segment)  # type: ignore[arg-type]
    assert a.session == b.session and loads(dumps(a.session)) == a.session
    spins = [np.array(u.mounting)[:, 2] for u in a.units.values()]
    assert len({tuple(np.round(s, 3)) for s in spins}) == len(spins)


@pytest.mark.slow
def test_far_leg_lost_side_on(sim: Simulation) -> None:
    frames = [f for _, f in sim.camera]
    seen = {"side_on": 0, "facing": 0}
    lost_side = []
    for k, f in enumerate(frames):
        conf = f.confidence
        lost = {j for j, c in conf.items() if c == 0.0}
        if not lost:
            seen["facing"] += 1
            continue
        seen["side_on"] += 1
        sides = {j.rsplit("_", 1)[1] for j in lost}
        assert len(sides) == 1
        side = sides.pop()
        assert lost == {f"{j}_{side}" for j in ("knee", "ankle", "foot")}
        lost_side.append((k, side))
    assert seen["side_on"] > 0.3 * len(frames) and seen["facing"] > 0.1 * len(frames)
    # side-on as the frame shows it: the line of sight (camera -> hip_center) and
    # the hips' left-right axis, in the camera frame, within 45° of each other
    lost_k = dict(lost_side)
    wrong = 0
    checked = 0
    for k, f in enumerate(frames):
        hc = np.array(f.joints["hip_center"])
        across = np.array(f.joints["hip_right"]) - np.array(f.joints["hip_left"])
        sight, across = hc[[0, 2]], across[[0, 2]]
        c = abs(sight @ across) / np.linalg.norm(sight) / np.linalg.norm(across)
        if c > math.cos(math.radians(35.0)):
            checked += 1
            far = "right" if f.joints["hip_right"][2] > f.joints["hip_left"][2] else "left"
            wrong += lost_k.get(k) != far
        elif c < math.cos(math.radians(55.0)):
            checked += 1
            wrong += k in lost_k
    assert checked > 0.5 * len(frames) and wrong < 0.02 * checked
    missing = simulate("walk", 2, 20.0, camera_errors=CameraErrors(untracked="missing"))
    for _, f in missing.camera:
        assert set(f.confidence.values()) == {1.0}
        assert len(f.joints) in (17, 20)


@pytest.mark.slow
def test_messages_are_valid_contract_messages(sim: Simulation) -> None:
    for _, key, msg in sim.messages(truth=True)[::97]:
        kind = type(msg)
        assert decoder(kind).decode(encode(msg)) == msg
        assert keys.parse(key).kind in ("imu", "skeleton", "truth")
    kinds = {type(m) for _, _, m in sim.messages(10.0, truth=True)}
    assert kinds == {ImuBatch, SkeletonFrame, JointAngleBatch}
    assert {type(m) for _, _, m in sim.messages(truth=True)} == {
        ImuSample,
        SkeletonFrame,
        JointAngle,
    }
    assert set(sim.truth) == {"knee_right", "ankle_right", "knee_left", "ankle_left"}


@pytest.mark.slow
def test_displacement_turns_the_unit_from_then_on() -> None:
    clean = simulate("walk", 4, 20.0)
    moved = simulate(
        "walk", 4, 20.0, displace=Displacement("shank_left", delta_deg=6.0, at_fraction=0.5)
    )
    at = clean.start_ns + 10 * 10**9
    for name in clean.imu:
        same = [a == b for a, b in zip(clean.imu[name], moved.imu[name], strict=True)]
        if name != "shank_left":
            assert all(same)
            continue
        times = [s.t_ns for s in clean.imu[name]]
        assert all(s for s, t in zip(same, times, strict=True) if t < at)
        assert not any(s for s, t in zip(same, times, strict=True) if t >= at)
        # the accelerometer turned by 6° about the segment's left-right axis
        before = np.array(
            [s.acc_m_s2 for s, t in zip(clean.imu[name], times, strict=True) if t >= at]
        )
        after = np.array(
            [s.acc_m_s2 for s, t in zip(moved.imu[name], times, strict=True) if t >= at]
        )
        cos = (
            np.sum(before * after, axis=1)
            / np.linalg.norm(before, axis=1)
            / np.linalg.norm(after, axis=1)
        )
        angles = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        assert np.max(angles) < 6.5 and np.percentile(angles, 90) > 3.0
