"""A short smoke run of ``jointflow bench load`` (issue 8, item 3): the full
run (16 units x 1 kHz, minutes) is a benchmark, not in the default test run;
this proves the machinery — real ptys, IMU drivers, estimation and recorder in
processes of their own through a router on 127.0.0.1 — and its checks, with
2 units at 1 kHz for 3 s: 0 samples lost, every fused angle there, with the
drivers publishing batches (the default) and one message per sample."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from apps.bench import load

pytestmark = pytest.mark.slow  # 16 units in real time, twice


@pytest.mark.parametrize("batch_ms", [10.0, 0.0])
def test_load_smoke(tmp_path: Path, batch_ms: float) -> None:
    """Batches of 10 ms (the default) and one message per sample: counted in
    samples, the same checks."""
    args = argparse.Namespace(
        units=2,
        rate=1000.0,
        duration=3.0,
        driver_procs=1,
        publish="fused,calib",
        path="pty",
        out=str(tmp_path),
        batch_ms=batch_ms,
    )
    result = load.run(args)
    print(load.format_result(result))
    assert result["problems"] == [], load.format_result(result)
    assert result["samples_lost"] == 0
    assert result["samples_sent"] >= 2 * 1000 * 2.5
    for unit in result["per_unit"].values():
        assert unit["sent"] == unit["recorded"] == unit["fused"]
        if batch_ms > 0:  # about one message per 10 ms, far fewer than samples
            assert unit["messages"] < unit["sent"] / 5
