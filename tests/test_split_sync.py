"""accel-angle and gyro-integrator pair a joint's samples as the estimation does.

A joint's distal sample meets its proximal unit's sample of the same time,
waiting for it when the bus brings the proximal late (docs/contract.md §1.3,
operators/pairing.py). The cores are stepped directly, as the adapter steps
them: each message at its arrival, ``tick`` every ``tick_period_s`` of that
clock, ``close`` at the end. The simulator's squat, with one unit's messages
40 ms (+ up to 20 ms) late or stopped; the composed estimation (paper) on
the same stream gives the reference where the bound is reached.
"""

from __future__ import annotations

import bisect
import random
from collections import defaultdict
from functools import cache
from typing import Any

import msgspec
import pytest

from drivers.sim import Simulation, simulate
from operators.accel_angle import AccelAngleCore
from operators.estimation import PROXIMAL_WAIT_NS, EstimationCore
from operators.gyro_integrator import GyroIntegratorCore
from operators.pairing import STOPPED_WAIT_NS
from pipeline.core import Core
from pipeline.messages import ImuBatch, ImuSample, JointAngle, JointAngleBatch

SECONDS = 12.0
Split = AccelAngleCore | GyroIntegratorCore
Event = tuple[int, Any]


@cache
def _sim() -> Simulation:
    return simulate("squat", 1, SECONDS, camera_until_s=SECONDS / 2)


@cache
def _stream(
    late_unit: str = "", late_ms: float = 0.0, batch_ms: float = 0.0, stop_s: float = 0.0
) -> tuple[Event, ...]:
    """The IMU messages as they arrive: ``late_unit``'s ``late_ms`` (+ up to
    half of it, jittered) late but its first (the session starts in step, so
    that every joint starts at the same sample), its own in order, none after
    ``stop_s`` (0: none stopped)."""
    sim = _sim()
    rng = random.Random(7)
    stop_ns = sim.start_ns + int(stop_s * 1e9) if stop_s else None
    events: list[tuple[int, int, Any]] = []
    last = -1
    for i, (arrival, _key, msg) in enumerate(sim.messages(batch_ms)):
        if not isinstance(msg, ImuSample | ImuBatch):
            continue
        if msg.unit == late_unit:
            if stop_ns is not None and msg.t_ns > stop_ns:
                continue
            if last >= 0:
                arrival += int((late_ms + rng.uniform(0, late_ms / 2)) * 1e6)
            arrival = last = max(arrival, last)
        events.append((arrival, i, msg))
    events.sort(key=lambda e: e[:2])
    return tuple((a, m) for a, _, m in events)


def _feed(core: Core, events: tuple[Event, ...] | list[Event]) -> dict[str, list[Any]]:
    """Each message at its arrival, the ticks of that clock between them, the
    end: the outputs by key, as JSON data."""
    out: list[tuple[str, Any]] = []
    period = int((core.tick_period_s or 0.0) * 1e9)
    next_tick = events[0][0] + period if period else None
    for arrival, msg in events:
        while next_tick is not None and arrival >= next_tick:
            out += core.tick(next_tick)
            next_tick += period
        out += core.step("", msg, arrival)
    out += core.close()
    by_key: dict[str, list[Any]] = defaultdict(list)
    for key, m in out:
        by_key[key].append(msgspec.to_builtins(m))
    return dict(by_key)


def _angles(outputs: dict[str, list[Any]], source: str) -> dict[str, list[tuple[int, float]]]:
    """Per joint, (t_ns, angle) of every sample, batch or not, in order."""
    got: dict[str, list[tuple[int, float]]] = defaultdict(list)
    for key, msgs in outputs.items():
        if f"/{source}" not in key:
            continue
        for m in msgs:
            if "ts_ns" in m:
                b = msgspec.convert(m, JointAngleBatch)
                got[b.joint] += zip(b.ts_ns.tolist(), b.angle_rad.tolist(), strict=True)
            else:
                a = msgspec.convert(m, JointAngle)
                got[a.joint].append((a.t_ns, a.angle_rad))
    return dict(got)


def _split(kind: type[Split]) -> Split:
    return kind(kind.__name__, _sim().session)


def _early(events: tuple[Event, ...], distal: str, proximal: str) -> int:
    """How many of ``distal``'s samples arrive before ``proximal``'s sample of
    their time (the latest at or before it) has: those the cores wait for."""
    times = [m.t_ns for m in _sim().imu[proximal]]
    newest, early = -1, 0  # the proximal's newest sample time arrived
    for _, m in events:
        ts = m.ts_ns.tolist() if isinstance(m, ImuBatch) else [m.t_ns]
        if m.unit == proximal:
            newest = ts[-1]
        elif m.unit == distal:
            for t in ts:
                k = bisect.bisect_right(times, t)
                early += k > 0 and newest < times[k - 1]
    return early


@pytest.mark.parametrize(
    ("late_unit", "batch_ms"),
    [("thigh_right", 0.0), ("thigh_right", 10.0), ("shank_right", 0.0)],
)
@pytest.mark.parametrize("kind", [AccelAngleCore, GyroIntegratorCore])
def test_a_unit_40_ms_late_gives_the_split_its_angles_in_lockstep(
    kind: type[Split], late_unit: str, batch_ms: float
) -> None:
    """The thigh late (the knee's proximal), or the shank (the knee's distal,
    the ankle's proximal): every angle and variance as in lockstep, exactly,
    none held beyond the wait. Holding the proximal's latest (before) took a
    thigh 40-60 ms stale at up to 200 °/s."""
    lockstep, late = _stream(batch_ms=batch_ms), _stream(late_unit, 40.0, batch_ms)
    distal = {"thigh_right": "shank_right", "shank_right": "foot_right"}[late_unit]
    assert _early(late, distal, late_unit) > 100  # the wait is exercised
    want = _feed(_split(kind), lockstep)
    core = _split(kind)
    got = _feed(core, late)
    assert sorted(got) == sorted(want)
    for key in want:  # the same messages on each key (a batch its own; their order)
        assert got[key] == want[key], key
    source = "accel" if kind is AccelAngleCore else "gyro"
    n = {j: len(a) for j, a in _angles(got, source).items()}
    assert n["knee_right"] > 1000 and n["ankle_right"] > 1000
    assert core.rejected["proximal_late_held"] == 0


@pytest.mark.parametrize("kind", [AccelAngleCore, GyroIntegratorCore])
def test_a_proximal_that_stops_is_held_after_the_wait_as_the_estimation_holds_it(
    kind: type[Split],
) -> None:
    """The thigh's samples stop at 6 s (and come 40 ms late before): the knee
    goes on with its latest held once the shank is PROXIMAL_WAIT_NS ahead,
    counted as the composed estimation counts them, with its angles; every
    shank sample is answered (the last ones by ``close``)."""
    events = _stream("thigh_right", 40.0, stop_s=6.0)
    core = _split(kind)
    got = _feed(core, events)
    est = EstimationCore("estimation", _paper(), publish=("gyro", "accel"), persist=False)
    composed = _feed(est, events)
    source = "accel" if kind is AccelAngleCore else "gyro"
    angles, want = _angles(got, source), _angles(composed, source)
    assert angles == want
    shank = [m.t_ns for m in _sim().imu["shank_right"]]
    assert [t for t, _ in angles["knee_right"]] == shank
    thigh_last = max(m.t_ns for _, m in events if m.unit == "thigh_right")
    after = sum(1 for t in shank if t > thigh_last)  # held but the one before its next is due
    held = core.rejected["proximal_late_held"]
    assert after > 500 and after - 2 <= held <= after
    assert held == est.rejected["proximal_late_held"]


def test_what_waits_goes_on_the_receive_clock_and_a_snapshot_keeps_it() -> None:
    """No sample after the last ones (the hub gone): what waits for the thigh
    goes STOPPED_WAIT_NS after it came, by ``tick`` (a stall of a few hundred
    ms lets nothing go); a core restored from a
    snapshot taken while it waits gives what the uninterrupted one gives."""
    end_ns = _sim().start_ns + 2_000_000_000
    events = [
        (a, m)
        for a, m in _stream()
        if m.t_ns < end_ns and not (m.unit == "thigh_right" and m.t_ns > end_ns - 30_000_000)
    ]
    last = events[-1][0]
    for kind in (AccelAngleCore, GyroIntegratorCore):
        core = _split(kind)
        for arrival, msg in events:
            core.step("", msg, arrival)
        waiting = len(core._units["shank_right"].held)
        assert waiting > 0
        twin = _split(kind)
        twin.restore(core.snapshot())
        assert not core.tick(last + 3 * PROXIMAL_WAIT_NS)
        out = core.tick(last + STOPPED_WAIT_NS + 1)
        knee = [m for k, m in out if "/knee_right/" in k]
        assert len(knee) == waiting and core.rejected["proximal_late_held"] == waiting
        assert isinstance(knee[-1], JointAngle)
        assert knee[-1].t_ns == max(m.t_ns for _, m in events if m.unit == "shank_right")
        assert list(twin.tick(last + STOPPED_WAIT_NS + 1)) == out
        assert twin.rejected == core.rejected


def _paper() -> Any:
    s = _sim().session
    return msgspec.structs.replace(s, filter=msgspec.structs.replace(s.filter, method="paper"))
