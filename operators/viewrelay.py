"""The view relay: what a live viewer shows, in 4 frames a second, from the
estimation's own process.

Why: a viewer in another process that subscribes to the full-rate keys
(``angle/*/*`` at the IMU rate, ``diag/*/filter/*``, ``truth/*``) makes every
one of those ``put``s on the estimation's thread go out on a link: about 3 µs
more CPU per ``put`` and a wake-up of zenoh's TX thread, with tails of
~100 µs on a 2-core machine (``jointflow bench view-overhead --put-cost``). That,
not the viewer's own work, was most of the estimation's added latency
(docs/viewing.md). zenoh's egress
``downsampling`` does not remove it: its interceptor costs ~2.6 µs on every
``put`` it sees, passed or dropped, and its rules limit a whole key
expression, not each key.

What the relay does instead, on the estimation's session:

* it declares publishers on ``jf/{site}/{subject}/@view/{name}/{slot}`` and
  waits, its thread asleep, for a subscriber to match them. ``@view`` is a
  verbatim chunk: ``jf/{site}/{subject}/**`` (a recorder, an ACL rule) and
  ``**`` never match it, so only a viewer that names it gets the frames and
  they are never recorded;
* while a viewer is there, one ring-channel subscriber per viewed key
  expression keeps what the estimation publishes inside zenoh (no Python per
  sample on the publishing thread: a local delivery into a ring, ~1 µs per
  ``put``), and every ``period_s`` (250 ms) one thread drains the rings and
  publishes everything they held as one ``ViewFrame`` (the original payloads,
  untouched, as raw JSON), so the link carries 4 messages a second. Frame
  ``seq`` goes on slot ``seq % slots`` (8): a viewer's newest-wins input keeps
  one frame per key, so it holds up to 8 frames (2 s) while it is held up,
  bounded, before it skips any;
* when the last viewer goes, the rings are undeclared: without a viewer the
  relay costs nothing but a declared publisher and its liveliness token.

Each ring holds ``capacity`` payloads (the oldest are dropped beyond; a batch
is one payload, all its samples): at the demo's rates (~900 angle samples/s
on ``angle/*/*``) a tick holds ~230, so nothing is lost unless the relay
thread is held up for ~18 s, and 16 units at 1 kHz sending one message a
sample (~48 000 angles/s) still fit a tick; a ring found full at a
drain is counted in ``saturated`` (the frame then misses the oldest samples
of that tick). A viewer that falls behind by more than the slots loses whole
frames (its newest-wins input; congestion control DROP on the frame
publishers if the link backs up).

``jointflow view`` (operators/viewer.py) looks for a relay's liveliness token
(``alive/@view/{name}``) and takes the frames when there is one; otherwise it
subscribes to the full-rate keys as before.

An operator kind, ``view-relay`` (``ViewRelayCore``): a dataflow places it on
the machine whose operators publish the viewed keys (the estimation's), and
``jointflow demo`` runs one beside its estimation. Its params: ``period_s``,
``capacity``, ``slots``; the relay is named after the operator. It works on
the machine's own session (``SourceIO.session``): the rings are zenoh's, so
that no Python runs per sample on the publishing thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import Any

import msgspec
import zenoh

from pipeline import keys
from pipeline.core import Context, Core, SourceIO

log = logging.getLogger(__name__)

#: what a viewer shows, relative to ``jf/{site}/{subject}``: the per-sample keys
#: and the batch keys of those that have batches (docs/deviations.md item 9; a
#: per-sample expression never matches a ``/batch`` key)
VIEWED = (
    "angle/*/*",
    "truth/*",
    "calib/*",
    "skeleton/*",
    "diag/*/filter/*",
    "angle/*/*/batch",
    "truth/*/batch",
    "diag/*/filter/*/batch",
)
VIEW_CHUNK = "@view"
# A viewer sends each frame to rerun in one flush (operators/viewer.py): its
# cost is per call, so fewer frames cost it less, and on a 2-core machine any
# few % of a core beside the estimation move the estimation's p95 latency.
PERIOD_S = 0.25
CAPACITY = 16384
SLOTS = 8


class ViewRelayParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """A ``view-relay`` operator's params (docs/viewing.md)."""

    period_s: float = PERIOD_S
    capacity: int = CAPACITY  # payloads a ring holds
    slots: int = SLOTS

    def __post_init__(self) -> None:
        if not 0.001 <= self.period_s <= 1.0:
            raise ValueError(f"period_s must be in 0.001..1, got {self.period_s!r}")
        if self.capacity < 16:
            raise ValueError(f"capacity must be >= 16, got {self.capacity!r}")
        if not 1 <= self.slots <= 64:
            raise ValueError(f"slots must be in 1..64, got {self.slots!r}")


class ViewFrame(msgspec.Struct, frozen=True):
    """What the relay publishes every period: the samples its rings held, by key,
    in arrival order per key (each one the publisher's own payload, raw JSON)."""

    t_ns: int
    seq: int
    samples: dict[str, list[msgspec.Raw]]
    #: rings found full at a drain since the relay started (samples may be missing)
    saturated: int = 0


class ReceivedFrame(msgspec.Struct, frozen=True):
    """A ``ViewFrame`` as a viewer decodes it: each key's samples stay one
    undecoded JSON array until the viewer knows the key's message type, and
    then decode in one call rather than one per sample."""

    t_ns: int
    seq: int
    samples: dict[str, msgspec.Raw]
    saturated: int = 0


def view_key(site: str, subject: str, name: str, slot: str = "*") -> str:
    """``jf/{site}/{subject}/@view/{name}/{slot}`` (``*`` allowed: a viewer's
    subscription is ``view_key(site, subject, "*")``)."""
    relay = keys.chunk(name, "relay")
    return f"{keys.prefix(site, subject)}/{VIEW_CHUNK}/{relay}/{keys.chunk(slot, 'slot')}"


def token_key(site: str, subject: str, name: str) -> str:
    """The relay's liveliness token, ``jf/{site}/{subject}/alive/@view/{name}``
    (not an operator's ``alive/{operator}``: ``alive/*`` never matches it)."""
    return f"{keys.prefix(site, subject)}/alive/{VIEW_CHUNK}/{keys.chunk(name, 'relay')}"


class ViewRelay:
    """Relays the viewed keys of one subject at display rate, on ``session``.

    ``start()`` declares the frame publisher, its matching listener and the
    liveliness token, and a thread that sleeps until a viewer matches;
    ``stop()`` undeclares everything. Give it the session of the process that
    publishes the full-rate keys (the node of the estimation).
    """

    def __init__(
        self,
        session: zenoh.Session,
        site: str,
        subject: str,
        *,
        name: str = "view",
        viewed: Sequence[str] = VIEWED,
        period_s: float = PERIOD_S,
        capacity: int = CAPACITY,
        slots: int = SLOTS,
    ) -> None:
        ViewRelayParams(period_s, capacity, slots)  # checks them
        self.session = session
        self.name = name
        self._site, self._subject = site, subject
        self.key = view_key(site, subject, name, "*")
        self.slots = slots
        self._token_key = token_key(site, subject, name)
        root = keys.prefix(site, subject)
        self._viewed = [f"{root}/{v}" for v in viewed]
        self.period_s = period_s
        self.capacity = capacity
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._matching = False
        self._thread: threading.Thread | None = None
        self._pubs: list[zenoh.Publisher] = []
        self._listener: Any = None
        self._token: zenoh.LivelinessToken | None = None
        self._rings: list[Any] = []
        self.frames = 0
        self.samples = 0
        self.saturated = 0
        self.activations = 0

    # -- life cycle -----------------------------------------------------------------

    def start(self) -> None:
        self._pubs = [
            self.session.declare_publisher(
                view_key(self._site, self._subject, self.name, str(slot)),
                encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.DROP,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for slot in range(self.slots)
        ]
        # Called on status changes only (a viewer came, the last one went); a
        # viewer subscribes to every slot, so the first one tells.
        self._listener = self._pubs[0].declare_matching_listener(self._on_matching)
        # A viewer was there first. (``matching_status`` is a MatchingStatus,
        # although zenoh's stub says bool.)
        status: Any = self._pubs[0].matching_status
        if bool(getattr(status, "matching", status)):
            self._matching = True
            self._wake.set()
        self._token = self.session.liveliness().declare_token(self._token_key)
        self._thread = threading.Thread(target=self._main, name=f"relay:{self.name}", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._close_rings()
        for entity in (self._listener, self._token, *self._pubs):
            if entity is not None:
                _quietly(entity.undeclare)
        self._token = self._listener = None
        self._pubs = []

    def __enter__(self) -> ViewRelay:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def active(self) -> bool:
        return bool(self._rings)

    def notes(self) -> dict[str, str]:
        return {
            "active": str(self.active),
            "activations": str(self.activations),
            "frames": str(self.frames),
            "samples": str(self.samples),
            "saturated": str(self.saturated),
        }

    # -- the relay thread -------------------------------------------------------------

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        self._matching = status.matching
        self._wake.set()

    def _main(self) -> None:
        try:
            while not self._stop.is_set():
                if not self._rings:
                    self._wake.wait()  # asleep while nobody watches
                    self._wake.clear()
                    if self._matching and not self._stop.is_set():
                        self._open_rings()
                    continue
                next_t = time.monotonic() + self.period_s
                self._relay()
                if not self._matching:
                    self._close_rings()
                    continue
                delay = next_t - time.monotonic()
                if delay > 0 and self._stop.wait(delay):
                    break
        except Exception:
            log.exception("view relay %s failed", self.name)

    def _open_rings(self) -> None:
        self.activations += 1
        self._rings = [
            self.session.declare_subscriber(k, zenoh.handlers.RingChannel(self.capacity))
            for k in self._viewed
        ]
        log.info("view relay %s: a viewer is there, relaying %s", self.name, self._viewed)

    def _close_rings(self) -> None:
        rings, self._rings = self._rings, []
        for ring in rings:
            _quietly(ring.undeclare)
        if rings:
            log.info("view relay %s: no viewer, relay idle", self.name)

    def _relay(self) -> None:
        samples: dict[str, list[msgspec.Raw]] = {}
        n = 0
        for ring in self._rings:
            try_recv = ring.try_recv
            drained = 0
            while (sample := try_recv()) is not None:
                drained += 1
                key = str(sample.key_expr)
                raw = msgspec.Raw(sample.payload.to_bytes())
                got = samples.get(key)
                if got is None:
                    samples[key] = [raw]
                else:
                    got.append(raw)
            if drained >= self.capacity:
                self.saturated += 1
            n += drained
        if not n or not self._pubs:
            return
        frame = ViewFrame(time.time_ns(), self.frames, samples, self.saturated)
        try:
            self._pubs[self.frames % self.slots].put(msgspec.json.encode(frame))
        except zenoh.ZError as e:  # the session is closing
            log.debug("view relay %s: frame not sent: %s", self.name, e)
            return
        self.frames += 1
        self.samples += n


class ViewRelayCore(Core):
    """Kind ``view-relay``: a ``ViewRelay`` of the operator's subject, named
    after the operator, on the machine's session (a source: it has no inputs
    the adapter delivers, its rings are zenoh's)."""

    def __init__(self, name: str, site: str, subject: str, params: ViewRelayParams) -> None:
        super().__init__(name)
        self.site, self.subject = site, subject
        self.params = params
        #: the running relay (None before ``run`` and after it)
        self.relay: ViewRelay | None = None

    def outputs(self) -> Sequence[str]:
        return [view_key(self.site, self.subject, self.name, "*")]

    def run(self, io: SourceIO) -> None:
        if io.session is None:
            raise ValueError(f"{self.name}: a view relay runs on a machine's zenoh session")
        p = self.params
        relay = ViewRelay(
            io.session,
            self.site,
            self.subject,
            name=self.name,
            period_s=p.period_s,
            capacity=p.capacity,
            slots=p.slots,
        )
        relay.start()
        self.relay = relay
        try:
            io.stop.wait()
        finally:
            self.relay = None
            relay.stop()

    def notes(self) -> dict[str, str]:
        relay = self.relay
        return relay.notes() if relay is not None else {}


def make(name: str, params: dict[str, Any], ctx: Context) -> ViewRelayCore:
    """Factory for ``kind = "view-relay"`` (params: ViewRelayParams)."""
    try:
        p = msgspec.convert(params, ViewRelayParams)
    except msgspec.ValidationError as e:
        raise ValueError(f"view-relay {name}: {e}") from None
    if "*" in ctx.site + ctx.subject:
        raise ValueError(f"view-relay {name}: relays one subject, not {ctx.site}/{ctx.subject}")
    keys.prefix(ctx.site, ctx.subject)
    return ViewRelayCore(name, ctx.site, ctx.subject, p)


def _quietly(call: Any) -> None:
    try:
        call()
    except zenoh.ZError as e:
        log.debug("undeclare: %s", e)
