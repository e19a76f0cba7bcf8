"""A stored calibration adopted by the next session with ``[filter] method =
"vqf"`` (docs/contract.md §1.7): a knee's and an ankle's hinge, its zero and
e_θ as the visit stored them (the store's files), angles from the hinge's
first sample without a camera; a unit re-strapped since is caught (the
stored hinge refused, the session's own found, the supervisor's flag); a
file from before the hinge was stored is still read. The simulator's squat,
its visit with the camera, then the same subject's units without it."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

from drivers.sim import Simulation, simulate
from operators.estimation import EstimationCore
from pipeline.messages import CalibState, HingeMounting, ImuSample, JointAngle, decode, encode

DURATION_S = 14.0  # the check of the stored axes is at hinge_learn_s (10 s)
JOINTS = ("knee_right", "ankle_right")


def _session(camera: bool) -> Simulation:
    return simulate("squat", 1, DURATION_S, camera_until_s=None if camera else 0.0)


def _turned(msg: ImuSample, r: np.ndarray) -> ImuSample:
    """A sample of a unit strapped on turned by ``r`` (its readings in the turned frame)."""
    acc, gyr = r.T @ np.array(msg.acc_m_s2), r.T @ np.array(msg.gyr_rad_s)
    return msgspec.structs.replace(msg, acc_m_s2=tuple(acc.tolist()), gyr_rad_s=tuple(gyr.tolist()))


def _about(axis: int, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, k = [a for a in range(3) if a != axis]
    r = np.eye(3)
    r[i, i] = r[k, k] = c
    r[i, k], r[k, i] = -s, s
    return r


class Run:
    """A session through the estimation core with the calibration store at
    ``store``: its fused angles per joint, the CalibStates it published."""

    def __init__(self, sim: Simulation, store: Path, turn: tuple[str, np.ndarray] | None = None):
        s = sim.session
        s = msgspec.structs.replace(
            s,
            supervisor=msgspec.structs.replace(s.supervisor, camera_operator=""),
            filter=msgspec.structs.replace(s.filter, method="vqf"),
        )
        self.sim = sim
        self.core = EstimationCore("estimation", s, store_dir=str(store))
        self.fused: dict[str, list[tuple[int, float]]] = {j: [] for j in JOINTS}
        self.calib: list[CalibState] = []
        for arrival, kind, msg in sim.events():
            if isinstance(msg, ImuSample) and turn is not None and msg.unit == turn[0]:
                msg = _turned(msg, turn[1])
            self._out(self.core.step("", msg, arrival), kind == "imu")
        self._out(self.core.close(), False)

    def _out(self, out: object, imu: bool) -> None:
        for _, m in out:  # type: ignore[attr-defined]
            if isinstance(m, JointAngle) and m.source == "fused" and imu:
                self.fused[m.joint].append((m.t_ns, m.angle_rad))
            elif isinstance(m, CalibState):
                self.calib.append(m)

    def first_s(self, joint: str) -> float:
        return (self.fused[joint][0][0] - self.sim.start_ns) * 1e-9

    def rmse_deg(self, joint: str, after_s: float = 0.0) -> float:
        t = np.array([x[0] for x in self.fused[joint]])
        th = np.array([x[1] for x in self.fused[joint]])
        keep = t >= self.sim.start_ns + after_s * 1e9
        d = np.remainder(th - self.sim.truth_at(joint, t) + math.pi, 2 * math.pi) - math.pi
        return math.degrees(float(np.sqrt(np.mean(d[keep] ** 2))))

    def flag(self, joint: str) -> str:
        w = self.core.sup.watch[joint]
        return w.reason if w.recal else ""


@pytest.fixture(scope="module")
def visit(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The store after the visit: the camera all along, the hinges found."""
    store = tmp_path_factory.mktemp("visit") / "calib"
    Run(_session(camera=True), store)
    return store


def _store(visit: Path, tmp_path: Path) -> Path:
    """A copy of the visit's store (a session writes its own into it)."""
    store = tmp_path / "calib"
    for p in visit.glob("*/*.json"):
        (store / p.parent.name).mkdir(parents=True, exist_ok=True)
        (store / p.parent.name / p.name).write_bytes(p.read_bytes())
    return store


def test_the_visit_stores_each_hinge_with_its_calibration(visit: Path) -> None:
    for joint in JOINTS:
        c = decode(CalibState, (visit / "s01" / f"{joint}.json").read_bytes())
        assert c.last_calibrated_ns > 0 and not c.recalibration_needed
        assert not isinstance(c.hinge, msgspec.UnsetType)
        for v in (c.hinge.hinge_proximal, c.hinge.hinge_distal, c.hinge.along_distal):
            assert abs(float(np.linalg.norm(v)) - 1.0) < 1e-9


def test_a_stored_hinge_is_adopted_without_a_camera(visit: Path, tmp_path: Path) -> None:
    """Angles from the hinge's first sample (VQF's first rest, 1.5 s) on, not
    after 10 s of learning; e_θ the visit's; no flag."""
    none = Run(_session(camera=False), tmp_path / "empty")
    home = Run(_session(camera=False), _store(visit, tmp_path))
    for joint in JOINTS:
        h = home.core.joints[joint].hinge
        assert h is not None and h.adopted and h.zero_kept and not h.refused
        assert h.check is not None and h.check[0] <= 1.5 * h.check[1]  # the axes held
        assert home.first_s(joint) < 2.0 and home.rmse_deg(joint) < 1.0, joint
        assert home.flag(joint) == ""
        # without the store the angle comes once the hinge is found from the motion
        assert none.core.joints[joint].hinge.adopted is False  # type: ignore[union-attr]
        assert not none.fused[joint] or none.first_s(joint) >= home.first_s(joint)
    stored = decode(CalibState, (_store(visit, tmp_path) / "s01" / "knee_right.json").read_bytes())
    published = [c for c in home.calib if c.joint == "knee_right"]
    assert published and published[0].accel_offset_rad == stored.accel_offset_rad
    assert published[0].last_calibrated_ns == stored.last_calibrated_ns


@pytest.mark.parametrize("unit", ["thigh_right", "shank_right"])
def test_a_unit_restrapped_out_of_the_hinge_plane_is_caught(
    visit: Path, tmp_path: Path, unit: str
) -> None:
    """The unit turned 25° about its segment: the stored axes are 25° off in
    its frame. The check at 10 s refuses them (their gyro residual far above a
    fit's), the fit from the session replaces them, and the supervisor flags."""
    home = Run(_session(camera=False), _store(visit, tmp_path), (unit, _about(0, 25.0)))
    joints = [j for j in JOINTS if unit in (home.sim.session.joints[j].proximal,
                                             home.sim.session.joints[j].distal)]  # fmt: skip
    for joint in joints:
        h = home.core.joints[joint].hinge
        assert h is not None and h.check is not None
        assert h.check[0] > 10 * h.check[1] and "does not fit" in h.refused
        assert "does not fit this session's motion" in home.flag(joint)
        assert home.rmse_deg(joint, after_s=11.0) < 1.0, joint
    flagged = [c for c in home.calib if c.joint == joints[0] and c.recalibration_needed]
    assert flagged and "re-strapped" in flagged[-1].reason


def test_a_unit_turned_about_the_hinge_axis_is_caught_at_once(visit: Path, tmp_path: Path) -> None:
    """The thigh's unit turned 8° about the knee's axis: the stored axes fit,
    the stored zero and e_θ do not. At the first samples the rest pose reads
    8° off the stored calibration's: the session's own zero, e_θ from the
    rest pose, and the flag."""
    home = Run(_session(camera=False), _store(visit, tmp_path), ("thigh_right", _about(1, 8.0)))
    h = home.core.joints["knee_right"].hinge
    assert h is not None and h.adopted and not h.zero_kept
    assert "rest pose" in home.flag("knee_right")
    assert home.first_s("knee_right") < 2.0 and home.rmse_deg("knee_right") < 1.0
    ankle = home.core.joints["ankle_right"].hinge
    assert ankle is not None and ankle.zero_kept and home.flag("ankle_right") == ""


def test_a_calibration_file_from_before_the_hinge_is_still_read(
    visit: Path, tmp_path: Path
) -> None:
    """A store file without ``hinge`` (an older jointflow's): its b_ω is taken,
    the hinge found from the data as before, no flag."""
    store = _store(visit, tmp_path)
    for joint in JOINTS:
        p = store / "s01" / f"{joint}.json"
        old = msgspec.json.decode(p.read_bytes())
        del old["hinge"]
        p.write_bytes(msgspec.json.encode(old))
        c = decode(CalibState, p.read_bytes())
        assert isinstance(c.hinge, msgspec.UnsetType)
        assert b'"hinge"' not in encode(c)  # written as before, too
    home = Run(_session(camera=False), store)
    for joint in JOINTS:
        h = home.core.joints[joint].hinge
        assert h is not None and not h.adopted and h.fits >= 1
        j = home.core.joints[joint]
        assert j.filt.ready and home.flag(joint) == ""
    stored = decode(CalibState, (store / "s01" / "knee_right.json").read_bytes())
    first = next(c for c in home.calib if c.joint == "knee_right")
    assert first.gyro_bias_rad_s != 0.0 and first.last_calibrated_ns == stored.last_calibrated_ns


def test_a_hinge_is_all_or_nothing_in_a_calibration() -> None:
    base = {"t_ns": 1, "subject": "s", "joint": "knee_right", "mode": "inertial",
            "gyro_bias_rad_s": 0.0, "gyro_bias_var": 0.0, "accel_offset_rad": 0.0,
            "accel_offset_var": 0.0}  # fmt: skip
    with pytest.raises(msgspec.ValidationError, match="hinge"):
        decode(CalibState, msgspec.json.encode({**base, "hinge": {"hinge_proximal": [1, 0, 0]}}))
    whole = {k: [0.0, 0.0, 1.0] for k in HingeMounting.__struct_fields__}
    bad = msgspec.json.encode({**base, "hinge": whole}).replace(b"1.0]", b"1e999]", 1)
    with pytest.raises(msgspec.ValidationError, match="hinge"):
        decode(CalibState, bad)
    c = decode(CalibState, msgspec.json.encode({**base, "hinge": whole}))
    assert decode(CalibState, encode(c)) == c
