"""forwarder: after an outage, the clinic gets what it missed from the hub's own recording.

zenoh does not buffer through an outage (docs/contract.md §6): a home hub goes on
estimating and recording locally, and when its link to the clinic returns the
clinic fetches what it did not receive. One operator kind (``forwarder``), two
roles (``params.role``):

``serve`` (the home hub, ``ServeCore``, a pure core):
    Input: a queryable (``Input.kind = "query"``) on ``jf/{site}/{subject}/**``.
    A selector ``KEYEXPR?t_ns_from=A;t_ns_to=B[;limit=N]`` is answered with the
    messages of the hub's local recording (the MCAP files of its recorder,
    ``params.recording``, read while they are being written: every chunk the
    recorder has flushed, about every second) whose key matches ``KEYEXPR`` and
    whose publish time (the message's ``t_ns``, ns of the shared clock) lies in
    ``[A, B]``, oldest first, at most ``N`` (default ``limit``): the payload
    bytes exactly as recorded, on their original keys. Liveliness records
    (``alive/``) and payloads the recorder kept as invalid are not served.
    Outputs: the replies only.

``catch-up`` (the clinic server, ``CatchUpCore``, pure bookkeeping, driven by
the operator ``CatchUpOperator``):
    Inputs: every hub's ``jf/{site}/{subject}/**`` as it arrives live (raw
    bytes) and the liveliness token ``jf/{site}/{subject}/alive/{forwarder}`` of
    the hub's serving forwarder. A gap is seen when the token goes and comes
    back (the link was down) or when the ``seq`` of an ``imu/`` or ``skeleton/``
    key jumps (samples lost without the token going; an ``imu/{unit}/batch``
    ImuBatch covers the ``seq`` of each of its samples, so consecutive batches
    are no gap). Then, ``settle_s`` later
    (the hub's recorder has flushed what it recorded during the gap), it asks
    the hub ``jf/{site}/{subject}/**?t_ns_from=…;t_ns_to=…`` for the gap's time
    range widened by ``margin_s`` on each side, and republishes each reply that
    the clinic did not already receive: de-duplicated by ``(key, seq)`` for IMU
    samples, IMU batches (their first ``seq``) and skeleton frames and by
    ``(key, payload digest)`` for everything else.
    Outputs: the missed messages, payload bytes unchanged, on their original
    keys; the clinic's recorder (``jf/**``) records them like any message
    (log time = when they came; its missing-``seq`` statistics fill back in).
    The router's access control does not pass these puts on to the hub
    (a hub receives no ``put`` on its own keys but calibrations,
    deploy/zenoh/router.json5), so a hub never records its own samples twice.

    ``CatchUpOperator`` is a plain core on the machine's session: the
    adapter delivers its inputs and sends its queries (a ``Query`` output,
    whose replies come back to ``step``), so nothing waits on a query and no
    second session is opened.

Why the time range and not only the missing ``seq`` ranges: angles,
calibrations and diagnostics carry no ``seq``, and the hub's recording holds
them too; one range per gap fetches all of them, and de-duplication drops the
overlap with what arrived live.
"""

from __future__ import annotations

import glob
import hashlib
import heapq
import logging
import os
import struct
import time
import zlib
from collections import Counter, deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import msgspec
import zstandard

from pipeline import keys
from pipeline.core import Context, Core, Input, Output, Outputs, Presence, Query, Reply, Skip
from pipeline.messages import TimesColumn, sample_count

log = logging.getLogger(__name__)

DEFAULT_LIMIT = 20_000
#: a range whose query fails (or gets no reply) this many times is given up (counted)
MAX_ATTEMPTS = 5
#: kinds whose messages carry a device ``seq`` (de-duplicated by it, gaps seen by it)
SEQ_KINDS = ("imu", "skeleton")


# -- selectors -------------------------------------------------------------------


@dataclass(frozen=True)
class Range:
    """What a catch-up query asks for: ``keyexpr`` with ``t_ns`` in ``[t_from, t_to]``."""

    keyexpr: str
    t_from: int
    t_to: int
    limit: int = DEFAULT_LIMIT
    attempt: int = 0  # the clinic's retries of this range

    def selector(self) -> str:
        return f"{self.keyexpr}?t_ns_from={self.t_from};t_ns_to={self.t_to};limit={self.limit}"


def parse_selector(selector: str, *, max_limit: int = DEFAULT_LIMIT) -> Range:
    """``KEYEXPR?t_ns_from=A;t_ns_to=B[;limit=N]`` (``;`` or ``&`` between
    parameters); raises ``Skip`` with the reason on anything else."""
    keyexpr, _, query = selector.partition("?")
    params: dict[str, str] = {}
    for part in query.replace("&", ";").split(";"):
        if part:
            name, _, value = part.partition("=")
            params[name] = value
    try:
        t_from = int(params["t_ns_from"])
        t_to = int(params["t_ns_to"])
        limit = int(params.get("limit", max_limit))
    except (KeyError, ValueError):
        raise Skip("selector without t_ns_from and t_ns_to") from None
    if t_to < t_from or limit <= 0:
        raise Skip("empty range in selector")
    try:
        keys.intersects(keyexpr, keyexpr)
    except Exception:
        raise Skip("bad key expression in selector") from None
    return Range(keyexpr, t_from, t_to, min(limit, max_limit))


# -- reading a recording while it is written ---------------------------------------

_MAGIC = b"\x89MCAP0\r\n"
_OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_FOOTER = 0x04, 0x05, 0x06, 0x02
_HEAD = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")


#: publish times further apart than this split a chunk's span in two
SPAN_GAP_NS = 1_000_000_000


@dataclass
class _Chunk:
    offset: int  # of the chunk's record body in the file
    length: int
    #: the publish times of its messages, as disjoint spans ``(first, last)``,
    #: oldest first: a chunk of the clinic's recording written while it catches
    #: up holds samples of now and republished ones of minutes ago, and a
    #: query for neither time need not read it
    spans: list[tuple[int, int]]

    def start_in(self, t_from: int, t_to: int) -> int | None:
        """The earliest publish time this chunk may hold in [t_from, t_to], or
        None when it holds none there."""
        for lo, hi in self.spans:
            if hi >= t_from and lo <= t_to:
                return max(lo, t_from)
        return None


def _spans(times: list[int]) -> list[tuple[int, int]]:
    times.sort()
    out: list[tuple[int, int]] = []
    for t in times:
        if out and t - out[-1][1] <= SPAN_GAP_NS:
            out[-1] = (out[-1][0], t)
        else:
            out.append((t, t))
    return out


@dataclass
class _File:
    path: Path
    scanned: int = len(_MAGIC)  # offset of the first record not yet indexed
    done: bool = False  # the footer was read: the file is complete
    channels: dict[int, tuple[str, bool]] = field(default_factory=dict)  # id -> (topic, serve)
    chunks: list[_Chunk] = field(default_factory=list)


class RecordingIndex:
    """The messages of a recorder's MCAP files, by publish time, read as they grow.

    ``paths`` (a callable) lists the files; each is indexed incrementally: the
    complete top-level records after the last indexed one are read (a record
    cut at the end of a file being written is left for next time), each chunk
    decompressed once to learn its channels and its publish-time span. A
    query decompresses only the chunks whose span meets its range. Files from
    a recorder killed mid-write are read up to their last complete chunk.
    """

    def __init__(self, paths: Callable[[], list[Path]]) -> None:
        self._paths = paths
        self._files: dict[Path, _File] = {}
        self._dctx = zstandard.ZstdDecompressor()
        self.errors: Counter[str] = Counter()

    def refresh(self) -> None:
        for path in self._paths():
            f = self._files.get(path)
            if f is None:
                f = self._files[path] = _File(path)
            if not f.done:
                self._scan(f)

    def _scan(self, f: _File) -> None:
        try:
            size = f.path.stat().st_size
            with open(f.path, "rb") as fh:
                if size < len(_MAGIC):
                    return  # just created: nothing written yet
                if f.scanned == len(_MAGIC) and fh.read(len(_MAGIC)) != _MAGIC:
                    self.errors["not an MCAP file"] += 1
                    f.done = True
                    return
                fh.seek(f.scanned)
                pos = f.scanned
                while pos + _HEAD.size <= size:
                    head = fh.read(_HEAD.size)
                    op, n = _HEAD.unpack(head)
                    body = pos + _HEAD.size
                    if body + n > size:
                        break  # being written: next time
                    if op == _OP_CHUNK:
                        self._index_chunk(f, fh.read(n), body)
                    elif op == _OP_CHANNEL:
                        self._channel(f, fh.read(n))
                    elif op == _OP_FOOTER:
                        f.done = True
                        pos = body + n
                        break
                    else:
                        fh.seek(n, os.SEEK_CUR)
                    pos = body + n
                f.scanned = pos
        except (OSError, ValueError, struct.error, zstandard.ZstdError) as e:
            self.errors[type(e).__name__] += 1
            log.warning("forwarder: %s unreadable after offset %d: %s", f.path, f.scanned, e)
            f.done = True

    def _channel(self, f: _File, body: bytes) -> None:
        cid, _schema = struct.unpack_from("<HH", body, 0)
        (n,) = struct.unpack_from("<I", body, 4)
        topic = body[8 : 8 + n].decode()
        p = 8 + n
        (n,) = struct.unpack_from("<I", body, p)
        p += 4 + n
        (mlen,) = struct.unpack_from("<I", body, p)
        invalid = b"jointflow.invalid" in body[p + 4 : p + 4 + mlen]
        f.channels[cid] = (topic, not invalid and _served(topic))

    def _records(self, body: bytes) -> bytes:
        # chunk: start u64, end u64, uncompressed size u64, crc u32, compression, records
        size, crc = struct.unpack_from("<QI", body, 16)
        (clen,) = struct.unpack_from("<I", body, 28)
        compression = body[32 : 32 + clen].decode()
        p = 32 + clen
        (rlen,) = struct.unpack_from("<Q", body, p)
        raw = body[p + 8 : p + 8 + rlen]
        if compression == "zstd":
            data = self._dctx.decompress(raw, max_output_size=size)
        elif compression == "":
            data = raw
        else:
            raise ValueError(f"chunk compression {compression!r} not supported")
        if crc and zlib.crc32(data) != crc:
            raise ValueError("chunk CRC mismatch")
        return bytes(data)

    def _index_chunk(self, f: _File, body: bytes, offset: int) -> None:
        data = self._records(body)
        times: list[int] = []
        p, end = 0, len(data)
        while p < end:
            op, n = _HEAD.unpack_from(data, p)
            b = p + _HEAD.size
            if op == _OP_MESSAGE:
                times.append(_MSG.unpack_from(data, b)[3])
            elif op == _OP_CHANNEL:
                self._channel(f, data[b : b + n])
            p = b + n
        if times:
            f.chunks.append(_Chunk(offset, len(body), _spans(times)))

    def messages(self, want: Range, limit: int | None = None) -> Iterator[tuple[str, int, bytes]]:
        """``(key, t_ns, payload)`` in ``want``, sorted by ``t_ns`` (ties in file order).

        Only the chunks with a span of publish times in the range are read.
        With ``limit``: at least the ``limit`` oldest (all, when there are
        fewer), reading no more chunks than that needs. Chunks are read by
        their earliest publish time in the range, and the reading stops once
        ``limit`` messages are found and the next chunk starts after the
        ``limit``-th oldest of them. A page of a catch-up thus reads about a page of the
        recording, not everything after it: without the limit a 10-minute
        outage (≈ 1.2 M messages, 60 pages) was quadratic in its length.
        """
        self.refresh()
        todo = sorted(
            (start, fi, c.offset, f, c)
            for fi, f in enumerate(self._files.values())
            for c in f.chunks
            if (start := c.start_in(want.t_from, want.t_to)) is not None
        )
        matches: dict[str, bool] = {}
        found: list[tuple[int, int, int, int, str, bytes]] = []
        handles: dict[Path, Any] = {}
        try:
            for start, fi, _off, f, c in todo:
                if limit is not None and len(found) >= limit:
                    nth = heapq.nsmallest(limit, (m[0] for m in found))[-1]
                    if start > nth:
                        break  # every message up to the limit-th oldest is read
                try:
                    fh = handles.get(f.path)
                    if fh is None:
                        fh = handles[f.path] = open(f.path, "rb")  # noqa: SIM115 - closed below
                    fh.seek(c.offset)
                    data = self._records(fh.read(c.length))
                    found.extend(self._matching(f, fi, c.offset, data, want, matches))
                except (OSError, ValueError, struct.error, zstandard.ZstdError) as e:
                    self.errors[type(e).__name__] += 1
                    log.warning("forwarder: reading %s at %d: %s", f.path, c.offset, e)
        finally:
            for fh in handles.values():
                fh.close()
        found.sort(key=lambda m: m[:4])
        for pub, _fi, _off, _pos, topic, payload in found:
            yield topic, pub, payload

    def count_new(self, want: Range, seen: set[tuple[Path, int]]) -> int:
        """How many messages in ``want`` the chunks not in ``seen`` hold (they
        are added to it): a watcher's running count of a growing recording,
        each chunk read once (a written chunk never changes)."""
        self.refresh()
        n = 0
        for fi, f in enumerate(self._files.values()):
            for c in f.chunks:
                if (f.path, c.offset) in seen or c.start_in(want.t_from, want.t_to) is None:
                    continue
                try:
                    with open(f.path, "rb") as fh:
                        fh.seek(c.offset)
                        data = self._records(fh.read(c.length))
                    n += sum(1 for _ in self._matching(f, fi, c.offset, data, want, {}))
                except (OSError, ValueError, struct.error, zstandard.ZstdError) as e:
                    self.errors[type(e).__name__] += 1
                    continue
                seen.add((f.path, c.offset))
        return n

    @staticmethod
    def _matching(
        f: _File, fi: int, offset: int, data: bytes, want: Range, matches: dict[str, bool]
    ) -> Iterator[tuple[int, int, int, int, str, bytes]]:
        """The messages of one decompressed chunk in ``want``: (publish time,
        file, chunk, position: the sort key; key, payload)."""
        p, end = 0, len(data)
        while p < end:
            op, n = _HEAD.unpack_from(data, p)
            b = p + _HEAD.size
            if op == _OP_MESSAGE:
                cid, _seq, _log, pub = _MSG.unpack_from(data, b)
                if want.t_from <= pub <= want.t_to:
                    topic, serve = f.channels.get(cid, ("", False))
                    ok = matches.get(topic)
                    if ok is None:
                        ok = matches[topic] = serve and keys.intersects(want.keyexpr, topic)
                    if ok:
                        yield pub, fi, offset, p, topic, data[b + 22 : b + n]
            p = b + n


def _served(topic: str) -> bool:
    try:
        return keys.parse(topic).kind != "alive"
    except ValueError:
        return False


def recording_files(out: Path) -> list[Path]:
    """The files a recorder with output ``out`` writes: ``NAME.mcap``, after a
    restart ``NAME-1.mcap`` …, rotated ``NAME_0000.mcap`` … (not ``-recovered``)."""
    pattern = str(out.with_name(f"{glob.escape(out.stem)}*{out.suffix or '.mcap'}"))
    return sorted(
        Path(p)
        for p in glob.glob(pattern)
        if "-recovered" not in Path(p).name and Path(p).is_file()
    )


# -- the hub side ---------------------------------------------------------------------


class ServeCore(Core):
    """The home hub's forwarder: answers catch-up queries from its recording."""

    def __init__(
        self, name: str, *, keyexpr: str, index: RecordingIndex, limit: int = DEFAULT_LIMIT
    ) -> None:
        super().__init__(name)
        self.keyexpr = keyexpr
        self.index = index
        self.limit = limit
        self.queries = 0
        self.served = 0

    def inputs(self) -> Sequence[Input]:
        return [Input(self.keyexpr, kind="query")]

    def answer(self, selector: str) -> Outputs:
        want = parse_selector(selector, max_limit=self.limit)
        self.queries += 1
        for n, (key, _t, payload) in enumerate(self.index.messages(want, want.limit)):
            if n >= want.limit:
                break
            self.served += 1
            yield key, payload

    def notes(self) -> dict[str, str]:
        out = {"queries": str(self.queries), "served": str(self.served)}
        if self.index.errors:
            out["read_errors"] = str(sum(self.index.errors.values()))
        return out


# -- the clinic side --------------------------------------------------------------------


class _Ident(msgspec.Struct):
    t_ns: int | None = None
    seq: int | None = None
    ts_ns: TimesColumn = b""  # a batch's sample times (docs/deviations.md item 9)


_ident = msgspec.json.Decoder(_Ident)
Ident = tuple[str, int]


def _decode(kind: str, payload: bytes) -> tuple[Ident, int | None, int | None, int]:
    try:
        m = _ident.decode(payload)
    except msgspec.DecodeError:
        m = _Ident()
    if kind in SEQ_KINDS and m.seq is not None:
        return ("seq", m.seq), m.t_ns, m.seq, sample_count(m.ts_ns) or 1
    digest = int.from_bytes(hashlib.blake2b(payload, digest_size=8).digest(), "big")
    return ("d", digest), m.t_ns, None, 1


def ident(kind: str, payload: bytes) -> tuple[Ident, int | None, int | None]:
    """``(id, t_ns, seq)`` of a payload: the id is ``("seq", seq)`` for IMU
    samples and skeleton frames, else a digest of the payload bytes (which
    the forwarder serves unchanged): angles, calibrations and diagnostics
    have no ``seq``, and ``t_ns`` alone is not unique on every key (two
    calibration states may share a sample's time). An ImuBatch
    (``imu/{unit}/batch``) is identified by its first sample's ``seq`` (a
    driver's batches never share one), its ``t_ns`` is its last sample's."""
    i, t_ns, seq, _n = _decode(kind, payload)
    return i, t_ns, seq


def _kind(key: str) -> str:
    parts = key.split("/")
    return parts[3] if len(parts) > 3 else ""


@dataclass
class _Key:
    last_seq: int | None = None
    last_t: int | None = None


@dataclass
class _Pending:
    t_from: int
    t_to: int
    due_ns: int
    attempt: int = 0
    # a page's continuation: what the pages before it republished (the
    # clinic's recorder may not have written it yet), held for this range only
    carry: frozenset[tuple[str, Ident]] = frozenset()


@dataclass
class _Hub:
    site: str
    subject: str
    prefix: str
    token: str
    alive: bool | None = None
    last_live_ns: int | None = None  # newest t_ns received live from this hub
    lost_from_ns: int | None = None  # the token went: the gap starts here
    pending: list[_Pending] = field(default_factory=list)
    keys: dict[str, _Key] = field(default_factory=dict)


class CatchUpParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The clinic side: ``hubs`` as ``"site/subject"``; ``recording`` is the
    ``out`` of the clinic's recorder on the same machine (what the clinic
    holds, to de-duplicate against)."""

    hubs: list[str]
    recording: str
    role: Literal["catch-up"] = "catch-up"
    forwarder: str = "forwarder"  # the hubs' serving operator (its alive/ token)
    margin_s: float = 2.0
    #: after a hub's token returns, the gap is taken to last this much longer
    #: (measured in the netns test: samples lost live up to 3.5 s after it)
    after_s: float = 10.0
    #: how long after a range's end it is asked: both recorders have flushed it
    #: (they flush about every second)
    lag_s: float = 3.0
    limit: int = DEFAULT_LIMIT
    query_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        if not self.hubs:
            raise ValueError("hubs must name at least one 'site/subject'")
        for h in self.hubs:
            site, sep, subject = h.partition("/")
            if not sep:
                raise ValueError(f"hub {h!r} is not 'site/subject'")
            keys.prefix(site, subject)
        for name in ("margin_s", "after_s", "lag_s", "query_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.limit <= 0:
            raise ValueError(f"limit must be > 0, got {self.limit!r}")


class CatchUpCore:
    """When to ask which hub for what, and which replies the clinic lacks.

    Pure: no zenoh, no clock (``now_ns`` is passed in). Triggers: ``live``
    for each message received live (a ``seq`` jump on an imu/skeleton key is
    a gap), ``presence`` for the hub's forwarder token (gone and back: the
    gap is from the last message before to ``margin_s`` after the return).
    ``due`` gives the ranges to ask now (``lag_s`` after their end, merged
    when they overlap). For each, ``begin`` takes what the clinic's recording
    holds in the range, ``reply`` says whether a reply is new (republish it),
    ``finished`` ends it (a full page asks for the rest).
    """

    def __init__(self, p: CatchUpParams) -> None:
        self.p = p
        self.margin_ns = int(p.margin_s * 1e9)
        self.lag_ns = int(p.lag_s * 1e9)
        self.hubs: dict[str, _Hub] = {}
        for h in p.hubs:
            site, _, subject = h.partition("/")
            prefix = keys.prefix(site, subject)
            token = keys.alive(site, subject, p.forwarder)
            self.hubs[prefix] = _Hub(site, subject, prefix, token)
        self.counts: Counter[str] = Counter()
        self.last_range = ""
        self._have: set[tuple[str, Ident]] = set()
        self._carries: dict[Range, frozenset[tuple[str, Ident]]] = {}  # due ranges' carries
        self._carried: frozenset[tuple[str, Ident]] = frozenset()  # the query's own

    def hub_of(self, key: str) -> _Hub | None:
        return self.hubs.get("/".join(key.split("/")[:3]))

    def live(self, key: str, payload: bytes, now_ns: int) -> None:
        hub = self.hub_of(key)
        kind = _kind(key)
        if hub is None or kind == "alive":
            return
        self.counts["live"] += 1
        _i, t_ns, seq, n = _decode(kind, payload)
        if t_ns is not None and (hub.last_live_ns is None or t_ns > hub.last_live_ns):
            hub.last_live_ns = t_ns
        if seq is None or t_ns is None:
            return
        if now_ns - t_ns > self.margin_ns:
            # not live: a republished sample (the catch-up's own, back through
            # the router) or one held up on the way; gaps are seen on live ones
            self.counts["not live"] += 1
            return
        k = hub.keys.get(key)
        if k is None:
            k = hub.keys[key] = _Key()
        if k.last_seq is None or k.last_t is None:
            k.last_seq, k.last_t = seq + n - 1, t_ns  # a batch: its last sample's
            return
        if t_ns <= k.last_t:
            return  # older than what came live: a republished or late sample
        if seq > k.last_seq + 1:
            self.counts["seq gaps"] += 1
            self._ask(hub, k.last_t - self.margin_ns, t_ns + self.margin_ns)
        # a batch of n samples covers seq … seq + n - 1 (the next one starts after);
        # also a device restart (seq back, time on)
        k.last_seq, k.last_t = seq + n - 1, t_ns

    def presence(self, token: str, alive: bool, now_ns: int) -> None:
        hub = next((h for h in self.hubs.values() if h.token == token), None)
        if hub is None:
            return
        was, hub.alive = hub.alive, alive
        if not alive and was:
            self.counts["hub lost"] += 1
            start = hub.last_live_ns if hub.last_live_ns is not None else now_ns
            hub.lost_from_ns = min(start, now_ns) - self.margin_ns
        elif alive and was is False and hub.lost_from_ns is not None:
            self.counts["hub back"] += 1
            self._ask(hub, hub.lost_from_ns, now_ns + int(self.p.after_s * 1e9))
            hub.lost_from_ns = None

    def _ask(self, hub: _Hub, t_from: int, t_to: int, due_ns: int | None = None) -> None:
        due = t_to + self.lag_ns if due_ns is None else due_ns
        for r in hub.pending:
            if t_from <= r.t_to and t_to >= r.t_from:
                r.t_from, r.t_to, r.due_ns = (
                    min(r.t_from, t_from),
                    max(r.t_to, t_to),
                    max(r.due_ns, due),
                )
                return
        hub.pending.append(_Pending(t_from, t_to, due))

    def due(self, now_ns: int) -> list[Range]:
        out: list[Range] = []
        for hub in self.hubs.values():
            if hub.alive is False:
                continue  # nobody to ask: the ranges wait for the token
            keep = []
            for r in hub.pending:
                if r.due_ns <= now_ns:
                    prefix = keys.subject_all(hub.site, hub.subject)
                    rng = Range(prefix, r.t_from, r.t_to, self.p.limit, r.attempt)
                    if r.carry:
                        self._carries[rng] = self._carries.get(rng, frozenset()) | r.carry
                    out.append(rng)
                else:
                    keep.append(r)
            hub.pending = keep
        return out

    def begin(self, want: Range, recorded: Iterator[tuple[str, int, bytes]]) -> None:
        """What the clinic's recording holds in ``want`` (key, t_ns, payload)."""
        self._have = {(key, ident(_kind(key), payload)[0]) for key, _t, payload in recorded}
        # Another range may have been asked since this one's previous page:
        # the carry is this range's, not the last query's.
        self._carried = self._carries.pop(want, frozenset())
        self._have |= self._carried

    def reply(self, want: Range, key: str, payload: bytes) -> bool:
        """Whether a reply is new to the clinic (then it counts as held)."""
        kind = _kind(key)
        if self.hub_of(key) is None or not keys.intersects(want.keyexpr, key) or kind == "alive":
            self.counts["reply outside the hub"] += 1
            return False
        i, t_ns, _seq = ident(kind, payload)
        if t_ns is not None and not want.t_from <= t_ns <= want.t_to:
            self.counts["reply outside the range"] += 1
            return False
        if (key, i) in self._have:
            self.counts["already held"] += 1
            return False
        self._have.add((key, i))
        self.counts["caught up"] += 1
        return True

    def finished(self, want: Range, replies: int, last_t: int | None, now_ns: int) -> None:
        """A query is over: a full page (``limit`` replies) asks for the rest,
        from its last ``t_ns`` on (what was republished at that time is kept)."""
        self.counts["queries"] += 1
        self.last_range = f"{want.keyexpr} {want.t_from}..{want.t_to}: {replies}"
        hub = self.hub_of(want.keyexpr)
        if replies >= want.limit and last_t is not None and hub is not None:
            self.counts["pages"] += 1
            nxt = max(last_t, want.t_from + 1)
            carry = frozenset((k, i) for k, i in self._have if k.startswith(hub.prefix + "/"))
            hub.pending.append(_Pending(nxt, want.t_to, now_ns, carry=carry))
        self._have = set()

    def failed(self, want: Range, now_ns: int) -> None:
        """A query failed or got no reply at all (the hub's link died while it
        was asked: a live hub's recording always holds something in a gap's
        range): asked again ``lag_s`` later, or when the hub is back, at most
        ``MAX_ATTEMPTS`` times."""
        self.counts["queries failed"] += 1
        hub = self.hub_of(want.keyexpr)
        if hub is not None and want.attempt + 1 < MAX_ATTEMPTS:
            hub.pending.append(
                _Pending(
                    want.t_from,
                    want.t_to,
                    now_ns + self.lag_ns,
                    want.attempt + 1,
                    carry=self._carried,
                )
            )
        elif hub is not None:
            self.counts["ranges given up"] += 1
        self._have = set()

    def notes(self) -> dict[str, str]:
        out = {name.replace(" ", "_"): str(n) for name, n in sorted(self.counts.items())}
        if self.last_range:
            out["last_query"] = self.last_range
        return out


class CatchUpOperator(Core):
    """Runs ``CatchUpCore`` on the machine's session, through the adapter.

    Inputs: each hub's ``jf/{site}/{subject}/**`` as it arrives (raw bytes,
    lossless) and its forwarder's liveliness token. Every tick the ranges
    come due are queued; one page is asked at a time (a ``Query``) and its
    replies come to ``step`` among the live samples. When the page is in, it
    is matched against what the clinic's recording holds and the new replies
    are republished on the machine's session, so the clinic's recorder on it
    records them. De-duplication is against the clinic recorder's files
    (what the clinic really holds), not against the live input.
    """

    tick_period_s = 0.1

    def __init__(self, name: str, p: CatchUpParams, *, recording: RecordingIndex) -> None:
        super().__init__(name)
        self.p = p
        self.core = CatchUpCore(p)
        self.recording = recording
        self._todo: deque[Range] = deque()
        self._asking: Range | None = None
        self._page: list[tuple[str, bytes, int | None]] = []
        self._asked_at = 0.0

    def inputs(self) -> Sequence[Input]:
        out: list[Input] = []
        for hub in self.core.hubs.values():
            out.append(Input(keys.subject_all(hub.site, hub.subject)))
            out.append(Input(hub.token, kind="liveliness"))
        return out

    def outputs(self) -> Sequence[str]:
        return [keys.subject_all(h.site, h.subject) for h in self.core.hubs.values()]

    def notes(self) -> dict[str, str]:
        return self.core.notes()

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if isinstance(msg, bytes):
            self.core.live(key, msg, recv_ns)
        elif isinstance(msg, Presence):
            self.core.presence(key, msg.alive, recv_ns)
        elif isinstance(msg, Reply) and self._asking is not None:
            if msg.selector != self._asking.selector():
                return ()  # of a query before a restart
            if msg.done:
                return self._finish(msg.error, recv_ns)
            self._page.append((key, msg.payload, ident(_kind(key), msg.payload)[1]))
        return ()

    def tick(self, now_ns: int) -> Outputs:
        self._todo.extend(self.core.due(now_ns))
        return self._ask()

    def _ask(self) -> list[Output]:
        """The next page to ask, when none is being asked."""
        if self._asking is not None or not self._todo:
            return []
        want = self._asking = self._todo.popleft()
        self._page = []
        self._asked_at = time.monotonic()
        return [(want.selector(), Query(timeout_s=self.p.query_timeout_s))]

    def _finish(self, error: str, now_ns: int) -> list[Output]:
        """A page is in: what the clinic's recording holds in the span its
        replies cover, then the new ones to republish. Reading the clinic's
        recording over the page's span, not the whole range left, keeps a
        page's cost that of a page (a 10-minute outage is some 60 pages)."""
        want, page = self._asking, self._page
        assert want is not None
        self._asking, self._page = None, []
        if error or not page:
            why = f"failed: {error}" if error else "no reply"
            log.warning("%s: catch-up query %s %s; asking again", self.name, want.selector(), why)
            self.core.failed(want, now_ns)
            return self._ask()
        times = [t for _k, _p, t in page if t is not None]
        last_t = max(times) if times else None
        # a reply without t_ns is matched over the whole range, as before
        span_to = last_t if last_t is not None and len(times) == len(page) else want.t_to
        held = Range(want.keyexpr, want.t_from, min(span_to, want.t_to), 2**62)
        self.core.begin(want, self.recording.messages(held))
        out: list[Output] = [(k, p) for k, p, _t in page if self.core.reply(want, k, p)]
        self.core.finished(want, len(page), last_t, now_ns)
        log.warning(
            "%s: caught up %d of %d replies for %s in %.2f s",
            self.name,
            len(out),
            len(page),
            want.selector(),
            time.monotonic() - self._asked_at,
        )
        return [*out, *self._ask()]


# -- factory ------------------------------------------------------------------------------


class ServeParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The hub side: ``recording`` is the ``out`` of the hub's recorder."""

    recording: str
    role: Literal["serve"] = "serve"
    keyexpr: str = ""  # default jf/{site}/{subject}/**
    limit: int = DEFAULT_LIMIT

    def __post_init__(self) -> None:
        if self.limit <= 0:
            raise ValueError(f"limit must be > 0, got {self.limit!r}")


def make(name: str, params: dict[str, Any], ctx: Context) -> Core:
    """Factory for ``kind = "forwarder"``: ``role = "serve"`` (ServeParams) or
    ``role = "catch-up"`` (CatchUpParams)."""
    role = params.get("role", "serve")
    try:
        if role == "serve":
            sp = msgspec.convert(params, ServeParams)
            out = Path(sp.recording)
            if not out.is_absolute():
                out = Path(ctx.base_dir) / out
            keyexpr = sp.keyexpr or keys.subject_all(ctx.site, ctx.subject)
            keys.intersects(keyexpr, keyexpr)
            index = RecordingIndex(lambda: recording_files(out))
            return ServeCore(name, keyexpr=keyexpr, index=index, limit=sp.limit)
        if role == "catch-up":
            cp = msgspec.convert(params, CatchUpParams)
            rec = Path(cp.recording)
            if not rec.is_absolute():
                rec = Path(ctx.base_dir) / rec
            index = RecordingIndex(lambda: recording_files(rec))
            return CatchUpOperator(name, cp, recording=index)
    except msgspec.ValidationError as e:
        raise ValueError(f"forwarder {name}: {e}") from None
    raise ValueError(f"forwarder {name}: role {role!r} is not 'serve' or 'catch-up'")


__all__ = [
    "CatchUpCore",
    "CatchUpOperator",
    "CatchUpParams",
    "Range",
    "RecordingIndex",
    "ServeCore",
    "ServeParams",
    "make",
    "parse_selector",
    "recording_files",
]
