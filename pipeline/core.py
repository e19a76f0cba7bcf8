"""What an operator core is, as the adapter (pipeline/adapter.py) sees it.

A core is a pure step: parameters, state, an input message in,
outputs back. It knows no zenoh: the adapter subscribes to its ``inputs()``,
decodes and validates every payload at the edge, calls ``step`` on the
adapter's own thread (never in a zenoh callback), and publishes what ``step``
returns. Tests drive cores directly, without a bus.

For speed a core mutates its own state in place (a fresh immutable state per
1 kHz sample would cost more than the filter); ``snapshot``/``restore`` give
the serialisable state that resume-equals-uninterrupted tests compare.

A core's constructor must have no side effects (no ports opened, no files
written): the dataflow validator builds every core of every machine just to
read its keys. Devices are opened in ``run`` (sources) or on first ``step``.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from msgspec import Struct

# What a core publishes: (key, message). A message may be pre-encoded bytes.
Output = tuple[str, Struct | bytes]
Outputs = Iterable[Output]


@dataclass(frozen=True)
class Input:
    """One subscription of a core.

    ``msg_type`` None hands the core the raw payload bytes (the recorder);
    with ``publisher`` too, as ``(payload, publisher)``: the sample's zenoh
    source id, "" where zenoh does not tell it.
    ``queue``: ``fifo`` is lossless and keeps arrival order across all fifo
    inputs of the core; ``latest`` keeps only the newest message per key
    (a viewer). ``kind``: ``sample`` (publications), ``liveliness`` (the core
    gets a ``Presence`` when a token appears or goes) or ``query`` (the core
    answers queries with ``answer``). ``monotonic``: the adapter drops, and
    counts, a message whose ``t_ns`` is not after the last accepted one on its
    key, or is implausible: ahead of the receive clock, or jumped ahead of the
    key's last accepted time by more than the receive clock moved (until a
    second message confirms the jump). A refused message never becomes what
    the next is measured against.
    ``max_bytes``: a larger payload is refused ("too large") without decoding.
    ``optional``: the dataflow's wiring check does not ask for a producer (an
    alternative form of another input, such as the ``/batch`` keys).
    ``max_queue``: at most this many messages of the input wait for the core;
    beyond, the newest are dropped and counted ("queue full"), so that a core
    that falls behind bounds its memory instead of growing without end.
    ``rate_check``: each key's message rate is held to a plausible one (4 x
    ``rate_hz`` when given, else 4 x the rate learned over the key's first
    seconds, at least 100 Hz; pipeline/adapter.py); the excess is dropped
    before decoding and counted per key and publisher ("over rate").
    """

    keyexpr: str
    msg_type: type[Struct] | None = None
    queue: Literal["fifo", "latest"] = "fifo"
    kind: Literal["sample", "liveliness", "query"] = "sample"
    monotonic: bool = False
    max_bytes: int = 1 << 20
    optional: bool = False
    max_queue: int = 1 << 16
    rate_check: bool = False
    rate_hz: float | None = None
    publisher: bool = False


class Presence(Struct, frozen=True):
    """A liveliness token appeared (``alive``) or went away, seen at ``t_ns``."""

    t_ns: int
    alive: bool


class Query(Struct, frozen=True):
    """An output that asks rather than publishes: ``(selector, Query())`` from
    ``step`` or ``tick``. The adapter sends it and does not wait: each reply
    comes to ``step`` as a ``Reply`` on the reply's key, among the core's
    other inputs, then one ``Reply`` with ``done`` on the selector when the
    query is over (every reply in, or ``timeout_s``). Every reply is kept
    (zenoh's consolidation to the newest per key is off)."""

    timeout_s: float = 10.0


class Reply(Struct, frozen=True):
    """A reply to the core's ``Query`` of ``selector``: its payload, or the end."""

    selector: str
    payload: bytes = b""
    done: bool = False
    #: with ``done``: why the query could not be sent ("" when it was)
    error: str = ""


class Skip(Exception):
    """Raised by ``step`` to refuse one input: counted by reason, then go on."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class Fatal(Exception):
    """Raised by a core that cannot work at all (the device or the optional
    package is missing): reported in one line, not restarted."""


class SourceIO:
    """What a source (a driver) gets in ``run``: publish, count, stop.

    ``session`` is the machine's zenoh session (None off the bus), for the one
    source whose work is zenoh's own: the view relay keeps the viewed samples
    in zenoh's rings while a viewer matches its frames, with no Python per
    sample (operators/viewrelay.py). Everything else goes through the adapter.
    """

    def __init__(
        self,
        publish: Callable[[str, Struct | bytes], None],
        stop: threading.Event,
        bad: Counter[str],
        session: Any = None,
    ) -> None:
        self.publish = publish
        self.stop = stop
        self.bad = bad
        self.session = session

    @property
    def stopped(self) -> bool:
        return self.stop.is_set()


class Core:
    """Base of every operator core; override what the operator needs."""

    #: seconds between ``tick`` calls (timeouts, presence), None for never
    tick_period_s: float | None = None

    def __init__(self, name: str) -> None:
        self.name = name
        #: reasons for refused inputs the core counted itself (merged into diag ``bad``)
        self.rejected: Counter[str] = Counter()

    def inputs(self) -> Sequence[Input]:
        return ()

    def outputs(self) -> Sequence[str]:
        """Key expressions this core may publish on (for the dataflow validator)."""
        return ()

    def startup_queries(self) -> Sequence[str]:
        """Selectors the adapter queries once at start; replies come to ``step``
        as ordinary messages (e.g. the last calibration of a home hub)."""
        return ()

    def startup_query_type(self) -> type[Struct] | None:
        return None

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        """Consume one decoded input; return what to publish."""
        return ()

    def tick(self, now_ns: int) -> Outputs:
        return ()

    def answer(self, selector: str) -> Outputs:
        """Replies to a query on one of the ``query`` inputs."""
        return ()

    def run(self, io: SourceIO) -> None:
        """A source's own loop (drivers): publish through ``io`` until ``io.stopped``."""
        return None

    @property
    def is_source(self) -> bool:
        return type(self).run is not Core.run

    def close(self) -> Outputs:
        """Called once at shutdown; last outputs (e.g. a final calibration)."""
        return ()

    def notes(self) -> dict[str, str]:
        """Free-form figures for the operator's diagnostics."""
        return {}

    def diag_due(self) -> bool:
        """True when the notes changed in a way to tell at once (a joint stopped
        or came back): the adapter publishes its diagnostics after this tick
        instead of at the next period."""
        return False

    def snapshot(self) -> bytes | None:
        """Serialisable state, for checkpoints (None: nothing worth keeping)."""
        return None

    def restore(self, state: bytes) -> None:
        return None


@dataclass(frozen=True)
class Context:
    """Where an operator runs: handed to every operator factory.

    A factory is ``make(name: str, params: dict[str, Any], ctx: Context) -> Core``,
    named in the dataflow by a builtin kind (pipeline/registry.py) or as
    ``module:attr``. It validates ``params`` (msgspec, unknown fields refused)
    and raises ``ValueError`` with the bad value in the message.
    """

    site: str
    subject: str
    #: the SESSION.toml the dataflow serves (path), if any
    session_file: str | None = None
    #: directory of the dataflow file, for relative paths in params
    base_dir: str = "."
    #: directory for state (calibration store, checkpoints)
    state_dir: str = "."
