"""``jointflow recover FILE [-o OUT]``: make a recording cut short whole.

A recorder killed with ``kill -9``, or stopped by a full disk, leaves a file
without its summary and footer, and possibly a last chunk cut in the middle.
This reads the file from the start with the mcap library's non-seeking
reader (chunk CRCs checked), keeps every record up to the first one that is
cut or corrupt, and writes a whole file: the same schemas, channels (same
topics, encodings and channel metadata), messages and metadata, plus a
``jointflow.recovered`` record saying where and why reading stopped, and
``jointflow.statistics`` recomputed from the messages when the original had
none (the recorder writes its statistics only when it closes): samples and
sequence gaps as the recorder counts them, batches included (an ImuBatch is
its samples' ``seq`` numbers).

The documented equivalent without jointflow: any MCAP reader that reads
records in order without the summary (``mcap recover`` of the mcap CLI, or
``mcap.stream_reader.StreamReader`` in Python).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field
from pathlib import Path

from mcap.records import Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from pipeline.mcap_io import (
    BATCH_TYPES,
    CHUNK_SIZE,
    SEQ_TYPES,
    ChannelStats,
    SeqTracker,
    format_stats,
    message_type,
    span,
    stats_metadata,
)


@dataclass
class Recovered:
    source: Path
    output: Path
    messages: int = 0
    complete: bool = False  # the source had its footer: nothing was missing
    stopped_because: str = ""
    stats: dict[str, ChannelStats] = field(default_factory=dict)


def default_output(path: Path) -> Path:
    return path.with_name(f"{path.stem}-recovered{path.suffix or '.mcap'}")


def recover(source: str | Path, output: str | Path | None = None) -> Recovered:
    """Copy every readable record of ``source`` into a whole file ``output``."""
    src = Path(source)
    out = Path(output) if output is not None else default_output(src)
    if out.resolve() == src.resolve():
        raise ValueError("recover writes a new file: give an output other than the input")
    result = Recovered(src, out)
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    channels: dict[int, Channel] = {}
    metadata: list[Metadata] = []
    trackers: dict[str, SeqTracker] = {}
    library = ""
    with open(src, "rb") as fin, open(out, "wb") as fout:
        writer = Writer(
            fout, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD, enable_data_crcs=True
        )
        started = False
        records = StreamReader(fin, validate_crcs=True).records
        while True:
            try:
                record = next(records)
            except StopIteration:
                result.complete = True
                break
            except Exception as e:  # a cut or corrupt record ends what is readable
                result.stopped_because = f"{type(e).__name__}: {e}".strip(": ")
                break
            if isinstance(record, Header):
                library = record.library
                writer.start(profile=record.profile, library=record.library)
                started = True
                continue
            if not started:
                writer.start(profile="", library="jointflow recover")
                started = True
            if isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(
                        record.name, record.encoding, record.data
                    )
            elif isinstance(record, Channel):
                if record.id not in channel_ids:
                    channel_ids[record.id] = writer.register_channel(
                        record.topic,
                        record.message_encoding,
                        schema_ids.get(record.schema_id, 0),
                        dict(record.metadata),
                    )
                    channels[record.id] = record
            elif isinstance(record, Message):
                cid = channel_ids.get(record.channel_id)
                if cid is None:
                    continue  # its channel record was lost with a cut chunk
                writer.add_message(
                    cid, record.log_time, record.data, record.publish_time, record.sequence
                )
                result.messages += 1
                _count(result.stats, trackers, channels[record.channel_id], record)
            elif isinstance(record, Metadata):
                metadata.append(record)
        if not started:
            writer.start(profile="", library="jointflow recover")
        names = {m.name for m in metadata}
        for m in metadata:
            if m.name != "jointflow.recovered":
                writer.add_metadata(m.name, dict(m.metadata))
        if "jointflow.statistics" not in names:
            writer.add_metadata("jointflow.statistics", stats_metadata(result.stats))
        writer.add_metadata(
            "jointflow.recovered",
            {
                "source": str(src),
                "messages": str(result.messages),
                "complete": str(result.complete).lower(),
                "stopped_because": result.stopped_because,
                "source_library": library,
            },
        )
        writer.finish()  # type: ignore[no-untyped-call]
    return result


def _count(
    stats: dict[str, ChannelStats],
    trackers: dict[str, SeqTracker],
    channel: Channel,
    m: Message,
) -> None:
    topic = channel.topic
    s = stats.get(topic)
    if s is None:
        t = message_type(topic)
        s = stats[topic] = ChannelStats(topic=topic, type=t.__name__ if t else "")
        trackers[topic] = SeqTracker()
    if channel.metadata.get("jointflow.invalid") == "true":
        s.invalid += 1
        return
    if s.messages == 0:
        s.first_log_ns = m.log_time
    t = message_type(topic)
    seq, n = span(m.data) if t in SEQ_TYPES or t in BATCH_TYPES else (None, 1)
    s.messages += 1
    s.samples += n
    s.bytes += len(m.data)
    s.last_log_ns = m.log_time
    if seq is not None and t in SEQ_TYPES:
        trackers[topic].observe(seq, (s,), n, log_ns=m.log_time, t_ns=m.publish_time)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="a recording cut short (or whole)")
    parser.add_argument(
        "-o", "--output", metavar="OUT", help="the whole file to write (default FILE-recovered)"
    )


def main(args: argparse.Namespace) -> int:
    from pipeline.cli import UserError, check_output

    src = Path(args.file)  # checked by pipeline/cli.py, and -o when given
    out = Path(args.output) if args.output is not None else default_output(src)
    if args.output is None:
        check_output(out, force=args.force)
    made = not out.exists()
    try:
        r = recover(src, out)
        if r.messages == 0 and not r.complete:
            raise UserError(
                f"{src}: not one message could be read (reading stopped: "
                f"{r.stopped_because or 'end of data'}): nothing to recover"
            )
    except BaseException as e:
        if made:  # nothing half-written is left behind
            out.unlink(missing_ok=True)
        if isinstance(e, ValueError):
            raise UserError(str(e)) from None
        raise
    if r.complete:
        print(f"{src} was whole; copied {r.messages} messages to {r.output}", file=sys.stderr)
    else:
        print(
            f"recovered {r.messages} messages from {src} into {r.output} "
            f"(reading stopped: {r.stopped_because or 'end of data'})",
            file=sys.stderr,
        )
    print(format_stats(r.stats, title="recovered"), file=sys.stderr)
    return 0
