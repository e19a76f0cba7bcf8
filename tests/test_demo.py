"""`jointflow demo`, the main job, end to end in a real subprocess."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.mcap_io import iter_messages
from tests.support import REPO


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
