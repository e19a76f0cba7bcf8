"""The golden recording (tests/golden/README.md): ``process`` over it gives its
committed output again, every message on every topic, numbers to 1e-9 (rad for
the angles)."""

from __future__ import annotations

from pathlib import Path

from apps.process import process_file
from tests.golden.compare import GOLDEN, by_topic, differences


def test_process_reproduces_the_golden_output(tmp_path: Path) -> None:
    out = tmp_path / "output.mcap"
    stats = process_file(GOLDEN / "session.mcap", GOLDEN / "session.toml", out)
    assert stats.output_messages == sum(len(v) for v in by_topic(GOLDEN / "output.mcap").values())
    diffs = differences(GOLDEN / "output.mcap", out)
    assert not diffs, f"{len(diffs)} differences, the first: " + "; ".join(diffs[:8])


def test_the_golden_session_has_what_it_is_for() -> None:
    """Camera present then gone, every frame late, one frame refused by the
    innovation gate alone, both IMU paths (per sample and batches)."""
    topics = by_topic(GOLDEN / "output.mcap")
    rejected = [
        m for key, msgs in topics.items() if key.endswith("/filter/knee_right")
        for _, m in msgs if m["source"] == "camera" and m["rejected"]
    ]  # fmt: skip
    assert len(rejected) == 1 and rejected[0]["nis"] > 12.0  # the session's gate_nis
    fused = [m for key, msgs in topics.items() if key.endswith("/filter/knee_right")
             for _, m in msgs if m["source"] == "camera" and not m["rejected"]]  # fmt: skip
    assert fused and max(m["nis"] for m in fused) <= 12.0
    modes = [m["mode"] for _, m in topics["jf/golden/g01/calib/knee_right"]]
    assert "calibrating" in modes and modes[-1] == "inertial"
    assert any(k.endswith("/fused/batch") for k in topics) and any(
        k.endswith("/fused") for k in topics
    )
    frames = [(log, m) for k, v in by_topic(GOLDEN / "session.mcap").items()
              if "/skeleton/" in k for log, m in v]  # fmt: skip
    assert frames and all(log - m["t_ns"] >= 50_000_000 for log, m in frames)
