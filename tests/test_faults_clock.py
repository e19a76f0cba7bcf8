"""Clock skew and clock steps (issue 8, item 1).

The clock operator (operators/clock.py) measures each peer's offset by
publish/subscribe ping-pong, flags more than 5 ms, and detects a ±1 s step.
A real step of a machine's clock needs a time namespace or faketime; here the
machine's clock is simulated by offsetting the clock function injected into
its cores (the clock operator's and the publishing source's), which is what a
step looks like to the rest of the deployment. Samples published across a
backward step are dropped and counted by the adapter's ``monotonic`` inputs
("time went backwards"), never reordered silently.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

import msgspec
import pytest
import zenoh

from operators.clock import (
    ClockCore,
    ClockOffset,
    ClockParams,
    ClockPing,
    ClockReply,
    ClockStep,
    make,
    ntp,
    skewed_clock,
)
from operators.estimation import EstimationCore
from pipeline import keys
from pipeline.adapter import Node
from pipeline.core import Context, Core, Outputs, SourceIO
from pipeline.messages import ImuSample, JointAngle, OperatorDiag, decode
from tests.support import wait_for
from tests.support.faults import JOINT, one_leg_session, swing_sample

SITE, SUBJECT = "lab", "p01"
MS = 1_000_000


class FakeClock:
    """A settable clock (ns) for driving cores without a bus."""

    def __init__(self, t: int = 1_000_000_000_000) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


def exchange(
    a: ClockCore, b: ClockCore, clocks: tuple[FakeClock, FakeClock], *, delay: int
) -> Outputs:
    """One ping of ``a`` answered by ``b``, ``delay`` ns each way (a's clock drives)."""
    ca, cb = clocks
    [(_, ping)] = [o for o in a.tick(0) if isinstance(o[1], ClockPing)]
    ca.t += delay
    cb.t += delay
    [(_, reply)] = list(b.step("k", ping, 0))
    ca.t += delay
    cb.t += delay
    return list(a.step("k", reply, 0))


def pair(offset_ns: int, **kw: Any) -> tuple[ClockCore, ClockCore, FakeClock, FakeClock]:
    ca, cb = FakeClock(), FakeClock()
    cb.t = ca.t + offset_ns
    mono = FakeClock(0)  # a's monotonic clock does not move: neither does a's wall clock step
    p = ClockParams(**kw)
    a = ClockCore(
        "clock-a", p, site=SITE, subject=SUBJECT, clock=ca, monotonic=lambda: ca.t - mono.t
    )
    b = ClockCore("clock-b", p, site=SITE, subject=SUBJECT, clock=cb)
    return a, b, ca, cb


def test_ntp_offset_and_round_trip() -> None:
    # peer 7 ms ahead, 1 ms each way, 0.2 ms in the peer
    t1 = 0
    t2 = t1 + 1 * MS + 7 * MS
    t3 = t2 + MS // 5
    t4 = t3 - 7 * MS + 1 * MS
    assert ntp(t1, t2, t3, t4) == (7 * MS, 2 * MS)


@pytest.mark.parametrize(("skew_ms", "flagged"), [(3, False), (7, True), (-12, True), (0, False)])
def test_skew_is_measured_and_flagged_above_5_ms(skew_ms: int, flagged: bool) -> None:
    a, b, ca, cb = pair(skew_ms * MS)
    for _ in range(4):
        out = exchange(a, b, (ca, cb), delay=300_000)
    offsets = [m for _, m in out if isinstance(m, ClockOffset)]
    assert offsets and offsets[-1].peer == "clock-b"
    assert abs(a.offset_ns("clock-b") - skew_ms * MS) <= 1  # type: ignore[operator]
    assert a.skewed("clock-b") is flagged
    notes = a.notes()
    assert notes["clock-b.offset_ms"] == f"{skew_ms:.3f}"
    assert notes["clock-b.status"] == ("skew > 5 ms" if flagged else "ok")


def test_the_fastest_exchange_wins_over_an_asymmetric_slow_one() -> None:
    a, b, ca, cb = pair(2 * MS)
    exchange(a, b, (ca, cb), delay=200_000)
    # a slow, asymmetric exchange: 40 ms out, 0.2 ms back -> raw offset off by ~20 ms
    [(_, ping)] = [o for o in a.tick(0) if isinstance(o[1], ClockPing)]
    ca.t += 40 * MS
    cb.t += 40 * MS
    [(_, reply)] = list(b.step("k", ping, 0))
    ca.t += 200_000
    cb.t += 200_000
    out = list(a.step("k", reply, 0))
    [off] = [m for _, m in out if isinstance(m, ClockOffset)]
    assert abs(off.raw_offset_ns - 2 * MS) > 15 * MS
    assert abs(off.offset_ns - 2 * MS) <= 1
    assert not off.skewed


@pytest.mark.parametrize("step_s", [1, -1])
def test_a_peer_clock_step_of_one_second_is_detected_and_reported(step_s: int) -> None:
    a, b, ca, cb = pair(1 * MS)
    for _ in range(5):
        exchange(a, b, (ca, cb), delay=250_000)
    cb.t += step_s * 1_000_000_000  # b's clock is stepped
    first = exchange(a, b, (ca, cb), delay=250_000)
    assert not [m for _, m in first if isinstance(m, ClockStep)]  # one sample: not yet
    second = exchange(a, b, (ca, cb), delay=250_000)
    [step] = [m for _, m in second if isinstance(m, ClockStep)]
    assert step.peer == "clock-b"
    assert abs(step.step_ns - step_s * 1_000_000_000) <= 1
    assert abs(a.offset_ns("clock-b") - (step_s * 1000 + 1) * MS) <= 1  # type: ignore[operator]
    notes = a.notes()
    assert notes["steps"] == "1" and notes["clock-b.steps"] == "1"
    assert notes["last_step"] == f"clock-b {step_s * 1000:+.1f} ms"


def test_one_odd_sample_is_not_a_step() -> None:
    a, b, ca, cb = pair(0)
    for _ in range(3):
        exchange(a, b, (ca, cb), delay=250_000)
    cb.t += 1_000_000_000
    exchange(a, b, (ca, cb), delay=250_000)
    cb.t -= 1_000_000_000  # back again (a glitch)
    for _ in range(3):
        out = exchange(a, b, (ca, cb), delay=250_000)
        assert not [m for _, m in out if isinstance(m, ClockStep)]
    assert a.steps == 0 and abs(a.offset_ns("clock-b") or 0) <= 1


def test_a_step_of_our_own_clock_is_seen_against_the_monotonic_clock() -> None:
    wall, mono = FakeClock(), FakeClock(5)
    core = ClockCore(
        "clock-a", ClockParams(), site=SITE, subject=SUBJECT, clock=wall, monotonic=mono
    )
    core.tick(0)
    wall.t += 1_000 * MS
    mono.t += 1_000 * MS
    assert not [m for _, m in core.tick(0) if isinstance(m, ClockStep)]
    wall.t -= 1_000 * MS  # the wall clock steps back; monotonic time goes on
    mono.t += 1_000 * MS
    [step] = [m for _, m in core.tick(0) if isinstance(m, ClockStep)]
    assert step.peer == "" and abs(step.step_ns + 2_000 * MS) <= 1
    assert core.notes()["local_steps"] == "1"


def test_replies_to_someone_else_or_forged_are_ignored() -> None:
    a, _, ca, cb = pair(0)
    [ping] = [m for _, m in a.tick(0) if isinstance(m, ClockPing)]
    forged = ClockReply(cb.t, "clock-a", "clock-b", ping.seq, ping.t_ns + 1, cb.t, cb.t)
    assert list(a.step("k", forged, 0)) == []
    assert a.rejected["clock reply: not to one of our pings"] == 1
    own = ClockPing(ca.t, "clock-a", 99)
    assert list(a.step("k", own, 0)) == []  # its own ping is not answered


def test_resume_equals_uninterrupted() -> None:
    a, b, ca, cb = pair(6 * MS)
    for _ in range(3):
        exchange(a, b, (ca, cb), delay=100_000)
    a2 = ClockCore("clock-a", ClockParams(), site=SITE, subject=SUBJECT, clock=ca)
    a2.restore(a.snapshot())
    a2.sent = dict(a.sent)
    for core in (a, a2):
        saved = (ca.t, cb.t)
        exchange(core, b, (ca, cb), delay=100_000)
        ca.t, cb.t = saved
    assert a.notes() == a2.notes()


def test_params_are_checked_with_the_bad_value_in_the_message() -> None:
    ctx = Context(site=SITE, subject=SUBJECT)
    with pytest.raises(ValueError, match=r"step_ms = 1\.0"):
        make("clock", {"step_ms": 1.0}, ctx)
    with pytest.raises(ValueError, match="unknown field `colour`"):
        make("clock", {"colour": 1}, ctx)
    assert make("clock", {"period_s": 0.5}, ctx).tick_period_s == 0.5


# -- through the adapter, on one isolated session ---------------------------------


class Offset:
    """A machine's simulated clock offset (ns), changed by the test: a step."""

    def __init__(self, ns: int) -> None:
        self.ns = ns

    def __call__(self) -> int:
        return self.ns


class Publisher(Core):
    """An IMU source on the skewed machine: ``t_ns`` from that machine's clock."""

    def __init__(self, clock: Any, rate_hz: float = 200.0) -> None:
        super().__init__("imu")
        self.clock = clock
        self.key = keys.imu(SITE, SUBJECT, "u1")
        self.period = 1 / rate_hz
        self.sent: list[ImuSample] = []
        self.lock = threading.Lock()

    def outputs(self) -> Sequence[str]:
        return [self.key]

    def run(self, io: SourceIO) -> None:
        start = time.monotonic()
        seq = 0
        while not io.stopped:
            s = swing_sample(self.clock(), seq, "u1", time.monotonic() - start)
            with self.lock:
                io.publish(self.key, s)
                self.sent.append(s)
            seq += 1
            io.stop.wait(max(0.0, start + seq * self.period - time.monotonic()))


def test_skew_and_a_backward_step_through_the_bus(session: zenoh.Session) -> None:
    """Machine B runs 8 ms ahead (flagged), then its clock steps back 1 s: the
    step is detected and reported by both sides; B's samples stamped before
    the time they had already reached are dropped and counted by the
    estimation's monotonic input, exactly, and every other sample is fused."""
    offset = Offset(8 * MS)
    clock_b = skewed_clock(offset)
    p = ClockParams(period_s=0.05)
    node = Node(session)
    a = ClockCore("clock-a", p, site=SITE, subject=SUBJECT)
    b = ClockCore("clock-b", p, site=SITE, subject=SUBJECT, clock=clock_b)
    est = EstimationCore("estimation", one_leg_session(SITE, SUBJECT), persist=False)
    pub = Publisher(clock_b)
    hosts = {
        c.name: node.add(c, site=SITE, subject=SUBJECT, diag_period_s=0.1) for c in (a, b, est, pub)
    }
    steps: list[ClockStep] = []
    fused: list[JointAngle] = []
    diags: list[OperatorDiag] = []
    subs = [
        session.declare_subscriber(
            keys.diag(SITE, SUBJECT, "*", "clock", "step"),
            lambda s: steps.append(decode(ClockStep, s.payload.to_bytes())),
        ),
        session.declare_subscriber(
            keys.angle(SITE, SUBJECT, JOINT, "fused"),
            lambda s: fused.append(decode(JointAngle, s.payload.to_bytes())),
        ),
        session.declare_subscriber(
            keys.diag(SITE, SUBJECT, "clock-a"),
            lambda s: diags.append(decode(OperatorDiag, s.payload.to_bytes())),
        ),
    ]
    node.start()
    try:
        assert wait_for(lambda: a.peers.get("clock-b") and len(a.peers["clock-b"].samples) >= 5)
        assert wait_for(lambda: diags and "clock-b.status" in diags[-1].notes)
        notes = diags[-1].notes
        measured = float(notes["clock-b.offset_ms"])
        assert abs(measured - 8.0) < 1.0, notes
        assert notes["clock-b.status"] == "skew > 5 ms"
        assert abs(b.offset_ns("clock-a") + 8 * MS) < MS  # type: ignore[operator]
        time.sleep(0.3)  # on purpose: steady samples before the step

        with pub.lock:  # the step, between two samples
            before = len(pub.sent)
            last_t = pub.sent[-1].t_ns
            offset.ns -= 1_000_000_000
        assert wait_for(lambda: len(steps) >= 2, timeout=3)
        time.sleep(1.3)  # on purpose: B's time catches up with where it was, and goes on
        with pub.lock:
            sent = list(pub.sent)
    finally:
        node.stop()
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]

    by = {s.peer: s for s in steps}
    assert abs(by["clock-b"].step_ns + 1_000_000_000) < 2 * MS  # A sees B step back 1 s
    assert abs(by["clock-a"].step_ns - 1_000_000_000) < 2 * MS  # B sees A "step" ahead
    assert b.local_steps == 1 and a.local_steps == 0  # B's own clock is the one that stepped

    after = sent[before:]
    backwards = [s for s in after if s.t_ns < last_t]
    equal = [s for s in after if s.t_ns == last_t]
    good = sent[:before] + [s for s in after if s.t_ns > last_t]
    assert len(backwards) > 150  # ~1 s at 200 Hz
    bad = hosts["estimation"].bad
    assert bad["time went backwards"] == len(backwards)
    assert bad["duplicate time"] == len(equal)
    fused_t = [f.t_ns for f in fused]
    assert fused_t == sorted(fused_t)  # never reordered
    assert set(fused_t) >= {s.t_ns for s in good[1:-5]}  # every other sample fused
    print(
        f"skew measured {measured:.3f} ms (true 8 ms, flagged); step -1 s detected by both; "
        f"{len(backwards)} samples counted 'time went backwards', {len(good)} fused"
    )


def test_the_query_answers_this_machines_time(session: zenoh.Session) -> None:
    node = Node(session)
    core = ClockCore("clock", ClockParams(), site=SITE, subject=SUBJECT, clock=skewed_clock(5 * MS))
    node.add(core, site=SITE, subject=SUBJECT)
    node.start()
    try:
        replies = list(session.get(core.query_key, timeout=2.0))
        got = msgspec.json.decode(replies[0].ok.payload.to_bytes())  # type: ignore[union-attr]
        assert got["operator"] == "clock"
        assert abs(got["t_ns"] - time.time_ns() - 5 * MS) < 50 * MS
    finally:
        node.stop()
