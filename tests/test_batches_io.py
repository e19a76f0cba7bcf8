"""Batches (docs/deviations.md item 9) on the recording and offline side: a
recording of ImuBatch / JointAngleBatch / FilterDiagBatch channels has
schemas that validate every message and that Foxglove reads; its statistics
count samples, and a gap between batches exactly as the same samples one by
one; recover recomputes them; ``process`` gives the accuracy summary of the
per-sample recording; ``report`` the same report; the catch-up and
``load_recording`` take batch keys.

Batch recordings are made here from per-sample messages, grouped by
``batched`` as a driver with ``batch_ms`` groups them: consecutive samples of
one key, a batch closed at a ``seq`` jump, sent when its last sample arrives.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import msgspec
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from msgspec import Struct

from apps.process import bare_pass, format_accuracy, process_file
from pipeline import keys
from pipeline.core import Context, Core, Input, Outputs
from pipeline.mcap_io import (
    ChannelStats,
    McapSink,
    SeqTracker,
    format_stats,
    iter_messages,
    message_type,
    read_info,
    schema_data,
    stats_from_metadata,
)
from pipeline.messages import (
    BATCH_OF,
    FilterDiag,
    FilterDiagBatch,
    ImuBatch,
    ImuSample,
    JointAngle,
    JointAngleBatch,
    Mode,
    as_lists,
    decoder,
    encode,
    items,
)
from tests.support.mcap import batched, check, foxglove_parsable, to_batch
from tests.support.squat import Record

SITE, SUBJECT = "clinic-a", "p7"
T0 = 1_700_000_000 * 10**9
BATCH_TYPES = (ImuBatch, JointAngleBatch, FilterDiagBatch)


# -- making batch recordings ---------------------------------------------------------


def write(path: Path, records: Iterable[Record], **kw: Any) -> McapSink:
    with McapSink(path, **kw) as sink:
        for log_ns, key, msg in records:
            sink.write(key, encode(msg), log_ns)
    return sink


def read_records(path: Path) -> list[Record]:
    """A recording's messages as records (decoded with their key's type)."""
    out: list[Record] = []
    for m in iter_messages(path):
        t = message_type(m.topic)
        assert t is not None, m.topic
        out.append((m.log_ns, m.topic, decoder(t).decode(m.data)))
    return out


def imu(unit: str, seq: int, *, period_ns: int = 1_000_000, t0: int = T0) -> ImuSample:
    t = t0 + seq * period_ns
    return ImuSample(t, seq, unit, (0.1 * (seq % 7), 9.81, 0.2), (0.01, 0.002 * (seq % 5), 0.0))


def imu_batch(unit: str, first: int, n: int, *, t0: int = T0) -> ImuBatch:
    b = to_batch([imu(unit, q, t0=t0) for q in range(first, first + n)])
    assert isinstance(b, ImuBatch)
    return b


def imu_records(unit: str, seqs: Iterable[int], *, key: str | None = None) -> list[Record]:
    k = key or keys.imu(SITE, SUBJECT, unit)
    return [(m.t_ns + 300_000, k, m) for m in (imu(unit, s) for s in seqs)]


# -- schemas ---------------------------------------------------------------------------


@pytest.mark.parametrize("msg_type", BATCH_TYPES, ids=lambda t: t.__name__)
def test_batch_schemas_are_valid_and_viewers_can_parse_them(msg_type: type[Struct]) -> None:
    schema = json.loads(schema_data(msg_type))
    jsonschema.Draft202012Validator.check_schema(schema)
    text = json.dumps(schema)
    assert "$ref" not in text and '"null"' not in text and "prefixItems" not in text
    foxglove_parsable(schema)
    # every field is declared, by its name on the wire; the columns are base64 strings
    assert set(schema["properties"]) == {f.encode_name for f in msgspec.structs.fields(msg_type)}
    ts = schema["properties"]["ts_ns"]
    assert ts["type"] == "string" and ts["contentEncoding"] == "base64"
    assert "int64 little-endian" in ts["description"]


def test_batch_schemas_refuse_what_the_types_refuse() -> None:
    imu_b = json.loads(encode(to_batch([imu("u", 0), imu("u", 1)])))
    v = jsonschema.Draft202012Validator(json.loads(schema_data(ImuBatch)))
    v.validate(imu_b)
    for field, bad in (
        ("acc_m_s2", [[0.0, 0.0, 9.8], [0.0, 0.0, 9.8]]),  # the list form is not what is written
        ("gyr_rad_s", 5),
        ("ts_ns", [1, 2]),
    ):
        assert not v.is_valid({**imu_b, field: bad}), field
    assert not v.is_valid({k: x for k, x in imu_b.items() if k != "gyr_rad_s"})
    ja = json.loads(encode(JointAngleBatch.of("knee_left", "fused", [2, 3], [0.1, 0.2])))
    va = jsonschema.Draft202012Validator(json.loads(schema_data(JointAngleBatch)))
    va.validate(ja)
    assert not va.is_valid({**ja, "angle_rad": [0.1, 0.2]})


def test_batch_keys_have_batch_types() -> None:
    assert message_type("jf/a/p/imu/u1/batch") is ImuBatch
    assert message_type("jf/a/p/angle/knee_left/fused/batch") is JointAngleBatch
    assert message_type("jf/a/p/truth/knee_left/batch") is JointAngleBatch
    assert message_type("jf/a/p/diag/est/filter/knee_left/batch") is FilterDiagBatch
    assert message_type("jf/a/p/skeleton/k/batch") is None


def mixed_records() -> list[Record]:
    """Two units in batches of 10 (one with a seq past 2³²), the fused angle and
    truth in batches, filter diagnostics in batches, a per-sample unit."""
    recs = imu_records("thigh", range(100)) + imu_records("shank", range(100))
    big = [imu("foot", 2**32 - 5 + i) for i in range(20)]
    recs += [(m.t_ns + 400_000, keys.imu(SITE, SUBJECT, "foot"), m) for m in big]
    for i in range(100):
        t = T0 + i * 1_000_000
        a = 0.3 * math.sin(i / 10)
        recs.append(
            (t + 500_000, keys.truth(SITE, SUBJECT, "knee"), JointAngle(t, "knee", "truth", a))
        )
        fused = JointAngle(t, "knee", "fused", a + 0.01, var_rad2=1e-4)
        recs.append((t + 600_000, keys.angle(SITE, SUBJECT, "knee", "fused"), fused))
        mode: Mode = "calibrating" if i < 55 else "inertial"
        fd = FilterDiag(t, "knee", "accel", mode, 0.01, 0.5, 4e-3, rejected=i == 70)
        recs.append((t + 700_000, keys.diag(SITE, SUBJECT, "est", "filter", "knee"), fd))
    recs.sort(key=lambda r: r[0])
    batches = batched(recs, 10)
    batches += imu_records("wrist", range(50))  # per-sample, next to the batches
    batches.sort(key=lambda r: r[0])
    return batches


def test_a_recording_of_batches_validates_message_by_message(tmp_path: Path) -> None:
    path = tmp_path / "b.mcap"
    recs = mixed_records()
    sink = write(path, recs)
    validators: dict[int, Any] = {}
    seen: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, m in reader.iter_messages(log_time_order=True):
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.metadata == {}  # nothing went to an invalid channel
            msg_type = message_type(channel.topic)
            assert msg_type is not None and schema.name == msg_type.__name__
            if schema.id not in validators:
                validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
                foxglove_parsable(json.loads(schema.data))
            validators[schema.id].validate(json.loads(m.data))
            decoded = decoder(msg_type).decode(m.data)
            assert m.publish_time == decoded.t_ns
            if isinstance(decoded, (ImuBatch, ImuSample)):
                assert m.sequence == decoded.seq % 2**32  # a batch: its first seq
            else:
                assert m.sequence == 0
            seen[schema.name] = seen.get(schema.name, 0) + 1
    assert set(seen) == {"ImuBatch", "ImuSample", "JointAngleBatch", "FilterDiagBatch"}
    assert seen["ImuSample"] == 50 and seen["ImuBatch"] == 22
    # FilterDiagBatch: a run per mode, so 55 calibrating = 6 batches, 45 inertial = 5
    assert seen["FilterDiagBatch"] == 11
    st = sink.stats
    thigh = st[keys.batch(keys.imu(SITE, SUBJECT, "thigh"))]
    assert (thigh.type, thigh.messages, thigh.samples, thigh.missed) == ("ImuBatch", 10, 100, 0)
    assert (thigh.seq_first, thigh.seq_last) == (0, 99)
    foot = st[keys.batch(keys.imu(SITE, SUBJECT, "foot"))]
    assert (foot.seq_first, foot.seq_last, foot.samples, foot.missed) == (
        2**32 - 5,
        2**32 + 14,
        20,
        0,
    )
    fused = st[keys.batch(keys.angle(SITE, SUBJECT, "knee", "fused"))]
    assert (fused.messages, fused.samples) == (10, 100)
    wrist = st[keys.imu(SITE, SUBJECT, "wrist")]
    assert (wrist.messages, wrist.samples) == (50, 50)
    stored = stats_from_metadata(read_info(path).metadata["jointflow.statistics"])
    assert stored == st
    # the same payloads come back, in order
    assert [(k, encode(m)) for _, k, m in read_records(path)] == [
        (k, encode(m)) for _, k, m in recs
    ]


def test_the_independent_checker_validates_batch_recordings(
    checker: Path, config: Path, tmp_path: Path
) -> None:
    """tests/mcapcheck (the Go mcap library and another JSON-schema validator)
    on a recording of batches and on ``process``'s batch outputs."""
    write(tmp_path / "b.mcap", mixed_records())
    write(tmp_path / "in.mcap", batched(swing_records(1.0), 10))
    run_process(tmp_path / "in.mcap", tmp_path / "out.mcap", config)
    reports = check(checker, tmp_path / "b.mcap", tmp_path / "out.mcap")
    assert all(r["ok"] for r in reports), [r["errors"] for r in reports]
    schemas = {v["schema"] for r in reports for v in r["channels"].values()}
    assert {"ImuBatch", "JointAngleBatch", "FilterDiagBatch"} <= schemas


def test_an_invalid_batch_goes_to_the_schemaless_channel(tmp_path: Path) -> None:
    key = keys.batch(keys.imu(SITE, SUBJECT, "u"))
    b = to_batch([imu("u", 0), imu("u", 1)])
    assert isinstance(b, ImuBatch)
    good = as_lists(b)
    acc = b.acc_m_s2.copy()
    acc[1, 2] = math.nan
    bad = [
        {**good, "ts_ns": [0, *good["ts_ns"]]},  # a column longer than the others
        {**good, "acc_m_s2": acc.tobytes()},  # not finite
        {**good, "ts_ns": good["ts_ns"][::-1], "t_ns": good["ts_ns"][0]},  # time backwards
    ]
    with McapSink(tmp_path / "x.mcap") as sink:
        sink.write(key, encode(b), 10)
        for i, x in enumerate(bad):
            sink.write(key, msgspec.json.encode(x), 11 + i)
        sink.write(key, encode(b).replace(b'"ts_ns":"', b'"ts_ns":"!'), 20)  # not base64
    s = sink.stats[key]
    assert (s.messages, s.samples, s.invalid) == (1, 2, 4)


# -- statistics --------------------------------------------------------------------------


def per_sample_and_batched(seqs: Sequence[int], n: int) -> tuple[ChannelStats, ChannelStats]:
    """The statistics of one unit's samples ``seqs`` recorded one by one and in
    batches of ``n`` (compared on the fields that do not depend on the grouping)."""
    key = keys.imu(SITE, SUBJECT, "u")
    one = imu_records("u", seqs)
    sink_a = McapSink("/dev/null")
    sink_b = McapSink("/dev/null")
    gaps_a: list[tuple[str, int, int]] = []
    gaps_b: list[tuple[str, int, int]] = []
    sink_a.on_gap = lambda k, a, b: gaps_a.append((k, a, b))
    sink_b.on_gap = lambda k, a, b: gaps_b.append((k.removesuffix("/batch"), a, b))
    for log_ns, k, m in one:
        sink_a.write(k, encode(m), log_ns)
    for log_ns, k, m in batched(one, n):
        sink_b.write(k, encode(m), log_ns)
    sink_a.close()
    sink_b.close()
    assert gaps_a == gaps_b
    return sink_a.stats[key], sink_b.stats[keys.batch(key)]


GAP_FIELDS = ("samples", "seq_first", "seq_last", "missed", "missing", "duplicates", "restarts")


def fields(s: ChannelStats) -> tuple[Any, ...]:
    return tuple(getattr(s, f) for f in GAP_FIELDS)


@pytest.mark.parametrize("n", [1, 7, 10, 64])
def test_gaps_between_batches_are_the_per_sample_gaps(n: int) -> None:
    seqs = [*range(0, 100), *range(120, 200), *range(201, 300), *range(310, 1000)]
    one, many = per_sample_and_batched(seqs, n)
    assert fields(one) == fields(many)
    assert (many.samples, many.missed, many.missing) == (
        len(seqs),
        31,
        [(100, 119), (200, 200), (300, 309)],
    )
    assert one.messages == len(seqs) and many.messages < len(seqs) // n + 5


def test_a_batch_lost_inside_a_run_of_batches_is_counted_in_samples() -> None:
    key = keys.batch(keys.imu(SITE, SUBJECT, "u"))
    recs = batched(imu_records("u", range(1000)), 10)
    del recs[42]  # the batch of seq 420-429
    del recs[60:63]  # (after the first) seq 610-639
    sink = McapSink("/dev/null")
    for log_ns, k, m in recs:
        sink.write(k, encode(m), log_ns)
    s = sink.close()[key]
    assert (s.messages, s.samples) == (96, 960)
    assert (s.missed, s.missing) == (40, [(420, 429), (610, 639)])
    assert (s.seq_first, s.seq_last, s.duplicates, s.restarts) == (0, 999, 0, 0)
    text = format_stats({key: s})
    assert "96 messages (960 samples) on 1 channels, 40 lost samples" in text.splitlines()[0]
    assert "420-429, 610-639" in text


def test_late_repeated_and_overlapping_batches() -> None:
    s = ChannelStats(topic="t", type="ImuBatch")
    t = SeqTracker()
    assert t.observe(0, (s,), 10) is None
    assert t.observe(10, (s,), 10) is None
    assert t.observe(40, (s,), 10) == (20, 39)  # 20-39 missing
    assert (s.missed, s.missing) == (20, [(20, 39)])
    t.observe(40, (s,), 10)  # the last batch again: 10 duplicates
    assert (s.duplicates, s.missed) == (10, 20)
    t.observe(25, (s,), 5)  # late, fills 25-29
    assert (s.missed, s.missing, s.reordered) == (15, [(20, 24), (30, 39)], 5)
    t.observe(15, (s,), 10)  # 15-19 were there, 20-24 were missing
    assert (s.missed, s.missing, s.reordered, s.duplicates) == (10, [(30, 39)], 10, 15)
    t.observe(45, (s,), 10)  # overlaps 45-49, new 50-54
    assert (s.duplicates, s.seq_last, t.last) == (20, 54, 54)
    assert t.observe(55, (s,), 1) is None  # a sample after a batch
    t.observe(0, (s,), 10)  # the driver restarted
    assert (s.restarts, s.seq_last, s.missed) == (1, 9, 10)
    assert t.observe(10, (s,), 10) is None and s.missed == 10


def test_rotation_with_batches_counts_the_boundary_as_no_gap(tmp_path: Path) -> None:
    seqs = [q for q in range(3500) if not 2000 <= q < 2010]
    recs = batched(imu_records("u", seqs), 10)
    with McapSink(tmp_path / "rot.mcap", max_duration_s=1.0) as sink:
        for log_ns, k, m in recs:
            sink.write(k, encode(m), log_ns)
    key = keys.batch(keys.imu(SITE, SUBJECT, "u"))
    per_file = [
        stats_from_metadata(read_info(p).metadata["jointflow.statistics"])[key] for p in sink.paths
    ]
    assert [s.missed for s in per_file] == [0, 0, 10, 0]
    assert sum(s.samples for s in per_file) == len(seqs) == sink.stats[key].samples
    assert sink.stats[key].missing == [(2000, 2009)]


def test_recover_counts_batches_as_the_recorder_does(tmp_path: Path) -> None:
    from apps.recover import recover

    path = tmp_path / "cut.mcap"
    seqs = [q for q in range(2000) if not 500 <= q < 530]
    recs = batched(imu_records("u", seqs), 10) + batched(
        [
            (T0 + i, keys.truth(SITE, SUBJECT, "k"), JointAngle(T0 + i, "k", "truth", 0.1))
            for i in range(95)
        ],
        10,
    )
    recs.sort(key=lambda r: r[0])
    sink = McapSink(path)
    for log_ns, k, m in recs:
        sink.write(k, encode(m), log_ns)
    sink.flush()
    expected = {k: fields(s) for k, s in sink.stats.items()}
    assert sink._file is not None
    sink._file.close()  # killed: no statistics, no footer
    r = recover(path, tmp_path / "whole.mcap")
    assert not r.complete
    assert {k: fields(s) for k, s in r.stats.items()} == expected
    imu_key = keys.batch(keys.imu(SITE, SUBJECT, "u"))
    assert (r.stats[imu_key].samples, r.stats[imu_key].missing) == (len(seqs), [(500, 529)])


def test_16_units_at_1khz_in_batches_through_the_bus_lose_no_sample(
    session: zenoh.Session, tmp_path: Path
) -> None:
    """16 units x 1 kHz in 10 ms batches (3 s each), as fast as the bus takes them:
    every sample recorded, 0 lost samples in the printed and the stored statistics;
    one batch not sent on one unit is exactly its 10 samples."""
    from tests.support.bus import Running, publisher

    out = tmp_path / "rec.mcap"
    rec = Running(session, out, f"jf/{SITE}/{SUBJECT}/**")
    units = [f"u{i:02d}" for i in range(16)]
    pubs = {u: publisher(session, keys.batch(keys.imu(SITE, SUBJECT, u))) for u in units}
    batches = {u: batched(imu_records(u, range(3000)), 10) for u in units}
    for i in range(300):
        for u in units:
            if u == "u07" and i == 123:
                continue  # seq 1230-1239 never sent
            pubs[u].put(encode(batches[u][i][2]))
    stats = rec.finish()
    for pub in pubs.values():
        pub.undeclare()  # type: ignore[no-untyped-call]
    stored = stats_from_metadata(read_info(out).metadata["jointflow.statistics"])
    assert stored == stats
    for u in units:
        s = stats[keys.batch(keys.imu(SITE, SUBJECT, u))]
        lost = 10 if u == "u07" else 0
        assert (s.type, s.samples, s.missed, s.duplicates, s.invalid) == (
            "ImuBatch",
            3000 - lost,
            lost,
            0,
            0,
        )
        assert (s.seq_first, s.seq_last) == (0, 2999)
    assert stats[keys.batch(keys.imu(SITE, SUBJECT, "u07"))].missing == [(1230, 1239)]
    others = {k: s for k, s in stats.items() if not k.endswith("/u07/batch")}
    line = format_stats(others).splitlines()[0]
    assert line == "recorded: 4500 messages (45000 samples) on 15 channels, 0 lost samples"
    assert rec.core.notes()["samples"] == str(16 * 3000 - 10)
    assert rec.core.gaps == [(keys.batch(keys.imu(SITE, SUBJECT, "u07")), 1230, 1239)]


def test_replay_of_batches_recorded_again_is_the_same(
    session: zenoh.Session, tmp_path: Path
) -> None:
    """record → replay (remapped) → record: the same batch payloads, the same
    statistics in samples (a gap between batches included)."""
    from apps.replay import replay
    from tests.support.bus import Running

    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    recs = mixed_records() + batched(
        imu_records("knee", [q for q in range(300) if q // 10 != 12]), 10
    )
    write(first, sorted(recs, key=lambda r: r[0]))
    rec = Running(session, second, "jf/t/**")
    result = replay(first, session, rate=None, remap=[(f"jf/{SITE}", "jf/t")])
    stats = rec.finish()
    assert result.published == len(recs)
    a = [(m.topic.replace(f"jf/{SITE}/", "jf/t/"), m.data) for m in iter_messages(first)]
    assert a == [(m.topic, m.data) for m in iter_messages(second)]
    before = stats_from_metadata(read_info(first).metadata["jointflow.statistics"])
    assert {k.replace(f"jf/{SITE}/", "jf/t/"): fields(v) for k, v in before.items()} == {
        k: fields(v) for k, v in stats.items()
    }
    knee = stats[keys.batch(keys.imu("t", SUBJECT, "knee"))]
    assert (knee.samples, knee.missing) == (290, [(120, 129)])


# -- process -----------------------------------------------------------------------------


class Integrator(Core):
    """Integrates gyr_rad_s[1] of each unit (Eq. 2): a JointAngle per ImuSample,
    a JointAngleBatch of the same values per ImuBatch."""

    def __init__(self, ctx: Context) -> None:
        super().__init__("estimation")
        self.theta: dict[str, float] = {}
        self.last_t: dict[str, int] = {}

    def inputs(self) -> Sequence[Input]:
        imu_keys = keys.imu(SITE, SUBJECT, "*")
        return [
            Input(imu_keys, ImuSample, monotonic=True),
            Input(keys.batch(imu_keys), ImuBatch, monotonic=True),
        ]

    def _one(self, m: ImuSample) -> float:
        last = self.last_t.get(m.unit)
        self.last_t[m.unit] = m.t_ns
        th = 0.0 if last is None else self.theta[m.unit] + m.gyr_rad_s[1] * (m.t_ns - last) / 1e9
        self.theta[m.unit] = th
        return th

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        joint = f"{msg.unit}_incl"
        out = keys.angle(SITE, SUBJECT, joint, "gyro")
        if isinstance(msg, ImuBatch):
            th = [self._one(m) for m in msg.items()]
            return [(keys.batch(out), JointAngleBatch.of(joint, "gyro", msg.ts_ns, th))]
        return [(out, JointAngle(msg.t_ns, joint, "gyro", self._one(msg)))]


def swing_records(seconds: float = 3.0, rate_hz: float = 200.0) -> list[Record]:
    """A thigh swinging at 0.5 Hz and a shank at 0.3 Hz, truth at half the rate."""
    recs: list[Record] = []
    n = int(seconds * rate_hz)
    for unit, f, amp in (("thigh", 0.5, 0.4), ("shank", 0.3, 0.6)):
        for i in range(n):
            t = 10**12 + i * int(1e9 / rate_hz) + (7 if unit == "shank" else 0)
            w = amp * 2 * math.pi * f * math.cos(2 * math.pi * f * i / rate_hz)
            m = ImuSample(t, i, unit, (0.0, 0.0, 9.81), (0.0, w, 0.0))
            recs.append((t + 2_000_000, keys.imu(SITE, SUBJECT, unit), m))
            if i % 2 == 0:
                a = amp * math.sin(2 * math.pi * f * i / rate_hz)
                truth = JointAngle(t, f"{unit}_incl", "truth", a)
                recs.append((t + 2_000_000, keys.truth(SITE, SUBJECT, f"{unit}_incl"), truth))
    recs.sort(key=lambda r: r[0])
    return recs


def run_process(rec: Path, out: Path, config: Path) -> Any:
    return process_file(rec, config, out, factory=Integrator, site=SITE, subject=SUBJECT)


@pytest.fixture
def config(tmp_path: Path) -> Path:
    path = tmp_path / "SESSION.toml"
    path.write_text(f'site = "{SITE}"\nsubject = "{SUBJECT}"\n')
    return path


@pytest.mark.parametrize(
    "kinds", [("imu", "truth"), ("imu",), ("truth",)], ids=["both", "imu", "truth"]
)
def test_process_accuracy_on_batches_is_the_per_sample_accuracy(
    kinds: tuple[str, ...], config: Path, tmp_path: Path
) -> None:
    recs = swing_records()
    write(tmp_path / "one.mcap", recs)
    write(tmp_path / "many.mcap", batched(recs, 10, kinds=kinds))
    one = run_process(tmp_path / "one.mcap", tmp_path / "one-out.mcap", config)
    many = run_process(tmp_path / "many.mcap", tmp_path / "many-out.mcap", config)
    assert set(one.accuracy) == {"thigh_incl/gyro", "shank_incl/gyro"}
    assert many.accuracy == one.accuracy
    assert format_accuracy(many.accuracy) == format_accuracy(one.accuracy)
    assert (
        one.accuracy["thigh_incl/gyro"]["n"] == 599
        and one.accuracy["thigh_incl/gyro"]["rmse_deg"] < 0.5
    )
    stored = read_info(tmp_path / "many-out.mcap").metadata["jointflow.accuracy"]
    assert stored == read_info(tmp_path / "one-out.mcap").metadata["jointflow.accuracy"]
    assert many.input_samples == one.input_samples == one.input_messages == len(recs)
    assert many.bad == one.bad == {}
    # the outputs are the per-sample outputs, column by column
    got = [items(m) for _, k, m in read_records(tmp_path / "many-out.mcap") if "/angle/" in k]
    want: list[list[Any]] = [
        [m] for _, k, m in read_records(tmp_path / "one-out.mcap") if "/angle/" in k
    ]
    flat = sorted((a.joint, a.t_ns, a.angle_rad) for group in got for a in group)
    assert flat == sorted((a.joint, a.t_ns, a.angle_rad) for group in want for a in group)
    # output messages counted as written, and the bare pass writes as many
    assert many.output_messages == read_info(tmp_path / "many-out.mcap").message_count
    seconds = bare_pass(tmp_path / "many.mcap", tmp_path / "bare.mcap", many.output_messages)
    assert seconds > 0 and read_info(tmp_path / "bare.mcap").message_count == many.output_messages


def test_process_copies_batch_inputs_with_their_samples_counted(
    config: Path, tmp_path: Path
) -> None:
    recs = batched(swing_records(1.0), 10)
    write(tmp_path / "in.mcap", recs)
    out = tmp_path / "out.mcap"
    process_file(
        tmp_path / "in.mcap",
        config,
        out,
        factory=Integrator,
        site=SITE,
        subject=SUBJECT,
        copy_inputs=True,
    )
    stored = stats_from_metadata(read_info(out).metadata["jointflow.statistics"])
    s = stored[keys.batch(keys.imu(SITE, SUBJECT, "thigh"))]
    assert (s.messages, s.samples) == (20, 200)


def sim_file(tmp_path: Path, seconds: float = 4.0) -> tuple[Path, Path]:
    from apps.bench.mcap import sim_recording

    rec = tmp_path / "squat.mcap"
    return rec, sim_recording(rec, seconds=seconds)


@pytest.mark.slow
def test_process_with_the_estimation_on_batched_truth_is_the_same(tmp_path: Path) -> None:
    """The real estimation operator, IMU per sample, truth in batches: the very
    same estimates, so the very same summary, and the command prints it."""
    pytest.importorskip("operators.estimation")
    from pipeline.cli import main

    # 8 s: a knee's hinge is found from its data (vqf, the default) after ~4.5 s
    rec, cfg = sim_file(tmp_path, seconds=8.0)
    write(tmp_path / "bt.mcap", batched(read_records(rec), 10, kinds=("truth",)))
    one = process_file(rec, cfg, tmp_path / "a.mcap")
    many = process_file(tmp_path / "bt.mcap", cfg, tmp_path / "b.mcap")
    assert "knee_right/fused" in one.accuracy
    assert many.accuracy == one.accuracy
    assert (
        main(
            [
                "process",
                str(tmp_path / "bt.mcap"),
                "--config",
                str(cfg),
                "-o",
                str(tmp_path / "c.mcap"),
                "--no-progress",
            ]
        )
        == 0
    )


def _takes_batches(cfg: Path, tmp_path: Path) -> bool:
    from apps.process import estimation_factory

    factory, site, subject = estimation_factory(cfg)
    ctx = Context(
        site=site,
        subject=subject,
        session_file=str(cfg),
        base_dir=str(tmp_path),
        state_dir=str(tmp_path),
    )
    return any(i.msg_type is ImuBatch for i in factory(ctx).inputs())


@pytest.mark.slow
def test_process_with_the_estimation_on_batches(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The real estimation operator over IMU and truth batches: batch outputs,
    every one of them in the summary. The estimation holds the proximal unit's
    latest sample, which with batches may be a batch older (docs/deviations.md
    item 9), so the figures are close, not equal. The paper's method (the
    reference mode): a 4 s recording is all hinge learning in the vqf default,
    whose fits batching moves (tests/test_estimation_batch.py bounds that)."""
    pytest.importorskip("operators.estimation")
    import msgspec

    from pipeline import session as session_mod
    from pipeline.cli import main

    rec, cfg = sim_file(tmp_path)
    s = session_mod.load(cfg)
    paper = msgspec.structs.replace(s.filter, method="paper")
    cfg.write_text(session_mod.dumps(msgspec.structs.replace(s, filter=paper)))
    if not _takes_batches(cfg, tmp_path):
        pytest.skip("the estimation operator takes no ImuBatch")
    write(tmp_path / "b.mcap", batched(read_records(rec), 10))
    one = process_file(rec, cfg, tmp_path / "a-out.mcap")
    many = process_file(tmp_path / "b.mcap", cfg, tmp_path / "b-out.mcap")
    assert many.input_samples == one.input_samples and many.input_messages < one.input_messages / 5
    assert set(many.accuracy) == set(one.accuracy) and "knee_right/fused" in many.accuracy
    for k, v in one.accuracy.items():
        w = many.accuracy[k]
        assert abs(w["n"] - v["n"]) <= 20, k
        if k.endswith("/fused"):
            assert abs(w["rmse_deg"] - v["rmse_deg"]) < 0.1, (k, v, w)
    topics = {c.topic for c in read_info(tmp_path / "b-out.mcap").channels.values()}
    assert keys.batch(keys.angle("clinic-a", "bench", "knee_right", "fused")) in topics
    assert (
        main(
            [
                "process",
                str(tmp_path / "b.mcap"),
                "--config",
                str(cfg),
                "-o",
                str(tmp_path / "c.mcap"),
                "--no-progress",
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    assert "knee_right/fused" in captured.out and "samples)" in captured.err


def _samples_by_key(path: Path) -> dict[str, list[bytes]]:
    """Each key's messages, a batch as its per-sample messages (encoded), but
    the operator's own diagnostics (they count the messages published)."""
    out: dict[str, list[bytes]] = {}
    for m in iter_messages(path):
        if m.topic.endswith("/diag/estimation"):
            continue
        t = message_type(m.topic)
        kept = out.setdefault(m.topic, [])
        if t in BATCH_OF:
            kept += [encode(x) for x in items(decoder(t).decode(m.data))]
        else:
            kept.append(m.data)
    return out


# vqf's case (6 s) in the slow tier: the fast tier stays under a minute
@pytest.mark.parametrize("method", ["paper", pytest.param("vqf", marks=pytest.mark.slow)])
def test_process_answers_a_second_of_batches_at_once_with_the_same_samples(
    method: str, tmp_path: Path
) -> None:
    """``process`` answers a joint's batches once a second (BATCH_OUT_S): the
    golden session (camera then gone: modes change; the ankle on 50 ms
    batches) and a squat in batches of 10 give, key by key, the very samples
    that one answer per ImuBatch gives, in fewer messages of at most 1 s."""
    pytest.importorskip("operators.estimation")
    from apps.process import BATCH_OUT_S
    from pipeline import session as session_mod
    from pipeline.registry import factory
    from tests.golden.compare import GOLDEN

    make = factory("estimation")
    rec, cfg = sim_file(tmp_path)
    write(tmp_path / "b.mcap", batched(read_records(rec), 10))
    golden = tmp_path / "golden.toml"
    for path, src in ((cfg, cfg), (golden, GOLDEN / "session.toml")):
        s = session_mod.load(src)
        f = msgspec.structs.replace(s.filter, method=method)
        path.write_text(session_mod.dumps(msgspec.structs.replace(s, filter=f)))
    for i, (inp, config) in enumerate(
        ((GOLDEN / "session.mcap", golden), (tmp_path / "b.mcap", cfg))
    ):
        s = session_mod.load(config)

        def each_batch(ctx: Context) -> Core:
            return make("estimation", {"persist": False}, ctx)

        one = process_file(inp, config, tmp_path / f"{i}-one.mcap", factory=each_batch,
                           site=s.site, subject=s.subject)  # fmt: skip
        long = process_file(inp, config, tmp_path / f"{i}-long.mcap")
        want, got = (
            _samples_by_key(tmp_path / f"{i}-one.mcap"),
            _samples_by_key(tmp_path / f"{i}-long.mcap"),
        )
        assert got == want and any(k.endswith("/gyro/batch") for k in got)
        assert long.output_messages < one.output_messages
        # (a hinge's fused backlog is one batch either way: vqf)
        answered = {m.data for m in iter_messages(tmp_path / f"{i}-one.mcap")}
        for m in iter_messages(tmp_path / f"{i}-long.mcap"):
            t = message_type(m.topic)
            if t in BATCH_OF and m.data not in answered:
                b = decoder(t).decode(m.data)
                assert int(b.ts_ns[-1] - b.ts_ns[0]) < BATCH_OUT_S * 1e9, m.topic


# -- report ------------------------------------------------------------------------------


@pytest.mark.slow
def test_report_on_batches_is_the_per_sample_report(tmp_path: Path) -> None:
    from apps.report import analyse, load_session, write_report
    from tests.support.squat import Squat, squat_messages, write_mcap

    sq = Squat(rate_hz=100.0)
    recs = squat_messages(sq, seed=3)
    many = batched(recs, 10)
    assert {type(m) for _, _, m in many} >= set(BATCH_TYPES)
    write_mcap(tmp_path / "one.mcap", recs)
    write_mcap(tmp_path / "many.mcap", many)
    a, b = load_session(tmp_path / "one.mcap"), load_session(tmp_path / "many.mcap")
    for joint, by_source in a.angles.items():
        for source, series in by_source.items():
            other = b.angles[joint][source]
            assert np.array_equal(series.t_ns, other.t_ns)
            assert np.array_equal(series.angle_rad, other.angle_rad)
            assert (series.var_rad2 is None) == (other.var_rad2 is None)
            if series.var_rad2 is not None:
                assert other.var_rad2 is not None
                assert np.array_equal(series.var_rad2, other.var_rad2, equal_nan=True)
    assert a.truth.keys() == b.truth.keys()
    assert all(np.array_equal(a.truth[j].angle_rad, b.truth[j].angle_rad) for j in a.truth)
    assert a.imu.keys() == b.imu.keys()
    for u, (t, seq) in a.imu.items():
        assert np.array_equal(t, b.imu[u][0]) and np.array_equal(seq, b.imu[u][1])
    assert a.rejected == b.rejected and sum(sum(c.values()) for c in a.rejected.values()) > 0
    qa, qb = analyse(a).quality, analyse(b).quality
    assert qa == qb and qa.imu["shank_left"]["lost"] == sq.lost_samples
    ra = write_report(a, tmp_path / "ra")
    rb = write_report(b, tmp_path / "rb")
    assert ra.summary["joints"] and ra.summary.pop("recording") == "one.mcap"
    assert rb.summary.pop("recording") == "many.mcap"
    assert ra.summary == rb.summary
    assert ra.html_path.read_text().replace("one.mcap", "many.mcap") == rb.html_path.read_text()
    assert [p.name for p in ra.figure_paths] == [p.name for p in rb.figure_paths]
    for fa, fb in zip(ra.figure_paths, rb.figure_paths, strict=True):
        assert fa.read_bytes() == fb.read_bytes(), fa.name


def test_report_chooses_the_subject_by_samples(tmp_path: Path) -> None:
    """A subject with 100 angles in 10 batches is chosen over one with 20 per sample."""
    from apps.report import session_from_messages

    recs: list[Record] = []
    for i in range(100):
        t = T0 + i * 10_000_000
        recs.append(
            (t, keys.angle(SITE, "batched", "knee", "fused"), JointAngle(t, "knee", "fused", 0.1))
        )
        if i < 20:
            recs.append(
                (
                    t,
                    keys.angle(SITE, "single", "knee", "fused"),
                    JointAngle(t, "knee", "fused", 0.1),
                )
            )
    many = batched(recs, 10, kinds=("angle",))
    many = [r for r in many if "/single/" not in r[1]] + [r for r in recs if "/single/" in r[1]]
    s = session_from_messages((log, k, encode(m)) for log, k, m in sorted(many, key=lambda r: r[0]))
    assert s.subject == "batched" and len(s.angles["knee"]["fused"].t_ns) == 100


# -- forwarder and importers ------------------------------------------------------------


def test_catch_up_sees_batches_as_their_samples() -> None:
    from operators.forwarder import CatchUpCore, CatchUpParams

    p = "jf/home-0412/s-0412"
    core = CatchUpCore(
        CatchUpParams(hubs=["home-0412/s-0412"], recording="x.mcap", margin_s=1.0, lag_s=1.0)
    )
    key = f"{p}/imu/thigh/batch"
    batches = [imu_batch("thigh", s, 10, t0=10**9) for s in range(0, 500, 10)]
    live = [b for i, b in enumerate(batches) if i != 20]  # seq 200-209 lost on the way
    for b in live:
        core.live(key, encode(b), b.t_ns)
    assert core.counts["seq gaps"] == 1  # consecutive batches are no gap
    (want,) = core.due(100 * 10**9)
    gap = batches[20]
    assert want.t_from <= gap.ts_ns[0] and gap.t_ns <= want.t_to
    core.begin(want, iter([(key, b.t_ns, encode(b)) for b in live]))
    new = [
        i
        for i, b in enumerate(batches)
        if want.t_from <= b.t_ns <= want.t_to and core.reply(want, key, encode(b))
    ]
    assert new == [20]  # only the lost batch; nothing twice
    assert not core.reply(want, key, encode(gap))


def test_load_recording_reads_batches(tmp_path: Path) -> None:
    from apps.importers import load_recording

    recs = swing_records(1.0)
    write(tmp_path / "one.mcap", recs)
    write(tmp_path / "many.mcap", batched(recs, 10))
    a, b = load_recording(tmp_path / "one.mcap"), load_recording(tmp_path / "many.mcap")
    assert a.imu.keys() == b.imu.keys() == {"thigh", "shank"}
    for u in a.imu:
        assert np.array_equal(a.imu[u].t_ns, b.imu[u].t_ns)
        assert np.array_equal(a.imu[u].acc, b.imu[u].acc)
        assert np.array_equal(a.imu[u].gyr, b.imu[u].gyr)
    assert a.truth.keys() == b.truth.keys()
    for j in a.truth:
        assert np.array_equal(a.truth[j][0], b.truth[j][0]) and np.array_equal(
            a.truth[j][1], b.truth[j][1]
        )
