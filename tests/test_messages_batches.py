"""The batch messages' binary columns (docs/contract.md §3.4, deviation 16):
JSON and MCAP round trips, bad columns refused with their reason and counted
by a real adapter, and recordings in the older list form read, replayed into
a recording and processed to the same output."""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import msgspec
import numpy as np
import pytest
import zenoh

from apps.process import process_file
from pipeline import keys
from pipeline.mcap_io import McapSink, iter_messages, message_type, schema_data
from pipeline.messages import (
    BATCH_OF,
    FilterDiagBatch,
    ImuBatch,
    ImuSample,
    JointAngleBatch,
    as_lists,
    decoder,
    encode,
)
from tests.golden.compare import GOLDEN, differences
from tests.support import fixtures, wait_for
from tests.support.faults import FUSED, IMU, PERIOD_NS, T0, Rig

rig = fixtures.rig
IMU_BATCH = keys.batch(IMU)
FUSED_BATCH = keys.batch(FUSED)


def imu_batch(first: int, n: int) -> ImuBatch:
    k = np.arange(first, first + n)
    ts = T0 + k * PERIOD_NS
    phi = 0.4 * np.sin(k * 0.05)
    acc = np.stack([9.81 * np.cos(phi), np.full(n, 0.02), 9.81 * np.sin(phi)], axis=1)
    gyr = np.stack([np.zeros(n), 0.02 * np.cos(k * 0.05), np.zeros(n)], axis=1)
    return ImuBatch.of(int(first), "u1", ts, acc, gyr)


def test_each_batch_type_round_trips_through_json_as_base64_columns() -> None:
    b = imu_batch(0, 7)
    wire = json.loads(encode(b))
    assert set(wire) == {"t_ns", "seq", "unit", "ts_ns", "acc_m_s2", "gyr_rad_s"}
    assert base64.b64decode(wire["acc_m_s2"]) == b.acc_m_s2.astype("<f8").tobytes()
    back = decoder(ImuBatch).decode(encode(b))
    assert back == b and back.acc_m_s2.shape == (7, 3) and not back.acc_m_s2.flags.writeable
    assert back.items() == b.items() and back.items()[3] == ImuSample(
        int(b.ts_ns[3]), 3, "u1", tuple(b.acc_m_s2[3].tolist()), tuple(b.gyr_rad_s[3].tolist())
    )
    a = JointAngleBatch.of("knee_left", "fused", b.ts_ns, b.acc_m_s2[:, 0], b.acc_m_s2[:, 2] ** 2)
    g = b.gyr_rad_s
    rejected = [False, True, False, False, False, False, True]
    d = FilterDiagBatch.of("knee_left", "accel", "inertial", b.ts_ns, g[:, 0], g[:, 1], g[:, 2],
                           rejected)  # fmt: skip
    for m in (a, d, JointAngleBatch.of("knee_left", "gyro", b.ts_ns, b.acc_m_s2[:, 1])):
        assert decoder(type(m)).decode(encode(m)) == m
    assert [x.rejected for x in d.items()] == rejected
    assert decoder(JointAngleBatch).decode(encode(a)).var_rad2.tolist() == a.var_rad2.tolist()


def test_batches_round_trip_through_mcap_and_validate_against_their_schema(
    tmp_path: Path,
) -> None:
    sent = [imu_batch(i, 10) for i in range(0, 50, 10)]
    with McapSink(tmp_path / "b.mcap") as sink:
        for b in sent:
            sink.write(IMU_BATCH, encode(b), b.t_ns + 1)
    got = list(iter_messages(tmp_path / "b.mcap"))
    assert [decoder(ImuBatch).decode(m.data) for m in got] == sent
    assert [m.publish_ns for m in got] == [b.t_ns for b in sent]
    assert sink.stats[IMU_BATCH].samples == 50 and sink.stats[IMU_BATCH].invalid == 0
    schema = jsonschema.Draft202012Validator(json.loads(schema_data(ImuBatch)))
    for m in got:
        schema.validate(json.loads(m.data))


def _bad_payloads(good: ImuBatch) -> dict[str, tuple[bytes, str]]:
    """Bad batches after ``good`` (a column short, a NaN, times backwards
    within, a batch before ``good``, not base64): payload, the reason's text."""
    wire = json.loads(encode(good))
    acc = good.acc_m_s2.copy()
    acc[2, 1] = math.nan
    ts = good.ts_ns + 10 * PERIOD_NS
    swapped = ts.copy()
    swapped[[3, 4]] = swapped[[4, 3]]
    later = {**wire, "t_ns": int(ts[-1]), "ts_ns": base64.b64encode(ts.tobytes()).decode()}
    return {
        "short": (
            msgspec.json.encode({**later, "gyr_rad_s": base64.b64encode(b"\0" * 48).decode()}),
            "gyr_rad_s has 48 bytes",
        ),
        "nan": (
            msgspec.json.encode({**later, "acc_m_s2": base64.b64encode(acc.tobytes()).decode()}),
            "acc_m_s2 must be finite, got nan",
        ),
        "unordered": (
            msgspec.json.encode({**later, "ts_ns": base64.b64encode(swapped.tobytes()).decode()}),
            "ts_ns must increase strictly",
        ),
        "garbage": (encode(good).replace(b'"acc_m_s2":"', b'"acc_m_s2":"*'), "base64"),
    }


@pytest.mark.parametrize("case", ["short", "nan", "unordered", "garbage"])
def test_a_bad_column_is_refused_with_its_reason(case: str) -> None:
    payload, reason = _bad_payloads(imu_batch(0, 10))[case]
    with pytest.raises(msgspec.DecodeError, match=reason):
        decoder(ImuBatch).decode(payload)


def test_bad_batches_are_counted_by_the_adapter_and_lose_nothing_else(
    rig: Rig, session: zenoh.Session
) -> None:
    fused: list[JointAngleBatch] = []
    sub = session.declare_subscriber(
        FUSED_BATCH, lambda s: fused.append(decoder(JointAngleBatch).decode(s.payload.to_bytes()))
    )
    pub = session.declare_publisher(
        IMU_BATCH,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    try:
        first, last = imu_batch(0, 10), imu_batch(20, 10)
        bad = _bad_payloads(first)
        old = encode(imu_batch(0, 5))  # times before ``first``'s last: backwards
        payloads = [encode(first), *(p for p, _ in bad.values()), old, encode(last)]
        for p in payloads:
            pub.put(p)
        assert wait_for(lambda: rig.est.received >= len(payloads) and not rig.est._fifo, 10)
        assert rig.est.bad == {"invalid": 3, "non-finite": 1, "time went backwards": 1}
        want = np.concatenate([first.ts_ns, last.ts_ns]).tolist()
        assert wait_for(lambda: sum(map(len, fused)) >= 20, 5)
        assert np.concatenate([f.ts_ns for f in fused]).tolist() == want
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
        pub.undeclare()  # type: ignore[no-untyped-call]


def _in_binary_form(src: Path, dst: Path) -> int:
    """``src`` with every batch payload in the binary form (the rest as is,
    everything at its log and publish times); returns the batches changed."""
    changed = 0
    with McapSink(dst, validate=False) as sink:
        for m in iter_messages(src):
            data = m.data
            t = message_type(m.topic)
            if t in BATCH_OF:
                fresh = encode(decoder(t).decode(data))
                changed += fresh != data
                data = fresh
            sink.write(m.topic, data, m.log_ns, m.publish_ns)
    return changed


def test_the_golden_recording_in_the_list_form_processes_like_its_binary_form(
    tmp_path: Path,
) -> None:
    """tests/golden/session.mcap was recorded before the binary columns: its
    batches are JSON lists. Read as they are and in the binary form, the
    estimation's output is the same, to the bit."""
    old = GOLDEN / "session.mcap"
    lists = [m for m in iter_messages(old) if m.topic.endswith("/batch")]
    assert lists and all(b'"ts_ns":[' in m.data for m in lists)
    binary = tmp_path / "binary.mcap"
    assert _in_binary_form(old, binary) == len(lists)
    process_file(old, GOLDEN / "session.toml", tmp_path / "from_lists.mcap")
    process_file(binary, GOLDEN / "session.toml", tmp_path / "from_binary.mcap")
    assert differences(tmp_path / "from_lists.mcap", tmp_path / "from_binary.mcap") == []
    outs = [m for m in iter_messages(tmp_path / "from_lists.mcap") if m.topic.endswith("/batch")]
    assert outs and all(b'"ts_ns":"' in m.data for m in outs)  # outputs: binary


def test_a_list_form_batch_is_recorded_in_the_binary_form(tmp_path: Path) -> None:
    """An older publisher (or ``replay`` of an older recording, which
    publishes what was recorded) sends lists: the recorder's sink keeps the
    batch, in the form its channel's schema describes."""
    b = imu_batch(0, 4)
    lists: dict[str, Any] = as_lists(b)
    with McapSink(tmp_path / "r.mcap") as sink:
        sink.write(IMU_BATCH, msgspec.json.encode(lists), 10)
    (m,) = iter_messages(tmp_path / "r.mcap")
    assert m.data == encode(b) and sink.stats[IMU_BATCH].invalid == 0
    assert decoder(ImuBatch).decode(msgspec.json.encode(lists)) == b


def test_a_replayed_older_recording_is_recorded_again_in_the_binary_form(
    session: zenoh.Session, tmp_path: Path
) -> None:
    """``replay`` publishes an older recording's list-form batches as they
    are; a recorder on the bus reads them and writes the same batches,
    binary, every sample counted."""
    from apps.replay import replay
    from tests.support.bus import Running

    old, again = tmp_path / "old.mcap", tmp_path / "again.mcap"
    sent = [imu_batch(i, 10) for i in range(0, 100, 10)]
    with McapSink(old, validate=False) as sink:  # payloads as older software wrote them
        for b in sent:
            sink.write(IMU_BATCH, msgspec.json.encode(as_lists(b)), b.t_ns + 1)
    assert all(b'"ts_ns":[' in m.data for m in iter_messages(old))
    rec = Running(session, again, "jf/**")
    result = replay(old, session, rate=None)
    stats = rec.finish()
    assert result.published == len(sent)
    got = [m.data for m in iter_messages(again) if m.topic == IMU_BATCH]
    assert got == [encode(b) for b in sent]
    assert (stats[IMU_BATCH].samples, stats[IMU_BATCH].invalid) == (100, 0)
