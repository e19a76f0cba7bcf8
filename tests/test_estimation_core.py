"""The estimation core on simulated sessions: resume, gating, modes, supervisor."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

from drivers.sim import Displacement, simulate
from operators.accel_angle import AccelAngleCore
from operators.estimation import EstimationCore, make
from operators.gyro_integrator import GyroIntegratorCore
from operators.supervisor import SupervisorCore
from pipeline import keys
from pipeline.core import Context, Presence
from pipeline.messages import CalibState, FilterDiag, JointAngle
from pipeline.session import Joint, Session, Unit


def _sup(s: Session, **kw: object) -> Session:
    return msgspec.structs.replace(
        s, supervisor=msgspec.structs.replace(s.supervisor, camera_operator="", **kw)
    )


def _paper(s: Session) -> Session:
    """The paper's method (docs/contract.md §1.7): its e_θ is the mounting's,
    the simulator's, and crosses sessions (a hinge's zero is each session's data's)."""
    return msgspec.structs.replace(s, filter=msgspec.structs.replace(s.filter, method="paper"))


def _feed(core: EstimationCore | AccelAngleCore | GyroIntegratorCore, events: list) -> list:  # type: ignore[type-arg]
    out = []
    for arrival, _kind, msg in events:
        out += list(core.step("", msg, arrival))
    return out


@pytest.fixture(scope="module")
def squat() -> object:
    return simulate("squat", 4, 24.0, camera_until_s=12.0)


def test_resume_equals_uninterrupted(squat, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    ev = squat.events()
    k = len(ev) * 2 // 3  # after the camera has gone: both modes in the state
    s = _sup(squat.session, init="camera")
    whole = EstimationCore("e", s, store_dir=str(tmp_path / "a"))
    ref = _feed(whole, ev)
    first = EstimationCore("e", s, store_dir=str(tmp_path / "b"))
    head = _feed(first, ev[:k])
    second = EstimationCore("e", s, store_dir=str(tmp_path / "b"))
    second.restore(first.snapshot())
    tail = _feed(second, ev[k:])
    assert [msgspec.json.encode(m) for _, m in head + tail] == [
        msgspec.json.encode(m) for _, m in ref
    ]
    for cls in (AccelAngleCore, GyroIntegratorCore):
        a = cls("x", s)
        r1 = _feed(a, ev)
        b = cls("x", s)
        h = _feed(b, ev[:k])
        c = cls("x", s)
        c.restore(b.snapshot())
        assert h + _feed(c, ev[k:]) == r1


def test_calibrated_session_is_accurate_and_modes_switch(squat) -> None:  # type: ignore[no-untyped-def]
    s = _paper(_sup(squat.session, init="camera"))
    core = EstimationCore("e", s, persist=False)
    out = _feed(core, squat.events())
    half = squat.start_ns + 12 * 10**9
    fused = [m for _, m in out if isinstance(m, JointAngle) and m.source == "fused"]
    for joint in s.joints:
        t = np.array([m.t_ns for m in fused if m.joint == joint])
        a = np.array([m.angle_rad for m in fused if m.joint == joint])
        err = np.degrees(a - squat.truth_at(joint, t))
        assert np.sqrt(np.mean(err**2)) < 3.0, joint
    modes = [(m.t_ns, m.mode) for _, m in out if isinstance(m, CalibState)]
    assert any(md == "calibrating" and t < half for t, md in modes)
    assert modes[-1][1] == "inertial"
    # the learned offset is the simulator's e_θ = θ − θ_a
    cal = [m for _, m in out if isinstance(m, CalibState) and m.joint == "knee_right"]
    e_true = squat.net_offset_rad["knee_right"]
    assert abs(math.degrees(cal[-1].accel_offset_rad - e_true)) < 1.5


def test_gross_camera_errors_are_rejected_not_fused() -> None:
    sim = simulate("shoulder_abduction", 9, 60.0)
    assert sim.gross_errors
    core = EstimationCore("e", _sup(sim.session, init="camera"), persist=False)
    _feed(core, sim.events())
    refused = sum(v for k, v in core.rejected.items() if k in ("camera_segment_length",))
    refused += core.sup.rejected["innovation"]
    assert refused >= 3


def test_liveliness_loss_switches_to_inertial(squat) -> None:  # type: ignore[no-untyped-def]
    s = msgspec.structs.replace(
        squat.session,
        supervisor=msgspec.structs.replace(squat.session.supervisor, init="camera"),
    )
    core = EstimationCore("e", s, persist=False)
    ev = squat.events()
    _feed(core, ev[: len(ev) // 4])
    assert core.joints["knee_right"].mode == 0  # calibrating
    core.step("", Presence(t_ns=core.now_ns, alive=False), 0)
    _feed(core, ev[len(ev) // 4 : len(ev) // 4 + 20])
    assert core.joints["knee_right"].mode != 0


def test_calibration_is_persisted_atomically_and_answered(squat, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    s = _paper(_sup(squat.session, init="camera"))
    core = make(
        "e", {"session": msgspec.to_builtins(s)}, Context("sim", "s01", state_dir=str(tmp_path))
    )
    assert isinstance(core, EstimationCore)
    _feed(core, squat.events())
    list(core.close())
    path = tmp_path / "calib" / "s01" / "knee_right.json"
    stored = msgspec.json.decode(path.read_bytes(), type=CalibState)
    assert stored.last_calibrated_ns > 0
    assert not list((tmp_path / "calib" / "s01").glob("*.tmp"))
    answers = list(core.answer(keys.prefix("sim", "s01") + "/calib/**"))
    assert {m.joint for _, m in answers} == set(s.joints)  # type: ignore[union-attr]
    # a new core (a home hub without camera) starts from the stored calibration
    home = EstimationCore("e", _sup(s, init="rest"), store_dir=str(tmp_path / "calib"))
    sim2 = simulate("squat", 4, 4.0, camera_until_s=0.0)
    _feed(home, sim2.events())
    assert home.joints["knee_right"].filt.e == pytest.approx(stored.accel_offset_rad, abs=1e-12)


@pytest.mark.slow  # 3.5-4.5 s: the fast tier stays under a minute
def test_displaced_sensor_flags_recalibration() -> None:
    sim = simulate("squat", 5, 40.0, displace=Displacement("shank_right", 20.0, 8.0))
    core = EstimationCore("e", _sup(sim.session, init="camera"), persist=False)
    out = _feed(core, sim.events())
    flags = [m for _, m in out if isinstance(m, CalibState) and m.recalibration_needed]
    assert flags and all(m.t_ns > sim.start_ns + 20 * 10**9 for m in flags)
    clean = simulate("squat", 5, 40.0)
    core2 = EstimationCore("e", _sup(clean.session, init="camera"), persist=False)
    out2 = _feed(core2, clean.events())
    assert not [m for _, m in out2 if isinstance(m, CalibState) and m.recalibration_needed]


@pytest.mark.slow  # 3.5-4.5 s: the fast tier stays under a minute
def test_thigh_shank_unit_swap_is_detected_and_not_fused() -> None:
    sim = simulate("sit_to_stand", 6, 30.0)
    s = sim.session
    # the session says the units are where they are not: thigh and shank swapped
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
    bad = _sup(msgspec.structs.replace(s, units=units, joints=joints), init="rest")
    core = EstimationCore("e", bad, persist=False)
    out = _feed(core, sim.events())
    # the unit with the thigh's data (configured on the shank) moves enough to tell;
    # the other sees the shank's few degrees, which no camera segment explains better
    assert core.sup.swapped.get("thigh_right", "").startswith("thigh")  # both legs move alike
    assert core.joints["knee_right"].mode != 0  # not fused with the camera
    reasons = {m.reason for _, m in out if isinstance(m, CalibState) and m.recalibration_needed}
    assert any("seems to be on" in r for r in reasons)
    good = EstimationCore("e", _sup(s, init="rest"), persist=False)
    _feed(good, sim.events())
    assert not good.sup.swapped


def test_supervisor_timeout_without_frames() -> None:
    sim = simulate("shoulder_abduction", 2, 6.0, camera_until_s=3.0)
    sup = SupervisorCore("s", sim.session, persist=False)
    for _a, f in sim.camera[:40]:
        sup.frame(f, {})
    t_last = sim.camera[39][1].t_ns
    assert sup.camera_present(t_last + 100_000_000)
    assert not sup.camera_present(t_last + 300_000_000)


@pytest.mark.slow  # 3.5-4.5 s: the fast tier stays under a minute
def test_displaced_sensor_is_flagged_in_inertial_mode() -> None:
    # the camera calibrates for 20 s, then leaves; the shank unit slips at 32 s
    disp = simulate(
        "squat", 2, 45.0, camera_until_s=20.0, displace=Displacement("shank_right", 32.0, 8.0)
    )
    core = EstimationCore("e", _sup(disp.session, init="camera"), persist=False)
    out = _feed(core, disp.events())
    flags = [m for _, m in out if isinstance(m, CalibState) and m.recalibration_needed]
    assert flags and min(m.t_ns for m in flags) > disp.start_ns + 32 * 10**9
    assert all(m.mode == "inertial" for m in flags)
    assert any("inertial mode" in m.reason for m in flags)
    assert "recal/knee_right" in core.notes()
    clean = simulate("squat", 2, 45.0, camera_until_s=20.0)
    core2 = EstimationCore("e", _sup(clean.session, init="camera"), persist=False)
    out2 = _feed(core2, clean.events())
    assert not [m for _, m in out2 if isinstance(m, CalibState) and m.recalibration_needed]


def test_left_right_unit_swap_is_detected_and_not_fused() -> None:
    # the right arm abducts, the left hangs; the session says the unit is on the left arm
    sim = simulate("shoulder_abduction", 3, 30.0)
    s = sim.session
    units = {"upper_arm_right": Unit(segment="upper_arm_left")}
    joints = {
        "shoulder_abduction_left": msgspec.structs.replace(
            s.joints["shoulder_abduction_right"], distal="upper_arm_right"
        )
    }
    bad = _sup(msgspec.structs.replace(s, units=units, joints=joints), init="camera")
    core = EstimationCore("e", bad, persist=False)
    out = _feed(core, sim.events())
    assert core.sup.swapped == {"upper_arm_right": "upper_arm_right"}
    assert core.joints["shoulder_abduction_left"].mode != 0  # not calibrating
    assert "swap/upper_arm_right" in core.notes()
    reasons = {m.reason for _, m in out if isinstance(m, CalibState) and m.recalibration_needed}
    assert any("seems to be on upper_arm_right" in r for r in reasons)
    # once suspected, no camera frame is fused into the joint
    swap_t = min(m.t_ns for _, m in out if isinstance(m, CalibState) and m.recalibration_needed)
    fused_after = [
        m
        for _, m in out
        if isinstance(m, FilterDiag)
        and m.source == "camera"
        and m.t_ns > swap_t + 10**9
        and not m.rejected
    ]
    assert not fused_after
    good = EstimationCore("e", _sup(s, init="camera"), persist=False)
    _feed(good, sim.events())
    assert not good.sup.swapped


@pytest.mark.slow
@pytest.mark.parametrize("task", ["sit_to_stand", "squat", "shoulder_abduction"])
def test_no_swap_or_recalibration_is_reported_on_clean_sessions(task: str) -> None:
    for seed in (7, 8):
        sim = simulate(task, seed, 40.0, camera_until_s=20.0)  # type: ignore[arg-type]
        core = EstimationCore("e", _sup(sim.session, init="camera"), persist=False)
        _feed(core, sim.events())
        assert not core.sup.swapped, (task, seed)
        assert not any(w.recal for w in core.sup.watch.values()), (task, seed)


def test_a_restored_core_waits_again_for_a_proximal_unit(squat, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """A snapshot taken before a joint's proximal unit gave a sample, restored
    into a core whose joints all stepped: the joint waits again (counted),
    while the unit's other joint (an inclination) steps."""
    s = _sup(squat.session)
    specs = {j.distal: j.proximal for j in s.joints.values()}
    distal = next(u for u, p in specs.items() if p)  # a unit with a proximal unit
    incl = Joint(kind="inclination", distal=distal)
    s = msgspec.structs.replace(s, joints={**s.joints, "incl": incl})
    imu = [e for e in squat.events() if type(e[2]).__name__ == "ImuSample"]
    early = EstimationCore("e", s, store_dir=str(tmp_path / "a"))
    _feed(early, [e for e in imu[:300] if e[2].unit == distal])  # its proximal unit silent
    busy = EstimationCore("e", s, store_dir=str(tmp_path / "b"))
    _feed(busy, imu[:300])  # every joint stepping
    busy.restore(early.snapshot())
    waited = busy.rejected["no_proximal_yet"]
    waiting = {n for n, j in s.joints.items() if j.distal == distal and j.proximal}
    filters = {n: busy.joints[n].filt.snapshot() for n in waiting}
    later = [e for e in imu[300:] if e[2].unit == distal][:5]
    out = _feed(busy, later)
    assert busy.rejected["no_proximal_yet"] >= waited + len(later)
    fused = [m for _, m in out if isinstance(m, JointAngle) and m.source == "fused"]
    assert not [m for m in fused if m.joint in waiting]
    assert {n: busy.joints[n].filt.snapshot() for n in waiting} == filters  # not stepped
    assert [m for m in fused if m.joint == "incl"]  # the unit's other joint did
