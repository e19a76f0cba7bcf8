"""A short smoke run of ``jointflow bench load`` (issue 8, item 3): the full
run (16 units x 1 kHz, minutes) is a benchmark, not in the default test run;
this proves the machinery — real ptys, IMU drivers, estimation and recorder in
processes of their own through a router on 127.0.0.1 — and its checks, with
2 units at 1 kHz for 3 s: 0 samples lost, every fused angle there."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.bench import load


def test_load_smoke(tmp_path: Path) -> None:
    args = argparse.Namespace(
        units=2,
        rate=1000.0,
        duration=3.0,
        driver_procs=1,
        publish="fused,calib",
        path="pty",
        out=str(tmp_path),
    )
    result = load.run(args)
    print(load.format_result(result))
    assert result["problems"] == [], load.format_result(result)
    assert result["samples_lost"] == 0
    assert result["samples_sent"] >= 2 * 1000 * 2.5
    for unit in result["per_unit"].values():
        assert unit["sent"] == unit["recorded"] == unit["fused"]
