"""MCAP conventions (pipeline/mcap_io.py): schemas, channels, times,
statistics, rotation, readers; read back with the mcap library's reader."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import msgspec
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from pipeline import keys
from pipeline.core import Presence
from pipeline.mcap_io import (
    ChannelStats,
    McapSink,
    SeqTracker,
    iter_messages,
    iter_messages_library,
    message_type,
    read_info,
    schema_data,
    stats_from_metadata,
)
from pipeline.messages import (
    CalibState,
    FilterDiag,
    ImuSample,
    JointAngle,
    OperatorDiag,
    SkeletonFrame,
    decoder,
    encode,
)
from tests.support.mcap import foxglove_parsable

TYPES = (ImuSample, SkeletonFrame, JointAngle, CalibState, OperatorDiag, FilterDiag, Presence)


@pytest.mark.parametrize("msg_type", TYPES, ids=lambda t: t.__name__)
def test_schemas_are_valid_and_viewers_can_parse_them(msg_type: type) -> None:
    schema = json.loads(schema_data(msg_type))
    jsonschema.Draft202012Validator.check_schema(schema)
    text = json.dumps(schema)
    assert "$ref" not in text and '"null"' not in text and "prefixItems" not in text
    foxglove_parsable(schema)


def test_kind_to_type() -> None:
    assert message_type("jf/a/p/imu/u1") is ImuSample
    assert message_type("jf/a/p/skeleton/k") is SkeletonFrame
    assert message_type("jf/a/p/angle/knee_left/fused") is JointAngle
    assert message_type("jf/a/p/truth/knee_left") is JointAngle
    assert message_type("jf/a/p/calib/knee_left") is CalibState
    assert message_type("jf/a/p/diag/est") is OperatorDiag
    assert message_type("jf/a/p/diag/est/filter/knee_left") is FilterDiag
    assert message_type("jf/a/p/diag/est/other") is None
    assert message_type("jf/a/p/alive/camera") is Presence
    assert message_type("not/a/jointflow/key/x") is None


def samples() -> list[tuple[str, bytes, int]]:
    out = []
    for i in range(400):
        t = 1_000_000_000 + i * 1_000_000
        out.append(
            (
                keys.imu("a", "p", "u1"),
                encode(ImuSample(t, i, "u1", (0, 0.5, 9.8), (0.1, 0, 0))),
                t + 300,
            )
        )
        if i % 33 == 0:
            frame = SkeletonFrame(
                t - 5_000_000, i // 33, "k", {"knee_left": (0.1, 0.2, 2.0)}, {"knee_left": 0.9}
            )
            out.append((keys.skeleton("a", "p", "k"), encode(frame), t + 900))
            angle = JointAngle(t, "knee_left", "fused", 0.3, var_rad2=1e-4)
            out.append((keys.angle("a", "p", "knee_left", "fused"), encode(angle), t + 950))
            calib = CalibState(t, "p", "knee_left", "calibrating", 0.01, 1e-6, 0.02, 1e-5)
            out.append((keys.calib("a", "p", "knee_left"), encode(calib), t + 960))
            diag = OperatorDiag(t, "est", 10, 20, {"invalid": 1}, notes={"x": "y"})
            out.append((keys.diag("a", "p", "est"), encode(diag), t + 970))
            fd = FilterDiag(t, "knee_left", "accel", "inertial", 0.01, 0.5, 4e-3)
            out.append((keys.diag("a", "p", "est", "filter", "knee_left"), encode(fd), t + 980))
    return out


def test_roundtrip_times_bytes_schemas(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    msgs = samples()
    with McapSink(path, metadata={"jointflow": {"software_version": "x"}}) as sink:
        for key, payload, log_ns in msgs:
            sink.write(key, payload, log_ns)
    got = []
    validators: dict[int, Any] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, m in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json"
            assert schema is not None and schema.encoding == "jsonschema"
            msg_type = message_type(channel.topic)
            assert msg_type is not None and schema.name == msg_type.__name__
            decoded = decoder(msg_type).decode(m.data)  # decodes with the contract type
            if schema.id not in validators:
                validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
            validators[schema.id].validate(json.loads(m.data))  # its channel's schema
            assert m.publish_time == decoded.t_ns
            if isinstance(decoded, (ImuSample, SkeletonFrame)):
                assert m.sequence == decoded.seq
            got.append((channel.topic, m.data, m.log_time))
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
    assert got == msgs
    assert meta["jointflow"] == {"software_version": "x"}
    stats = stats_from_metadata(meta["jointflow.statistics"])
    assert stats[keys.imu("a", "p", "u1")].messages == 400
    assert (
        json.loads(meta["jointflow.calibration"][keys.calib("a", "p", "knee_left")])["joint"]
        == "knee_left"
    )


def test_fast_reader_equals_the_library(tmp_path: Path) -> None:
    path = tmp_path / "r.mcap"
    with McapSink(path, chunk_size=2000) as sink:  # many chunks
        for key, payload, log_ns in samples():
            sink.write(key, payload, log_ns)
    assert list(iter_messages(path)) == list(iter_messages_library(path))
    assert read_info(path).message_count == len(samples())
    lo, hi = 1_050_000_000, 1_100_000_000
    window = list(iter_messages(path, start_ns=lo, end_ns=hi, topics=lambda t: "/imu/" in t))
    assert [m.log_ns for m in window] == [t + 300 for t in range(lo, hi, 1_000_000)]


def test_log_time_order_when_chunks_overlap(tmp_path: Path) -> None:
    """A file whose messages are not in log-time order (another writer)."""
    path = tmp_path / "x.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=300)
        w.start()
        sid = w.register_schema("ImuSample", "jsonschema", schema_data(ImuSample))
        c = w.register_channel("jf/a/p/imu/u", "json", sid)
        times = [5, 3, 9, 1, 7, 2, 8, 4, 6, 0] * 5
        for i, t in enumerate(times):
            w.add_message(c, t * 1000 + i, encode(ImuSample(t, i, "u", (0, 0, 9.8), (0, 0, 0))), t)
        w.finish()  # type: ignore[no-untyped-call]
    got = [m.log_ns for m in iter_messages(path)]
    assert got == sorted(got) and len(got) == 50
    assert got == [m.log_ns for m in iter_messages_library(path)]


def test_sequence_gaps_are_exact() -> None:
    s = ChannelStats(topic="t", type="ImuSample")
    tracker = SeqTracker()
    gaps = [tracker.observe(q, (s,)) for q in [0, 1, 2, 5, 6, 6, 4, 10, 11, 0, 1]]
    assert [g for g in gaps if g] == [(3, 4), (7, 9)]
    # 4 arrived late (reordered), 6 twice (duplicate), 0 after 11: a restart
    assert (s.missed, s.missing, s.duplicates, s.reordered, s.restarts) == (
        4,
        [(3, 3), (7, 9)],
        1,
        1,
        1,
    )


def test_invalid_payloads_are_kept_on_a_schemaless_channel(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    key = keys.imu("a", "p", "u")
    good = encode(ImuSample(1, 0, "u", (0, 0, 9.8), (0, 0, 0)))
    bad = [
        b'{"t_ns": 2, "seq": 1}',
        b"not json",
        b'{"t_ns":3,"seq":2,"unit":"u","acc_m_s2":[1e999,0,0],"gyr_rad_s":[0,0,0]}',
    ]
    with McapSink(path) as sink:
        sink.write(key, good, 10)
        for i, b in enumerate(bad):
            sink.write(key, b, 11 + i)
    assert sink.stats[key].messages == 1 and sink.stats[key].invalid == 3
    with open(path, "rb") as f:
        by_channel: dict[int, list[bytes]] = {}
        for schema, channel, m in make_reader(f).iter_messages():
            by_channel.setdefault(channel.id, []).append(m.data)
            if schema is None:
                assert channel.metadata == {"jointflow.invalid": "true"} and channel.topic == key
    assert sorted(by_channel.values()) == sorted([[good], bad])  # nothing lost


def test_rotation_by_duration_and_size(tmp_path: Path) -> None:
    key = keys.imu("a", "p", "u")
    with McapSink(tmp_path / "rot.mcap", max_duration_s=1.0) as sink:
        for seq in range(3500):  # 3.5 s at 1 kHz, a gap at 2000-2009
            if 2000 <= seq < 2010:
                continue
            sink.write(
                key, encode(ImuSample(seq, seq, "u", (0, 0, 9.8), (0, 0, 0))), seq * 1_000_000
            )
    names = [p.name for p in sink.paths]
    assert names == ["rot_0000.mcap", "rot_0001.mcap", "rot_0002.mcap", "rot_0003.mcap"]
    per_file = [read_info(p) for p in sink.paths]
    assert [i.message_count for i in per_file] == [1000, 1000, 990, 500]
    file_stats = [stats_from_metadata(i.metadata["jointflow.statistics"])[key] for i in per_file]
    assert [s.missed for s in file_stats] == [0, 0, 10, 0]  # file boundaries are no gaps
    assert sink.stats[key].missing == [(2000, 2009)]
    with McapSink(tmp_path / "size.mcap", max_size_bytes=60_000, chunk_size=20_000) as sink:
        for seq in range(5000):
            sink.write(key, encode(ImuSample(seq, seq, "u", (0, 0, 9.8), (0.1 * seq, 0, 0))), seq)
    assert len(sink.paths) > 2
    assert sum(read_info(p).message_count for p in sink.paths) == 5000
    assert all(p.stat().st_size < 60_000 + 40_000 for p in sink.paths)


def test_same_messages_same_bytes(tmp_path: Path) -> None:
    for name in ("a.mcap", "b.mcap"):
        with McapSink(tmp_path / name, metadata={"jointflow": {"k": "v"}}) as sink:
            for key, payload, log_ns in samples():
                sink.write(key, payload, log_ns)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def test_stats_round_trip() -> None:
    s = ChannelStats(topic="t", type="ImuSample", messages=3, missing=[(1, 2)], missed=2)
    assert msgspec.json.decode(msgspec.json.encode(s), type=ChannelStats) == s


def test_fast_writer_writes_what_the_library_writes(tmp_path: Path) -> None:
    """FastWriter and mcap.writer.Writer, same calls: the same bytes."""
    from mcap.writer import CompressionType

    from pipeline.mcap_io import FastWriter

    def calls(w: Any) -> None:
        w.start(profile="", library="same")
        w.add_metadata("jointflow", {"software_version": "1", "b": "2"})
        sid = w.register_schema("ImuSample", "jsonschema", schema_data(ImuSample))
        chans = [
            w.register_channel(f"jf/a/p/imu/u{i}", "json", sid, {"k": str(i)}) for i in range(3)
        ]
        for i in range(3000):
            if i == 1200:
                chans.append(w.register_channel("jf/a/p/other", "json", 0))
            w.add_message(chans[i % len(chans)], 1000 + (i * 7919) % 5000, b'{"x":%d}' % i, i, i)
            if i % 1000 == 999:
                w.flush()
        w.add_metadata("jointflow.statistics", {"t": "{}"})
        w.finish()

    with open(tmp_path / "lib.mcap", "wb") as f:
        calls(Writer(f, chunk_size=5000, compression=CompressionType.ZSTD, enable_data_crcs=True))
    with open(tmp_path / "fast.mcap", "wb") as f:
        calls(FastWriter(f, chunk_size=5000))
    assert (tmp_path / "fast.mcap").read_bytes() == (tmp_path / "lib.mcap").read_bytes()
