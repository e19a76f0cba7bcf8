"""Smoke test of ``jointflow bench pipeline`` at tiny sizes: the pieces run and
the JSON has the keys issue 9 names. Not a measurement: no timed assertions."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pytest

from apps.bench import peers, perf

ISSUE_KEYS = {
    "latency_p50_ratio",
    "latency_p99_ratio",
    "throughput_samples_s",
    "throughput_ratio",
    "filter_step_ratio_closed_form",
    "filter_speedup_vs_filterpy",
    "process_ratio",
    "process_realtime_factor",
    "record_ratio",
    "record_lost",
}


def test_closed_form_matches_filterpy_in_lockstep() -> None:
    out = perf.bench_filter(perf.Sizes(filter_steps=300, repeats=1), lambda _: None)
    assert out["lockstep_verified"], out["lockstep_max_abs_diff"]
    assert out["lockstep_max_abs_diff"] < 1e-9
    for k in ("jointflow_step_us", "closed_form_step_us", "filterpy_step_us"):
        assert out[k] > 0


def test_synthetic_samples_are_deterministic_and_gravity_sized() -> None:
    a = peers.samples(["thigh_right", "shank_right"], 50, rate_hz=1000.0, t0_ns=1)
    b = peers.samples(["thigh_right", "shank_right"], 50, rate_hz=1000.0, t0_ns=1)
    assert a == b and len(a) == 100
    acc, _ = peers.synthetic("foot_right", 0, 1000.0)
    assert math.isclose(math.hypot(*acc), peers.G, rel_tol=0.01)


def test_sessions_check() -> None:
    from pipeline import session

    for s in (perf.session3(), perf.session16()):
        assert session.check(s) is s
    assert len(perf.session16().units) == 16


@pytest.mark.slow
def test_quick_run_writes_the_issue_keys(tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    args = argparse.Namespace(
        json=str(out), quick=True, only=["filter", "offline", "recording", "latency"]
    )
    assert perf.main(args) == 0
    report = json.loads(out.read_text())
    got = set(report) & ISSUE_KEYS
    assert got == ISSUE_KEYS - {"throughput_samples_s", "throughput_ratio"}
    assert report["record_lost"] == 0
    assert report["latency"]["relay"]["received"] > 0
    assert report["latency"]["estimation"]["received"] > 0
    for k in got:
        assert isinstance(report[k], int | float) and report[k] >= 0
