"""The operator adapter through isolated in-memory zenoh sessions."""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

import msgspec
import pytest
import zenoh

from pipeline import keys
from pipeline.adapter import Node, RestartPolicy
from pipeline.core import Core, Fatal, Input, Outputs, Presence, Query, Reply, Skip, SourceIO
from pipeline.messages import ImuSample, JointAngle, OperatorDiag, decode, encode
from tests.support import wait_for, wait_until

SITE, SUBJECT = "lab", "p01"
IMU = keys.imu(SITE, SUBJECT, "u1")
OUT = keys.angle(SITE, SUBJECT, "thigh_right_incl", "gyro")


def sample(seq: int, gz: float = 0.1) -> ImuSample:
    return ImuSample(
        t_ns=1_000_000 * (seq + 1),
        seq=seq,
        unit="u1",
        acc_m_s2=(0.0, 0.0, 9.81),
        gyr_rad_s=(0.0, 0.0, gz),
    )


class Echo(Core):
    """Publishes the gyro z of every sample as an angle; raises on demand."""

    def __init__(self, name: str = "echo", *, explode_at: int | None = None) -> None:
        super().__init__(name)
        self.seen: list[int] = []
        self.explode_at = explode_at

    def inputs(self) -> Sequence[Input]:
        return [Input(keys.imu(SITE, SUBJECT, "*"), ImuSample, monotonic=True)]

    def outputs(self) -> Sequence[str]:
        return [OUT]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if msg.seq == self.explode_at:
            self.explode_at = None
            raise RuntimeError("boom")
        if msg.gyr_rad_s[2] < 0:
            raise Skip("negative rate")
        self.seen.append(msg.seq)
        return [(OUT, JointAngle(msg.t_ns, "thigh_right_incl", "gyro", msg.gyr_rad_s[2]))]

    def snapshot(self) -> bytes:
        return msgspec.json.encode(self.seen)

    def restore(self, state: bytes) -> None:
        self.seen = msgspec.json.decode(state)


def collect(session: zenoh.Session, keyexpr: str) -> tuple[list[Any], Any]:
    got: list[Any] = []
    sub = session.declare_subscriber(keyexpr, lambda s: got.append(s.payload.to_bytes()))
    return got, sub


def last_diag(got: list[bytes]) -> OperatorDiag:
    return decode(OperatorDiag, got[-1])


def test_bad_payloads_are_counted_and_the_operator_goes_on(session: zenoh.Session) -> None:
    node = Node(session)
    core = Echo()
    host = node.add(core, site=SITE, subject=SUBJECT, diag_period_s=0.05)
    angles, sub_a = collect(session, OUT)
    diags, sub_d = collect(session, keys.diag(SITE, SUBJECT, "echo"))
    node.start()
    pub = session.declare_publisher(IMU)
    pub.put(encode(sample(0)))
    pub.put(b"{not json")  # malformed
    pub.put(b'{"t_ns": "soon", "seq": 1}')  # wrong type
    pub.put(encode(sample(1)).replace(b"[0.0,0.0,9.81]", b"[1e999,0.0,9.81]"))  # infinity
    pub.put(b'{"t_ns":9,"seq":1,"unit":"u1","acc_m_s2":[NaN,0,9.8],"gyr_rad_s":[0,0,0]}')
    pub.put(encode(sample(0)))  # time going backwards (duplicate)
    pub.put(encode(sample(2, gz=-1.0)))  # refused by the core itself
    pub.put(encode(sample(3)))
    assert wait_for(lambda: len(angles) == 2)
    assert wait_for(lambda: diags and last_diag(diags).received == 8)
    node.stop()
    assert core.seen == [0, 3]
    d = last_diag(diags)
    assert d.bad == {
        "malformed": 2,
        "invalid": 1,
        "non-finite": 1,
        "duplicate time": 1,
        "negative rate": 1,
    }
    assert d.published == 2
    assert host.bad["malformed"] == 2
    sub_a.undeclare()
    sub_d.undeclare()


def test_fifo_is_lossless_and_ordered(session: zenoh.Session) -> None:
    node = Node(session)
    core = Echo()
    node.add(core, site=SITE, subject=SUBJECT)
    node.start()
    pub = session.declare_publisher(
        IMU,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    n = 20_000
    for i in range(n):
        pub.put(encode(sample(i)))
    assert wait_for(lambda: len(core.seen) == n, timeout=20)
    node.stop()
    assert core.seen == list(range(n))


class Slow(Core):
    def __init__(self) -> None:
        super().__init__("slow")
        self.seen: list[int] = []

    def inputs(self) -> Sequence[Input]:
        return [Input(IMU, ImuSample, queue="latest")]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        time.sleep(0.01)  # on purpose: a slow step is what the "latest" queue is for
        self.seen.append(msg.seq)
        return ()


def test_latest_queue_keeps_the_newest(session: zenoh.Session) -> None:
    node = Node(session)
    core = Slow()
    host = node.add(core, site=SITE, subject=SUBJECT)
    node.start()
    pub = session.declare_publisher(IMU)
    for i in range(300):
        pub.put(encode(sample(i)))
    assert wait_for(lambda: core.seen and core.seen[-1] == 299)
    node.stop()
    assert len(core.seen) < 300
    assert core.seen == sorted(core.seen)
    assert host.dropped["superseded (newest-wins)"] == 300 - len(core.seen)


def test_a_crashing_core_restarts_from_its_checkpoint(session: zenoh.Session) -> None:
    node = Node(session)
    first = Echo(explode_at=5)
    host = node.add(
        first,
        site=SITE,
        subject=SUBJECT,
        factory=lambda: Echo(),
        restart=RestartPolicy(checkpoint_period_s=0.0),
    )
    node.start()
    pub = session.declare_publisher(IMU)
    for i in range(10):  # one at a time: each step is checkpointed before the next
        pub.put(encode(sample(i)))
        wait_until(
            lambda i=i: host.crashes == 1 if i == 5 else host.core.seen[-1:] == [i],  # type: ignore[misc]
            5,
            f"sample {i} stepped",
        )
    assert wait_for(lambda: isinstance(host.core, Echo) and host.core.seen[-1:] == [9])
    node.stop()
    assert host.crashes == 1
    assert host.core is not first
    # resumed from the checkpoint: nothing before the crash was forgotten
    assert host.core.seen == [0, 1, 2, 3, 4, 6, 7, 8, 9]


class Watch(Core):
    def __init__(self) -> None:
        super().__init__("watch")
        self.events: list[bool] = []

    def inputs(self) -> Sequence[Input]:
        return [Input(keys.alive(SITE, SUBJECT, "*"), kind="liveliness")]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        assert isinstance(msg, Presence)
        if key.endswith("/camera"):
            self.events.append(msg.alive)
        return ()


class Ticker(Core):
    """A source: publishes until stopped."""

    def outputs(self) -> Sequence[str]:
        return [IMU]

    def run(self, io: SourceIO) -> None:
        seq = 0
        while not io.stopped:
            io.publish(IMU, sample(seq))
            seq += 1
            io.stop.wait(0.001)


def test_liveliness_and_sources(session: zenoh.Session) -> None:
    node = Node(session)
    watch = Watch()
    echo = Echo()
    node.add(watch, site=SITE, subject=SUBJECT)
    node.add(echo, site=SITE, subject=SUBJECT)
    camera = node.add(Ticker("camera"), site=SITE, subject=SUBJECT)
    node.start()
    assert wait_for(lambda: watch.events == [True] and len(echo.seen) > 10)
    camera.stop()
    assert wait_for(lambda: watch.events == [True, False])
    node.stop()


def test_stop_is_prompt_with_a_busy_source(session: zenoh.Session) -> None:
    node = Node(session)
    node.add(Ticker("t"), site=SITE, subject=SUBJECT)
    echo = Echo()
    node.add(echo, site=SITE, subject=SUBJECT)
    node.start()
    wait_until(lambda: len(echo.seen) > 10, 5, "the ticker's samples at the echo")
    t0 = time.monotonic()
    node.stop()
    assert time.monotonic() - t0 < 1.0
    assert not any(t.name.startswith("op:") for t in threading.enumerate())


@pytest.mark.parametrize("bad", [b"", b"[]", b"null", b"\xff\xfe"])
def test_garbage_never_reaches_the_core(session: zenoh.Session, bad: bytes) -> None:
    node = Node(session)
    core = Echo()
    host = node.add(core, site=SITE, subject=SUBJECT)
    node.start()
    session.put(IMU, bad)
    session.put(IMU, encode(sample(0)))
    assert wait_for(lambda: core.seen == [0])
    node.stop()
    assert sum(host.bad.values()) == 1


class NoDevice(Core):
    def run(self, io: SourceIO) -> None:
        raise Fatal("no such camera")


def test_a_fatal_core_fails_once_without_restarts(session: zenoh.Session) -> None:
    node = Node(session)
    host = node.add(NoDevice("cam"), site=SITE, subject=SUBJECT, factory=lambda: NoDevice("cam"))
    node.start()
    assert wait_for(lambda: host.failed)
    node.stop()
    assert host.crashes == 0
    assert host.fatal == "no such camera"
    assert node.failed == [host]


def test_a_huge_payload_is_refused_without_decoding(session: zenoh.Session) -> None:
    node = Node(session)
    core = Echo()
    host = node.add(core, site=SITE, subject=SUBJECT)
    node.start()
    session.put(IMU, b"[" + b"0," * 5_000_000 + b"0]")  # 10 MB
    session.put(IMU, encode(sample(0)))
    assert wait_for(lambda: core.seen == [0])
    node.stop()
    assert host.bad == {"too large": 1}


class Asker(Core):
    """Asks ``lab/ask/**`` at its first sample; keeps what comes back."""

    def __init__(self) -> None:
        super().__init__("asker")
        self.replies: list[Reply] = []

    def inputs(self) -> Sequence[Input]:
        return [Input(IMU, ImuSample)]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if isinstance(msg, Reply):
            self.replies.append(msg)
            return ()
        return [("lab/ask/**", Query(timeout_s=2.0))] if msg.seq == 0 else ()


def test_a_cores_query_gets_its_replies_and_its_end_among_the_samples(
    session: zenoh.Session,
) -> None:
    answers = session.declare_queryable("lab/ask/a", lambda q: q.reply("lab/ask/a", b"42"))
    node = Node(session)
    core = Asker()
    host = node.add(core, site=SITE, subject=SUBJECT)
    node.start()
    session.put(IMU, encode(sample(0)))
    assert wait_for(lambda: any(r.done for r in core.replies), timeout=5)
    session.put(IMU, encode(sample(1)))  # the core still steps after them
    assert wait_for(lambda: host.received == 4)  # 2 samples, a reply and the end
    node.stop()
    answers.undeclare()  # type: ignore[no-untyped-call]
    assert [(r.payload, r.done) for r in core.replies] == [(b"42", False), (b"", True)]
    assert not host.failed and host.crashes == 0
