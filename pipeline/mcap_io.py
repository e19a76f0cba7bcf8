"""jointflow's MCAP conventions (docs/contract.md §5), shared by record, replay,
process and recover.

* One channel per zenoh key, topic = the key, message encoding ``json``.
* Schema encoding ``jsonschema``, the schema generated from the msgspec type of
  the key's kind (``pipeline.messages.json_schema``: no ``$ref``, no null
  unions, so Foxglove and Lichtblick display it); see ``message_type``.
* Log time = receive time (or, for ``process``, the log time of the input that
  produced the output), publish time = the message's ``t_ns``; the MCAP
  message ``sequence`` carries ``seq`` of ImuSample / SkeletonFrame (mod 2³²),
  and of an ImuBatch its first sample's ``seq`` (mod 2³²).
* zstd chunks; ``flush()`` closes the chunk in progress, so a file cut short
  (kill -9, a full disk) is readable up to its last flushed chunk by a
  non-seeking reader (``apps/recover.py``).
* Metadata records: ``jointflow`` (software version, who wrote the file),
  ``jointflow.dataflow`` / ``jointflow.session`` (the configuration files, as
  text), ``jointflow.calibration`` (the calibration in force: the latest
  ``calib/`` message per key), ``jointflow.statistics`` (per channel: messages
  and samples written, sequence gaps with the exact missing ranges,
  duplicates, payloads that did not validate). Values are strings (MCAP
  metadata is str → str); statistics are JSON text.
* Batches (``{key}/batch``, docs/deviations.md item 9) are channels like the
  others, typed with their batch type. Their statistics count samples as
  well as messages, and sequence tracking sees an ImuBatch of ``n`` samples
  with ``seq`` = s as the samples s … s+n−1: a gap is between two batches,
  counted in samples, exactly as if the samples had come one by one. A
  batch's columns are binary (base64 in the JSON, docs/contract.md §3.4); a
  batch that comes in the list form of older software is written in the
  binary form, so that its channel holds what the schema describes.
* A payload that does not validate against its key's contract type is still
  recorded, byte for byte, but on a second channel of the same topic without a
  schema (channel metadata ``jointflow.invalid=true``), so that every channel
  with a schema holds only messages that validate against it, and nothing is
  lost. Keys outside the key scheme also go to schemaless ``json`` channels.

Rotation (``max_size_bytes`` / ``max_duration_s``) writes numbered files
``NAME_0000.mcap``, ``NAME_0001.mcap``, ...; each is a whole MCAP file with its
own metadata and statistics. Sequence tracking runs across the files, so the
boundary between two files is not a gap.

Nothing in this module reads the wall clock: given the same messages, the same
bytes come out (``process`` relies on it).
"""

from __future__ import annotations

import bisect
import itertools
import json
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from functools import cache
from pathlib import Path
from typing import IO, Any, NamedTuple

import msgspec
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from msgspec import Struct

import pipeline
from pipeline import keys
from pipeline.core import Presence
from pipeline.messages import (
    BATCH_FOR,
    BATCH_OF,
    SKELETON_JOINTS,
    CalibState,
    FilterDiag,
    ImuBatch,
    ImuSample,
    JointAngle,
    OperatorDiag,
    SkeletonFrame,
    TimesColumn,
    decoder,
    encode,
    json_schema,
    sample_count,
)

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
#: uncompressed bytes per chunk: large enough for zstd to do well and the
#: writer's per-chunk cost to vanish, small enough that ``flush()`` about
#: every second (the recorder) decides the chunk boundaries, not this
CHUNK_SIZE = 4 * 1024 * 1024
#: zstd level of jointflow's files: level 1 compresses this JSON about as well
#: as the library's default 3 (measured: smaller, even) at 4x the speed
ZSTD_LEVEL = 1
#: at most this many missing-sequence ranges are kept per channel (the count
#: ``missed`` stays exact beyond it)
MAX_RANGES = 10_000

_KIND_TYPES: dict[str, type[Struct]] = {
    "imu": ImuSample,
    "skeleton": SkeletonFrame,
    "angle": JointAngle,
    "truth": JointAngle,
    "calib": CalibState,
    "alive": Presence,  # liveliness changes, as the recorder saw them
}


@cache
def message_type(key: str) -> type[Struct] | None:
    """The contract type of the messages on a concrete key, None if unknown.

    ``diag/{operator}`` is OperatorDiag and ``diag/{operator}/filter/{joint}``
    FilterDiag; a ``/batch`` key the batch of its per-sample type; ``alive/``
    is the Presence the recorder writes when a liveliness token appears or
    goes; other diag paths and foreign keys have no type.
    """
    try:
        parsed = keys.parse(key)
    except keys.KeyError_:
        return None
    if parsed.kind == "diag":
        t: type[Struct] | None = None
        if len(parsed.rest) == 1:
            t = OperatorDiag
        elif len(parsed.rest) == 3 and parsed.rest[1] == "filter":
            t = FilterDiag
    else:
        t = _KIND_TYPES.get(parsed.kind)
    if parsed.batch and t is not None:
        return BATCH_FOR.get(t)
    return t


def viewer_schema(msg_type: type[Struct]) -> dict[str, Any]:
    """``json_schema(msg_type)`` in the subset Foxglove and Lichtblick parse.

    Their JSON-schema reader (``parseJsonSchema`` of Foxglove's mcap-support)
    wants every field to have a ``type``, every array an ``items`` object
    with a ``type``, and every object a ``properties`` map. So: fixed-length
    tuples (``Vec3``) become arrays of numbers with min/max items; ``enum``
    fields get their ``type``; maps (``dict[str, ...]``) get ``properties``:
    the 20 skeleton joints for SkeletonFrame's ``joints``/``confidence`` (so
    ``/topic.joints.knee_left[1]`` plots), none elsewhere, the map itself
    still open through ``additionalProperties``.

    A batch's columns are base64 strings (docs/contract.md §3.4): typed
    fields to the viewers, which show the string, not the numbers.
    """

    def fix(node: Any, field: str = "") -> Any:
        if isinstance(node, list):
            return [fix(v) for v in node]
        if not isinstance(node, dict):
            return node
        node = dict(node)
        if "prefixItems" in node:
            items = [fix(i) for i in node.pop("prefixItems")]
            first = items[0] if items else {"type": "number"}
            node["items"] = first if all(i == first for i in items) else {"type": "number"}
            node.setdefault("minItems", len(items))
            node.setdefault("maxItems", len(items))
        elif isinstance(node.get("items"), dict):
            node["items"] = fix(node["items"])
        if "enum" in node and "type" not in node:
            kinds = {type(v) for v in node["enum"]}
            node["type"] = {str: "string", int: "integer", float: "number", bool: "boolean"}.get(
                kinds.pop() if len(kinds) == 1 else str, "string"
            )
        if "properties" in node:
            node["properties"] = {k: fix(v, k) for k, v in node["properties"].items()}
        if node.get("type") == "object" and "properties" not in node:
            extra = node.get("additionalProperties")
            if isinstance(extra, dict):
                extra = node["additionalProperties"] = fix(extra)
                names = SKELETON_JOINTS if field in ("joints", "confidence") else ()
                node["properties"] = {n: extra for n in names}
            else:
                node["properties"] = {}
        return node

    schema: dict[str, Any] = fix(json_schema(msg_type))
    return schema


@cache
def schema_data(msg_type: type[Struct]) -> bytes:
    """The jsonschema bytes of a type (sorted keys: the same bytes every time)."""
    return json.dumps(viewer_schema(msg_type), sort_keys=True, separators=(",", ":")).encode()


#: types whose ``seq`` is tracked (an ImuBatch's covers its samples)
SEQ_TYPES: tuple[type[Struct], ...] = (ImuSample, SkeletonFrame, ImuBatch)
BATCH_TYPES: tuple[type[Struct], ...] = tuple(BATCH_OF)
_BATCH_NAMES = frozenset(t.__name__ for t in BATCH_OF)


class _Span(Struct):
    """What the statistics need of a message, decoded without validating it
    (``recover``, and batches written without validation)."""

    seq: int | None = None
    ts_ns: TimesColumn = b""


_span_decoder = msgspec.json.Decoder(_Span)


def span(payload: bytes) -> tuple[int | None, int]:
    """``(seq, samples)`` of a payload: ``seq`` None where it has none (or
    does not decode), samples the length of a batch's ``ts_ns``, else 1."""
    try:
        m = _span_decoder.decode(payload)
    except msgspec.DecodeError:
        return None, 1
    return m.seq, sample_count(m.ts_ns) or 1


# -- statistics ----------------------------------------------------------------


class ChannelStats(Struct):
    """What was recorded on one topic, and what was seen to be lost.

    ``messages`` counts messages written, ``samples`` the per-sample messages
    they carry (a batch's items; one per message elsewhere; 0 in statistics
    written before batches: read ``samples or messages``). Everything about
    sequence numbers counts samples: ``missed`` the sequence numbers never
    seen between the first and the last, ``missing`` lists them as inclusive
    ranges ``[first, last]``; ``duplicates``: samples seen twice (a ``seq``
    twice in a row, a batch again); ``restarts``: ``seq`` went back to numbers
    never missed (a driver restarted; counted once per restart); ``jumps``:
    ``seq`` jumped further ahead than the time allows (another numbering on
    the key: a second publisher, an injected sample; ``SeqTracker``);
    ``reordered``: missing samples that arrived late (they are then no longer
    missing).
    """

    topic: str
    type: str
    messages: int = 0
    samples: int = 0
    bytes: int = 0
    invalid: int = 0
    first_log_ns: int = 0
    last_log_ns: int = 0
    seq_first: int | None = None
    seq_last: int | None = None
    missed: int = 0
    missing: list[tuple[int, int]] = []
    missing_truncated: bool = False
    duplicates: int = 0
    reordered: int = 0
    restarts: int = 0
    jumps: int = 0


#: a forward jump of ``seq`` is a gap (samples lost) when plausible: at most
#: SEQ_GAP_FLOOR samples, or what SEQ_MAX_RATE_HZ makes in the time since the
#: series' last message (receive time or the messages' own, the longer);
#: beyond, it is another numbering (a second publisher, an injected sample)
SEQ_GAP_FLOOR = 1000
SEQ_MAX_RATE_HZ = 10_000
#: sequences followed per topic; the one seen least recently is forgotten
MAX_SERIES = 16


class _Series:
    """One numbering on a topic: its publisher, last message and when."""

    __slots__ = ("first", "last", "log_ns", "source", "t_ns")

    def __init__(self, source: str, first: int, last: int, log_ns: int, t_ns: int) -> None:
        self.source = source
        self.first = first  # of the last message
        self.last = last
        self.log_ns = log_ns
        self.t_ns = t_ns


class SeqTracker:
    """Follows ``seq`` on one topic and reports gaps to the stats it feeds.

    ``observe(seq, sinks, n)`` takes a message covering the ``n`` sequence
    numbers ``seq`` … ``seq + n - 1`` (an ImuBatch; 1 for a sample): the
    gaps (``missed``, ``missing``, ``seq_first``/``seq_last``) are those of
    the ``n`` samples one by one in that order.

    A topic may carry several numberings at once: a second publisher on the
    key (an injected sample, a misconfigured second driver), a driver
    restarted from 0. Each is a series of its own, so that a gap is counted
    only within one: per publisher where zenoh tells it (``source``), and
    within a publisher, a message starts a new series when its ``seq`` goes
    back to numbers never missed (``restarts``) or jumps further ahead than
    the time since the series' last message allows (``jumps``; SEQ_GAP_FLOOR,
    SEQ_MAX_RATE_HZ). Numbers seen before count as samples: the last message
    again is ``n`` duplicates, a batch that fills part of a gap is reordered
    where it fills and duplicates elsewhere, one that overlaps the end of the
    last is duplicates up to it.
    """

    __slots__ = ("_recent", "_series")

    def __init__(self) -> None:
        self._series: list[_Series] = []  # the most recently seen last
        self._recent: _Series | None = None

    @property
    def last(self) -> int | None:
        """The last ``seq`` of the series seen last."""
        return None if self._recent is None else self._recent.last

    def observe(
        self,
        seq: int,
        sinks: Iterable[ChannelStats],
        n: int = 1,
        *,
        source: str = "",
        log_ns: int = 0,
        t_ns: int = 0,
    ) -> tuple[int, int] | None:
        """Count ``seq`` … ``seq + n - 1`` of publisher ``source`` ("": not
        told), received at ``log_ns``, stamped ``t_ns``; a new gap is returned
        as ``(first, last)`` missing."""
        end = seq + n - 1
        r = self._recent
        if r is not None and seq == r.last + 1 and r.source == source:  # the common case
            r.first, r.last, r.log_ns, r.t_ns = seq, end, log_ns, t_ns
            for s in sinks:
                if s.seq_first is None:  # a new file of a rotated recording
                    s.seq_first = seq
                s.seq_last = end
            return None
        mine = [x for x in self._series if x.source == source]
        if t_ns and any(x.last >= end and x.t_ns > t_ns for x in mine):
            # stamped before a series' message that numbered past it: an old
            # message again (a catch-up, a retransmission), not a restart
            for s in sinks:
                s.duplicates += n - _fill(s, seq, end)
            return None
        below = [x for x in mine if x.last < seq]
        r = max(below, key=lambda x: x.last) if below else None
        if r is not None and seq - r.last - 1 > SEQ_GAP_FLOOR:
            dt_ns = max(log_ns - r.log_ns, t_ns - r.t_ns, 0)
            if seq - r.last - 1 > SEQ_GAP_FLOOR + SEQ_MAX_RATE_HZ * dt_ns // 1_000_000_000:
                for s in sinks:  # a numbering of its own
                    s.jumps += 1
                self._start(source, seq, end, log_ns, t_ns, sinks)
                return None
        if r is None:
            # at or before every series' last: the end of one again, or late
            # samples filling a gap, or a new numbering (a restart)
            r = next(
                (x for x in mine if seq <= x.last < end or (seq, end) == (x.first, x.last)), None
            )
            if r is None:
                filled = [(s, _fill(s, seq, end)) for s in sinks]
                if any(k for _, k in filled):
                    for s, k in filled:
                        if k:
                            s.duplicates += n - k
                    return None
                if mine:
                    for s in sinks:
                        s.restarts += 1
                self._start(source, seq, end, log_ns, t_ns, sinks)
                return None
        self._touch(r)
        last = r.last
        if seq > last + 1:
            r.first, r.last, r.log_ns, r.t_ns = seq, end, log_ns, t_ns
            for s in sinks:
                if s.seq_first is None:
                    s.seq_first = seq
                _add_gap(s, last + 1, seq - 1)
                s.seq_last = end
            return (last + 1, seq - 1)
        if end > last:
            # a batch overlapping the end of the last one: the overlap is late
            # samples where missing, duplicates elsewhere; the rest is new
            r.first, r.last, r.log_ns, r.t_ns = seq, end, log_ns, t_ns
            for s in sinks:
                s.duplicates += last - seq + 1 - _fill(s, seq, last)
                s.seq_last = end
            return None
        for s in sinks:  # the last message again
            s.duplicates += n
        return None

    def _start(
        self, source: str, seq: int, end: int, log_ns: int, t_ns: int, sinks: Iterable[ChannelStats]
    ) -> None:
        if len(self._series) >= MAX_SERIES:
            del self._series[0]
        self._touch(_Series(source, seq, end, log_ns, t_ns))
        for s in sinks:
            if s.seq_first is None:  # the first message, or a new file of a rotated recording
                s.seq_first = seq
            s.seq_last = end

    def _touch(self, r: _Series) -> None:
        if self._recent is not r:
            if r in self._series:
                self._series.remove(r)
            self._series.append(r)
            self._recent = r


def _add_gap(s: ChannelStats, first: int, last: int) -> None:
    """Count ``first`` … ``last`` as missing, less what is missing already (a
    series' gap may lie over another's), keeping ``missing`` sorted."""
    missing = s.missing
    i = bisect.bisect_left(missing, (first, first))
    if i and missing[i - 1][1] >= first:
        i -= 1
    new = []
    while first <= last:
        if i < len(missing) and missing[i][0] <= last:
            a, b = missing[i]
            if a > first:
                new.append((first, a - 1))
            first, i = max(first, b + 1), i + 1
        else:
            new.append((first, last))
            break
    for a, b in new:
        s.missed += b - a + 1
        if len(missing) < MAX_RANGES:
            bisect.insort(missing, (a, b))
        else:
            s.missing_truncated = True


def _fill(s: ChannelStats, first: int, last: int) -> int:
    """Take ``first`` … ``last`` out of the missing ranges; how many were missing."""
    missing = s.missing
    i = max(0, bisect.bisect_right(missing, (first, 2**63)) - 1)
    filled = 0
    while i < len(missing):
        a, b = missing[i]
        if a > last:
            break
        if b < first:
            i += 1
            continue
        pieces = [r for r in ((a, first - 1), (last + 1, b)) if r[0] <= r[1]]
        missing[i : i + 1] = pieces
        filled += min(b, last) - max(a, first) + 1
        i += len(pieces)
    s.missed -= filled
    s.reordered += filled
    return filled


def stats_metadata(stats: Mapping[str, ChannelStats]) -> dict[str, str]:
    """The ``jointflow.statistics`` record: topic → JSON of its ChannelStats."""
    return {topic: msgspec.json.encode(s).decode() for topic, s in sorted(stats.items())}


def stats_from_metadata(record: Mapping[str, str]) -> dict[str, ChannelStats]:
    return {t: msgspec.json.decode(v, type=ChannelStats) for t, v in record.items()}


def format_stats(stats: Mapping[str, ChannelStats], *, title: str = "recorded") -> str:
    """A table a person reads: per channel, written / missed / invalid.

    With batch channels, a ``samples`` column (the per-sample messages the
    batches carry) and the summary line in samples; missed and duplicates
    are samples in every case.
    """
    batches = any(s.type in _BATCH_NAMES for s in stats.values())
    head = ["topic", "messages", *(["samples"] if batches else []), "missed", "dup", "invalid"]
    rows = [(*head, "missing seq")]
    total = [0, 0, 0, 0, 0]
    for topic, s in sorted(stats.items()):
        ranges = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in s.missing[:4])
        if len(s.missing) > 4 or s.missing_truncated:
            ranges += ", ..."
        n = [s.messages, s.samples or s.messages, s.missed, s.duplicates, s.invalid]
        total = [a + b for a, b in zip(total, n, strict=True)]
        if not batches:
            del n[1]
        rows.append((topic, *map(str, n), ranges))
    if not batches:
        del total[1]
    rows.append(("total", *map(str, total), ""))
    cols = len(rows[0])
    widths = [max(len(r[i]) for r in rows) for i in range(cols)]
    if batches:
        line = (
            f"{title}: {total[0]} messages ({total[1]} samples) on {len(stats)} channels, "
            f"{total[2]} lost samples"
        )
    else:
        line = f"{title}: {total[0]} messages on {len(stats)} channels, {total[1]} lost"
    lines = [line]
    for r in rows:
        lines.append(
            "  "
            + "  ".join(
                c.ljust(widths[i]) if i in (0, cols - 1) else c.rjust(widths[i])
                for i, c in enumerate(r)
            ).rstrip()
        )
    return "\n".join(lines)


# -- writing -------------------------------------------------------------------


# -- the writer ------------------------------------------------------------------

MAGIC = b"\x89MCAP0\r\n"
_MSG_RECORD = struct.Struct("<BQHIQQ")


class FastWriter:
    """The mcap library's ``Writer`` (zstd chunks, all indexes, statistics,
    summary offsets, chunk, data-section and summary CRCs), with the
    per-message path rewritten: a message is two appends to a bytearray and
    two to its channel's index list (about 1 µs), where the library's writer
    builds record objects and BytesIO writes per message (about 8 µs, which
    alone would keep ``process`` under 20× real time with three outputs per
    sample). Everything else is serialised by the library's own record
    classes. The same calls give the same bytes as ``mcap.writer.Writer(...,
    compression=ZSTD, enable_data_crcs=True)`` at ``zstd_level=3`` (the
    library's); tests/test_mcap_io.py checks
    it byte for byte, and tests/mcapcheck checks the files independently.

    A full chunk's CRC and compression run on a thread of their own while the
    caller fills the next chunk (zlib and zstd release the GIL: for
    ``process`` at 16 units, about a tenth of its time off the main thread);
    the chunk is written, in order, before anything that follows it in the
    file (the next chunk, a metadata record, ``flush``, ``finish``).
    """

    def __init__(
        self, stream: IO[bytes], *, chunk_size: int = CHUNK_SIZE, zstd_level: int = 3
    ) -> None:
        self._out = stream
        self._chunk_size = chunk_size
        self._zstd_level = zstd_level
        self._pos = 0
        self._crc = 0
        self._chunk = bytearray()
        self._index: dict[int, list[int]] = {}
        self._n = 0  # messages in the chunk in progress
        self._start = 0
        self._end = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._counts: dict[int, int] = {}
        self._messages = 0
        self._first = 0
        self._last = 0
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._packer: ThreadPoolExecutor | None = None
        #: the chunk being packed: (its CRC and compressed bytes), start, end,
        #: message index, uncompressed size
        self._packing: tuple[Future[tuple[int, bytes]], int, int, dict[int, list[int]], int] | None
        self._packing = None

    def _write(self, data: bytes | bytearray) -> None:
        self._out.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    @staticmethod
    def _record(record: McapRecord) -> bytes:
        builder = RecordBuilder()
        record.write(builder)
        data: bytes = builder.end()  # type: ignore[no-untyped-call]
        return data

    def start(self, *, profile: str = "", library: str) -> None:
        self._write(MAGIC)
        self._write(self._record(Header(profile=profile, library=library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        schema = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._schemas[sid] = schema
        self._chunk += self._record(schema)
        if len(self._chunk) > self._chunk_size:
            self._finish_chunk()
        return sid

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        cid = len(self._channels) + 1
        channel = Channel(
            id=cid,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=metadata or {},
        )
        self._channels[cid] = channel
        self._chunk += self._record(channel)
        if len(self._chunk) > self._chunk_size:
            self._finish_chunk()
        return cid

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0
    ) -> None:
        chunk = self._chunk
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index.append(log_time)
        index.append(len(chunk))
        chunk += _MSG_RECORD.pack(5, 22 + len(data), channel_id, sequence, log_time, publish_time)
        chunk += data
        if len(chunk) > self._chunk_size:
            self._finish_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._write_packed()
        record = self._record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(
            MetadataIndex(offset=self._pos, length=len(record), name=name)
        )
        self._write(record)

    def size(self) -> int:
        """Bytes in the file so far, the chunk being packed included (waits for it)."""
        self._write_packed()
        return self._pos

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS."""
        self._finish_chunk()
        self._write_packed()
        self._out.flush()

    def _finish_chunk(self) -> None:
        if not self._index:
            return
        # times and counts from the index lists (log times at even places): no
        # per-message bookkeeping on the hot path
        counts = self._counts
        for cid, entries in self._index.items():
            times = entries[0::2]
            lo, hi = min(times), max(times)
            if self._n == 0:
                self._start, self._end = lo, hi
            else:
                self._start, self._end = min(self._start, lo), max(self._end, hi)
            self._n += len(times)
            counts[cid] = counts.get(cid, 0) + len(times)
        if self._messages == 0:
            self._first, self._last = self._start, self._end
        else:
            self._first, self._last = min(self._first, self._start), max(self._last, self._end)
        self._messages += self._n
        raw = self._chunk
        self._write_packed()  # the chunk before this one
        if self._packer is None:
            self._packer = ThreadPoolExecutor(1, thread_name_prefix="mcap-chunk")
        packed = self._packer.submit(_pack_chunk, raw, self._zstd_level)
        self._packing = (packed, self._start, self._end, self._index, len(raw))
        self._chunk = bytearray()
        self._index = {}
        self._n = 0
        self._start = self._end = 0

    def _write_packed(self) -> None:
        """The chunk being packed, when it is: its record and message indexes."""
        if self._packing is None:
            return
        packed, start, end, index, size = self._packing
        self._packing = None
        crc, compressed = packed.result()
        chunk_start = self._pos
        self._write(
            self._record(
                Chunk(
                    compression="zstd",
                    data=compressed,
                    message_start_time=start,
                    message_end_time=end,
                    uncompressed_crc=crc,
                    uncompressed_size=size,
                )
            )
        )
        chunk_length = self._pos - chunk_start
        offsets: dict[int, int] = {}
        parts = []
        at = self._pos
        for cid, entries in index.items():
            n = len(entries)
            part = struct.pack(f"<BQHI{n}Q", Opcode.MESSAGE_INDEX, 6 + 8 * n, cid, 8 * n, *entries)
            offsets[cid] = at
            at += len(part)
            parts.append(part)
        index_start = self._pos
        self._write(b"".join(parts))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._pos - index_start,
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=size,
            )
        )

    def finish(self) -> None:
        """Summary (schemas, channels, statistics, indexes, offsets), footer, magic."""
        self._finish_chunk()
        self._write_packed()
        if self._packer is not None:
            self._packer.shutdown()
            self._packer = None
        self._write(self._record(DataEnd(data_section_crc=self._crc)))
        summary_start = self._pos
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Iterable[McapRecord]) -> None:
            start = builder.count
            for r in records:
                r.write(builder)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + start,
                    group_length=builder.count - start,
                )
            )

        stats = Statistics(
            attachment_count=0,
            channel_count=len(self._channels),
            channel_message_counts=dict(self._counts),
            chunk_count=len(self._chunk_indexes),
            message_count=self._messages,
            metadata_count=len(self._metadata_indexes),
            message_start_time=self._first,
            message_end_time=self._last,
            schema_count=len(self._schemas),
        )
        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary = builder.end()  # type: ignore[no-untyped-call]
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc
        )
        self._out.write(summary)
        self._out.write(
            self._record(
                Footer(
                    summary_start=summary_start,
                    summary_offset_start=summary_offset_start,
                    summary_crc=crc,
                )
            )
        )
        self._out.write(MAGIC)


def _pack_chunk(raw: bytearray, level: int) -> tuple[int, bytes]:
    """A chunk's records: their CRC and their zstd compression (on the packer's thread)."""
    return zlib.crc32(raw), zstandard.compress(raw, level)


class _Chan(NamedTuple):
    id: int
    decoder: Any  # messages.decoder(type) (a batch type's: BatchDecoder), None: not validated
    track_seq: bool
    batch: bool  # messages carry several samples (``ts_ns``)
    #: the statistics it feeds: the recording's and the file's (a new _Chan per file)
    sinks: tuple[ChannelStats, ChannelStats]
    tracker: SeqTracker


def rotated_path(path: Path, index: int) -> Path:
    """``NAME.mcap`` → ``NAME_0003.mcap``."""
    return path.with_name(f"{path.stem}_{index:04d}{path.suffix or '.mcap'}")


class McapSink:
    """Writes messages into one MCAP recording, rotated into numbered files.

    ``write(key, payload, log_ns, publish_ns, source)`` keeps the payload
    bytes as given; ``source`` is the publisher where zenoh tells it (its
    ``seq`` is a series of its own: ``SeqTracker``). With ``validate`` each
    payload on a key of known type is decoded with the contract type (one
    reused msgspec decoder per type): a payload that does not validate goes
    to the topic's schemaless channel, and ``seq`` of IMU samples, IMU
    batches (all their samples' numbers) and skeleton frames feeds the gap
    statistics; ``publish_ns`` None takes the message's ``t_ns``. Without
    ``validate`` (``process``, whose outputs are built by the contract types)
    payloads are
    written as they are and ``publish_ns`` must be given.

    ``metadata`` is written at the start of every file; ``calibration`` holds
    the latest payload seen per ``calib/`` key and goes into each file's
    ``jointflow.calibration`` record when it closes (with ``statistics``).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        max_size_bytes: int | None = None,
        max_duration_s: float | None = None,
        chunk_size: int = CHUNK_SIZE,
        validate: bool = True,
        library: str | None = None,
        opener: Callable[[Path], IO[bytes]] | None = None,
    ) -> None:
        self.path = Path(path)
        self._metadata = {k: dict(v) for k, v in (metadata or {}).items()}
        self._max_size = max_size_bytes
        self._max_duration_ns = None if max_duration_s is None else int(max_duration_s * 1e9)
        self._rotating = max_size_bytes is not None or max_duration_s is not None
        self._chunk_size = chunk_size
        self._validate = validate
        self._library = library or f"jointflow {pipeline.__version__}"
        self._opener = opener or (lambda p: open(p, "wb"))  # noqa: SIM115
        self.paths: list[Path] = []
        #: statistics of the whole recording (all files), per topic
        self.stats: dict[str, ChannelStats] = {}
        #: statistics of the file being written
        self.file_stats: dict[str, ChannelStats] = {}
        self.calibration: dict[str, str] = {}
        #: called as ``on_gap(key, first_missing, last_missing)`` when a gap is seen
        self.on_gap: Callable[[str, int, int], None] | None = None
        self._trackers: dict[str, SeqTracker] = {}
        self._channels: dict[str, _Chan] = {}
        self._invalid_channels: dict[str, int] = {}
        self._schemas: dict[type[Struct], int] = {}
        self._file: IO[bytes] | None = None
        self._writer: FastWriter | None = None
        self._file_start_ns: int | None = None
        self._since_size_check = 0
        self.closed = False
        self._open_next()

    # the hot path ---------------------------------------------------------

    def write(
        self, key: str, payload: bytes, log_ns: int, publish_ns: int | None = None, source: str = ""
    ) -> None:
        if self._rotating:
            self._maybe_rotate(log_ns)
        chan = self._channels.get(key)
        if chan is None:
            chan = self._open_channel(key)
        writer = self._writer
        assert writer is not None
        sequence = 0
        n = 1
        if chan.decoder is not None:
            try:
                if chan.batch:
                    msg, lists = chan.decoder.decode_form(payload)
                    if lists:  # an older publisher's list form: its channel is binary
                        payload = encode(msg)
                    n = len(msg)
                else:
                    msg = chan.decoder.decode(payload)
            except msgspec.DecodeError:
                self._write_invalid(key, payload, log_ns, publish_ns)
                return
            if publish_ns is None:
                publish_ns = msg.t_ns
            if chan.track_seq:
                seq = msg.seq
                sequence = seq & 0xFFFFFFFF
                gap = chan.tracker.observe(
                    seq, chan.sinks, n, source=source, log_ns=log_ns, t_ns=msg.t_ns
                )
                if gap is not None and self.on_gap is not None:
                    self.on_gap(key, *gap)
            if key in self.calibration or type(msg) is CalibState:
                self.calibration[key] = payload.decode()
        elif chan.batch:  # not validated: what the statistics need only
            n = span(payload)[1]
        writer.add_message(chan.id, log_ns, payload, publish_ns or 0, sequence)
        for s in chan.sinks:
            if s.messages == 0:
                s.first_log_ns = log_ns
            s.messages += 1
            s.samples += n
            s.bytes += len(payload)
            s.last_log_ns = log_ns

    def channel(self, key: str) -> tuple[FastWriter, int]:
        """The writer and channel id of ``key`` in the file being written, for
        callers that write many messages with their own cache (``process``):
        ``writer.add_message(cid, log_ns, payload, publish_ns)`` skips
        validation, rotation and the per-topic statistics. Invalidated by
        rotation (``process`` does not rotate)."""
        chan = self._channels.get(key) or self._open_channel(key)
        assert self._writer is not None
        return self._writer, chan.id

    def write_many(self, items: Iterable[tuple[str, bytes, int, int]]) -> None:
        """``(key, payload, log_ns, publish_ns)`` items, without validation."""
        for key, payload, log_ns, publish_ns in items:
            self.write(key, payload, log_ns, publish_ns)

    def add_metadata(self, name: str, record: Mapping[str, str]) -> None:
        """A metadata record in the file being written."""
        assert self._writer is not None
        self._writer.add_metadata(name, dict(record))

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS: after
        this, a kill -9 loses nothing written so far."""
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> dict[str, ChannelStats]:
        """Write statistics and calibration, the summary and the footer."""
        if not self.closed:
            self._close_file()
            self.closed = True
        return self.stats

    def __enter__(self) -> McapSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # the rest -------------------------------------------------------------

    def _open_next(self) -> None:
        path = rotated_path(self.path, len(self.paths)) if self._rotating else self.path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self._opener(path)
        self.paths.append(path)
        writer = FastWriter(self._file, chunk_size=self._chunk_size, zstd_level=ZSTD_LEVEL)
        writer.start(profile="", library=self._library)
        for name, record in self._metadata.items():
            writer.add_metadata(name, record)
        self._writer = writer
        self._channels.clear()
        self._invalid_channels.clear()
        self._schemas.clear()
        self.file_stats = {}
        self._file_start_ns = None

    def _close_file(self) -> None:
        writer, f = self._writer, self._file
        if writer is None or f is None:
            return
        self._writer = self._file = None
        try:
            writer.add_metadata("jointflow.statistics", stats_metadata(self.file_stats))
            if self.calibration:
                writer.add_metadata("jointflow.calibration", dict(sorted(self.calibration.items())))
            writer.finish()
        finally:
            f.close()

    def _maybe_rotate(self, log_ns: int) -> None:
        if self._file_start_ns is None:
            self._file_start_ns = log_ns
            return
        due = (
            self._max_duration_ns is not None
            and log_ns - self._file_start_ns >= self._max_duration_ns
        )
        if not due and self._max_size is not None:
            self._since_size_check += 1
            if self._since_size_check >= 256:
                self._since_size_check = 0
                assert self._writer is not None
                due = self._writer.size() >= self._max_size
        if due and self.file_stats:
            start = log_ns
            if self._max_duration_ns is not None:  # files cover whole windows of time
                windows = (log_ns - self._file_start_ns) // self._max_duration_ns
                start = self._file_start_ns + max(1, windows) * self._max_duration_ns
                start = min(start, log_ns)
            self._close_file()
            self._open_next()
            self._file_start_ns = start

    def _schema_id(self, msg_type: type[Struct]) -> int:
        sid = self._schemas.get(msg_type)
        if sid is None:
            assert self._writer is not None
            sid = self._writer.register_schema(
                msg_type.__name__, SCHEMA_ENCODING, schema_data(msg_type)
            )
            self._schemas[msg_type] = sid
        return sid

    def _open_channel(self, key: str) -> _Chan:
        assert self._writer is not None
        msg_type = message_type(key)
        sid = 0 if msg_type is None else self._schema_id(msg_type)
        cid = self._writer.register_channel(key, MESSAGE_ENCODING, sid)
        dec = decoder(msg_type) if (msg_type is not None and self._validate) else None
        type_name = msg_type.__name__ if msg_type is not None else ""
        if key not in self.stats:
            self.stats[key] = ChannelStats(topic=key, type=type_name)
            self._trackers[key] = SeqTracker()
        self.file_stats.setdefault(key, ChannelStats(topic=key, type=type_name))
        chan = _Chan(
            cid,
            dec,
            dec is not None and msg_type in SEQ_TYPES,
            msg_type in BATCH_TYPES,
            (self.stats[key], self.file_stats[key]),
            self._trackers[key],
        )
        self._channels[key] = chan
        return chan

    def _write_invalid(self, key: str, payload: bytes, log_ns: int, publish_ns: int | None) -> None:
        assert self._writer is not None
        cid = self._invalid_channels.get(key)
        if cid is None:
            cid = self._writer.register_channel(
                key, MESSAGE_ENCODING, 0, {"jointflow.invalid": "true"}
            )
            self._invalid_channels[key] = cid
        self._writer.add_message(cid, log_ns, payload, publish_ns or 0, 0)
        for s in (self.stats[key], self.file_stats[key]):
            s.invalid += 1
            s.bytes += len(payload)


# -- reading -------------------------------------------------------------------


class LogMessage(NamedTuple):
    topic: str
    log_ns: int
    publish_ns: int
    data: bytes
    sequence: int


class FileInfo(NamedTuple):
    metadata: dict[str, dict[str, str]]
    channels: dict[int, Channel]
    schemas: dict[int, Schema]
    message_count: int
    start_ns: int
    end_ns: int
    #: per channel id
    counts: dict[int, int]


def read_info(path: str | Path) -> FileInfo:
    """Summary of a whole file (it must have a footer: see ``recover``)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise ValueError(f"{path}: no summary section (cut short? try `jointflow recover`)")
        metadata: dict[str, dict[str, str]] = {}
        for m in reader.iter_metadata():
            metadata[m.name] = dict(m.metadata)
        st = summary.statistics
        return FileInfo(
            metadata=metadata,
            channels=dict(summary.channels),
            schemas=dict(summary.schemas),
            message_count=st.message_count if st else 0,
            start_ns=st.message_start_time if st else 0,
            end_ns=st.message_end_time if st else 0,
            counts=dict(st.channel_message_counts) if st else {},
        )


_MSG_HEAD = struct.Struct("<HIQQ")
_RECORD_HEAD = struct.Struct("<BQ")
_OP_MESSAGE = 0x05


def iter_messages(
    path: str | Path,
    *,
    topics: Callable[[str], bool] | None = None,
    start_ns: int | None = None,
    end_ns: int | None = None,
) -> Iterator[LogMessage]:
    """Messages in log-time order (ties in file order), from a whole file.

    The common case, a file whose chunks do not overlap in time (anything the
    recorder or ``process`` wrote), is read chunk by chunk with a tight parser
    (about 1 µs a message); otherwise the mcap library's reader merges the
    chunks by log time. ``end_ns`` is exclusive.
    """
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            raise ValueError(f"{path}: no summary section (cut short? try `jointflow recover`)")
        chans = summary.channels
        wanted = {cid: topics is None or topics(c.topic) for cid, c in chans.items()}
        if not summary.chunk_indexes:  # empty, or written without chunks
            yield from _iter_library(reader, chans, wanted, start_ns, end_ns)
            return
        chunk_list = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        ordered = all(
            a.message_end_time <= b.message_start_time for a, b in itertools.pairwise(chunk_list)
        )
        if not ordered:
            yield from _iter_library(reader, chans, wanted, start_ns, end_ns)
            return
        lo = -1 if start_ns is None else start_ns
        hi = 2**64 if end_ns is None else end_ns
        todo = [c for c in chunk_list if c.message_end_time >= lo and c.message_start_time < hi]
        with ThreadPoolExecutor(1, thread_name_prefix="mcap-read") as unpacker:
            # the next chunk is read, decompressed and checked (GIL released)
            # while this one is parsed and consumed
            ahead = [unpacker.submit(_unpack_chunk, f, c.chunk_start_offset, c.chunk_length)
                     for c in todo[:1]]  # fmt: skip
            for k in range(len(todo)):
                data = ahead.pop().result()
                if k + 1 < len(todo):
                    c = todo[k + 1]
                    ahead.append(
                        unpacker.submit(_unpack_chunk, f, c.chunk_start_offset, c.chunk_length)
                    )
                items: list[LogMessage] = []
                sorted_ = True
                prev = -1
                for cid, seq, log_ns, pub_ns, payload in _records(data):
                    if log_ns < prev:
                        sorted_ = False
                    prev = log_ns
                    if lo <= log_ns < hi and wanted.get(cid, False):
                        items.append(LogMessage(chans[cid].topic, log_ns, pub_ns, payload, seq))
                if not sorted_:
                    items.sort(key=lambda m: m.log_ns)  # stable: ties stay in file order
                yield from items


def _unpack_chunk(f: IO[bytes], offset: int, length: int) -> bytes:
    """A chunk's records, decompressed and checked against its CRC."""
    f.seek(offset)
    record = f.read(length)
    # chunk record: opcode u8, length u64, start u64, end u64, size u64, crc u32,
    # compression str (u32 length), records bytes (u64 length)
    pos = 1 + 8 + 8 + 8
    (uncompressed_size, crc) = struct.unpack_from("<QI", record, pos)
    pos += 12
    (clen,) = struct.unpack_from("<I", record, pos)
    pos += 4
    compression = record[pos : pos + clen].decode()
    pos += clen
    (rlen,) = struct.unpack_from("<Q", record, pos)
    pos += 8
    raw = record[pos : pos + rlen]
    if compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=uncompressed_size)
    elif compression == "":
        data = raw
    else:
        import lz4.frame  # type: ignore[import-untyped]

        data = lz4.frame.decompress(raw)
    if crc != 0 and zlib.crc32(data) != crc:
        raise ValueError(f"chunk at offset {offset}: CRC mismatch")
    return data


def _records(data: bytes) -> list[tuple[int, int, int, int, bytes]]:
    """``(channel, sequence, log_ns, publish_ns, payload)`` of a chunk's messages."""
    out: list[tuple[int, int, int, int, bytes]] = []
    append = out.append
    unpack_head = _RECORD_HEAD.unpack_from
    unpack_msg = _MSG_HEAD.unpack_from
    end = len(data)
    p = 0
    while p < end:
        op, n = unpack_head(data, p)
        body = p + 9
        if op == _OP_MESSAGE:
            cid, seq, log_ns, pub_ns = unpack_msg(data, body)
            append((cid, seq, log_ns, pub_ns, data[body + 22 : body + n]))
        p = body + n
    return out


def _iter_library(
    reader: Any,
    chans: Mapping[int, Channel],
    wanted: Mapping[int, bool],
    start_ns: int | None,
    end_ns: int | None,
) -> Iterator[LogMessage]:
    for _schema, channel, m in reader.iter_messages(
        start_time=start_ns, end_time=end_ns, log_time_order=True
    ):
        if end_ns is not None and m.log_time >= end_ns:
            continue
        if wanted.get(channel.id, False):
            yield LogMessage(channel.topic, m.log_time, m.publish_time, m.data, m.sequence)


def iter_messages_library(path: str | Path) -> Iterator[LogMessage]:
    """The mcap library's own log-time-ordered reader (the bare-pass baseline)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, m in reader.iter_messages(log_time_order=True):
            yield LogMessage(channel.topic, m.log_time, m.publish_time, m.data, m.sequence)
