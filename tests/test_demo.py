"""`jointflow demo`, the main job, end to end in a real subprocess."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from pipeline.mcap_io import iter_messages
from tests.support import REPO, stop_within, wait_for

#: issue 21: every process exits on SIGTERM in under 0.5 s; twice that on a
#: loaded 2-core machine (as tests/test_up_stop.py)
BOUND_S = 1.0


@pytest.mark.parametrize(
    "batch_ms, imu, fused", [(0, "imu/thigh_right", "angle/knee_right/fused"),
                             (10, "imu/thigh_right/batch", "angle/knee_right/fused/batch")]
)  # fmt: skip
def test_demo_runs_records_and_meets_its_accuracy(
    tmp_path: Path, batch_ms: int, imu: str, fused: str
) -> None:
    out, summary = tmp_path / "demo", tmp_path / "summary.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.cli",
            "demo",
            "--duration",
            "16",
            "--task",
            "squat",
            "--out",
            str(out),
            "--summary-json",
            str(summary),
            "--quiet",
            "--batch-ms",
            str(batch_ms),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=90,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    joints = json.loads(summary.read_text())["joints"]
    assert set(joints) == {"knee_right", "ankle_right"}
    for joint, s in joints.items():
        assert s["rmse_with_camera_deg"] <= 3.0, (joint, s)
        assert s["rmse_without_camera_deg"] <= 3.0, (joint, s)
    topics = {m.topic for m in iter_messages(out / "session.mcap")}
    for needed in (
        imu,
        "skeleton/kinect0",
        fused,
        "truth/knee_right",
        "calib/knee_right",
    ):
        assert any(t.endswith(needed) for t in topics), needed
    assert (out / "session.toml").is_file()


def test_demo_ends_on_sigterm_within_the_bound_with_its_summary(tmp_path: Path) -> None:
    """The demo read its whole recording back after the signal to compare the
    fused angles with the truth: 1.2-2.3 s after 10-20 s of a session here
    (2.26 s in this test), growing with the session. It now compares them as they come: its summary
    is every fused angle of the recording, against the truth recorded beside
    them (interpolated to the angles' times, so within a small tolerance)."""
    out, summary, log = tmp_path / "demo", tmp_path / "summary.json", tmp_path / "demo.log"
    argv = [sys.executable, "-m", "pipeline.cli", "demo", "--duration", "120", "--task", "squat"]
    with open(log, "wb") as f:  # not a terminal: a plain status line every 5 s
        demo = subprocess.Popen(
            [*argv, "--out", str(out), "--summary-json", str(summary)],
            cwd=REPO,
            stdout=f,
            stderr=subprocess.STDOUT,
        )
    try:

        def elapsed_s() -> float:  # the newest status line's "  15/120 s" with an angle in it
            lines = re.findall(r"^ *(\d+)/120 s .*knee_right", log.read_text(), re.M)
            return float(lines[-1]) if lines else 0.0

        assert wait_for(lambda: elapsed_s() >= 15, timeout=120), log.read_text()
    finally:
        code, took = stop_within(demo)
    print(f"demo (15 s into its session) ended {took:.3f} s after SIGTERM")
    assert code == 0, log.read_text()[-2000:]
    assert took < BOUND_S, (took, log.read_text()[-2000:])
    joints = json.loads(summary.read_text())["joints"]
    fused: dict[str, list[tuple[int, float]]] = {}
    truth: dict[str, list[tuple[int, float]]] = {}
    for m in iter_messages(out / "session.mcap"):
        kind, name = m.topic.split("/")[3:5]
        d = msgspec.json.decode(m.data)
        if m.topic.endswith("/fused"):
            fused.setdefault(name, []).append((d["t_ns"], d["angle_rad"]))
        elif kind == "truth":
            truth.setdefault(name, []).append((d["t_ns"], d["angle_rad"]))
    assert set(joints) == set(fused) == {"knee_right", "ankle_right"}
    for joint, s in joints.items():
        assert s["samples"] == len(fused[joint]) > 1000, (joint, s)  # >= 10 s of angles
        t, angle = np.array(fused[joint]).T
        tt, ta = np.array(truth[joint]).T
        inside = (t >= tt[0]) & (t <= tt[-1])
        err = np.degrees(angle[inside] - np.interp(t[inside], tt, ta))
        assert math.isclose(s["rmse_with_camera_deg"], math.sqrt(np.mean(err**2)), abs_tol=0.05)
        assert s["rmse_with_camera_deg"] <= 3.0, (joint, s)
        assert math.isnan(s["rmse_without_camera_deg"])  # the camera leaves at 60 s
