"""The recorder: bus topics into MCAP (docs/contract.md §5, pipeline/mcap_io.py).

Inputs: every key matching its key expressions (default ``jf/**`` for the
command, ``jf/{site}/{subject}/**`` in a dataflow), as raw payload bytes
(``Input.msg_type`` None) on the adapter's lossless fifo queue. Outputs: none
on the bus; an MCAP file (or numbered files when rotating) with one channel
per key, the payload bytes exactly as received, log time = receive time,
publish time = the message's ``t_ns``, and the statistics of what was written
and what was seen to be lost (sequence gaps of ``imu/`` and ``skeleton/``,
with the exact missing ``seq`` ranges) stored in the file, printed at the
end, and published in the operator's ``diag/{operator}`` notes.

A gap counts within one series of ``seq`` (pipeline/mcap_io.py,
``SeqTracker``): a second publisher on a key (an injected sample, a second
driver: apart by the publisher zenoh tells, else by its numbering) or a
restarted driver is a series of its own, not a gap.

A gap in ``skeleton/`` is not a lost message: a SkeletonFrame's ``seq`` is the
camera's own frame counter, so the frames it skips are frames the camera
never sent (no body found, dropped in the device). They are counted apart
(``not_sent``, "device drops"), logged at INFO; a gap anywhere else is data
lost on the way, logged as an ERROR, and makes ``jointflow record`` exit 1.

Batch keys (``imu/{unit}/batch`` ImuBatch, ``angle/…/batch``, ``truth/…/batch``,
``diag/…/filter/…/batch``) are recorded and validated like the others; their
statistics count samples (an ImuBatch with ``seq`` s and n samples is the
samples s … s+n−1, a gap between two batches is counted in samples), so the
end-of-recording table and the notes say how many samples were recorded and
lost whether they came one per message or in batches.

Liveliness tokens under its key expressions (``alive/{operator}``) are
recorded too, as a Presence message (``t_ns`` = when the recorder saw the
token appear or go, ``alive``) on the token's key, so that ``process`` sees
an operator die when it died, as the live pipeline did.

At start the recorder queries ``calib/`` keys (replies are recorded like any
message), so the calibration in force is in the file even when the
supervisor publishes it rarely.

Durability: the chunk in progress is flushed to the OS every quarter second
(``flush_s``), so a ``kill -9`` loses at most that much; ``jointflow recover``
makes such a file whole. A write that fails (disk full) stops the recorder
with a clear error naming the file; what was flushed before stays readable.

``jointflow record -o FILE.mcap [KEYEXPR ...] [--max-size MB]
[--max-duration S] [--duration S] [--dataflow F] [--session F] [bus flags]``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgspec

import pipeline
from pipeline import keys
from pipeline.core import Context, Core, Input, Outputs, Presence
from pipeline.mcap_io import ChannelStats, McapSink, format_stats
from pipeline.messages import encode

log = logging.getLogger(__name__)

CALIB_SELECTOR = "jf/*/*/calib/*"
#: the chunk in progress goes to the OS this often: what a kill -9 can lose
#: (with the restart's own time, under 1 s: issue 21 item 6)
FLUSH_S = 0.25
ALIVE_KEYS = "jf/*/*/alive/*"
#: kinds of key whose ``seq`` counts the device's frames: a gap is a device drop
DEVICE_COUNTED = ("skeleton",)


def device_counted(topic: str) -> bool:
    parts = topic.split("/")
    return len(parts) > 3 and parts[3] in DEVICE_COUNTED


def lost(stats: dict[str, ChannelStats]) -> int:
    """Samples lost on the way (sequence gaps but the device drops)."""
    return sum(s.missed for t, s in stats.items() if not device_counted(t))


def not_sent(stats: dict[str, ChannelStats]) -> int:
    """Frames the devices never sent (their frame counters' gaps)."""
    return sum(s.missed for t, s in stats.items() if device_counted(t))


def format_recording(stats: dict[str, ChannelStats], *, title: str = "recorded") -> str:
    """The statistics table (pipeline.mcap_io.format_stats), headed by what
    was lost on the way and, apart, what the devices did not send."""
    lines = format_stats(stats, title=title).splitlines()
    messages = sum(s.messages for s in stats.values())
    samples = sum(s.samples or s.messages for s in stats.values())
    in_samples = f" ({samples} samples)" if samples != messages else ""
    lines[0] = (
        f"{title}: {messages} messages{in_samples} on {len(stats)} channels, "
        f"{lost(stats)} lost on the way; {not_sent(stats)} frames the camera did not send "
        "(device drops, not loss)"
    )
    return "\n".join(lines)


class RecorderParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Parameters of a recorder in a dataflow (``kind = "recorder"``)."""

    out: str  # relative to the dataflow file's directory
    keyexprs: list[str] = []  # default: jf/{site}/{subject}/**
    max_size_mb: float | None = None
    max_duration_s: float | None = None
    flush_s: float = FLUSH_S
    dataflow: str | None = None  # the dataflow file, for the metadata
    query_calibration: bool = True
    #: shed what comes faster than a key's plausible rate (pipeline/adapter.py),
    #: counted: a hub's own recorder against a flood; never the clinic's, whose
    #: catch-up republishes a whole outage as fast as it can
    rate_check: bool = False

    def __post_init__(self) -> None:
        if self.max_size_mb is not None and not self.max_size_mb > 0:
            raise ValueError(f"max_size_mb must be > 0, got {self.max_size_mb!r}")
        if self.max_duration_s is not None and not self.max_duration_s > 0:
            raise ValueError(f"max_duration_s must be > 0, got {self.max_duration_s!r}")
        if not 0 < self.flush_s <= 60:
            raise ValueError(f"flush_s must be in (0, 60], got {self.flush_s!r}")


class RecordingError(RuntimeError):
    """Writing the recording failed (disk full, ...): the message says what
    was kept and how to make it whole."""


def config_metadata(
    *, dataflow: str | None, session: str | None, tool: str, keyexprs: Sequence[str]
) -> dict[str, dict[str, str]]:
    """The ``jointflow``, ``jointflow.dataflow`` and ``jointflow.session`` records."""
    meta: dict[str, dict[str, str]] = {
        "jointflow": {
            "software_version": pipeline.__version__,
            "writer": tool,
            "keyexprs": " ".join(keyexprs),
        }
    }
    for name, path in (("dataflow", dataflow), ("session", session)):
        if path:
            p = Path(path)
            meta[f"jointflow.{name}"] = {"path": str(p), "text": p.read_text()}
    return meta


def unique_path(path: Path) -> Path:
    """``path`` itself, or ``NAME-1.mcap``, ``NAME-2.mcap``, ... if taken
    (a restarted recorder must never overwrite what it wrote before)."""
    if not path.exists():
        return path
    n = 1
    while True:
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
        if not candidate.exists():
            return candidate
        n += 1


class Recorder(Core):
    """Writes every input payload to MCAP; see the module docstring."""

    tick_period_s = 0.25

    def __init__(
        self,
        name: str,
        *,
        out: str | Path,
        keyexprs: Sequence[str] = ("jf/**",),
        metadata: dict[str, dict[str, str]] | Callable[[], dict[str, dict[str, str]]] | None = None,
        max_size_bytes: int | None = None,
        max_duration_s: float | None = None,
        flush_s: float = FLUSH_S,
        query_calibration: bool = True,
        calib_selector: str = CALIB_SELECTOR,
        overwrite: bool = False,
        rate_check: bool = False,
    ) -> None:
        super().__init__(name)
        self._rate_check = rate_check
        self.out = Path(out)
        self.keyexprs = list(keyexprs)
        for k in self.keyexprs:
            keys.intersects(k, k)  # a bad key expression fails here, not on the bus
        self._metadata = metadata or {}
        self._max_size = max_size_bytes
        self._max_duration_s = max_duration_s
        self._flush_ns = int(flush_s * 1e9)
        self._query_calibration = query_calibration
        self._calib_selector = calib_selector
        self._overwrite = overwrite
        self.sink: McapSink | None = None
        self.error: RecordingError | None = None
        self.gaps: list[tuple[str, int, int]] = []
        self._last_flush_ns = 0
        self._lock = threading.Lock()

    # -- the core interface ---------------------------------------------------

    def inputs(self) -> Sequence[Input]:
        samples = [
            Input(k, None, "fifo", rate_check=self._rate_check, publisher=True)
            for k in self.keyexprs
        ]
        tokens = [
            Input(k, kind="liveliness") for k in self.keyexprs if keys.intersects(k, ALIVE_KEYS)
        ]
        return samples + tokens

    def startup_queries(self) -> Sequence[str]:
        if not self._query_calibration:
            return ()
        if any(keys.intersects(k, self._calib_selector) for k in self.keyexprs):
            return (self._calib_selector,)
        return ()

    def open(self) -> McapSink:
        """Create the file (the first step does it if nobody did)."""
        if self.sink is None:
            path = self.out if self._overwrite else unique_path(self.out)
            meta = self._metadata() if callable(self._metadata) else dict(self._metadata)
            if "jointflow" not in meta:
                meta.update(
                    config_metadata(
                        dataflow=None,
                        session=None,
                        tool=f"recorder {self.name}",
                        keyexprs=self.keyexprs,
                    )
                )
            self.sink = McapSink(
                path,
                metadata=meta,
                max_size_bytes=self._max_size,
                max_duration_s=self._max_duration_s,
            )
            self.sink.on_gap = self._on_gap
        return self.sink

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if self.error is not None:
            raise self.error
        sink = self.sink or self.open()
        source = ""
        if type(msg) is tuple:  # the payload and its publisher
            msg, source = msg
        elif isinstance(msg, Presence):  # a liveliness token came or went
            msg = encode(msg)
        try:
            sink.write(key, msg, recv_ns, source=source)
            if recv_ns - self._last_flush_ns >= self._flush_ns:
                self._last_flush_ns = recv_ns
                sink.flush()
        except OSError as e:
            raise self._fail(e) from e
        return ()

    def tick(self, now_ns: int) -> Outputs:
        if (
            self.sink is not None
            and self.error is None
            and now_ns - self._last_flush_ns >= (self._flush_ns)
        ):
            self._last_flush_ns = now_ns
            try:
                self.sink.flush()
            except OSError as e:
                raise self._fail(e) from e
        return ()

    def close(self) -> Outputs:
        if self.sink is not None and self.error is None:
            try:
                self.sink.close()
            except OSError as e:
                raise self._fail(e) from e
        return ()

    def notes(self) -> dict[str, str]:
        stats = self.stats
        notes = {
            "recorded": str(sum(s.messages for s in stats.values())),
            "samples": str(sum(s.samples for s in stats.values())),
            "missed": str(lost(stats)),
            "not_sent": str(not_sent(stats)),
            "invalid": str(sum(s.invalid for s in stats.values())),
        }
        if self.sink is not None:
            notes["file"] = str(self.sink.paths[-1])
        if self.gaps:
            key, a, b = self.gaps[-1]
            notes["last_gap"] = f"{key} seq {a}-{b}"
        if self.error is not None:
            notes["error"] = str(self.error)
        return notes

    # -- the rest -------------------------------------------------------------

    @property
    def stats(self) -> dict[str, ChannelStats]:
        return {} if self.sink is None else self.sink.stats

    def _on_gap(self, key: str, first: int, last: int) -> None:
        self.gaps.append((key, first, last))
        n = last - first + 1
        if device_counted(key):  # the camera skipped frames: nothing for the user to do
            log.info("%s: %s: %d frame(s) not sent: seq %d-%d", self.name, key, n, first, last)
        else:
            log.error("%s: %s lost %d sample(s): seq %d-%d", self.name, key, n, first, last)

    def _fail(self, e: OSError) -> RecordingError:
        sink = self.sink
        path = sink.paths[-1] if sink is not None else self.out
        written = sum(s.messages for s in self.stats.values())
        what = "disk full" if e.errno == 28 else (e.strerror or type(e).__name__)
        self.error = RecordingError(
            f"recording stopped: {what} writing {path} ({e}); {written} messages were "
            f"received; what was flushed before (all but at most the last "
            f"{self._flush_ns / 1e9:g} s) is readable: "
            f"`jointflow recover {path}` makes the file whole"
        )
        if sink is not None:
            sink.closed = True  # nothing more can be written; do not try a footer
            f = sink._file
            if f is not None:
                with contextlib.suppress(OSError):
                    f.close()
        log.error("%s: %s", self.name, self.error)
        return self.error


def make(name: str, params: dict[str, Any], ctx: Context) -> Recorder:
    """Factory for ``kind = "recorder"`` in a dataflow."""
    p = msgspec.convert(params, RecorderParams)
    keyexprs = p.keyexprs or [keys.subject_all(ctx.site, ctx.subject)]
    out = Path(p.out) if Path(p.out).is_absolute() else Path(ctx.base_dir) / p.out
    dataflow = None
    if p.dataflow:
        df = Path(p.dataflow)
        dataflow = str(df if df.is_absolute() else Path(ctx.base_dir) / df)

    def metadata() -> dict[str, dict[str, str]]:  # read when the file opens
        return config_metadata(
            dataflow=dataflow, session=ctx.session_file, tool=f"recorder {name}", keyexprs=keyexprs
        )

    core = Recorder(
        name,
        out=out,
        keyexprs=keyexprs,
        metadata=metadata,
        max_size_bytes=None if p.max_size_mb is None else int(p.max_size_mb * 1e6),
        max_duration_s=p.max_duration_s,
        flush_s=p.flush_s,
        query_calibration=p.query_calibration,
        rate_check=p.rate_check,
        # A router refuses a hub's query for other subjects' keys, silently:
        # ask only for this subject's calibration, from any site.
        calib_selector=f"jf/*/{keys.chunk(ctx.subject, 'subject')}/calib/*",
    )
    return core


# -- the command -----------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.bus import add_bus_arguments

    parser.add_argument("-o", "--output", required=True, metavar="FILE.mcap")
    parser.add_argument(
        "keyexprs", nargs="*", metavar="KEYEXPR", help="what to record (default: jf/**)"
    )
    parser.add_argument(
        "--max-size", type=float, metavar="MB", help="start a new numbered file past this size"
    )
    parser.add_argument(
        "--max-duration", type=float, metavar="S", help="start a new numbered file every S s"
    )
    parser.add_argument(
        "--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C)"
    )
    parser.add_argument("--dataflow", metavar="FILE", help="DATAFLOW.toml to store in the file")
    parser.add_argument("--session", metavar="FILE", help="SESSION.toml to store in the file")
    parser.add_argument(
        "--site", default="local", help="site of the recorder's own diag/alive keys"
    )
    parser.add_argument(
        "--subject", default="recorder", help="subject of the recorder's own diag/alive keys"
    )
    add_bus_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from pipeline.bus import options_from_args
    from pipeline.cli import UserError

    out = Path(args.output)  # pipeline/cli.py checked it (it exists only with --force)
    for name in ("max_size", "max_duration", "duration"):
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise UserError(f"--{name.replace('_', '-')} must be > 0, got {value}")
    keyexprs = args.keyexprs or ["jf/**"]
    try:
        for k in keyexprs:
            keys.intersects(k, k)
    except Exception as e:
        raise UserError(f"bad key expression: {e}") from None
    metadata = config_metadata(
        dataflow=args.dataflow, session=args.session, tool="jointflow record", keyexprs=keyexprs
    )
    core = Recorder(
        "recorder",
        out=out,
        keyexprs=keyexprs,
        metadata=metadata,
        max_size_bytes=None if args.max_size is None else int(args.max_size * 1e6),
        max_duration_s=args.max_duration,
        overwrite=True,
    )
    stats = record(
        core,
        options_from_args(args),
        duration_s=args.duration,
        site=args.site,
        subject=args.subject,
    )
    print(format_recording(stats), file=sys.stderr)
    if core.error is not None:
        raise UserError(str(core.error))
    missed = lost(stats)
    invalid = sum(s.invalid for s in stats.values())
    paths = core.sink.paths if core.sink is not None else []
    print(f"wrote {', '.join(map(str, paths))}", file=sys.stderr)
    if missed or invalid:
        print(
            f"jointflow record: ERROR: {missed} sample(s) lost upstream, {invalid} invalid "
            "(recorded on schemaless channels); see the statistics above",
            file=sys.stderr,
        )
        return 1
    return 0


def record(
    core: Recorder,
    bus: Any,
    *,
    duration_s: float | None = None,
    site: str = "local",
    subject: str = "recorder",
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
    install_signals: bool = True,
    quiet_s: float = 0.2,
    quiet_max_s: float = 2.0,
) -> dict[str, ChannelStats]:
    """Run a recorder on its own node until ``stop``, ``duration_s`` or Ctrl-C;
    drain everything received, close the file, return the statistics.

    After ``stop`` or ``duration_s``, what was put may still be on its way:
    the recorder waits until its input is quiet. After SIGINT/SIGTERM it
    does not (a live source is never quiet: that wait was 2 s of the exit),
    and stops with what zenoh has delivered."""
    from pipeline.adapter import Node, stop_on_signals

    stop = stop or threading.Event()
    signalled = threading.Event()
    if install_signals and threading.current_thread() is threading.main_thread():
        stop_on_signals(signalled)
    core.open()
    node = Node(bus)
    host = node.add(core, site=site, subject=subject)
    node.start()
    if ready is not None:
        ready.set()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop.is_set() and not signalled.is_set() and not host.failed:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                break
            stop.wait(0.05 if remaining is None else min(0.05, remaining))
    finally:
        # Samples already put may still be on their way: wait until the input
        # has been quiet for ``quiet_s`` (at most ``quiet_max_s``), then stop
        # the inputs and drain the whole queue before the session goes.
        quiet_until = time.monotonic() + (0.0 if signalled.is_set() else quiet_max_s)
        seen, since = -1, time.monotonic()
        while time.monotonic() < quiet_until and not host.failed:
            arrived = host.received + len(host._fifo)
            now = time.monotonic()
            if arrived != seen:
                seen, since = arrived, now
            elif now - since >= quiet_s:
                break
            time.sleep(0.02)
        for sub in list(host._declared):
            try:
                sub.undeclare()
            except Exception as e:
                log.debug("undeclare: %s", e)
        host._declared.clear()
        host.request_stop()
        while not host.join(1.0):
            log.info("recorder: draining %d queued messages", len(host._fifo))
        node.stop()
    return core.stats
