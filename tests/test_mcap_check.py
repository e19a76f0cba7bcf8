"""A check by an MCAP reader that is not jointflow's code (issue 6, Done when):
tests/mcapcheck, built on the foxglove/mcap Go library and the
santhosh-tekuri/jsonschema validator: CRCs, indexes, statistics, and every
channel's JSON schema validating its messages.

Needs Go (the modules come from the Go module proxy, or its cache); skipped
with the reason otherwise. By hand: ``cd tests/mcapcheck && go run . FILE.mcap``.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import zenoh
from mcap.writer import Writer

from apps.recover import recover
from operators.recorder import Recorder, record
from pipeline import keys
from pipeline.mcap_io import McapSink, schema_data
from pipeline.messages import (
    CalibState,
    FilterDiag,
    ImuSample,
    JointAngle,
    OperatorDiag,
    SkeletonFrame,
    encode,
)
from tests.support.mcap import check


def publish_everything(session: zenoh.Session) -> int:
    pubs: dict[str, Any] = {}

    def put(key: str, payload: bytes) -> None:
        if key not in pubs:
            pubs[key] = session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        pubs[key].put(payload)

    n = 0
    for i in range(500):
        t = 1_700_000_000_000_000_000 + i * 1_000_000
        for u in ("thigh_r", "shank_r"):
            put(
                keys.imu("clinic-a", "p1", u),
                encode(ImuSample(t, i, u, (0.1, 0.2, 9.8), (0.0, 0.3, 0.0))),
            )
            n += 1
        if i % 33 == 0:
            frame = SkeletonFrame(
                t, i // 33, "kinect", {"knee_right": (0.1, -0.4, 2.1)}, {"knee_right": 0.8}
            )
            put(keys.skeleton("clinic-a", "p1", "kinect"), encode(frame))
            for source in ("fused", "accel", "gyro", "camera"):
                put(
                    keys.angle("clinic-a", "p1", "knee_right", source),
                    encode(JointAngle(t, "knee_right", source, 0.5, var_rad2=1e-3)),
                )
            put(
                keys.calib("clinic-a", "p1", "knee_right"),
                encode(CalibState(t, "p1", "knee_right", "calibrating", 0.01, 1e-6, 0.02, 1e-5)),
            )
            put(
                keys.diag("clinic-a", "p1", "est", "filter", "knee_right"),
                encode(FilterDiag(t, "knee_right", "camera", "calibrating", 0.01, 0.3, 1e-3)),
            )
            n += 7
    put(keys.diag("clinic-a", "p1", "est"), encode(OperatorDiag(1, "est", 10, 9, {"invalid": 1})))
    put(keys.imu("clinic-a", "p1", "thigh_r"), b'{"t_ns": 1, "seq": "not a number"}')  # kept, aside
    for p in pubs.values():
        p.undeclare()
    return n + 2


def test_a_recording_through_the_bus_passes(
    checker: Path, session: zenoh.Session, tmp_path: Path
) -> None:
    out = tmp_path / "bus.mcap"
    core = Recorder("recorder", out=out, keyexprs=["jf/**"], query_calibration=False)
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(
        target=record,
        args=(core, session),
        kwargs={"stop": stop, "ready": ready, "install_signals": False},
    )
    thread.start()
    assert ready.wait(5)
    sent = publish_everything(session)
    stop.set()
    thread.join(30)
    (report,) = check(checker, out)
    assert report["ok"], report["errors"]
    assert report["chunks"] >= 1 and report["messages"] >= sent  # + the recorder's own diag
    assert report["channels"]["jf/clinic-a/p1/imu/thigh_r (invalid payloads)"]["messages"] == 1
    schemas = {v["schema"] for v in report["channels"].values()}
    assert {
        "ImuSample",
        "SkeletonFrame",
        "JointAngle",
        "CalibState",
        "FilterDiag",
        "OperatorDiag",
    } <= schemas
    assert {"jointflow", "jointflow.statistics", "jointflow.calibration"} <= set(report["metadata"])


def test_rotated_and_recovered_files_pass(checker: Path, tmp_path: Path) -> None:
    key = keys.imu("s", "p", "u")
    with McapSink(tmp_path / "rot.mcap", max_duration_s=0.5, chunk_size=4000) as sink:
        for seq in range(1500):
            sink.write(
                key, encode(ImuSample(seq, seq, "u", (0, 0, 9.8), (0, 0, 0))), seq * 1_000_000
            )
            if seq % 100 == 0:
                sink.flush()
    cut = tmp_path / "cut.mcap"
    data = sink.paths[0].read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    recover(cut, tmp_path / "whole.mcap")
    reports = check(checker, *sink.paths, tmp_path / "whole.mcap")
    assert all(r["ok"] for r in reports) and len(reports) == 4


def test_the_checker_catches_what_it_must(checker: Path, tmp_path: Path) -> None:
    bad_schema = tmp_path / "bad-message.mcap"
    with open(bad_schema, "wb") as f:
        w = Writer(f, enable_data_crcs=True)
        w.start()
        sid = w.register_schema("JointAngle", "jsonschema", schema_data(JointAngle))
        c = w.register_channel("jf/a/p/angle/knee_left/fused", "json", sid)
        w.add_message(c, 1, b'{"t_ns": 1, "joint": "knee_left", "source": "fused"}', 1)  # no angle
        w.finish()  # type: ignore[no-untyped-call]
    no_schema = tmp_path / "no-schema.mcap"
    with open(no_schema, "wb") as f:
        w = Writer(f, enable_data_crcs=True)
        w.start()
        c = w.register_channel("jf/a/p/imu/u", "json", 0)
        w.add_message(c, 1, encode(ImuSample(1, 0, "u", (0, 0, 9.8), (0, 0, 0))), 1)
        w.finish()  # type: ignore[no-untyped-call]
    good = tmp_path / "good.mcap"
    with McapSink(good) as sink:
        for seq in range(2000):
            sink.write(
                keys.imu("a", "p", "u"),
                encode(ImuSample(seq, seq, "u", (0, 0, 9.8), (0.0, 0.001 * seq, 0))),
                seq,
            )
    flipped = tmp_path / "flipped.mcap"
    data = bytearray(good.read_bytes())
    data[len(data) // 3] ^= 0x40  # inside the chunk
    flipped.write_bytes(bytes(data))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[:-100])
    reports = check(checker, good, bad_schema, no_schema, flipped, cut)
    assert [r["ok"] for r in reports] == [True, False, False, False, False]
    assert "does not validate" in " ".join(reports[1]["errors"])
    assert "no schema" in " ".join(reports[2]["errors"])
    assert any("CRC" in e or "decompress" in e for e in reports[3]["errors"]), reports[3]["errors"]


def test_process_output_passes(checker: Path, tmp_path: Path) -> None:
    from apps.process import process_file
    from tests.support.offline import SITE, SUBJECT, Integrator, recording

    recording(tmp_path / "in.mcap")
    (tmp_path / "S.toml").write_text("")
    process_file(
        tmp_path / "in.mcap",
        tmp_path / "S.toml",
        tmp_path / "out.mcap",
        factory=Integrator,
        site=SITE,
        subject=SUBJECT,
    )
    reports = check(checker, tmp_path / "in.mcap", tmp_path / "out.mcap")
    assert all(r["ok"] for r in reports), [r["errors"] for r in reports]
