"""The supervisor without false alarms (issue 18 item 5): a drifting or large
gyro bias is not a displaced sensor nor a unit swap; a displaced or swapped
unit still is one. The decisions' arithmetic (operators/method.py) on known
signals, then whole sessions through the estimation core."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from drivers.sim import Simulation, default_session, situations
from operators import method
from operators.estimation import EstimationCore
from operators.kinect_angle import UP, body_plane, inclinations, segment_vector
from operators.supervisor import SupervisorCore
from pipeline.messages import CalibState, SkeletonFrame
from pipeline.session import Session, Unit, plane_of, side_of

DEG = math.pi / 180.0


def _sup(s: Session) -> Session:
    return msgspec.structs.replace(
        s, supervisor=msgspec.structs.replace(s.supervisor, camera_operator="", init="camera")
    )


def _flags(core: EstimationCore, sim: Simulation, camera_until_s: float) -> list[CalibState]:
    """Run a session, the camera there until ``camera_until_s``; the flags."""
    end = sim.start_ns + int(camera_until_s * 1e9)
    out = []
    for arrival, kind, msg in sim.events():
        if kind == "imu" or msg.t_ns < end:
            out += [m for _, m in core.step("", msg, arrival)]
    return [m for m in out if isinstance(m, CalibState) and m.recalibration_needed]


# --- the inertial step test (method.pull_step) ---------------------------------------------


def _pull(rng: np.random.Generator, step_deg: float) -> tuple[np.ndarray, ...]:
    """14 s of the pull at 2 Hz: a bias residual of 0.4 °/s drifting by
    0.05 °/s/√s, a 2 % gyro scale error on a squat's θ, noise; ``step_deg``
    at t = 0 (the split)."""
    t = np.arange(-12.0, 2.01, 0.5)
    theta = (45.0 - 45.0 * np.cos(2 * math.pi * t / 5.0)) * DEG
    bias = 0.4 + np.cumsum(rng.normal(0.0, 0.05 * math.sqrt(0.5), t.size))  # °/s
    pull = -np.cumsum(bias) * 0.5 * DEG + 0.02 * theta + rng.normal(0.0, 0.2, t.size) * DEG
    return t, pull + np.where(t > 0, step_deg * DEG, 0.0), theta


def test_pull_step_takes_the_drifting_bias_and_scale_error_off() -> None:
    rng = np.random.default_rng(1)
    steps, means = [], []
    for _ in range(50):
        t, pull, theta = _pull(rng, 0.0)
        step, bias, lag = method.pull_step(t, pull, theta, 0.0, 0.1)
        assert 6.0 < lag < 8.0  # from the fit's centre (−6 s) to the last 2 s' (1.25 s)
        steps.append(abs(step))
        # the test before: the mean of the last 6 s against the 6 s before
        means.append(abs(pull[(t > -6) & (t <= 0)].mean() - pull[t <= -6].mean()))
    assert max(steps) < 1.5 * DEG  # the default limit is 1.5° + 0.2 °/s × lag
    assert np.median(means) > 4 * np.median(steps)  # a ramp moves the means whole
    t, pull, theta = _pull(rng, 6.0)
    step, bias, _ = method.pull_step(t, pull, theta, 0.0, 0.1)
    assert abs(step - 6.0 * DEG) < 1.0 * DEG
    assert bias < 0  # the pull ramps down where the gyro's bias grew: −b residual


def test_pull_step_bounds_the_scale_error_without_motion() -> None:
    t = np.arange(-12.0, 2.01, 0.5)
    theta = np.where(t > 0, 60.0, 0.0) * DEG + 1e-9 * t  # still, then moved in the last 2 s
    pull = np.random.default_rng(3).normal(0.0, 0.1 * DEG, t.size)
    step, _, _ = method.pull_step(t, pull, theta, 0.0, 0.1)
    # at most the bound × θ's move, not 60° × what a fit makes of noise over 1e-9 rad
    assert abs(step) < (0.1 * 60.0 + 0.5) * DEG


# --- the swap check's residual (method.swap_residual) --------------------------------------


def test_swap_residual_takes_the_units_own_bias_off() -> None:
    rng = np.random.default_rng(2)
    n = 60
    dt = 0.4 + rng.uniform(0.0, 0.033, n)
    d_seg = 30.0 * DEG * np.sin(np.linspace(0.0, 6 * math.pi, n))
    d_unit = d_seg + 18.0 * DEG * dt + rng.normal(0.0, 0.3 * DEG, n)  # 18 °/s of bias
    moving = np.abs(d_unit - 18.0 * DEG * dt) >= 5.0 * DEG
    r = method.swap_residual(d_unit, d_seg, dt, moving, 10)
    assert r is not None and r < 1.0 * DEG
    assert float(np.median(np.abs(d_unit - d_seg)[moving])) > 7.0 * DEG  # without: 18 × 0.4
    still = np.zeros(n)
    r_still = method.swap_residual(d_unit, still, dt, moving, 10)
    assert r_still is not None and r_still > 5.0 * DEG
    assert method.swap_residual(d_unit, np.full(n, np.nan), dt, moving, 10) is None


# --- whole sessions ------------------------------------------------------------------------


@pytest.mark.slow
def test_a_large_bias_is_neither_a_swap_nor_a_displacement() -> None:
    sit = situations.large_bias("squat")
    for seed in (27, 28):  # sessions the check without the bias taken off called swapped
        sim = sit.simulate(seed, 40.0)
        core = EstimationCore("e", _sup(sim.session), persist=False)
        flags = _flags(core, sim, 20.0)
        assert not core.sup.swapped and not core.sup.rejected["unit_swap"], seed
        assert not flags, (seed, [f.reason for f in flags])


@pytest.mark.slow
def test_a_swap_is_still_found_under_a_large_bias() -> None:
    sim = situations.large_bias("sit_to_stand").simulate(6, 30.0)
    s = sim.session
    units = dict(s.units)
    units["thigh_right"], units["shank_right"] = (
        Unit(segment="shank_right"),
        Unit(segment="thigh_right"),
    )
    joints = dict(s.joints)
    joints["knee_right"] = msgspec.structs.replace(
        joints["knee_right"], proximal="shank_right", distal="thigh_right"
    )
    joints["ankle_right"] = msgspec.structs.replace(joints["ankle_right"], proximal="thigh_right")
    core = EstimationCore(
        "e", _sup(msgspec.structs.replace(s, units=units, joints=joints)), persist=False
    )
    flags = _flags(core, sim, 30.0)
    assert core.sup.swapped.get("thigh_right", "").startswith("thigh")
    assert any("seems to be on thigh" in f.reason for f in flags)


@pytest.mark.slow
def test_a_drifting_bias_is_not_flagged_a_displacement_is() -> None:
    sit = situations.drift("sit_to_stand")
    sim = sit.simulate(22, 80.0)  # the windowed means without the ramp taken off flagged it
    core = EstimationCore("e", _sup(sim.session), persist=False)
    assert not _flags(core, sim, 30.0)
    assert 0.0 < max(w.in_max for w in core.sup.watch.values()) < 1.0  # it ran, below its limit
    moved = sit.displaced(6.0, 0.75)
    sim = moved.simulate(22, 80.0)
    core = EstimationCore("e", _sup(sim.session), persist=False)
    flags = _flags(core, sim, 30.0)
    at = sim.start_ns + 60 * 10**9
    assert flags and at < min(f.t_ns for f in flags) < at + 5 * 10**9
    assert all(f.mode == "inertial" and "stepped" in f.reason for f in flags)


def test_along_step_is_the_residuals_step_over_its_spread() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(-12.0, 2.01, 0.5)
    along = rng.normal(0.0, 0.02, t.size) + np.where(t > 0, 0.9, 0.0)  # m/s²
    step, sd = method.along_step(t, along, 0.0)
    assert step == pytest.approx(0.9, abs=0.05)
    assert 0.005 < sd < 0.05


@pytest.mark.slow  # 3.5-4.5 s: the fast tier stays under a minute
def test_a_foot_turned_out_of_its_fitted_plane_is_flagged() -> None:
    """A foot that stood still while its hinge was fitted has j_d anywhere ⟂ its
    gravity (here about 57° off the true axis): θ_a sees half of a 6° turn on
    the segment, which the pull test takes for less than its limit; the hinge's
    accelerometer residual a'_p·j_p − a'_d·j_d steps by |g|·sin 6°·sin 57°."""
    moved = situations.large_bias("squat").displaced(6.0, 0.75)
    assert moved.unit(28) == "foot_right"
    sim = moved.simulate(28, 80.0)
    s = _sup(sim.session)
    s = msgspec.structs.replace(s, filter=msgspec.structs.replace(s.filter, method="vqf"))
    core = EstimationCore("e", s, persist=False)
    flags = _flags(core, sim, 30.0)
    at = sim.start_ns + 60 * 10**9
    assert {f.joint for f in flags} == {"ankle_right"}
    assert at < flags[0].t_ns < at + 5 * 10**9
    assert "accelerometer residual" in flags[0].reason
    assert core.sup.watch["knee_right"].in_along_max < 1.0


# --- the swap check and the joints the camera does not track -------------------------------


def _legs(t: float) -> dict[str, tuple[float, float, float]]:
    """Both legs swinging in antiphase in the sagittal plane (x forward, y up, z
    right), the knees bending with them."""
    out: dict[str, tuple[float, float, float]] = {}
    for side, z, sign in (("right", 0.1, 1.0), ("left", -0.1, -1.0)):
        hip = np.array([0.0, 0.9, z])
        thigh = sign * 0.4 * math.sin(2 * math.pi * t / 1.1)
        shank = thigh - 0.3 * (1 - math.cos(2 * math.pi * t / 1.1))
        knee = hip + 0.42 * np.array([math.sin(thigh), -math.cos(thigh), 0.0])
        ankle = knee + 0.4 * np.array([math.sin(shank), -math.cos(shank), 0.0])
        for name, p in (("hip", hip), ("knee", knee), ("ankle", ankle)):
            out[f"{name}_{side}"] = (float(p[0]), float(p[1]), float(p[2]))
        out[f"foot_{side}"] = (float(ankle[0] + 0.15), float(ankle[1]), float(ankle[2]))
    return out


def _guessed_far_leg(confidence: float) -> SupervisorCore:
    """12 s of frames in which the camera puts the left leg's knee, ankle and foot
    at the right leg's, moved across (a walk side-on, drivers/sim/walk.py), with
    ``confidence``; each unit's ∫ω follows its own (true) segment."""
    s = _sup(default_session("walk"))
    sup = SupervisorCore("s", s, persist=False)
    far = ("knee_left", "ankle_left", "foot_left")
    for k in range(360):
        t = k / 30.0
        true = _legs(t)
        plane = body_plane(true, UP)
        assert plane is not None
        segs = [u.segment for u in s.units.values()]
        vectors = np.array([segment_vector(true, g) for g in segs])
        normals = np.array([plane.normal(plane_of(g), side_of(g)) for g in segs])
        theta = dict(zip(s.units, inclinations(vectors, normals, UP).tolist(), strict=True))
        seen = dict(true)
        for j in far:
            near = np.array(true[j.replace("left", "right")])
            across = np.array(true["hip_left"]) - np.array(true["hip_right"])
            seen[j] = tuple((near + across).tolist())
        conf = dict.fromkeys(far, confidence)
        sup.frame(SkeletonFrame(t_ns=k * 33_333_333, seq=k, camera="kinect0", joints=seen,
                                confidence=conf), theta)  # fmt: skip
    return sup


def test_untracked_joints_are_no_unit_swap() -> None:
    """The far leg's guessed segments turn with the near leg: judged from them, the
    far leg's units looked swapped (walk seeds 1, 2 and 5, whose far-leg joints
    then never started from the camera); untracked, they are not judged."""
    taken_as_seen = _guessed_far_leg(1.0)
    assert set(taken_as_seen.swapped) >= {"thigh_left"}  # what the guess alone does
    sup = _guessed_far_leg(0.0)
    assert not sup.swapped and not sup.rejected["unit_swap"]
    assert "thigh_left" not in sup.lengths  # nor a length learned from a guess
    assert {"thigh_right", "shank_right"} <= set(sup.lengths)


def test_a_new_zero_of_the_accelerometer_angle_is_no_displacement() -> None:
    """A hinge fitted again gives θ_a another zero, which e_θ learns again
    (squat seed 4 with a 15-20 °/s bias: a first fit's e_θ 22°, the next 0°):
    the reference is taken again (``new_zero``), so that is not a displaced
    sensor; the same move of e_θ without it is one."""
    s = default_session("squat")
    flagged = []
    for told in (True, False):
        sup = SupervisorCore("s", s, persist=False)
        j = next(iter(s.joints))
        converged = (1.0 * DEG) ** 2 / 4.0
        sup.update(j, 1_000_000_000, "calibrating", (0.0, 0.0, 22.0 * DEG), 1e-6, converged)
        assert sup.watch[j].e_ref == 22.0 * DEG
        if told:
            sup.new_zero(j)
        c = sup.update(j, 2_000_000_000, "calibrating", (0.0, 0.0, 0.0), 1e-6, converged)
        flagged.append(c is not None and c.recalibration_needed)
    assert flagged == [False, True]
