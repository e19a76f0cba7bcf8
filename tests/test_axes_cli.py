"""``jointflow axes``: the units' axes and the hinges found from a recording of
the simulator's walking (units strapped on at random, none of it in the
session), with a camera and without, checked against what the simulator did."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from apps import axes as axes_app
from apps.importers import load_recording
from drivers.sim import Simulation, simulate
from pipeline import session as session_mod
from pipeline.mcap_io import McapSink
from pipeline.messages import encode

pytestmark = pytest.mark.slow  # four hinges fitted twice: about a minute of CPU

Z = np.array([0.0, 0.0, 1.0])  # knee and ankle axis, segment frames (docs/simulator.md)
HINGES = {
    "knee_right": ("thigh_right", "shank_right"),
    "ankle_right": ("shank_right", "foot_right"),
    "knee_left": ("thigh_left", "shank_left"),
    "ankle_left": ("shank_left", "foot_left"),
}


def record(sim: Simulation, path: Path) -> Path:
    with McapSink(path) as sink:
        for arrival, key, msg in sim.messages(batch_ms=0):
            sink.write(key, encode(msg), arrival)
    return path


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b) / float(np.linalg.norm(a) * np.linalg.norm(b))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


@pytest.fixture(scope="module")
def walking(tmp_path_factory: pytest.TempPathFactory) -> tuple[Simulation, Path, Path]:
    """30 s of walking (a turn included), the camera there throughout."""
    sim = simulate("walk", 5, 30.0)
    d = tmp_path_factory.mktemp("axes")
    cfg = d / "session.toml"
    cfg.write_text(session_mod.dumps(sim.session))
    return sim, record(sim, d / "walk.mcap"), cfg


def check(sim: Simulation, s: session_mod.Session, *, tol_deg: float) -> None:
    """Every hinge axis within ``tol_deg`` of the simulator's, flexion signed
    as the truth's (docs/contract.md §1.3: the rate of θ = φ_p − φ_d for a
    knee), and each unit's rotation = its joint's axis."""
    for joint, (prox, dist) in HINGES.items():
        j = s.joints[joint]
        assert j.hinge_proximal is not None and j.hinge_distal is not None
        o_p = np.array(sim.units[prox].mounting)  # sensor -> segment
        o_d = np.array(sim.units[dist].mounting)
        # a rate about the segments' +z (to the subject's right) moves a distal end
        # anterior: dφ/dt = ω·z for every leg segment, so j = +z for the knee
        # (θ = φ_p − φ_d) and the ankle (θ = φ_d − φ_p − 90°) alike
        want_p, want_d = o_p.T @ Z, o_d.T @ Z
        got_p, got_d = np.array(j.hinge_proximal), np.array(j.hinge_distal)
        assert angle_deg(got_p, want_p) < tol_deg, joint
        assert angle_deg(got_d, want_d) < tol_deg, joint
        assert np.linalg.norm(j.centre_proximal_m) < 0.6  # type: ignore[arg-type]
    for unit in ("shank_right", "foot_left"):
        joint = "knee_right" if unit == "shank_right" else "ankle_left"
        rot = np.array(s.units[unit].rotation)
        assert angle_deg(rot, np.array(s.joints[joint].hinge_distal)) < 1e-3


def test_axes_with_a_camera_as_a_command(walking: tuple[Simulation, Path, Path]) -> None:
    sim, rec, cfg = walking
    out = rec.parent / "found.toml"
    plot = rec.parent / "fit.png"
    res = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "axes", str(rec), "--config", str(cfg),
         "-o", str(out), "--plot", str(plot)],
        capture_output=True, text=True, timeout=600, check=False,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "sign from the camera" in res.stdout  # the knees'
    assert "onto the camera's φ" in res.stdout
    assert plot.stat().st_size > 10_000
    found = session_mod.load(out)  # loads and checks
    check(sim, found, tol_deg=3.0)
    # the thigh's along axis is the segment's (+y of the thigh frame, proximal)
    o = np.array(sim.units["thigh_right"].mounting)
    along = np.array(found.units["thigh_right"].along)
    assert angle_deg(along, o.T @ np.array([0.0, 1.0, 0.0])) < 10.0


def test_axes_without_a_camera(walking: tuple[Simulation, Path, Path]) -> None:
    sim, rec, cfg = walking
    s = session_mod.load(cfg)
    found = axes_app.find(load_recording(rec), (np.zeros(0, dtype=np.int64), []), s)
    notes = "\n".join(line for lines in found.notes.values() for line in lines)
    assert "sign from the knee's range" in notes
    assert "sign from knee_left's axis in the shank" in notes
    out = axes_app.apply(s, found)
    check(sim, out, tol_deg=3.0)
    text = axes_app.toml_entries(out, found)
    assert session_mod.loads(f'site = "a"\nsubject = "b"\n{text}').joints.keys() == HINGES.keys()


def test_a_unit_that_is_not_in_the_recording_is_named(
    walking: tuple[Simulation, Path, Path], tmp_path: Path
) -> None:
    _, rec, cfg = walking
    text = (
        cfg.read_text()
        .replace("[units.foot_left]", "[units.foot_x]")
        .replace('distal = "foot_left"', 'distal = "foot_x"')
    )
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    res = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "axes", str(rec), "--config", str(bad)],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert res.returncode == 2
    assert "foot_x" in res.stderr
