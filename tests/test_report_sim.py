"""The report on sessions from the simulator (drivers.sim) run through the
estimation core (operators.estimation), as ``jointflow demo`` records them: the
true number of repetitions, and each repetition's range of motion within
max(2°, 1.5 × fused RMSE) of the truth."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import msgspec
import numpy as np
import pytest

from apps.report import analyse, build_report, load_session
from drivers.sim import Simulation, simulate
from pipeline.messages import JointAngleBatch
from tests.support.sim import DAY_NS, sim_records, write_session
from tests.support.squat import write_mcap

pytestmark = pytest.mark.slow  # sessions simulated and estimated


def true_repetitions(
    sim: Simulation, joint: str, within_ns: tuple[int, int] | None = None
) -> list[tuple[float, float]]:
    """Repetitions of the truth by a different rule than the report's: each
    crossing above half the excursion from rest and back below it; (min, max)
    in degrees from the previous repetition's end to the next one's start.
    ``within_ns``: only those that leave rest and come back inside it (the
    time an estimate covers)."""
    t = np.arange(sim.start_ns, sim.start_ns + int(sim.duration_s * 1e9), 5_000_000)
    x = np.degrees(sim.truth_at(joint, t))
    rest = float(np.median(x[: int(1.5 / 0.005)]))  # every task starts at rest, 2 s
    sign = 1.0 if x.max() - rest >= rest - x.min() else -1.0
    d = sign * (x - rest)
    above = d > d.max() / 2
    ups = list(np.flatnonzero(~above[:-1] & above[1:]))
    downs = list(np.flatnonzero(above[:-1] & ~above[1:]))
    pairs = [(u, next(dn for dn in downs if dn > u)) for u in ups if any(dn > u for dn in downs)]
    if within_ns is not None:
        at_rest = np.flatnonzero(d <= 0.1 * d.max())
        pairs = [
            (u, dn)
            for u, dn in pairs
            if at_rest[at_rest < u].size
            and at_rest[at_rest > dn].size
            and t[at_rest[at_rest < u][-1]] >= within_ns[0]
            and t[at_rest[at_rest > dn][0]] <= within_ns[1]
        ]
    reps = []
    for i, (_u, _dn) in enumerate(pairs):
        lo = pairs[i - 1][1] if i > 0 else 0
        hi = pairs[i + 1][0] if i + 1 < len(pairs) else len(d) - 1
        reps.append((float(x[lo : hi + 1].min()), float(x[lo : hi + 1].max())))
    return reps


@pytest.fixture(scope="module")
def squat(tmp_path_factory: pytest.TempPathFactory) -> tuple[Simulation, Path]:
    sim = simulate("squat", 3, 40.0, camera_until_s=20.0)
    path = tmp_path_factory.mktemp("sim") / "session.mcap"
    return sim, write_mcap(path, sim_records(sim))


def test_squat_repetitions_and_rom_match_the_simulation(
    squat: tuple[Simulation, Path], tmp_path: Path
) -> None:
    sim, path = squat
    report = build_report(path, tmp_path)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert set(summary["joints"]) == set(sim.session.joints)
    for joint in sim.session.joints:
        truth = true_repetitions(sim, joint)
        entry = summary["joints"][joint]
        assert len(truth) >= 5
        assert entry["repetitions"] == len(truth), joint
        tol = max(2.0, 1.5 * entry["truth"]["fused_rmse_deg"])
        for (lo, hi), (tlo, thi) in zip(entry["rom_deg"], truth, strict=True):
            assert abs(lo - tlo) <= tol and abs(hi - thi) <= tol, (joint, lo, hi, tlo, thi, tol)
    assert report.truth_failures() == []
    modes = summary["quality"]["modes_s"][sim.session.joints.__iter__().__next__()]
    # camera until 20 s; with ``[filter] method = "vqf"`` a hinge's estimate starts at
    # its first samples, at VQF's first rest (1.5 s): "unknown" before
    assert modes["calibrating"] + modes["unknown"] == pytest.approx(20.0, abs=1.0)
    assert modes["unknown"] < 2.0
    assert summary["quality"]["cameras"]["kinect0"]["coverage_pct"] == pytest.approx(50, abs=3)


@pytest.mark.parametrize("task", ["sit_to_stand", "shoulder_abduction"])
def test_other_tasks_count_their_repetitions(task: str, tmp_path: Path) -> None:
    sim = simulate(task, 5, 24.0, camera_until_s=12.0)  # type: ignore[arg-type]
    path = write_mcap(tmp_path / "s.mcap", sim_records(sim))
    report = build_report(path, tmp_path / "out")
    for joint in sim.session.joints:
        got = report.summary["joints"][joint]["repetitions"]
        if joint.startswith("ankle"):
            # measured in the knee's repetitions: as many as the exercise has
            assert got == report.summary["joints"][joint.replace("ankle", "knee")]["repetitions"]
            continue
        # what the estimate covers, less what it took to settle (vqf's hinges: none)
        fused = report.analysis.session.angles[joint]["fused"].t_ns
        left_out_ns = round(report.analysis.joints[joint].left_out_s * 1e9)
        covered = (int(fused[0]) + left_out_ns, int(fused[-1]))
        assert got == len(true_repetitions(sim, joint, covered)), joint


@pytest.mark.parametrize("method", ["vqf", "paper"])
def test_the_first_squat_is_counted(method: str, tmp_path: Path) -> None:
    """The simulator's squat leaves rest 2 s in. With vqf a knee's and an
    ankle's estimate starts at VQF's first rest (about 1.5 s), its filter
    initialised from the hinge at the rest pose (θ = θ_a + e_θ) and replayed
    from there: nothing to settle, yet the report left out its first second,
    and the first squat with it (seed 1: one squat of two). With paper the
    filter starts at the first sample from ``rest_deg`` and converges: its
    first second is still left out."""
    sim = simulate("squat", 1, 12.0)  # the camera the whole session
    s = sim.session
    s = msgspec.structs.replace(s, filter=msgspec.structs.replace(s.filter, method=method))
    sim = dataclasses.replace(sim, session=s)
    report = build_report(write_mcap(tmp_path / "s.mcap", sim_records(sim)), tmp_path / "r")
    left_out_ns = {"vqf": 0, "paper": 1_000_000_000}[method]
    for joint in sim.session.joints:
        fused = report.analysis.session.angles[joint]["fused"].t_ns
        first = int(fused[0])
        assert (first - sim.start_ns) / 1e9 < {"vqf": 1.8, "paper": 0.1}[method]
        r = report.analysis.joints[joint]
        assert int(r.curve.t_ns[0]) - first == pytest.approx(left_out_ns, abs=10_000_000)
        truth = true_repetitions(sim, joint, (first + left_out_ns, int(fused[-1])))
        entry = report.summary["joints"][joint]
        assert len(truth) == entry["repetitions"] == 2, joint
        tol = max(2.0, 1.5 * entry["truth"]["fused_rmse_deg"])
        for (lo, hi), (tlo, thi) in zip(entry["rom_deg"], truth, strict=True):
            assert abs(lo - tlo) <= tol and abs(hi - thi) <= tol, (joint, lo, hi, tlo, thi, tol)
    assert report.summary["exercise"]["sides"]["right"]["partial"]["start"] == 0
    said = {
        "vqf": "it starts settled: all of it is used for the repetitions",
        "paper": "its first 1 s, while the estimate settles, are not used for the repetitions",
    }
    assert said[method] in report.html_path.read_text()
    assert report.truth_failures() == []


def test_a_stored_hinge_starts_settled_unless_refused(tmp_path: Path) -> None:
    """A later session adopting a visit's stored calibration (its hinge, its
    e_θ) starts settled as a hinge found from data does; one whose stored
    calibration is refused (another seed's units: they sit otherwise) learns
    e_θ again, from one camera frame, and is left its first second."""
    visit_ns = 1_800_000_000_000_000_000
    home = {"start_ns": visit_ns + 11 * DAY_NS, "site": "home", "subject": "s1", "camera": True}
    for visit_seed, seed, refused in ((0, 2, False), (1, 3, True)):
        visit = tmp_path / f"visit{visit_seed}.mcap"
        cal = write_session(visit, start_ns=visit_ns, site="clinic", subject="s1", seed=visit_seed,
                            camera=True, duration_s=14.0)  # fmt: skip
        path = tmp_path / f"home{seed}.mcap"
        write_session(path, seed=seed, calibration=cal, duration_s=8.0, **home)  # type: ignore[arg-type]
        a = analyse(load_session(path))
        assert set(a.joints) == {"knee_right", "ankle_right"}
        for joint, r in a.joints.items():
            calib = a.session.calib[joint]
            assert calib.hinge.all() and calib.recalibration_needed.any() == refused, joint
            assert r.left_out_s == pytest.approx(1.0 if refused else 0.0, abs=0.02), joint


def test_a_squat_before_the_measured_angle_is_said(tmp_path: Path) -> None:
    """A hinge's estimate starts at VQF's first rest: a subject who squats
    before it has a squat the measured angle never sees. The camera saw it:
    not counted, and said. The simulator's session with its knee's and
    ankle's estimates (not the camera's angles) cut until between its first
    two squats."""
    sim = simulate("squat", 1, 12.0)
    t = np.arange(sim.start_ns, sim.start_ns + 12_000_000_000, 10_000_000)
    x = np.degrees(sim.truth_at("knee_right", t))
    edges = np.flatnonzero(np.diff((x > x.max() / 2).astype(np.int8)))
    assert len(edges) >= 3  # the first squat's rise and fall, the second's rise
    cut_ns = int(t[edges[1]] + t[edges[2]]) // 2

    def kept(key: str, msg: object) -> bool:
        if "/angle/" not in key or "/camera" in key:
            return True
        t_ns = msg.ts_ns[0] if isinstance(msg, JointAngleBatch) else msg.t_ns  # type: ignore[attr-defined]
        return int(t_ns) >= cut_ns

    records = [r for r in sim_records(sim) if kept(r[1], r[2])]
    report = build_report(write_mcap(tmp_path / "s.mcap", records), tmp_path / "r")
    side = report.summary["exercise"]["sides"]["right"]
    assert side["seen_before"] == 1 and side["partial"]["start"] == 0
    assert side["repetitions"] == report.summary["joints"]["knee_right"]["truth"]["repetitions"]
    assert (
        side["repetitions"] == len(true_repetitions(sim, "knee_right", (cut_ns, int(t[-1])))) >= 1
    )
    page = report.html_path.read_text()
    assert "1 repetition not counted: before the measured angle began, seen by the camera" in page
