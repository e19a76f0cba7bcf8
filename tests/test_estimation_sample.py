"""A sample is answered with its own row, also when its step grows the
filters' history (the bank is then made anew: operators/kalman.py Bank.resize)."""

from __future__ import annotations

import tempfile
from typing import Any

from apps.bench import peers, perf
from operators.estimation import EstimationCore
from pipeline import keys
from pipeline.messages import ImuSample, decoder, encode

PUBLISH = ("gyro", "accel", "fused", "diag", "calib")


def _answers(core: EstimationCore, samples: list[tuple[str, ImuSample]]) -> list[Any]:
    out = []
    for key, msg in samples:
        out += [(k, m if isinstance(m, bytes) else encode(m)) for k, m in core.step(key, msg, 0)]
    return out


def test_a_sample_whose_step_grows_the_history_is_answered_with_its_own_row() -> None:
    # 50 kHz: the 400 ms of history each filter keeps outgrow the bank's first room
    items = peers.samples(perf.UNITS3, 6000, rate_hz=50_000.0, t0_ns=1_700_000_000_000_000_000)
    dec = decoder(ImuSample).decode
    samples = [(keys.imu(perf.SITE, perf.SUBJECT, u), dec(b)) for u, b in items]

    def core() -> EstimationCore:
        return EstimationCore(
            "estimation", perf.session3(), store_dir=tempfile.mkdtemp(), persist=False,
            publish=PUBLISH, rate_hz=50_000.0,
        )  # fmt: skip

    growing = core()
    cap = growing._bank.cap
    roomy = core()
    roomy._bank.resize(cap=1 << 15)  # room for all of it from the start: it never grows
    got, want = _answers(growing, samples), _answers(roomy, samples)
    assert growing._bank.cap > cap  # it did grow, within some sample's step
    assert len(got) == len(want) > 0
    assert [i for i, (a, b) in enumerate(zip(got, want, strict=True)) if a != b] == []
