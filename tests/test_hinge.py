"""operators/hinge.py: a hinge's axes and centres from its two units' data,
and the joint-angle measurement, on the simulator's walking (drivers/sim/walk.py:
3D, lever arms, turns, units strapped on at random, none of it given)."""

from __future__ import annotations

import functools
import math
from typing import Any

import msgspec
import numpy as np
import pytest

from drivers.sim import Simulation, simulate
from operators import hinge
from operators.estimation import EstimationCore
from pipeline import keys
from pipeline import session as session_mod
from pipeline.messages import ImuSample, JointAngle

Z = np.array([0.0, 0.0, 1.0])  # the knee's and ankle's axis in the segment frames (right)


@functools.cache
def walk(seed: int) -> Simulation:
    return simulate("walk", seed, 40.0)


@functools.cache
def short_walk(seed: int) -> Simulation:
    return simulate("walk", seed, 25.0)


def arrays(sim: Simulation, unit: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ms = sim.imu[unit]
    return (
        np.array([m.t_ns for m in ms], dtype=np.int64),
        np.array([m.acc_m_s2 for m in ms]),
        np.array([m.gyr_rad_s for m in ms]),
    )


def paired(sim: Simulation, prox: str, dist: str) -> tuple[np.ndarray, ...]:
    """The distal unit's rows with the proximal's interpolated at their times."""
    tp, ap, gp = arrays(sim, prox)
    td, ad, gd = arrays(sim, dist)
    inside = (td > tp[0]) & (td < tp[-1])
    td, ad, gd = td[inside], ad[inside], gd[inside]

    def at(x: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(td, tp, x[:, k]) for k in range(3)], axis=1)

    return td, at(gp), at(ap), gd, ad


def truth(sim: Simulation, prox: str, dist: str) -> tuple[np.ndarray, ...]:
    """(j_p, j_d, o_p, o_d): the axis and the centre in each unit's frame, the
    centres moved along the axis to the point nearest both (as the fit does)."""
    o = {u: np.array(sim.units[u].mounting) for u in (prox, dist)}  # sensor -> segment
    lever = {u: np.array(sim.units[u].lever_arm_m) for u in (prox, dist)}
    j_p, j_d = o[prox].T @ Z, o[dist].T @ Z
    # the joint is at the proximal segment's distal end, the distal segment's origin
    end = np.array([0.0, -sim.segment_lengths_m[prox], 0.0])
    o_p, o_d = o[prox].T @ (end - lever[prox]), o[dist].T @ (-lever[dist])
    s = -0.5 * (o_p @ j_p + o_d @ j_d)
    return j_p, j_d, o_p + s * j_p, o_d + s * j_d


@pytest.mark.slow
@pytest.mark.parametrize(
    ("seed", "prox", "dist"),
    [(3, "thigh_right", "shank_right"), (4, "shank_left", "foot_left")],
)
def test_axes_and_centres_from_walking(seed: int, prox: str, dist: str) -> None:
    sim = walk(seed)
    t, gp, ap, gd, ad = paired(sim, prox, dist)
    fit = hinge.fit_hinge(t, gp, ap, gd, ad)
    j_p, j_d, o_p, o_d = truth(sim, prox, dist)
    sign = math.copysign(1.0, float(fit.axes.axis_p @ j_p))
    assert math.degrees(math.acos(min(1.0, sign * float(fit.axes.axis_p @ j_p)))) < 2.0
    # the relative sign is the data's (the accelerometer residual), not the caller's
    assert math.degrees(math.acos(min(1.0, sign * float(fit.axes.axis_d @ j_d)))) < 2.0
    assert np.linalg.norm(fit.centres.centre_p - o_p) < 0.02
    assert np.linalg.norm(fit.centres.centre_d - o_d) < 0.02
    # refining from the fit stays there
    again = hinge.fit_hinge(t, gp, ap, gd, ad, start=fit, rounds=1)
    assert abs(float(again.axes.axis_p @ fit.axes.axis_p)) > math.cos(math.radians(0.5))


def test_the_measurement_cancels_translation_and_turning() -> None:
    """θ_a from the accelerations moved to the knee follows the true knee
    angle through steps and turns; from the raw accelerations it does not. The
    rate ω_d·j_d − ω_p·j_p is the knee's, though the whole leg turns."""
    sim = walk(3)
    prox, dist = "thigh_right", "shank_right"
    t, gp, ap, gd, ad = paired(sim, prox, dist)
    j_p, j_d, o_p, o_d = truth(sim, prox, dist)
    # the segments' along axes at the start (standing: the rest pose's up)
    fp = hinge.unit_frame(ap[0], j_p)
    fd = hinge.unit_frame(ad[0], j_d)
    dp = hinge.angular_acceleration(t, gp, tau_s=0.005)
    dd = hinge.angular_acceleration(t, gd, tau_s=0.005)
    n = len(t)
    knee = sim.truth_at("knee_right", t)

    def measure(cp: np.ndarray, cd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        th, r, w = np.empty(n), np.empty(n), np.empty(n)
        hinge.hinge_columns(
            ap, gp, dp, ad, gd, dd, fp, fd, cp, cd, 1.0, -1.0, 0.0, 9.80665, 1e-3, 2.0, 30.0,
            th, r, w,
        )  # fmt: skip
        return th, r, w

    def rms_deg(theta: np.ndarray) -> float:
        e = np.unwrap(theta) - knee
        e -= np.median(e)  # the zero is e_θ's (the camera's or the rest pose's)
        return float(np.degrees(np.sqrt(np.mean(e**2))))

    theta, var, rate = measure(o_p, o_d)
    raw = measure(np.zeros(3), np.zeros(3))[0]
    assert rms_deg(theta) < 3.5
    assert rms_deg(raw) > 2.0 * rms_deg(theta)
    # the rate: the knee's flexion rate (the common sign: flexion = φ_thigh − φ_shank)
    knee_rate = np.gradient(knee, t * 1e-9)
    turning = np.abs(gp @ np.array(sim.units[prox].mounting).T[:, 1]) > math.radians(20)
    assert turning.sum() > 100  # the leg does turn about its long axis / the vertical
    err = rate - knee_rate
    assert math.degrees(float(np.sqrt(np.mean(err**2)))) < 3.0
    assert np.all(var > 0)


def test_walking_speed_does_not_bias_the_streamed_angle() -> None:
    """The stream's θ_a with the true hinge (the units' samples one at a time, as
    they arrive, each at its own rate, 100-200 Hz) follows the knee alike walking
    straight and turning: Γ's ω̇ and both units' samples at one instant (a causal
    ω̇ and the proximal's sample held put the 1/r-weighted mean error of seed 402's
    knee 1.9° apart, fast straights against slow turns, which the supervisor's
    inertial pull test read as a displaced unit)."""
    sim = walk(3)
    prox, dist = "thigh_right", "shank_right"
    j_p, j_d, o_p, o_d = truth(sim, prox, dist)
    fit = hinge.Hinge(hinge.HingeFit(j_p, j_d, 0.0, 0.0, 0), hinge.CentreFit(o_p, o_d, 0.0, 0))
    h = hinge.HingeJoint("knee", 1.0, -1.0, 0.0, hinge.HingeParams(), fit)
    t, rows = [], []
    for _, _, msg in sim.events():
        if not isinstance(msg, ImuSample) or msg.unit not in (prox, dist):
            continue
        if msg.unit == dist and h.first_p is None:
            continue  # as the estimation: a distal sample waits for its proximal's
        ts = np.array([msg.t_ns], dtype=np.int64)
        if msg.unit == prox:
            h.proximal(ts, (msg.acc_m_s2,), (msg.gyr_rad_s,))
        elif (got := h.distal(ts, (msg.acc_m_s2,), (msg.gyr_rad_s,))) is not None:
            t.append(msg.t_ns)
            rows.append(got[0, :2].copy())
    td, (theta, var) = np.array(t), np.array(rows).T
    err = np.degrees(np.unwrap(theta) - sim.truth_at("knee_right", td))
    # turning: the thigh's rate about gravity (its accelerometer over 0.5 s) above 15 °/s
    tp, ap, gp = arrays(sim, prox)
    box = np.ones(100) / 100
    up = np.stack([np.convolve(ap[:, k], box, "same") for k in range(3)], axis=1)
    yaw = np.convolve(np.sum(gp * up, axis=1) / np.linalg.norm(up, axis=1), box, "same")
    turning = np.interp(td, tp, np.abs(yaw)) > math.radians(15.0)
    walking = td > sim.start_ns + 5_000_000_000
    straight, turn = walking & ~turning, walking & turning
    assert straight.sum() > 2000 and turn.sum() > 500

    def mean(keep: np.ndarray) -> float:  # what the filter's pull follows: 1/r-weighted
        return float(np.sum(err[keep] / var[keep]) / np.sum(1.0 / var[keep]))

    assert abs(mean(straight) - mean(turn)) < 0.3


def test_too_little_motion_is_refused() -> None:
    t = np.arange(200, dtype=np.int64) * 10_000_000
    still = np.zeros((200, 3))
    g = np.tile([0.0, 9.8, 0.0], (200, 1))
    with pytest.raises(ValueError, match="joint must flex"):
        hinge.fit_hinge(t, still, g, still, g)


# -- through the estimation: [filter] method = "vqf" ----------------------------------


def vqf_session(sim: Simulation) -> session_mod.Session:
    """The simulator's session (segments and joints only) with the front end,
    started from the resting pose, no camera."""
    s = sim.session
    return msgspec.structs.replace(
        s,
        filter=msgspec.structs.replace(s.filter, method="vqf"),
        supervisor=msgspec.structs.replace(s.supervisor, init="rest", camera_operator=""),
    )


def fused(core: EstimationCore, sim: Simulation, until_ns: int | None = None) -> dict[str, Any]:
    got: dict[str, tuple[list[int], list[float]]] = {}
    s = core.session
    for arrival, _, msg in sim.events():
        if not isinstance(msg, ImuSample) or (until_ns is not None and arrival > until_ns):
            continue
        for _, m in core.step(keys.imu(s.site, s.subject, msg.unit), msg, arrival):
            if type(m) is JointAngle and m.source == "fused":
                t, v = got.setdefault(m.joint, ([], []))
                t.append(m.t_ns)
                v.append(m.angle_rad)
    return got


@pytest.mark.slow
def test_walking_through_the_estimation_without_the_mounting() -> None:
    """The session names segments and joints only: the estimation finds each
    hinge from the first 10 s of walking, and the knees and ankles follow the
    truth from the rest pose on (the filter run over those seconds then),
    without a camera."""
    sim = walk(3)
    core = EstimationCore("estimation", vqf_session(sim), publish=("fused",), persist=False)
    got = fused(core, sim)
    assert core.rejected["hinge_not_found_yet"] > 0  # the first seconds: learning
    for joint in ("knee_right", "ankle_right", "knee_left", "ankle_left"):
        t, v = (np.asarray(x) for x in got[joint])
        assert t[0] < sim.start_ns + 3_000_000_000  # from VQF's first rest on
        err = np.degrees(v - sim.truth_at(joint, t))
        assert float(np.sqrt(np.mean(err**2))) < 4.0, joint


@pytest.mark.slow
def test_resume_with_a_hinge_equals_uninterrupted() -> None:
    """A snapshot taken while the hinges are being learned, restored into a new
    core: the rest of the session gives the very same angles."""
    sim = short_walk(4)
    s = vqf_session(sim)
    whole = fused(EstimationCore("estimation", s, publish=("fused",), persist=False), sim)
    first = EstimationCore("estimation", s, publish=("fused",), persist=False)
    cut = sim.start_ns + 8_000_000_000  # before the first fit: its windows are restored
    head = fused(first, sim, until_ns=cut)
    second = EstimationCore("estimation", s, publish=("fused",), persist=False)
    second.restore(first.snapshot())
    tail: dict[str, tuple[list[int], list[float]]] = {}
    st = second.session
    for arrival, _, msg in sim.events():
        if not isinstance(msg, ImuSample) or arrival <= cut:
            continue
        for _, m in second.step(keys.imu(st.site, st.subject, msg.unit), msg, arrival):
            if type(m) is JointAngle and m.source == "fused":
                t, v = tail.setdefault(m.joint, ([], []))
                t.append(m.t_ns)
                v.append(m.angle_rad)
    for joint, (t, v) in whole.items():
        ht, hv = head.get(joint, ([], []))
        tt, tv = tail[joint]
        assert ht + tt == t
        assert np.array_equal(np.array(hv + tv), np.array(v)), joint


@functools.cache
def short_squat(seed: int) -> Simulation:
    return simulate("squat", seed, 14.0)


def test_while_a_hinge_is_learned_the_joint_follows_the_camera() -> None:
    """A knee whose hinge is not in SESSION.toml: until a first fit holds
    (provisional, from 3 s of samples, where the camera says its angle moves the
    knee's way) it has no fused angle and the notes say why; then the filter,
    initialised at the rest pose with e_θ from all the camera's angles of the
    while, runs over those seconds with them, and their fused angles come out
    at once, as accurate as the rest (not the camera's own: 5° noise); the fit
    learned afresh at 10 s."""
    sim = short_squat(1)
    s = sim.session
    s = msgspec.structs.replace(
        s,
        filter=msgspec.structs.replace(s.filter, method="vqf"),
        supervisor=msgspec.structs.replace(s.supervisor, init="camera", camera_operator=""),
    )
    core = EstimationCore("estimation", s, publish=("fused", "camera"), persist=False)
    got: dict[str, list[JointAngle]] = {"fused": [], "camera": []}
    learning, arrivals = [], []
    for arrival, _, msg in sim.events():
        if isinstance(msg, ImuSample):
            key = keys.imu(s.site, s.subject, msg.unit)
        else:
            key = keys.skeleton(s.site, s.subject, "kinect0")
        for _, m in core.step(key, msg, arrival):
            if type(m) is JointAngle and m.joint == "knee_right":
                got[m.source].append(m)
                if m.source == "fused":
                    arrivals.append(arrival)
        learning.append((arrival, "hinge/knee_right" in core.notes()))
    fused = got["fused"]
    camera = {m.t_ns: m for m in got["camera"] if isinstance(m.var_rad2, float) and m.var_rad2 > 0}
    found = next(a for a, busy in learning if not busy)
    assert 2.9e9 < found - sim.start_ns < 9e9  # a provisional fit, before hinge_learn_s
    assert arrivals[0] >= found  # none before the hinge is found
    first = [m for m in fused if m.t_ns < found - 200_000_000]
    assert first and first[0].t_ns - sim.start_ns < 2e9  # the while's, from the rest pose on
    assert not any(m.t_ns in camera for m in first)  # the filter's, at the samples' times
    t = np.array([m.t_ns for m in first])
    err = np.degrees(np.array([m.angle_rad for m in first]) - sim.truth_at("knee_right", t))
    assert float(np.sqrt(np.mean(err**2))) < 2.0
    h = core.joints["knee_right"].hinge
    assert h is not None and h.fits >= 2  # learned afresh at 10 s
    after = [m for m in fused if m.t_ns - sim.start_ns > 11e9]
    assert len(after) > 200 and not any(m.t_ns in camera for m in after)
    t = np.array([m.t_ns for m in after])
    err = np.degrees(np.array([m.angle_rad for m in after]) - sim.truth_at("knee_right", t))
    assert float(np.sqrt(np.mean(err**2))) < 2.0


def test_without_a_camera_a_hinge_being_learned_says_so() -> None:
    """No camera: no angle until the hinge is found, the samples counted and
    the notes saying why; then the angles from the rest pose on, at once."""
    sim = short_squat(1)
    core = EstimationCore("estimation", vqf_session(sim), publish=("fused",), persist=False)
    s = core.session
    early = ""
    first_fused = None
    for arrival, _, msg in sim.events():
        if not isinstance(msg, ImuSample):
            continue
        for _, m in core.step(keys.imu(s.site, s.subject, msg.unit), msg, arrival):
            if type(m) is JointAngle and m.joint == "knee_right" and first_fused is None:
                first_fused = (m.t_ns - sim.start_ns, arrival - sim.start_ns)
        if not early and arrival - sim.start_ns > 5e9:
            early = core.notes().get("hinge/knee_right", "")
    assert "being found from the session's motion" in early and "s of samples to go" in early
    assert first_fused is not None
    assert first_fused[1] > 9e9 and first_fused[0] < 3e9  # at the fit, from the rest pose
    assert core.rejected["hinge_not_found_yet"] > 0
    assert "hinge/knee_right" not in core.notes()
