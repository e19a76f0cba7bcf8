"""The golden recording (tests/golden/README.md): ``process`` over it gives its
committed output again, every message on every topic, numbers to 1e-9 (rad for
the angles)."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgspec

from apps.process import process_file
from pipeline.mcap_io import iter_messages

GOLDEN = Path(__file__).resolve().parent / "golden"
TOL = 1e-9


def _by_topic(path: Path) -> dict[str, list[tuple[int, Any]]]:
    out: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    for m in iter_messages(path):
        out[m.topic].append((m.log_ns, msgspec.json.decode(m.data)))
    return out


def _differences(want: Any, got: Any, where: str) -> list[str]:
    """Where ``got`` is not ``want``: numbers beyond TOL, anything else unequal."""
    if isinstance(want, dict) and isinstance(got, dict):
        if want.keys() != got.keys():
            return [f"{where}: fields {sorted(want)} != {sorted(got)}"]
        return [d for k in want for d in _differences(want[k], got[k], f"{where}.{k}")]
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return [f"{where}: {len(want)} values != {len(got)}"]
        return [d for i, (a, b) in enumerate(zip(want, got, strict=True))
                for d in _differences(a, b, f"{where}[{i}]")]  # fmt: skip
    if type(want) is float or type(got) is float:
        if isinstance(got, int | float) and math.isclose(want, got, rel_tol=TOL, abs_tol=TOL):
            return []
        return [f"{where}: {want!r} != {got!r}"]
    return [] if want == got else [f"{where}: {want!r} != {got!r}"]


def test_process_reproduces_the_golden_output(tmp_path: Path) -> None:
    out = tmp_path / "output.mcap"
    stats = process_file(GOLDEN / "session.mcap", GOLDEN / "session.toml", out)
    want, got = _by_topic(GOLDEN / "output.mcap"), _by_topic(out)
    assert sorted(got) == sorted(want)
    assert stats.output_messages == sum(len(v) for v in want.values())
    diffs: list[str] = []
    for topic, msgs in want.items():
        if len(msgs) != len(got[topic]):
            diffs.append(f"{topic}: {len(msgs)} messages != {len(got[topic])}")
            continue
        for i, ((t_want, a), (t_got, b)) in enumerate(zip(msgs, got[topic], strict=True)):
            if t_want != t_got:
                diffs.append(f"{topic}[{i}]: log time {t_want} != {t_got}")
            diffs += _differences(a, b, f"{topic}[{i}]")
    assert not diffs, f"{len(diffs)} differences, the first: " + "; ".join(diffs[:8])


def test_the_golden_session_has_what_it_is_for() -> None:
    """Camera present then gone, every frame late, one frame refused by the
    innovation gate alone, both IMU paths (per sample and batches)."""
    topics = _by_topic(GOLDEN / "output.mcap")
    rejected = [
        m for key, msgs in topics.items() if key.endswith("/filter/knee_right")
        for _, m in msgs if m["source"] == "camera" and m["rejected"]
    ]  # fmt: skip
    assert len(rejected) == 1
    modes = [m["mode"] for _, m in topics["jf/golden/g01/calib/knee_right"]]
    assert "calibrating" in modes and modes[-1] == "inertial"
    assert any(k.endswith("/fused/batch") for k in topics) and any(
        k.endswith("/fused") for k in topics
    )
    frames = [(log, m) for k, v in _by_topic(GOLDEN / "session.mcap").items()
              if "/skeleton/" in k for log, m in v]  # fmt: skip
    assert frames and all(log - m["t_ns"] >= 50_000_000 for log, m in frames)
