"""``jointflow replay FILE.mcap``: republish a recording on the bus.

Each message goes out on its recorded key (or the key remapped with
``--remap OLD=NEW``, OLD a key prefix of whole chunks), payload bytes as
recorded, in log-time order, at the recorded timing scaled by ``--rate R``
(2 = twice as fast) or as fast as possible with ``--max``. ``--start`` and
``--end`` are seconds from the first message of the file; ``--topics KEYEXPR``
(repeatable) keeps only matching keys; ``--loop`` starts over at the end.
Publishers are RELIABLE with congestion control BLOCK, so nothing is dropped
on the way out. A progress bar goes to stderr; Ctrl-C stops cleanly and says
how far it got.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import zenoh

from pipeline.mcap_io import iter_messages, read_info


class Progress:
    """A one-line progress bar on stderr, redrawn at most every ``period_s``."""

    def __init__(
        self,
        label: str,
        *,
        enabled: bool | None = None,
        stream: IO[str] | None = None,
        period_s: float = 0.2,
    ) -> None:
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.label = label
        self.period_s = period_s
        self._next = 0.0
        self._started = time.monotonic()

    def update(self, fraction: float, detail: str = "", *, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now < self._next:
            return
        self._next = now + self.period_s
        fraction = min(max(fraction, 0.0), 1.0)
        width = 30
        filled = int(fraction * width)
        bar = "#" * filled + "-" * (width - filled)
        elapsed = now - self._started
        self.stream.write(
            f"\r{self.label} [{bar}] {100 * fraction:5.1f}% {detail} {elapsed:6.1f} s "
        )
        self.stream.flush()

    def done(self, detail: str = "") -> None:
        if self.enabled:
            self.update(1.0, detail, force=True)
            self.stream.write("\n")
            self.stream.flush()


def parse_remap(specs: Sequence[str]) -> list[tuple[str, str]]:
    out = []
    for spec in specs:
        old, sep, new = spec.partition("=")
        old, new = old.rstrip("/"), new.rstrip("/")
        if not sep or not old or not new:
            raise ValueError(f"--remap {spec!r}: want OLD=NEW (key prefixes, e.g. jf/a/p1=jf/b/p2)")
        for part in (old, new):
            if "*" in part or "$" in part:
                raise ValueError(f"--remap {spec!r}: prefixes are plain keys, no wildcards")
            zenoh.KeyExpr(part)
        out.append((old, new))
    return out


def remapper(remaps: Sequence[tuple[str, str]]) -> Callable[[str], str]:
    """The first matching ``OLD`` prefix (whole chunks) is replaced by ``NEW``."""
    cache: dict[str, str] = {}

    def remap(key: str) -> str:
        got = cache.get(key)
        if got is None:
            got = key
            for old, new in remaps:
                if key == old or key.startswith(old + "/"):
                    got = new + key[len(old) :]
                    zenoh.KeyExpr(got)
                    break
            cache[key] = got
        return got

    return remap


def topic_filter(keyexprs: Sequence[str]) -> Callable[[str], bool] | None:
    if not keyexprs:
        return None
    exprs = [zenoh.KeyExpr(k) for k in keyexprs]

    def wanted(topic: str) -> bool:
        try:
            key = zenoh.KeyExpr(topic)
        except zenoh.ZError:
            return False
        return any(e.includes(key) for e in exprs)

    return wanted


@dataclass
class ReplayResult:
    published: int = 0
    loops: int = 0
    interrupted: bool = False
    seconds: float = 0.0


def replay(
    path: str | Path,
    session: zenoh.Session,
    *,
    rate: float | None = 1.0,
    start_s: float | None = None,
    end_s: float | None = None,
    topics: Sequence[str] = (),
    remap: Sequence[tuple[str, str]] = (),
    loop: bool = False,
    stop: threading.Event | None = None,
    progress: Progress | None = None,
) -> ReplayResult:
    """Publish the messages of ``path`` on ``session``; ``rate`` None is ``--max``."""
    if rate is not None and not rate > 0:
        raise ValueError(f"--rate must be > 0, got {rate}")
    stop = stop or threading.Event()
    info = read_info(path)
    t0 = info.start_ns
    lo = None if start_s is None else t0 + int(start_s * 1e9)
    hi = None if end_s is None else t0 + int(end_s * 1e9)
    span_ns = max(1, (hi if hi is not None else info.end_ns + 1) - (lo if lo is not None else t0))
    first_ns = lo if lo is not None else t0
    wanted = topic_filter(topics)
    rename = remapper(remap)
    publishers: dict[str, zenoh.Publisher] = {}
    result = ReplayResult()
    began = time.monotonic()
    try:
        while not stop.is_set():
            wall0 = time.monotonic()
            base_ns: int | None = None
            for m in iter_messages(path, topics=wanted, start_ns=lo, end_ns=hi):
                if base_ns is None:
                    base_ns = m.log_ns
                if rate is not None:
                    due = wall0 + (m.log_ns - base_ns) / 1e9 / rate
                    delay = due - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        break
                elif stop.is_set():
                    break
                key = rename(m.topic)
                pub = publishers.get(key)
                if pub is None:
                    pub = publishers[key] = session.declare_publisher(
                        key,
                        encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        reliability=zenoh.Reliability.RELIABLE,
                    )
                pub.put(m.data)
                result.published += 1
                if progress is not None and result.published % 64 == 0:
                    progress.update(
                        (m.log_ns - first_ns) / span_ns,
                        f"{(m.log_ns - first_ns) / 1e9:8.1f} s {result.published} msgs",
                    )
            result.loops += 1
            if not loop:
                break
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        for pub in publishers.values():
            with contextlib.suppress(zenoh.ZError):
                pub.undeclare()  # type: ignore[no-untyped-call]
        result.seconds = time.monotonic() - began
    if stop.is_set():
        result.interrupted = True
    if progress is not None:
        progress.done(f"{result.published} msgs")
    return result


def nothing_to_replay(
    path: Path, topics: Sequence[str], start_s: float | None, end_s: float | None
) -> str | None:
    """Why nothing of ``path`` would be published (None: something would)."""
    from pipeline.cli import holds

    info = read_info(path)
    wanted = topic_filter(topics)
    kept = [c.topic for cid, c in info.channels.items() if info.counts.get(cid, 0)]
    if wanted is not None:
        kept = [t for t in kept if wanted(t)]
    if not kept:
        what = f"no key matches --topics {' '.join(topics)}" if topics else "no messages"
        return f"{path}: {what}; the file holds {holds(c.topic for c in info.channels.values())}"
    length_s = (info.end_ns - info.start_ns) / 1e9
    if start_s is not None and start_s > length_s:
        return (
            f"{path}: --start {start_s:g} is after the end (the recording is {length_s:.1f} s long)"
        )
    if end_s is not None and end_s <= 0:
        return f"--end {end_s:g} is not after the first message"
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.bus import add_bus_arguments

    parser.add_argument("file", metavar="FILE.mcap")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, metavar="R", help="speed (default 1)")
    speed.add_argument("--max", action="store_true", help="as fast as possible, in order")
    parser.add_argument("--loop", action="store_true", help="start over at the end")
    parser.add_argument("--start", type=float, metavar="S", help="seconds from the first message")
    parser.add_argument("--end", type=float, metavar="S", help="seconds from the first message")
    parser.add_argument(
        "--topics", action="append", default=[], metavar="KEYEXPR", help="keep only these keys"
    )
    parser.add_argument(
        "--remap", action="append", default=[], metavar="OLD=NEW", help="rename a key prefix"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_bus_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from pipeline.bus import open_session, options_from_args
    from pipeline.cli import UserError

    path = Path(args.file)  # checked by pipeline/cli.py
    try:
        remaps = parse_remap(args.remap)
        for k in args.topics:
            zenoh.KeyExpr(k)
    except (ValueError, zenoh.ZError) as e:
        raise UserError(str(e)) from None
    if args.start is not None and args.end is not None and args.end <= args.start:
        raise UserError(f"--end {args.end} is not after --start {args.start}")
    nothing = nothing_to_replay(path, args.topics, args.start, args.end)
    if nothing:
        raise UserError(nothing)
    session = open_session(options_from_args(args))
    try:
        result = replay(
            path,
            session,
            rate=None if args.max else args.rate,
            start_s=args.start,
            end_s=args.end,
            topics=args.topics,
            remap=remaps,
            loop=args.loop,
            progress=Progress("replay", enabled=False if args.no_progress else None),
        )
    finally:
        session.close()  # type: ignore[no-untyped-call]
    how = "interrupted after" if result.interrupted else "published"
    print(
        f"replay: {how} {result.published} messages in {result.seconds:.1f} s",
        file=sys.stderr,
    )
    return 130 if result.interrupted else 0
