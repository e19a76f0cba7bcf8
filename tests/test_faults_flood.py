"""Bounded work per input (issue 21, item 2), and a joint that stops says so.

Through real adapters on an isolated session: a flood on one unit's key is
shed by the rate check before it is decoded, counted per key and publisher,
and the other unit's fused angles all come, in time; a core that falls behind
drops what finds its queue full, counted, instead of growing without end; a
joint whose unit goes silent is reported stopped within a second, and no
longer once it comes back. The rate a key is held to is learned robustly (a
start-up burst, a pause, a starved pump) or configured.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from typing import Any

import zenoh

from operators.estimation import EstimationCore
from pipeline import keys
from pipeline import session as session_file
from pipeline.adapter import LEARN_NS, MIN_RATE_HZ, RATE_BURST_S, RATE_FACTOR, Node, _KeyRate
from pipeline.core import Core, Input, Outputs
from pipeline.messages import ImuSample, JointAngle, OperatorDiag, decode, encode
from tests.support import wait_for
from tests.support.faults import swing_sample

SITE, SUBJECT = "lab", "p01"
PERIOD_NS = 10_000_000  # 100 Hz


def two_units() -> session_file.Session:
    return session_file.loads(f"""
site = "{SITE}"
subject = "{SUBJECT}"

[units.u1]
segment = "thigh_right"

[units.u2]
segment = "thigh_left"

[joints.thigh_right_incl]
kind = "inclination"
distal = "u1"

[joints.thigh_left_incl]
kind = "inclination"
distal = "u2"
""")


class Units:
    """Two units at 100 Hz in real time, stamped on the wall clock."""

    def __init__(self, session: zenoh.Session) -> None:
        self.pubs = {
            u: session.declare_publisher(
                keys.imu(SITE, SUBJECT, u),
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for u in ("u1", "u2")
        }
        self.sent: dict[str, list[int]] = {"u1": [], "u2": []}
        self.paused: set[str] = set()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        seq, start = 0, time.monotonic()
        while not self.stop.is_set():
            t = time.time_ns()
            for u, pub in self.pubs.items():
                if u not in self.paused:
                    pub.put(encode(swing_sample(t, seq, u, seq * 0.01)))
                    self.sent[u].append(t)
            seq += 1
            self.stop.wait(max(0.0, start + seq * 0.01 - time.monotonic()))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        for pub in self.pubs.values():
            pub.undeclare()  # type: ignore[no-untyped-call]


def test_a_flood_on_one_key_is_shed_and_counted_and_the_other_unit_is_unharmed(
    session: zenoh.Session,
) -> None:
    node = Node(session)
    core = EstimationCore("estimation", two_units(), persist=False, rate_hz=100.0)
    host = node.add(core, site=SITE, subject=SUBJECT, diag_period_s=0.2)
    fused: list[tuple[JointAngle, int]] = []
    diags: list[OperatorDiag] = []
    subs = [
        session.declare_subscriber(
            keys.angle(SITE, SUBJECT, "*", "fused"),
            lambda s: fused.append((decode(JointAngle, s.payload.to_bytes()), time.time_ns())),
        ),
        session.declare_subscriber(
            keys.diag(SITE, SUBJECT, "estimation"),
            lambda s: diags.append(decode(OperatorDiag, s.payload.to_bytes())),
        ),
    ]
    node.start()
    units = Units(session)
    units.thread.start()
    flooder = session.declare_publisher(
        keys.imu(SITE, SUBJECT, "u2"),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    try:
        assert wait_for(lambda: len({a.joint for a, _ in fused}) == 2, timeout=10)
        n_flood = 20_000  # at 20 kHz for 1 s, in steps of 5 ms: 100 x 2 x 100 Hz
        t_flood = time.time_ns()
        start = time.monotonic()
        for k in range(n_flood):
            flooder.put(encode(swing_sample(time.time_ns(), 10**9 + k, "u2", 0.0)))
            if k % 100 == 99:
                # on purpose: the flood's rate, 20 kHz
                time.sleep(max(0.0, start + (k + 1) / 20_000 - time.monotonic()))
        t_end = time.time_ns()
        time.sleep(1.0)  # on purpose: the units go on for a second after the flood
        units.paused.add("u2")
        time.sleep(0.3)  # on purpose: u2 paused for a while
    finally:
        units.close()
        flooder.undeclare()  # type: ignore[no-untyped-call]
        assert wait_for(lambda: not host._fifo, timeout=10)
        node.stop()
        for s in subs:
            s.undeclare()  # type: ignore[no-untyped-call]
    key = keys.imu(SITE, SUBJECT, "u2")
    u2_total = n_flood + len(units.sent["u2"])
    [rate] = [r for rates in host._rates for k, r in rates.items() if k == key]
    assert rate.passed + rate.shed == u2_total
    assert host.dropped["over rate"] == rate.shed > n_flood * 0.9, host._shed_by  # u1: none
    assert host._shed_by[key] == {"unidentified": rate.shed}  # this publisher attaches no info
    assert f"shed/{key}" in diags[-1].notes
    # u1's every sample fused, none late: the flood went by it
    u1 = [(a.t_ns, recv) for a, recv in fused if a.joint == "thigh_right_incl"]
    assert {t for t, _ in u1} >= set(units.sent["u1"][1:])
    # (its age: in one process the flooding thread shares the GIL; the figure
    # that counts is bench flood's, across processes)
    during = [(recv - t) / 1e6 for t, recv in u1 if t_flood <= t <= t_end]
    assert during
    print(f"u1's fused angles during the flood: {len(during)}, age at most {max(during):.0f} ms")
    # u2 produces again after the flood
    assert any(a.t_ns > t_end for a, _ in fused if a.joint == "thigh_left_incl")


def test_a_joint_whose_unit_goes_silent_is_reported_stopped_within_a_second(
    session: zenoh.Session,
) -> None:
    node = Node(session)
    core = EstimationCore("estimation", two_units(), persist=False)
    node.add(core, site=SITE, subject=SUBJECT)  # the periodic diag: 1 s
    diags: list[tuple[OperatorDiag, int]] = []
    sub = session.declare_subscriber(
        keys.diag(SITE, SUBJECT, "estimation"),
        lambda s: diags.append((decode(OperatorDiag, s.payload.to_bytes()), time.time_ns())),
    )
    node.start()
    units = Units(session)
    units.thread.start()
    try:
        assert wait_for(lambda: core.joints["thigh_left_incl"].filt.ready, timeout=10)
        time.sleep(0.5)  # on purpose: both units run a while before the pause
        t_pause = time.time_ns()
        units.paused.add("u2")

        def stopped() -> list[int]:
            return [t for d, t in diags if "stopped/thigh_left_incl" in d.notes]

        assert wait_for(stopped, timeout=3)
        told_s = (stopped()[0] - t_pause) / 1e9
        assert told_s < 1.0, told_s
        last = next(d for d, _ in reversed(diags) if "stopped/thigh_left_incl" in d.notes)
        assert "stopped/thigh_right_incl" not in last.notes  # the other goes on
        assert "u2" in last.notes["stopped/thigh_left_incl"]
        t_back = time.time_ns()
        units.paused.clear()
        assert wait_for(
            lambda: any(t > t_back and "stopped/thigh_left_incl" not in d.notes for d, t in diags),
            timeout=3,
        )
    finally:
        units.close()
        node.stop()
        sub.undeclare()  # type: ignore[no-untyped-call]
    print(f"stopped told {told_s:.2f} s after the unit went silent")


class Slow(Core):
    def __init__(self) -> None:
        super().__init__("slow")
        self.n = 0

    def inputs(self) -> Sequence[Input]:
        return [Input(keys.imu(SITE, SUBJECT, "*"), ImuSample, max_queue=100)]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        time.sleep(0.001)  # on purpose: a core slower than its input
        self.n += 1
        return ()


def test_a_core_that_falls_behind_drops_what_finds_its_queue_full(
    session: zenoh.Session,
) -> None:
    node = Node(session)
    core = Slow()
    host = node.add(core, site=SITE, subject=SUBJECT)
    node.start()
    pub = session.declare_publisher(
        keys.imu(SITE, SUBJECT, "u1"),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    n = 3000
    for k in range(n):
        pub.put(encode(swing_sample(1_000_000 + k * PERIOD_NS, k, "u1", 0.0)))
    assert wait_for(lambda: core.n + host.dropped["queue full"] == n, timeout=20)
    node.stop()
    pub.undeclare()  # type: ignore[no-untyped-call]
    assert host.dropped["queue full"] > 0
    assert host.high_water <= 100


def feed(rate: _KeyRate, times_ns: list[int]) -> int:
    return sum(rate.take(t) for t in times_ns)


def test_the_learned_rate_holds_a_flood_and_passes_bursts_pauses_and_bunching() -> None:
    """A 110 Hz key: a start-up burst, a pause of a second, messages that came
    bunched (a starved pump) are learned as 110 Hz, not less and not much
    more; the limit is RATE_FACTOR times that; a flood after gets through at
    that limit."""
    hz = 110
    period = round(1e9 / hz)
    for shape in ("burst", "pause", "bunched"):
        ts = [k * period for k in range(round(LEARN_NS / period) + 50)]
        if shape == "burst":
            ts = [0] * 200 + [t + 1 for t in ts]
        elif shape == "pause":
            ts = [t if t < 1_000_000_000 else t + 1_000_000_000 for t in ts]
        else:  # arrivals in lumps of 0.4 s
            ts = [t - t % 400_000_000 for t in ts]
        rate = _KeyRate(ts[0], None)
        assert feed(rate, ts) == len(ts)  # nothing lost while learning
        assert not rate.learning
        assert RATE_FACTOR * hz * 0.8 <= rate.limit_hz <= RATE_FACTOR * hz * 2.2, (shape, rate)
        # a flood of 20 kHz for 3 s: about the limit passes, plus the burst allowance
        t0 = ts[-1] + period
        flood = [t0 + k * 50_000 for k in range(60_000)]
        passed = feed(rate, flood)
        assert passed <= rate.limit_hz * (3 + RATE_BURST_S) + 1
        assert rate.shed == len(flood) - passed
    quiet = _KeyRate(0, None)  # a key that hardly speaks is held to the floor
    feed(quiet, [k * 1_000_000_000 for k in range(6)])
    assert quiet.limit_hz == MIN_RATE_HZ
    configured = _KeyRate(0, 100.0)
    assert not configured.learning and math.isclose(configured.limit_hz, RATE_FACTOR * 100.0)


def test_a_key_that_starts_slowly_is_not_held_to_its_first_rate() -> None:
    """An estimation output comes at 20 Hz while the filter starts, then at
    134 Hz (one per sample): its limit rises with it and it loses at most
    what came in the first ADAPT_NS; a flood on it later does not raise it."""
    from pipeline.adapter import ADAPT_NS

    slow = [k * 50_000_000 for k in range(round(LEARN_NS / 50_000_000) + 2)]
    rate = _KeyRate(0, None)
    feed(rate, slow)
    assert rate.limit_hz == MIN_RATE_HZ
    period = round(1e9 / 134)
    t0 = slow[-1] + period
    fast = [t0 + k * period for k in range(134 * 10)]  # 10 s at 134 Hz
    feed(rate, fast)
    assert rate.limit_hz >= RATE_FACTOR * 134 * 0.9
    lost_in_first = rate.shed
    assert lost_in_first <= (134 - MIN_RATE_HZ) * ADAPT_NS * 1e-9 + 1
    limit = rate.limit_hz
    t1 = fast[-1] + period
    feed(rate, [t1 + k * 50_000 for k in range(60_000)])  # 3 s at 20 kHz
    assert rate.limit_hz == limit
