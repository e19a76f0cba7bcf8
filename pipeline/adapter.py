"""The operator adapter: binds pure cores (pipeline/core.py) to a zenoh session.

One ``Node`` is one process's zenoh session and the ``Host`` of each operator
on it (docs/contract.md §6: a machine's operators share one session, so a hub's own
pipeline never depends on the network).

Following zenoh's own rules:

* no work in zenoh's threads: decoding, validation and ``step`` run on the
  host's own thread, never in a callback;
* ``fifo`` inputs share one deque per operator, lossless while the core keeps
  up, each input bounded (``Input.max_queue``: beyond, the newest are dropped
  and counted "queue full"; memory per input is at most PUMP_CAPACITY +
  ``max_queue`` messages, whatever arrives). Each fifo
  sample input has a zenoh FIFO channel, filled by zenoh's network thread
  without the GIL, and a small pump thread that moves what the channel holds
  into the deque in batches: one GIL hand-off per batch instead of one per
  sample (per-sample Python callbacks cost a GIL hand-off each, and at high
  rates that, not the work, bounded an operator's throughput; see
  docs/performance.md). Arrival order is kept per input, and across inputs
  to within one batch (under load a batch is what arrived while the operator
  was busy); liveliness and query inputs keep callbacks. ``latest`` inputs
  keep the newest message per key and count the ones they replace as dropped;
  an input follows at most MAX_KEYS keys;
* bounded work per input (``Input.rate_check``): each key's message rate is
  held to RATE_FACTOR times its configured or learned rate before anything is
  decoded; the excess is dropped and counted, per key and per publisher where
  zenoh tells it (``Sample.source_info``, which zenoh 1.10 carries only when
  the publisher attaches it), so that a flood on one key delays neither the
  other keys nor the diagnostics, and zenoh's network thread never waits;
* publishers are RELIABLE with congestion control BLOCK (the default DROP loses
  samples under load) and are kept alive for the host's lifetime;
* subscribers, queryables, tokens and publishers are undeclared explicitly.

Bad input never stops an operator: a payload that does not decode, has the
wrong type, carries NaN, or goes back in time or implausibly ahead of it
(``Host._time_refused``: a refused time never becomes what the next is
measured against) is counted by reason in
``diag/{operator}`` (OperatorDiag), logged (rate-limited), and dropped; the
next good message is processed as usual. A core that raises an unexpected
exception is restarted from its last checkpoint by the restart policy.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
import types
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import msgspec
import zenoh

from pipeline import keys
from pipeline.bus import BusOptions, build_config
from pipeline.core import Core, Fatal, Input, Output, Presence, Query, Reply, Skip, SourceIO
from pipeline.messages import OperatorDiag, decoder, encode

log = logging.getLogger(__name__)

DIAG_PERIOD_S = 1.0
#: items a fifo input's zenoh channel holds before zenoh's network thread waits
#: (back-pressure, nothing lost); the pump empties it into the unbounded deque
PUMP_CAPACITY = 1 << 16
#: at most this many samples per GIL hand-off of a pump
PUMP_BATCH = 4096
#: a pump that found this many waiting naps PUMP_NAP_S before the next batch:
#: under a flood, one wake-up (a GIL hand-off) per message cost the process
#: more than the messages themselves
PUMP_NAP_AT = 32
PUMP_NAP_S = 0.004
#: a ``monotonic`` input refuses a message stamped further than this past the
#: receive clock (machines are kept within milliseconds; a clock stepped or
#: set this far ahead is a fault, reported by the clock operator)
MAX_AHEAD_NS = 2_000_000_000
#: ... and one ahead of its key's timeline (``Host._time_refused``) by this
#: much, unless the next message confirms the jump
MAX_JUMP_NS = 1_000_000_000
#: ``rate_check``: a key's rate is learned over its first LEARN_NS of messages
#: and held to RATE_FACTOR times that (RATE_FACTOR times ``Input.rate_hz`` when
#: given), never above MAX_RATE_HZ; a burst of RATE_BURST_S at that rate passes
#: (what arrives together after a stall)
LEARN_NS = 4_000_000_000
RATE_FACTOR = 2.0
MAX_RATE_HZ = 4000.0
MIN_RATE_HZ = 100.0
ADAPT_NS = 2_000_000_000
ADAPT_MAX = 4.0
RATE_BURST_S = 0.5
#: keys an input follows (rates, times, newest-wins slots): more are refused
MAX_KEYS = 512
#: publishers whose shed messages are told apart in the diagnostics
MAX_PUBLISHERS = 16
#: a fifo's outputs are put in bursts of up to this many, at the latest when
#: the fifo is empty: one zenoh put after another costs ~1.5 µs, one put
#: between two steps ~9 µs (it wakes zenoh's sender for each); under a backlog
#: an output waits for at most this many outputs' steps, otherwise none
OUTBOX = 64
_LOG_FIRST = 5  # log the first few bad messages of each reason, then every 1000th
#: the input through which the replies to a core's own queries (``Query``) come
_REPLIES = Input("(replies)")
#: a fifo's entry: (input index, sample / query / reply, receive ns, key): the
#: key's string built once per message, where it comes in
_Entry = tuple[int, Any, int, str]


@dataclass(frozen=True)
class RestartPolicy:
    """``on-failure``: rebuild a core that raised, from its last checkpoint;
    give up after ``max_restarts`` within ``window_s``."""

    mode: str = "on-failure"  # or "never"
    max_restarts: int = 5
    window_s: float = 60.0
    checkpoint_period_s: float = 1.0


def classify(error: msgspec.DecodeError) -> str:
    """A short, stable reason for a payload that did not decode."""
    text = str(error)
    if not isinstance(error, msgspec.ValidationError):
        return "malformed"
    if "finite" in text or "out of range" in text:
        return "non-finite"
    return "invalid"


class Host:
    """Runs one operator core on a session, on a thread of its own."""

    def __init__(
        self,
        session: zenoh.Session,
        core: Core,
        *,
        site: str,
        subject: str,
        factory: Callable[[], Core] | None = None,
        restart: RestartPolicy = RestartPolicy(),
        diag_period_s: float = DIAG_PERIOD_S,
    ) -> None:
        self.session = session
        self.core = core
        self.name = core.name
        self.site, self.subject = site, subject
        self._factory = factory
        self._restart = restart
        self._diag_period_s = diag_period_s
        self._diag_key = keys.diag(site, subject, core.name)
        self._alive_key = keys.alive(site, subject, core.name)

        self.received = 0
        self.published = 0
        self.bad: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.crashes = 0
        self.failed = False
        self.fatal = ""
        self.high_water = 0

        #: (input index, item, receive ns, its key: built once, by the producer)
        self._fifo: deque[_Entry] = deque()
        self._latest: dict[tuple[int, str], tuple[Any, int]] = {}
        self._latest_lock = threading.Lock()
        self._wake = threading.Event()
        #: held by whichever thread steps the core: the operator's own, or a pump
        #: while the operator's thread is idle (``_idle``), so that a sample is
        #: stepped and its outputs published without a hand-off between threads
        self._core_lock = threading.Lock()
        self._idle = False
        self._next_checkpoint = 0.0
        self._stop = threading.Event()
        self._inputs: list[Input] = [*core.inputs(), _REPLIES]
        self._replies_index = len(self._inputs) - 1
        #: per input: messages put into the fifo, and taken out (``max_queue``)
        self._enq = [0] * len(self._inputs)
        self._deq = [0] * len(self._inputs)
        #: per rate-checked input, its keys' rates; what they shed, by key and publisher
        self._rates: list[dict[str, _KeyRate]] = []
        self._shed_by: dict[str, Counter[str]] = {}
        #: per key of a ``monotonic`` input: the last accepted t_ns and the key's
        #: timeline (t_ns − receive ns, at its largest), and a jump ahead
        #: (t_ns, its t_ns − receive ns) waiting for a second message to confirm it
        self._last_t: dict[str, tuple[int, int]] = {}
        self._jump: dict[str, tuple[int, int]] = {}
        self._publishers: dict[str, zenoh.Publisher] = {}
        #: each declared publisher's ``put``, by key (the per-sample path)
        self._puts: dict[str, Callable[[bytes], None]] = {}
        self._pub_lock = threading.Lock()
        #: the fast path's encoded outputs, (put, payload), until ``_flush``
        self._outbox: list[tuple[Callable[[bytes], None], bytes]] = []
        self._declared: list[Any] = []
        self._pumps: list[tuple[_Pumped, threading.Thread]] = []
        self._token: zenoh.LivelinessToken | None = None
        self._thread: threading.Thread | None = None
        self._checkpoint: bytes | None = None
        self._restarts: deque[float] = deque()
        self._started = time.monotonic()
        self._fast = [self._fast_handler(i) for i in self._inputs]

    # -- life cycle ---------------------------------------------------------

    def start(self) -> None:
        for index, inp in enumerate(self._inputs):
            if inp is _REPLIES:
                continue  # nothing to declare: each query brings its own
            if inp.kind == "sample" and inp.queue == "fifo":
                self._declare_pump(index, inp)
            else:
                self._declared.append(self._declare_input(index, inp))
        self._token = self.session.liveliness().declare_token(self._alive_key)
        self._thread = threading.Thread(target=self._main, name=f"op:{self.name}", daemon=True)
        self._thread.start()

    def request_stop(self) -> None:
        self._stop.set()
        self._wake.set()

    def join(self, timeout: float) -> bool:
        if self._thread is not None:
            self._thread.join(timeout)
            return not self._thread.is_alive()
        return True

    def stop(self, timeout: float = 2.0) -> None:
        self.request_stop()
        if not self.join(timeout):
            log.warning("%s: did not stop within %.1f s", self.name, timeout)
        self._undeclare()

    def abandon(self) -> None:
        """Stop draining now (a shutdown deadline passed): what is still queued is
        dropped, counted and reported as an error, so that the process can end
        instead of publishing on a session that is closing."""
        left = len(self._fifo)
        self._fifo.clear()
        self._deq[:] = self._enq
        if left:
            self.dropped["not processed: stopped"] += left
            log.error("%s: stopped with %d message(s) not processed", self.name, left)
        self.join(0.5)

    def _undeclare(self) -> None:
        for entity in self._declared:
            _quietly(entity.undeclare)
        self._declared.clear()
        self._close_pumps()
        if self._token is not None:
            _quietly(self._token.undeclare)
            self._token = None
        with self._pub_lock:
            self._puts.clear()
            for pub in self._publishers.values():
                _quietly(pub.undeclare)
            self._publishers.clear()

    # -- the zenoh side: callbacks only enqueue -------------------------------

    def _declare_pump(self, index: int, inp: Input) -> None:
        """A fifo sample input: a zenoh FIFO channel and its pump. The pump
        sheds what is over rate (``rate_check``) and what finds the input's
        queue full, so that zenoh's thread never waits on a flood and one
        key's flood neither delays the others nor grows memory: at most
        PUMP_CAPACITY messages in the channel and ``max_queue`` in the fifo."""
        sub = self.session.declare_subscriber(
            inp.keyexpr, zenoh.handlers.FifoChannel(PUMP_CAPACITY)
        )
        handler = sub.handler
        fifo, wake, lock = self._fifo, self._wake, self._core_lock
        tns = time.time_ns
        admit = self._rate_gate(inp) if inp.rate_check else None
        enqueue = self._enqueuer(index, inp)

        def pump() -> None:
            recv, try_recv = handler.recv, handler.try_recv
            since = tns()  # what comes next arrived after this (at zenoh)
            try:
                while True:
                    first = recv()  # blocks without the GIL
                    items = [first]
                    append = items.append
                    for _ in range(PUMP_BATCH - 1):
                        more = try_recv()
                        if more is None:
                            break
                        append(more)
                    # one receive time for the batch: every item of it was in
                    # by then (a clock read per message cost more than its use)
                    now = tns()
                    batch = [(index, x, now, str(x.key_expr)) for x in items]
                    busy = len(batch) >= PUMP_NAP_AT
                    if admit is not None:
                        batch, since = admit(batch, since, now), now
                    if busy:  # a flood: let it gather, a wake-up costs more than a message
                        time.sleep(PUMP_NAP_S)
                    if not enqueue(batch):
                        continue
                    # the operator's thread is waiting: step here, in order (it
                    # is what that thread would do next) and without waking it.
                    # Not a backlog: what a core publishes onto its own pumped
                    # keys must fit this pump's channel while it steps.
                    if self._idle and len(fifo) <= PUMP_BATCH and lock.acquire(blocking=False):
                        try:
                            self._drain()
                            self._checkpoint_due()
                        finally:
                            lock.release()
                        if self.failed:
                            wake.set()
                    else:
                        wake.set()
            except zenoh.ZError:  # undeclared: the channel is empty and closed
                return

        thread = threading.Thread(target=pump, name=f"pump:{self.name}", daemon=True)
        pumped = _Pumped(sub)
        self._pumps.append((pumped, thread))
        self._declared.append(pumped)
        thread.start()

    def _close_pumps(self, timeout: float = 1.0) -> None:
        """Undeclare the pumped subscribers; their pumps move what is left in
        the channels into the fifo, then end."""
        for pumped, _ in self._pumps:
            pumped.undeclare()
        for _, thread in self._pumps:
            if thread is not threading.current_thread():
                thread.join(timeout)

    def _enqueuer(self, index: int, inp: Input) -> Callable[[list[_Entry]], int]:
        """Puts what fits of a batch into the fifo (the input's ``max_queue``),
        counts the rest as "queue full"; returns how many went in. One writer
        per counter: ``_enq`` this input's producer, ``_deq`` whoever drains
        (under the core lock)."""
        fifo, enq, deq, cap = self._fifo, self._enq, self._deq, inp.max_queue

        def enqueue(batch: list[_Entry]) -> int:
            room = cap - (enq[index] - deq[index])
            if len(batch) > room:
                lost = len(batch) - max(room, 0)
                self.dropped["queue full"] += lost
                if self.dropped["queue full"] == lost:  # the first time: say so
                    log.error("%s: %s: queue of %d full, dropping", self.name, inp.keyexpr, cap)
                batch = batch[: max(room, 0)]
            if batch:
                enq[index] += len(batch)
                fifo.extend(batch)
            return len(batch)

        return enqueue

    def _rate_gate(self, inp: Input) -> Callable[[list[_Entry], int, int], list[_Entry]]:
        """The pump's rate check of one input: per key a token bucket (see
        ``_KeyRate``), taken once per key and batch; what it sheds is counted
        by key and publisher."""
        rates: dict[str, _KeyRate] = {}
        self._rates.append(rates)
        shed_by = self._shed_by

        def shed(item: Any, key: str, reason: str) -> None:
            self.dropped[reason] += 1
            by = shed_by.get(key)
            if by is None:
                by = shed_by[key] = Counter()
            who = publisher_of(item) or "unidentified"
            by[who if who in by or len(by) < MAX_PUBLISHERS else "other publishers"] += 1

        def admit(batch: list[_Entry], since: int, now: int) -> list[_Entry]:
            """What of ``batch`` (received by ``now``) passes: of each key, its
            first messages up to what its bucket holds. ``since``: they reached
            zenoh after this (the pump may have been held up, and they with it)."""
            counts: dict[str, int] = {}
            for entry in batch:
                key = entry[3]
                counts[key] = counts.get(key, 0) + 1
            left: dict[str, int] = {}  # of a key that sheds: how many more pass
            for key, n in counts.items():
                rate = rates.get(key)
                if rate is None:
                    if len(rates) >= MAX_KEYS:
                        left[key] = -1
                        continue
                    rate = rates[key] = _KeyRate(now, inp.rate_hz, since_ns=since)
                passed = rate.take(now, n)
                if passed < n:
                    left[key] = passed
            if not left:
                return batch
            kept = []
            for entry in batch:
                key = entry[3]
                k = left.get(key)
                if k is None:
                    kept.append(entry)
                elif k > 0:
                    left[key] = k - 1
                    kept.append(entry)
                else:
                    shed(entry[1], key, "too many keys" if k < 0 else "over rate")
            return kept

        return admit

    def _declare_input(self, index: int, inp: Input) -> Any:
        wake = self._wake
        enqueue = self._enqueuer(index, inp)

        if inp.kind == "query":

            def on_query(query: zenoh.Query) -> None:
                if not enqueue([(index, query, time.time_ns(), "")]):
                    query.drop()  # type: ignore[no-untyped-call]
                wake.set()

            return self.session.declare_queryable(inp.keyexpr, on_query)

        if inp.queue == "latest":
            latest, lock = self._latest, self._latest_lock

            def on_latest(sample: zenoh.Sample) -> None:
                slot = (index, str(sample.key_expr))
                with lock:
                    if slot in latest:
                        self.dropped["superseded (newest-wins)"] += 1
                    elif len(latest) >= MAX_KEYS:
                        self.dropped["too many keys"] += 1
                        return
                    latest[slot] = (sample, time.time_ns())
                wake.set()

            callback = on_latest
        else:

            def on_fifo(sample: zenoh.Sample) -> None:
                enqueue([(index, sample, time.time_ns(), str(sample.key_expr))])
                wake.set()

            callback = on_fifo
        if inp.kind == "liveliness":
            return self.session.liveliness().declare_subscriber(inp.keyexpr, callback, history=True)
        return self.session.declare_subscriber(inp.keyexpr, callback)

    # -- the operator's own thread ------------------------------------------

    def _main(self) -> None:
        try:
            if self.core.is_source:
                self._run_source()
            else:
                self._run_steps()
        finally:
            self._finish()

    def _run_source(self) -> None:
        # A source's thread belongs to its own loop; its diagnostics go out
        # from a small companion thread.
        threading.Thread(target=self._diag_loop, name=f"diag:{self.name}", daemon=True).start()
        while not self._stop.is_set():
            io = SourceIO(self.publish, self._stop, self.bad, self.session)
            try:
                self.core.run(io)
                return
            except Fatal as e:
                self._give_up(e)
                return
            except Exception:
                if not self._recover("run"):
                    return

    def _diag_loop(self) -> None:
        while not self._stop.wait(self._diag_period_s):
            self.publish_diag()

    def _run_steps(self) -> None:
        self._startup_queries()
        period = self.core.tick_period_s
        next_tick = time.monotonic() + period if period else float("inf")
        next_diag = time.monotonic() + self._diag_period_s
        self._next_checkpoint = time.monotonic() + self._restart.checkpoint_period_s
        while True:
            now = time.monotonic()
            timeout = max(0.0, min(next_tick, next_diag) - now)
            self._idle = True  # a pump may step the core meanwhile
            self._wake.wait(timeout)
            self._idle = False
            self._wake.clear()
            with self._core_lock:  # a pump stepping finishes its batch first
                self._drain()
                now = time.monotonic()
                if now >= next_tick:
                    self._guarded("tick", self.core.tick, time.time_ns())
                    next_tick = now + (period or float("inf"))
                    if self.core.diag_due():  # a joint stopped, say, or came back
                        next_diag = now
                if now >= next_diag:
                    self.publish_diag()
                    next_diag = now + self._diag_period_s
                self._checkpoint_due()
                if self._stop.is_set() or self.failed:
                    self._close_pumps()  # what zenoh already holds comes in too
                    while self._fifo and not self.failed:
                        self._drain()  # lossless to the end
                    return

    def _checkpoint_due(self) -> None:
        """The core's state for a restart, every ``checkpoint_period_s``."""
        if self._factory is not None:
            now = time.monotonic()
            if now >= self._next_checkpoint:
                self._checkpoint = self.core.snapshot()
                self._next_checkpoint = now + self._restart.checkpoint_period_s

    def _drain(self) -> None:
        """Step what the fifo held when called (at least PUMP_BATCH), then the
        newest-wins slots: a fifo that refills as fast as it drains must not
        keep the operator's thread from its ticks and diagnostics."""
        fifo = self._fifo
        depth = len(fifo)
        if depth > self.high_water:
            self.high_water = depth
        popleft = fifo.popleft
        fast = self._fast
        inputs = self._inputs
        deq = self._deq
        outbox, flush = self._outbox, self._flush
        try:
            for _ in range(max(depth, PUMP_BATCH)):
                if not fifo:
                    break
                index, item, recv_ns, key = popleft()
                deq[index] += 1
                handle = fast[index]
                if handle is not None:
                    handle(item, recv_ns, key)
                    if len(outbox) >= OUTBOX:
                        flush()
                else:
                    flush()  # in order with what this one publishes
                    self._handle(inputs[index], item, recv_ns, key)
                if self.failed:
                    return
        finally:
            flush()
        if fifo:
            self._wake.set()  # more came in meanwhile: the loop comes straight back
        if self._latest:
            with self._latest_lock:
                pending = dict(self._latest)
                self._latest.clear()
            try:
                for (index, key), (item, recv_ns) in pending.items():
                    handle = fast[index]
                    if handle is not None:
                        handle(item, recv_ns, key)
                    else:  # a latest liveliness input
                        flush()
                        self._handle(inputs[index], item, recv_ns, key)
            finally:
                flush()

    def _fast_handler(self, inp: Input) -> Callable[[Any, int, str], None] | None:
        """The path of a sample input's messages, with everything constant bound
        once (the decoder, the limits, the publishers' ``put``): the size
        check, then the payload decoded (or as bytes, with its publisher where
        the input asks), the time check, the step, its outputs into the outbox.
        None for the inputs ``_handle`` keeps (liveliness, queries, replies)."""
        if inp.kind != "sample" or inp is _REPLIES:  # a reply is a tuple, not a Sample
            return None
        decode = None if inp.msg_type is None else decoder(inp.msg_type).decode
        with_publisher = inp.publisher
        max_bytes = inp.max_bytes
        monotonic = inp.monotonic
        time_refused = self._time_refused
        puts = self._puts
        count_bad = self._count_bad
        enc = encode
        post = self._outbox.append

        def handle(item: Any, recv_ns: int, key: str) -> None:
            self.received += 1
            data = item.payload.to_bytes()
            if len(data) > max_bytes:
                count_bad("too large", key, f"{len(data)} bytes > {max_bytes}")
                return
            msg: Any = data
            if decode is None:
                if with_publisher:
                    msg = (data, publisher_of(item))
            else:
                try:
                    msg = decode(data)
                except msgspec.DecodeError as e:
                    count_bad(classify(e), key, str(e))
                    return
                if monotonic:
                    refused = time_refused(key, msg.t_ns, recv_ns)
                    if refused:
                        count_bad(refused, key, f"t_ns {msg.t_ns} (received at {recv_ns})")
                        return
            try:
                for out_key, out_msg in self.core.step(key, msg, recv_ns):
                    put = puts.get(out_key)
                    if put is None:
                        self._flush()
                        self.publish(out_key, out_msg)  # declares the publisher
                        continue
                    post((put, out_msg if isinstance(out_msg, bytes) else enc(out_msg)))
            except Skip as s:
                count_bad(s.reason, key, s.reason)
            except Fatal as e:
                self._give_up(e)
            except Exception:
                self._recover(key)

        return handle

    def _flush(self) -> None:
        """Put what the fast path left in the outbox, in order."""
        outbox = self._outbox
        if outbox:
            try:
                for put, data in outbox:
                    put(data)
                    self.published += 1
            except Exception:  # the session is closing, say: as a failed step
                self._recover("publish")
            finally:
                outbox.clear()

    def _handle(self, inp: Input, item: Any, recv_ns: int, key: str) -> None:
        """What is not a sample input's message (``_fast_handler``): a reply,
        a query, a liveliness token."""
        self.received += 1
        if inp is _REPLIES:
            selector, reply, error = item
            self._reply(selector, reply, error, recv_ns)
        elif inp.kind == "query":
            self._answer(item)
        else:
            msg = Presence(t_ns=recv_ns, alive=item.kind == zenoh.SampleKind.PUT)
            self._guarded(key, self.core.step, key, msg, recv_ns)

    def _time_refused(self, key: str, t_ns: int, recv_ns: int) -> str:
        """Why a ``monotonic`` input's message is refused ("": accepted, and it
        becomes what the next is measured against). A refused one never does,
        so one bad sample cannot silence a key: ahead of the receive clock, or
        ahead of the key's own timeline (its ``t_ns`` − receive time, at its
        largest over the key's accepted messages: delays only lower it, so a
        late or starved receive never looks like a jump) by MAX_JUMP_NS, it is
        refused and the next good sample is accepted. A real jump (a replay
        skipping a pause, a clock set forward) is confirmed by the message
        after it, on the same new timeline, and accepted from there: one lost."""
        if t_ns > recv_ns + MAX_AHEAD_NS:
            return "time ahead of the clock"
        offset = t_ns - recv_ns
        last = self._last_t.get(key)
        if last is not None:
            last_t, timeline = last
            if t_ns <= last_t:
                return "duplicate time" if t_ns == last_t else "time went backwards"
            if offset > timeline + MAX_JUMP_NS:
                jump = self._jump.get(key)
                if jump is None or not (jump[0] < t_ns and abs(offset - jump[1]) <= MAX_JUMP_NS):
                    self._jump[key] = (t_ns, offset)
                    return "time jumped ahead"
                timeline = offset  # confirmed: the key's new timeline
            if self._jump:
                self._jump.pop(key, None)
            offset = max(offset, timeline)
        elif len(self._last_t) >= MAX_KEYS:
            return "too many keys"
        self._last_t[key] = (t_ns, offset)
        return ""

    def _guarded(self, what: str, call: Callable[..., Iterable[Output]], *args: Any) -> None:
        try:
            outputs = call(*args)
            for out_key, out_msg in outputs:
                self.publish(out_key, out_msg)
        except Skip as s:
            self._count_bad(s.reason, what, s.reason)
        except Fatal as e:
            self._give_up(e)
        except Exception:
            self._recover(what)

    def _give_up(self, e: Fatal) -> None:
        """A core that cannot work (no device, no package): one line, no restarts."""
        log.error("%s: %s", self.name, e)
        self.fatal = str(e)
        self.failed = True

    def _recover(self, what: str) -> bool:
        """A core raised: restart it from its checkpoint, or give up."""
        if self._stop.is_set():
            # Stopping: the session may already be closing under a slow drain.
            # Not a crash to restart from; what was not sent is counted.
            self.dropped["not sent: stopping"] += 1
            if self.dropped["not sent: stopping"] == 1:  # once: the rest is counted
                log.warning("%s: stopping, %s failed", self.name, what, exc_info=True)
            return False
        self.crashes += 1
        log.exception("%s: operator raised while handling %s", self.name, what)
        now = time.monotonic()
        self._restarts.append(now)
        while self._restarts and now - self._restarts[0] > self._restart.window_s:
            self._restarts.popleft()
        if (
            self._factory is None
            or self._restart.mode != "on-failure"
            or len(self._restarts) > self._restart.max_restarts
        ):
            log.error("%s: giving up after %d crash(es)", self.name, self.crashes)
            self.failed = True
            return False
        core = self._factory()
        if self._checkpoint is not None:
            core.restore(self._checkpoint)
        self.core = core
        log.warning("%s: restarted (%d so far)", self.name, self.crashes)
        return True

    def _answer(self, query: zenoh.Query) -> None:
        try:
            for key, msg in self.core.answer(str(query.selector)):
                query.reply(key, msg if isinstance(msg, bytes) else encode(msg))
        except Skip as s:
            self._count_bad(s.reason, str(query.selector), s.reason)
        except Exception:
            self._recover(f"query {query.selector}")
        finally:
            query.drop()  # type: ignore[no-untyped-call]

    def _query(self, selector: str, query: Query) -> None:
        """Send a core's query without waiting: its replies, then its end, come
        into the fifo as ``_REPLIES`` items, stepped in order with the rest."""
        fifo, wake, index = self._fifo, self._wake, self._replies_index

        def on_reply(reply: zenoh.Reply) -> None:
            fifo.append((index, (selector, reply, ""), time.time_ns(), selector))
            wake.set()

        def on_end() -> None:
            fifo.append((index, (selector, None, ""), time.time_ns(), selector))
            wake.set()

        try:
            self.session.get(
                selector,
                zenoh.handlers.Callback(on_reply, on_end),
                timeout=query.timeout_s,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
        except zenoh.ZError as e:
            fifo.append(
                (index, (selector, None, str(e) or "query failed"), time.time_ns(), selector)
            )
            wake.set()

    def _reply(self, selector: str, reply: zenoh.Reply | None, error: str, recv_ns: int) -> None:
        if reply is None:
            key, msg = selector, Reply(selector, done=True, error=error)
        elif reply.ok is None:
            self._count_bad("error reply", selector, "a queryable answered with an error")
            return
        else:
            key, msg = str(reply.ok.key_expr), Reply(selector, reply.ok.payload.to_bytes())
        self._guarded(key, self.core.step, key, msg, recv_ns)

    def _startup_queries(self) -> None:
        msg_type = self.core.startup_query_type()
        for selector in self.core.startup_queries():
            try:
                # What others know (the clinic's last calibration): this
                # session's own queryables, the core's among them, cannot
                # answer while this thread waits, and would only repeat it.
                replies = self.session.get(
                    selector, timeout=2.0, allowed_destination=zenoh.Locality.REMOTE
                )
                for reply in replies:
                    if reply.ok is None:
                        continue
                    sample = reply.ok
                    payload = sample.payload.to_bytes()
                    try:
                        msg = payload if msg_type is None else decoder(msg_type).decode(payload)
                    except msgspec.DecodeError as e:
                        self._count_bad(classify(e), str(sample.key_expr), str(e))
                        continue
                    key = str(sample.key_expr)
                    self._guarded(key, self.core.step, key, msg, time.time_ns())
            except zenoh.ZError as e:
                log.warning("%s: startup query %s failed: %s", self.name, selector, e)

    def _count_bad(self, reason: str, key: str, detail: str) -> None:
        self.bad[reason] += 1
        n = self.bad[reason]
        if n <= _LOG_FIRST or n % 1000 == 0:
            log.warning(
                "%s: dropped a message on %s (%s, #%d): %s", self.name, key, reason, n, detail
            )

    # -- publishing ----------------------------------------------------------

    def publish(self, key: str, msg: msgspec.Struct | bytes) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            if isinstance(msg, Query):  # a selector, never a publisher's key
                self._query(key, msg)
                return
            with self._pub_lock:
                pub = self._publishers.get(key)
                if pub is None:
                    pub = self.session.declare_publisher(
                        key,
                        encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE,
                    )
                    self._publishers[key] = pub
                    self._puts[key] = pub.put
        pub.put(msg if isinstance(msg, bytes) else encode(msg))
        self.published += 1

    def diagnostics(self) -> OperatorDiag:
        bad = Counter(self.bad)
        bad.update(self.core.rejected)
        notes = dict(self.core.notes())
        if self.crashes:
            notes["crashes"] = str(self.crashes)
        for rates in self._rates:
            for key, rate in list(rates.items()):
                if rate.shed:
                    by = ", ".join(f"{who} {n}" for who, n in self._shed_by[key].most_common())
                    notes[f"shed/{key}"] = (
                        f"passed {rate.passed}, shed {rate.shed} over {rate.limit_hz:.0f} Hz "
                        f"(by publisher: {by})"
                    )
        return OperatorDiag(
            t_ns=time.time_ns(),
            operator=self.name,
            received=self.received,
            published=self.published,
            bad=dict(bad),
            dropped=dict(self.dropped),
            queue_depth=len(self._fifo),
            queue_high_water=self.high_water,
            uptime_s=round(time.monotonic() - self._started, 3),
            notes=notes,
        )

    def publish_diag(self) -> None:
        try:
            self.session.put(self._diag_key, encode(self.diagnostics()))
        except zenoh.ZError as e:  # the session is closing
            log.debug("%s: diagnostics not sent: %s", self.name, e)

    def _finish(self) -> None:
        self._guarded("close", self.core.close)
        self.publish_diag()


class _KeyRate:
    """One key's token bucket (``Input.rate_check``): RATE_BURST_S of messages
    at ``limit_hz`` (or, after a silence, as long as it lasted) pass at once,
    then ``limit_hz``. The limit is RATE_FACTOR
    times the configured rate; without one, MAX_RATE_HZ (a plausible IMU) while
    the key's rate is learned (over its first LEARN_NS: the median of its busy
    half seconds), then RATE_FACTOR times that, never below MIN_RATE_HZ (a
    camera that starts slowly, a calibration at 1 Hz: never held below it).
    A learned limit rises to RATE_FACTOR times what the key offers over
    ADAPT_NS when that is over 3/4 of it and not over ADAPT_MAX times it."""

    __slots__ = ("adapts", "counts", "first_ns", "last_ns", "learning", "limit_hz", "offered",
                 "passed", "shed", "tokens", "window", "window_ns")  # fmt: skip

    def __init__(self, now_ns: int, rate_hz: float | None, *, since_ns: int | None = None) -> None:
        """``since_ns``: the key's first messages may have waited since then
        (a pump held up): they may pass at once, as after a silence."""
        self.first_ns = self.window_ns = now_ns
        self.last_ns = now_ns if since_ns is None else min(since_ns, now_ns)
        self.learning = rate_hz is None
        self.limit_hz = MAX_RATE_HZ if rate_hz is None else RATE_FACTOR * rate_hz
        self.tokens = self.limit_hz * RATE_BURST_S
        self.passed = self.shed = self.window = self.offered = 0
        self.counts: list[int] = []  # messages per half second while learning
        self.adapts = rate_hz is None  # a learned limit may rise (``take``)

    def take(self, now_ns: int, n: int = 1) -> int:
        """How many of ``n`` messages that came by ``now_ns`` pass."""
        if now_ns > self.last_ns:
            # after a silence of T (the process or the network held the key
            # up), what was held may come at once: up to T at the limit
            # (without max/min: this runs for every message of the key)
            idle_s = (now_ns - self.last_ns) * 1e-9
            limit = self.limit_hz
            cap = limit * (idle_s if idle_s > RATE_BURST_S else RATE_BURST_S)
            if self.tokens < cap:
                tokens = self.tokens + idle_s * limit
                self.tokens = tokens if tokens < cap else cap
            self.last_ns = now_ns
        if self.learning:
            if now_ns - self.window_ns >= 500_000_000:
                if self.window:
                    self.counts.append(self.window)
                self.window, self.window_ns = 0, now_ns
            if now_ns - self.first_ns >= LEARN_NS and self.counts:
                # the median busy half second: a pause does not lower it, a
                # start-up burst does not raise it (messages that came bunched
                # do: a looser limit, not a lost sample)
                learned_hz = sorted(self.counts)[len(self.counts) // 2] * 2.0
                self.limit_hz = min(MAX_RATE_HZ, max(RATE_FACTOR * learned_hz, MIN_RATE_HZ))
                self.tokens = min(self.tokens, self.limit_hz * RATE_BURST_S)
                self.learning = False
                self.window, self.window_ns = 0, now_ns
        elif self.adapts:
            # a key that came slowly at first (an output once its filter is
            # ready) and now offers more than 3/4 of its limit, but less than
            # ADAPT_MAX times it (a flood is far more), has a new rate
            self.offered += n
            if now_ns - self.window_ns >= ADAPT_NS:
                offered_hz = self.offered * 1e9 / (now_ns - self.window_ns)
                if 0.75 * self.limit_hz < offered_hz <= ADAPT_MAX * self.limit_hz:
                    self.limit_hz = min(MAX_RATE_HZ, RATE_FACTOR * offered_hz)
                self.offered, self.window_ns = 0, now_ns
        passed = n if self.tokens >= n else int(self.tokens)
        self.tokens -= passed
        self.passed += passed
        self.shed += n - passed
        if self.learning:
            self.window += passed
        return passed


class _Pumped:
    """A pumped subscriber in ``Host._declared``: undeclaring it (the
    recorder's ``record`` does, to stop input before its final drain) closes
    the channel, and the pump moves what is left into the fifo."""

    def __init__(self, sub: zenoh.Subscriber[Any]) -> None:
        self.sub = sub
        self.closed = False

    def undeclare(self) -> None:
        if not self.closed:
            self.closed = True
            _quietly(self.sub.undeclare)


def publisher_of(sample: zenoh.Sample) -> str:
    """The zenoh id of a sample's publisher ("" unless the publisher attached
    its ``source_info``: zenoh 1.10 carries it only then)."""
    info = sample.source_info
    return "" if info is None else f"{info.source_id.zid}:{info.source_id.eid}"


def _quietly(call: Callable[[], Any]) -> None:
    try:
        call()
    except zenoh.ZError as e:
        log.debug("undeclare: %s", e)


class Node:
    """One process: one zenoh session and the operators hosted on it."""

    def __init__(self, bus: BusOptions | zenoh.Session | None = None) -> None:
        if isinstance(bus, zenoh.Session):
            self.session, self._owns_session = bus, False
        else:
            self.session = zenoh.open(build_config(bus or BusOptions()))
            self._owns_session = True
        self.hosts: list[Host] = []

    def add(
        self,
        core: Core,
        *,
        site: str,
        subject: str,
        factory: Callable[[], Core] | None = None,
        restart: RestartPolicy = RestartPolicy(),
        diag_period_s: float = DIAG_PERIOD_S,
    ) -> Host:
        host = Host(
            self.session,
            core,
            site=site,
            subject=subject,
            factory=factory,
            restart=restart,
            diag_period_s=diag_period_s,
        )
        self.hosts.append(host)
        return host

    def start(self) -> None:
        # Sinks first, so that a source's first samples find their subscribers.
        for host in sorted(self.hosts, key=lambda h: h.core.is_source):
            host.start()

    @property
    def failed(self) -> list[Host]:
        return [h for h in self.hosts if h.failed]

    def stop(self, timeout: float = 1.5) -> None:
        """Stop sources first, then sinks (they drain), then close the session.

        ``Session.close`` can hang when the router it was connected to is gone,
        so it runs on a daemon thread with a deadline.
        """
        deadline = time.monotonic() + timeout
        sources = [h for h in self.hosts if h.core.is_source]
        sinks = [h for h in self.hosts if not h.core.is_source]
        for group in (sources, sinks):
            for h in group:
                h.request_stop()
            for h in group:
                h.join(max(0.05, deadline - time.monotonic()))
        for h in self.hosts:
            if not h.join(0.0):
                h.abandon()
            h._undeclare()
        if self._owns_session:
            closer = threading.Thread(target=_quietly, args=(self.session.close,), daemon=True)
            closer.start()
            closer.join(max(0.2, deadline - time.monotonic()))
            if closer.is_alive():
                log.warning("zenoh session did not close in time (router gone?); leaving it")

    def __enter__(self) -> Node:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def stop_on_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` (the main thread waits on it)."""

    def handler(signum: int, frame: types.FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def serve(node: Node) -> int:
    """Run a started node until SIGINT/SIGTERM (0) or until an operator fails
    for good (1); stop it either way. The body of a one-operator command."""
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        while not stop.wait(0.2):
            if node.failed:
                return 1
    finally:
        node.stop()
    return 0
