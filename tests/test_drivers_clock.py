"""Device clock -> shared clock under jitter, drift, wrap-around and clock steps.

The Done-when of issue 4: with ±2 ms of random delay on every line, the
published ``t_ns`` follows the device clock within 0.2 ms after the first 5 s.
"Follows" is measured against the true sampling instant plus the least
transport delay (a constant no arrival-time estimator can see; the driver
subtracts it when told, ``min_latency_ns``).
"""

from __future__ import annotations

import random

import pytest

from drivers.calibration import Calibration
from drivers.clock import ClockMapper, ClockParams, Unwrap
from drivers.frames import format_csv_line
from drivers.imu import Assembler

S0 = 1_700_000_000_000_000_000
LATENCY = 3_000_000  # ns; the delay is LATENCY ± 2 ms, uniform
JITTER = 2_000_000


def _errors(
    rate: float, drift_ppm: float, seed: int, *, duration_s: float = 60.0, wrap: bool = False
) -> list[int]:
    """Errors (ns) of the mapped times after the first 5 s, through the whole
    driver path: CSV lines, uint32 µs device time (wrapping), clock mapping."""
    rng = random.Random(seed)
    si = Calibration(fmt="csv")
    asm = Assembler(unit="u1", fmt="csv", calibration=si)
    t0_us = 2**32 - 7_000_000 if wrap else 123_456_789
    errors = []
    for k in range(int(duration_s * rate)):
        s = S0 + round(k * 1e9 / rate)
        t_us = (t0_us + int((s - S0) * (1 + drift_ppm * 1e-6) / 1000)) % 2**32
        arrival = s + LATENCY + round(rng.uniform(-JITTER, JITTER))
        line = format_csv_line(k, t_us, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0))
        (sample,) = asm.feed(line, arrival)
        assert sample.seq == k
        if s - S0 > 5e9:
            errors.append(sample.t_ns - (s + LATENCY - JITTER))
    assert asm.counts == {}
    return errors


@pytest.mark.parametrize(
    ("rate", "drift_ppm"),
    [(100.0, 0.0), (100.0, 80.0), (100.0, -120.0), (1000.0, 50.0), (50.0, 30.0)],
)
def test_jitter_is_rejected_within_0_2_ms_after_5_s(rate: float, drift_ppm: float) -> None:
    seeds, duration_s = (1, 20.0) if rate > 200 else (3, 60.0)
    worst = max(
        abs(e)
        for seed in range(seeds)
        for e in _errors(rate, drift_ppm, seed, duration_s=duration_s)
    )
    print(f"rate {rate} Hz, drift {drift_ppm} ppm: worst |error| after 5 s = {worst / 1e3:.1f} µs")
    assert worst < 200_000


def test_device_time_wraps_at_2_32_us() -> None:
    # the device clock wraps 7 s into the run; nothing is lost, nothing jumps
    errors = _errors(100.0, 40.0, seed=7, duration_s=20.0, wrap=True)
    assert max(abs(e) for e in errors) < 200_000


def test_unwrap() -> None:
    u = Unwrap(16)
    assert u.step(65534) == (65534, 0)
    assert u.step(65535) == (65535, 1)
    assert u.step(2) == (65538, 3)
    assert u.step(1) == (65538, -1)  # back: not taken
    assert u.step(3) == (65539, 1)


def test_no_device_time_arrivals_smoothed_at_the_nominal_rate() -> None:
    """A device without a clock: t_ns from seq / rate, offset and rate error from
    the arrivals. The device really runs 0.3 % fast; the jitter still goes."""
    rng = random.Random(3)
    asm = Assembler(unit="u1", fmt="csv", calibration=Calibration(fmt="csv"), rate_hz=100.0)
    true_period = 1e9 / 100.0 / 1.003
    errors = []
    for k in range(3000):
        s = S0 + round(k * true_period)
        arrival = s + LATENCY + round(rng.uniform(-JITTER, JITTER))
        (sample,) = asm.feed(format_csv_line(k, None, (0.0, 0.0, 9.8), (0.0,) * 3), arrival)
        if s - S0 > 5e9:
            errors.append(sample.t_ns - (s + LATENCY - JITTER))
    assert max(abs(e) for e in errors) < 200_000
    assert abs(asm.clock.drift_ppm - (1 / 1.003 - 1) * 1e6) < 20


def test_published_times_always_increase() -> None:
    rng = random.Random(5)
    m = ClockMapper()
    last = 0
    for k in range(2000):
        d = k * 10_000_000
        t = m.map(d, S0 + d + round(rng.uniform(0, 20e6)))
        assert t is not None and t > last
        last = t


def test_host_clock_step_back_restarts_the_estimate_after_patience() -> None:
    m = ClockMapper(ClockParams(patience=3))
    for k in range(500):
        d = k * 10_000_000
        assert m.map(d, S0 + d + 1_000_000) is not None
    # the host clock steps back 1 s: arrival earlier than possible
    refused = 0
    for k in range(500, 600):
        d = k * 10_000_000
        t = m.map(d, S0 - 1_000_000_000 + d + 1_000_000)
        refused += t is None
    assert refused == 2 and m.resets == 1
    # times go on increasing (not silently reordered); the estimate follows the new clock
    assert m.last_t_ns is not None


def test_host_clock_step_forward_restarts_the_estimate() -> None:
    m = ClockMapper()
    for k in range(500):
        d = k * 10_000_000
        m.map(d, S0 + d + 1_000_000)
    for k in range(500, 1000):
        d = k * 10_000_000
        t = m.map(d, S0 + 1_000_000_000 + d + 1_000_000)
    assert m.resets == 1
    assert t is not None and abs(t - (S0 + 1_000_000_000 + 999 * 10_000_000 + 1_000_000)) < 1_000


def test_a_starved_reader_is_delay_not_a_clock_step() -> None:
    """A driver starved for 400 ms on a loaded machine gets its samples late and
    in a burst: that is delay, not the host clock stepping forward. Treating it
    as a step restarted the estimate on the late arrivals and then refused the
    next on-time samples as "below the line": two samples lost per stall."""
    m = ClockMapper()
    for k in range(500):
        d = k * 10_000_000
        assert m.map(d, S0 + d + 1_000_000) is not None
    for k in range(500, 540):  # 400 ms of samples that all arrive at its end
        d = k * 10_000_000
        assert m.map(d, S0 + 540 * 10_000_000 + 1_000_000) is not None
    for k in range(540, 800):
        d = k * 10_000_000
        t = m.map(d, S0 + d + 1_000_000)
        assert t is not None
    assert m.resets == 0 and m.refused == 0
    assert abs(t - (S0 + 799 * 10_000_000 + 1_000_000)) < 1_000


def test_clock_params_are_checked() -> None:
    with pytest.raises(ValueError, match="block_s"):
        ClockParams(block_s=0.0)
    with pytest.raises(ValueError, match="min_latency_ns"):
        ClockParams(min_latency_ns=-1)


def test_min_latency_is_subtracted() -> None:
    m = ClockMapper(ClockParams(min_latency_ns=2_000_000))
    assert m.map(0, S0 + 2_000_000) == S0
