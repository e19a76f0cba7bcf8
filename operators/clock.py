"""clock: the skew of this machine's clock against its peers, measured continuously.

docs/contract.md §3 stamps every sample with the deployment's shared clock, so a
machine whose clock is off shifts its samples in time: 10 ms of skew is about
1° at 100 °/s. Each machine runs one clock operator; they measure one another
NTP-style by publish/subscribe ping-pong (a core makes no zenoh calls, so no
``get``): every ``period_s`` the operator publishes a ping carrying its time t1;
every other clock operator of the subject answers with (t1, t2, t3), its
receive and send times; on receipt at t4 the requester computes

    offset θ = ((t2 − t1) + (t3 − t4)) / 2      (peer clock − our clock)
    round trip δ = (t4 − t1) − (t3 − t2)

and keeps, per peer, the offset of the sample with the smallest round trip in
the last ``window`` samples (NTP's clock filter: a delayed sample is
asymmetric, the fastest one is the most trustworthy). An offset beyond
``flag_ms`` (default 5 ms) is flagged. A *step* of a clock (±1 s, an NTP step
or a hand-set clock) is detected twice over: a raw offset that jumps by more
than ``step_ms`` from the estimate, confirmed by ``step_confirm`` samples in a
row, is a step between us and that peer (reported as such, the window
restarting from the new offset); and a change of (wall clock − monotonic
clock) of more than ``step_ms`` between two ticks is a step of *this*
machine's own clock. Samples published across a backward step are not
reordered silently: the adapter's ``monotonic`` inputs drop and count them
("time went backwards", pipeline/adapter.py).

Keys (all under the operator's own ``diag/{name}/clock``, so that the access
control of a subject covers them):

- out ``jf/{site}/{subject}/diag/{name}/clock/ping`` — ClockPing (t1_ns);
- in ``jf/{site}/{subject}/diag/*/clock/ping`` — the others' pings (our own ignored);
- out ``jf/{site}/{subject}/diag/{name}/clock/reply/{origin}`` — ClockReply;
- in ``jf/{site}/{subject}/diag/*/clock/reply/{name}`` — replies to our pings;
- out ``jf/{site}/{subject}/diag/{name}/clock/peer/{peer}`` — ClockOffset per
  accepted reply (offset_ns, rtt_ns, skewed, step flags);
- out ``jf/{site}/{subject}/diag/{name}/clock/step`` — ClockStep on a detected step;
- query ``jf/{site}/{subject}/diag/{name}/clock`` — answers a ClockReading
  (this machine's time now), for tools that want a one-shot reading;
- notes of ``diag/{name}``: per peer ``{peer}.offset_ms``, ``{peer}.rtt_ms``,
  ``{peer}.status`` (``ok`` / ``skew > 5 ms``), ``{peer}.steps``; ``steps``
  and ``last_step`` overall, ``local_steps`` for steps of our own clock.

Simulating a clock step: a machine's clock cannot be stepped inside a test
without a time namespace or faketime, so the core takes its clock as an
injected function (``clock``, default ``time.time_ns``) and the tests offset it
(``skewed_clock``); ``simulate_offset_ms`` does the same from a dataflow file,
for demonstrations only. The adapter's own receive stamps stay on the real
clock; the core stamps t2, t3, t4 itself, with its clock, when it steps.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import msgspec

from pipeline import keys
from pipeline.core import Context, Core, Input, Output, Outputs

log = logging.getLogger(__name__)

Clock = Callable[[], int]


class ClockPing(msgspec.Struct, frozen=True):
    """A request for a peer's time: ``t1_ns`` our clock when sent."""

    t_ns: int  # = t1_ns (every jointflow message has t_ns)
    origin: str
    seq: int


class ClockReply(msgspec.Struct, frozen=True):
    """A peer's answer: t1 echoed, t2 its clock on receipt, t3 on reply."""

    t_ns: int  # = t3_ns
    origin: str
    responder: str
    seq: int
    t1_ns: int
    t2_ns: int
    t3_ns: int


class ClockOffset(msgspec.Struct, frozen=True):
    """One measurement of a peer: ``offset_ns`` is the filtered peer − local
    clock offset, ``raw_offset_ns`` this sample's, ``rtt_ns`` its round trip."""

    t_ns: int
    peer: str
    offset_ns: int
    raw_offset_ns: int
    rtt_ns: int
    skewed: bool
    step: bool = False


class ClockStep(msgspec.Struct, frozen=True):
    """A clock step: ``peer`` is the peer whose offset jumped ("" when it is
    our own clock, seen against the monotonic clock); ``step_ns`` its size."""

    t_ns: int
    peer: str
    step_ns: int
    offset_before_ns: int
    offset_after_ns: int


class ClockReading(msgspec.Struct, frozen=True):
    t_ns: int
    operator: str


class ClockParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    period_s: float = 1.0
    window: int = 8
    flag_ms: float = 5.0
    step_ms: float = 500.0
    step_confirm: int = 2
    max_rtt_ms: float = 200.0
    #: forget a peer not heard from for this long
    peer_timeout_s: float = 30.0
    #: for demonstrations only: add this to the clock (a simulated skew)
    simulate_offset_ms: float = 0.0

    def __post_init__(self) -> None:
        if not 0.01 <= self.period_s <= 3600:
            raise ValueError(f"period_s = {self.period_s!r}: must be in 0.01..3600")
        if not 1 <= self.window <= 1000:
            raise ValueError(f"window = {self.window!r}: must be in 1..1000")
        if not 0 < self.flag_ms <= 60_000:
            raise ValueError(f"flag_ms = {self.flag_ms!r}: must be in (0, 60000]")
        if not self.flag_ms < self.step_ms <= 3_600_000:
            raise ValueError(f"step_ms = {self.step_ms!r}: must be in (flag_ms, 3600000]")
        if not 1 <= self.step_confirm <= 100:
            raise ValueError(f"step_confirm = {self.step_confirm!r}: must be in 1..100")
        if not 0 < self.max_rtt_ms <= 60_000:
            raise ValueError(f"max_rtt_ms = {self.max_rtt_ms!r}: must be in (0, 60000]")
        if not self.peer_timeout_s > 0:
            raise ValueError(f"peer_timeout_s = {self.peer_timeout_s!r}: must be > 0")


class PeerState:
    """What we know of one peer: recent (rtt, offset) samples and the estimate."""

    __slots__ = ("last_heard_ns", "offset_ns", "pending", "rtt_ns", "samples", "steps")

    def __init__(self, window: int) -> None:
        self.samples: deque[tuple[int, int]] = deque(maxlen=window)  # (rtt, offset)
        self.offset_ns: int | None = None
        self.rtt_ns = 0
        self.steps = 0
        self.pending: list[int] = []  # raw offsets far from the estimate, in a row
        self.last_heard_ns = 0


def skewed_clock(offset_ns: Callable[[], int] | int) -> Clock:
    """``time.time_ns`` plus an offset (fixed, or a function: a step in a test)."""
    if isinstance(offset_ns, int):
        fixed = offset_ns
        return lambda: time.time_ns() + fixed
    off = offset_ns
    return lambda: time.time_ns() + off()


def ntp(t1: int, t2: int, t3: int, t4: int) -> tuple[int, int]:
    """(offset, round trip) of one exchange; offset is the peer's clock minus ours."""
    return ((t2 - t1) + (t3 - t4)) // 2, (t4 - t1) - (t3 - t2)


class ClockCore(Core):
    def __init__(
        self,
        name: str,
        params: ClockParams,
        *,
        site: str,
        subject: str,
        clock: Clock = time.time_ns,
        monotonic: Clock = time.monotonic_ns,
    ) -> None:
        super().__init__(name)
        self.params = p = params
        self.tick_period_s = p.period_s
        self.clock = clock
        self.monotonic = monotonic
        base = keys.diag(site, subject, name, "clock")
        self.site, self.subject = site, subject
        self.query_key = base
        self.ping_key = f"{base}/ping"
        self.peers_ping = keys.diag(site, subject, "*", "clock", "ping")
        self.replies_in = keys.diag(site, subject, "*", "clock", "reply", name)
        self.step_key = f"{base}/step"
        self.peers: dict[str, PeerState] = {}
        self.seq = 0
        self.sent: dict[int, int] = {}  # seq -> t1 of our recent pings
        self.steps = 0
        self.local_steps = 0
        self.last_step = ""
        self._wall_minus_mono: int | None = None
        self._flag_ns = int(p.flag_ms * 1e6)
        self._step_ns = int(p.step_ms * 1e6)
        self._max_rtt_ns = int(p.max_rtt_ms * 1e6)

    # -- the core interface ----------------------------------------------------

    def inputs(self) -> Sequence[Input]:
        return [
            Input(self.peers_ping, ClockPing),
            Input(self.replies_in, ClockReply),
            Input(self.query_key, kind="query"),
        ]

    def outputs(self) -> Sequence[str]:
        return [
            self.ping_key,
            keys.diag(self.site, self.subject, self.name, "clock", "reply", "*"),
            keys.diag(self.site, self.subject, self.name, "clock", "peer", "*"),
            self.step_key,
        ]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        now = self.clock()
        if isinstance(msg, ClockPing):
            if msg.origin == self.name:
                return ()
            keys.chunk(msg.origin, "clock origin")
            reply_key = keys.diag(self.site, self.subject, self.name, "clock", "reply", msg.origin)
            t3 = self.clock()
            return [(reply_key, ClockReply(t3, msg.origin, self.name, msg.seq, msg.t_ns, now, t3))]
        if isinstance(msg, ClockReply):
            return self.on_reply(msg, now)
        self.rejected["unexpected_message"] += 1
        return ()

    def tick(self, now_ns: int) -> Outputs:
        out: list[Output] = []
        t = self.clock()
        out.extend(self._local_step(t))
        self.seq += 1
        self.sent[self.seq] = t
        while len(self.sent) > 64:
            del self.sent[next(iter(self.sent))]
        timeout = int(self.params.peer_timeout_s * 1e9)
        for name in [n for n, s in self.peers.items() if t - s.last_heard_ns > timeout]:
            del self.peers[name]
        out.append((self.ping_key, ClockPing(t, self.name, self.seq)))
        return out

    def answer(self, selector: str) -> Outputs:
        return [(self.query_key, ClockReading(self.clock(), self.name))]

    def notes(self) -> dict[str, str]:
        notes: dict[str, str] = {
            "peers": str(len(self.peers)),
            "steps": str(self.steps),
            "local_steps": str(self.local_steps),
        }
        if self.last_step:
            notes["last_step"] = self.last_step
        for name, s in sorted(self.peers.items()):
            if s.offset_ns is None:
                continue
            notes[f"{name}.offset_ms"] = f"{s.offset_ns / 1e6:.3f}"
            notes[f"{name}.rtt_ms"] = f"{s.rtt_ns / 1e6:.3f}"
            notes[f"{name}.status"] = (
                f"skew > {self.params.flag_ms:g} ms" if self.skewed(name) else "ok"
            )
            notes[f"{name}.steps"] = str(s.steps)
        return notes

    # -- measurement -------------------------------------------------------------

    def skewed(self, peer: str) -> bool:
        s = self.peers.get(peer)
        return s is not None and s.offset_ns is not None and abs(s.offset_ns) > self._flag_ns

    def offset_ns(self, peer: str) -> int | None:
        s = self.peers.get(peer)
        return None if s is None else s.offset_ns

    def on_reply(self, r: ClockReply, t4: int) -> Outputs:
        if r.origin != self.name:
            return ()
        if self.sent.get(r.seq) != r.t1_ns:
            self.rejected["clock reply: not to one of our pings"] += 1
            return ()
        offset, rtt = ntp(r.t1_ns, r.t2_ns, r.t3_ns, t4)
        if rtt < 0 or rtt > self._max_rtt_ns:
            # a negative round trip is our own clock stepping back mid-exchange
            self.rejected["clock reply: round trip out of range"] += 1
            return ()
        keys.chunk(r.responder, "clock responder")
        s = self.peers.get(r.responder)
        if s is None:
            s = self.peers[r.responder] = PeerState(self.params.window)
        s.last_heard_ns = t4
        out: list[Output] = []
        step = False
        if s.offset_ns is not None and abs(offset - s.offset_ns) > self._step_ns:
            s.pending.append(offset)
            if len(s.pending) < self.params.step_confirm:
                return ()  # one odd sample is not yet a step
            spread = max(s.pending) - min(s.pending)
            if spread > self._step_ns:
                s.pending = [offset]  # the far samples disagree among themselves
                return ()
            before = s.offset_ns
            s.steps += 1
            self.steps += 1
            step = True
            s.samples.clear()
            for o in s.pending[:-1]:
                s.samples.append((rtt, o))
            s.pending = []
            self.last_step = f"{r.responder} {(offset - before) / 1e6:+.1f} ms"
            log.warning("%s: clock step against %s: %s", self.name, r.responder, self.last_step)
            out.append((self.step_key, ClockStep(t4, r.responder, offset - before, before, offset)))
        else:
            s.pending = []
        s.samples.append((rtt, offset))
        best_rtt, best = min(s.samples)
        s.offset_ns, s.rtt_ns = best, best_rtt
        key = keys.diag(self.site, self.subject, self.name, "clock", "peer", r.responder)
        out.append(
            (
                key,
                ClockOffset(t4, r.responder, best, offset, rtt, abs(best) > self._flag_ns, step),
            )
        )
        return out

    def _local_step(self, t: int) -> Outputs:
        """A step of our own clock: wall − monotonic moved by more than step_ms."""
        diff = t - self.monotonic()
        prev, self._wall_minus_mono = self._wall_minus_mono, diff
        if prev is None or abs(diff - prev) <= self._step_ns:
            return ()
        self.local_steps += 1
        self.steps += 1
        self.last_step = f"local {(diff - prev) / 1e6:+.1f} ms"
        log.warning("%s: this machine's clock stepped: %s", self.name, self.last_step)
        return [(self.step_key, ClockStep(t, "", diff - prev, prev, diff))]

    # -- state ---------------------------------------------------------------------

    def snapshot(self) -> bytes:
        return msgspec.json.encode(
            {
                "seq": self.seq,
                "steps": self.steps,
                "local_steps": self.local_steps,
                "peers": {
                    n: {"samples": list(s.samples), "offset": s.offset_ns, "steps": s.steps}
                    for n, s in self.peers.items()
                },
            }
        )

    def restore(self, state: bytes) -> None:
        d = msgspec.json.decode(state)
        self.seq, self.steps, self.local_steps = int(d["seq"]), d["steps"], d["local_steps"]
        for n, pd in d["peers"].items():
            s = self.peers[n] = PeerState(self.params.window)
            s.samples.extend((int(a), int(b)) for a, b in pd["samples"])
            s.offset_ns = pd["offset"]
            s.steps = int(pd["steps"])
            s.last_heard_ns = self.clock()


def make(name: str, params: dict[str, Any], ctx: Context) -> ClockCore:
    """``kind = "clock"`` (registry: ``operators.clock:make``); params: ClockParams."""
    try:
        p = msgspec.convert(params, ClockParams)
    except msgspec.ValidationError as e:
        raise ValueError(f"clock {name}: {e}") from None
    clock: Clock = time.time_ns
    if p.simulate_offset_ms:
        clock = skewed_clock(int(p.simulate_offset_ms * 1e6))
    return ClockCore(name, p, site=ctx.site, subject=ctx.subject, clock=clock)
