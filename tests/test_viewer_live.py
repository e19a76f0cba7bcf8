"""The live viewer's view relay: idle without a viewer, every viewed sample in
~30 frames a second with one, never seen by a recorder's ``**``; the viewer
shows a relay's frames exactly as it shows the messages themselves; and
``jointflow view --connect`` over 127.0.0.1 finds the relay and takes its
frames (the full-rate keys only with ``--direct``)."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgspec
import pytest
import zenoh
from rerun.chunk import RrdReader

from apps.report import iter_recording
from operators.viewer import (
    ViewerCore,
    ViewerParams,
    messages_for_viewer,
    stream_factory,
)
from operators.viewrelay import (
    ReceivedFrame,
    ViewFrame,
    ViewRelay,
    ViewRelayCore,
    ViewRelayParams,
    token_key,
    view_key,
)
from pipeline.adapter import Node
from pipeline.bus import BusOptions, build_config
from pipeline.core import Context, Core
from pipeline.messages import CalibState, JointAngle, encode
from pipeline.registry import factory
from tests.support import REPO, free_port, wait_for
from tests.support.squat import Squat, squat_recording

SITE, SUBJECT = "clinic-a", "s01"
ROOT = f"jf/{SITE}/{SUBJECT}"


def _angle(i: int, joint: str = "knee_left") -> bytes:
    return encode(JointAngle(1_000_000 * (i + 1), joint, "fused", 0.01 * i, var_rad2=1e-4))


def test_the_relay_is_idle_without_a_viewer_and_relays_every_sample_with_one(
    session: zenoh.Session,
) -> None:
    relay = ViewRelay(session, SITE, SUBJECT, period_s=0.02)
    recorder: list[str] = []
    everything = session.declare_subscriber(
        f"{ROOT}/**", lambda s: recorder.append(str(s.key_expr))
    )
    fused = f"{ROOT}/angle/knee_left/fused"
    pub = session.declare_publisher(fused)
    calib = session.declare_publisher(f"{ROOT}/calib/knee_left")
    imu = session.declare_publisher(f"{ROOT}/imu/thigh_left")
    with relay:
        for i in range(20):
            pub.put(_angle(i))
        assert not relay.active and relay.frames == 0  # nobody watches: no rings, no frames
        tokens = [r.ok for r in session.liveliness().get(token_key(SITE, "*", "*"))]
        assert [str(t.key_expr) for t in tokens if t is not None] == [
            token_key(SITE, SUBJECT, "view")
        ]
        frames: list[ViewFrame] = []
        viewer = session.declare_subscriber(
            view_key("*", "*", "*"),  # every slot of every relay
            lambda s: frames.append(msgspec.json.decode(s.payload.to_bytes(), type=ViewFrame)),
        )
        assert wait_for(lambda: relay.active)
        for i in range(300):
            pub.put(_angle(i))
            imu.put(b"{}")  # not a viewed key
            if i % 100 == 0:
                calib.put(b'{"t_ns": 1}')
            time.sleep(0.0005)  # on purpose: 2 kHz
        assert wait_for(lambda: sum(len(f.samples.get(fused, [])) for f in frames) == 300)
        got: dict[str, list[Any]] = defaultdict(list)
        for f in frames:
            for key, raws in f.samples.items():
                got[key] += [msgspec.json.decode(r) for r in raws]
        assert set(got) == {fused, f"{ROOT}/calib/knee_left"}
        assert [m["t_ns"] for m in got[fused]] == [
            1_000_000 * (i + 1) for i in range(300)
        ]  # every sample, in order, the publisher's own payload
        assert len(got[f"{ROOT}/calib/knee_left"]) == 3
        assert 1 < len(frames) < 300  # batched: far fewer frames than samples
        assert [f.seq for f in frames] == list(range(len(frames)))
        viewer.undeclare()  # type: ignore[no-untyped-call]
        assert wait_for(lambda: not relay.active)
        n = relay.frames
        pub.put(_angle(1000))
        time.sleep(0.1)  # on purpose: an absence (no frame without a viewer)
        assert relay.frames == n
    assert not any("@view" in k for k in recorder)  # a verbatim chunk: ** never matches it
    everything.undeclare()  # type: ignore[no-untyped-call]


def _rows(rrd: Path) -> dict[str, list[Any]]:
    rows: dict[str, list[Any]] = defaultdict(list)
    for c in RrdReader(rrd).store().stream():
        if c.is_static:
            continue
        rb = c.to_record_batch()
        if "Scalars:scalars" in rb.schema.names:
            rows[c.entity_path] += rb.column(rb.schema.names.index("Scalars:scalars")).to_pylist()
    return rows


def _wire(frame: ViewFrame) -> ReceivedFrame:
    """A relay's frame as the viewer's input decodes it."""
    return msgspec.json.decode(msgspec.json.encode(frame), type=ReceivedFrame)


def test_the_viewer_shows_a_relays_frames_as_it_shows_the_messages(tmp_path: Path) -> None:
    sq = Squat(rate_hz=100.0, depths_knee_deg=(70.0, 90.0), camera_gap=(4.0, 6.0))
    recording = squat_recording(tmp_path / "s.mcap", sq, seed=2, with_imu=False)
    messages = list(messages_for_viewer(iter_recording(recording)))
    direct = ViewerCore(
        "v", ViewerParams(), stream_factory(save=str(tmp_path / "d.rrd"), connect=None, spawn=False)
    )
    for log_ns, key, msg in messages:
        direct.step(key, msg, log_ns)
    direct.close()
    direct._rec.disconnect()  # the footer: the file is complete
    relayed = ViewerCore(
        "v",
        ViewerParams(relay="view"),
        stream_factory(save=str(tmp_path / "r.rrd"), connect=None, spawn=False),
    )
    frame: dict[str, list[msgspec.Raw]] = defaultdict(list)
    slot = view_key(SITE, SUBJECT, "view", "0")
    seq, frame_start = 0, messages[0][0]
    for log_ns, key, msg in messages:
        if log_ns - frame_start > 33_000_000:
            relayed.step(slot, _wire(ViewFrame(log_ns, seq, dict(frame))), log_ns)
            frame.clear()
            seq, frame_start = seq + 1, log_ns
        frame[key].append(msgspec.Raw(encode(msg)))
    relayed.step(slot, _wire(ViewFrame(frame_start, seq, dict(frame))), 0)
    relayed.close()
    relayed._rec.disconnect()
    assert relayed.received == direct.received == len(messages)
    assert relayed.frames == seq + 1 and relayed.frames_missed == 0
    d, r = _rows(tmp_path / "d.rrd"), _rows(tmp_path / "r.rrd")
    assert any("/angle/" in e for e in d) and any("/calib/" in e for e in d)
    assert d == r  # every curve, the calibration, the modes and presence: the same rows
    notes = relayed.notes()
    assert notes["frames"] == str(seq + 1) and notes["frames_missed"] == "0"


def test_a_malformed_sample_in_a_frame_loses_only_itself(tmp_path: Path) -> None:
    viewer = ViewerCore(
        "v",
        ViewerParams(relay="view"),
        stream_factory(save=str(tmp_path / "m.rrd"), connect=None, spawn=False),
    )
    fused = f"{ROOT}/angle/knee_left/fused"
    good = [msgspec.Raw(_angle(i)) for i in range(5)]
    bad = msgspec.Raw(b'{"t_ns": 7, "joint": "knee_left", "source": "fused", "angle_rad": "x"}')
    frame = ViewFrame(0, 0, {fused: [*good[:2], bad, *good[2:]], f"{ROOT}/imu/thigh": good[:1]})
    viewer.step(view_key(SITE, SUBJECT, "view", "0"), _wire(frame), 0)
    viewer.close()
    viewer._rec.disconnect()
    assert viewer.rejected == {"malformed": 1, "not a viewed key": 1}
    assert viewer.received == 5
    rows = _rows(tmp_path / "m.rrd")
    degrees = [v[0] for v in rows[f"/{fused}"]]
    assert degrees == pytest.approx([math.degrees(0.01 * i) for i in range(5)])
    assert len(rows[f"/{fused}/plus_2sigma"]) == 5


class _Angles(Core):
    """Stands for the estimation: an operator that publishes a subject's angles."""

    def outputs(self) -> Sequence[str]:
        return [f"{ROOT}/angle/*/*", f"{ROOT}/calib/*"]


def _relays(session: zenoh.Session) -> list[str]:
    replies = session.liveliness().get(token_key("*", "*", "*"), timeout=1.0)
    return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)


def test_a_view_relay_is_an_operator_placed_where_the_angles_are(session: zenoh.Session) -> None:
    """No node relays by itself; the ``view-relay`` kind relays its subject
    on the node's session, named after the operator, figures in its diag."""
    bare = Node(session)
    bare.add(_Angles("estimation"), site=SITE, subject=SUBJECT)
    with bare:
        assert _relays(session) == []
    node = Node(session)
    node.add(_Angles("estimation"), site=SITE, subject=SUBJECT)
    core = factory("view-relay")("view", {"period_s": 0.05}, Context(SITE, SUBJECT))
    assert isinstance(core, ViewRelayCore)
    host = node.add(core, site=SITE, subject=SUBJECT)
    with node:
        assert wait_for(lambda: _relays(session) == [token_key(SITE, SUBJECT, "view")])
        # the relay declares its token before the core holds it: wait for both
        assert wait_for(lambda: core.relay is not None)
        assert core.relay is not None and core.relay.period_s == 0.05
        assert host.diagnostics().notes["frames"] == "0"
    assert wait_for(lambda: _relays(session) == [])
    for params, ctx, why in [
        ({"period_s": 0}, Context(SITE, SUBJECT), "period_s"),
        ({"rings": 3}, Context(SITE, SUBJECT), "rings"),
        ({}, Context(SITE, "*"), "one subject"),
    ]:
        with pytest.raises(ValueError, match=why):
            factory("view-relay")("view", params, ctx)


def test_jointflow_view_over_loopback_takes_the_relay_frames(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(build_config(BusOptions(listen=(endpoint,))))
    try:
        node = Node(session)
        host = node.add(_Angles("estimation"), site=SITE, subject=SUBJECT)
        relay_core = ViewRelayCore("view-relay", SITE, SUBJECT, ViewRelayParams())
        node.add(relay_core, site=SITE, subject=SUBJECT)
        node.start()
        assert wait_for(lambda: relay_core.relay is not None)
        relay = relay_core.relay
        assert relay is not None

        def view(*extra: str) -> tuple[subprocess.Popen[str], Path]:
            rrd = tmp_path / f"view{len(extra)}.rrd"
            child = subprocess.Popen(
                [
                    *(sys.executable, "-m", "pipeline.cli", "view", "--connect", endpoint),
                    *("--save", str(rrd), "--site", SITE, "--subject", SUBJECT),
                    *("--duration", "60", *extra),
                ],
                cwd=REPO,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            alive = f"{ROOT}/alive/viewer"
            assert wait_for(lambda: list(session.liveliness().get(alive, timeout=0.5)), 30)
            return child, rrd

        fused_key = f"{ROOT}/angle/knee_left/fused"
        for extra, how in (((), "frames of the view relay"), (("--direct",), "full-rate keys")):
            child, rrd = view(*extra)
            time.sleep(0.5)  # its subscriptions reach this node
            t0 = time.time_ns()
            for i in range(400):
                t = t0 + i * 5_000_000
                host.publish(fused_key, JointAngle(t, "knee_left", "fused", 0.01 * i))
                if i % 100 == 0:
                    cs = CalibState(t, SUBJECT, "knee_left", "calibrating", 0.01, 1e-6, 0.02, 1e-6)
                    host.publish(f"{ROOT}/calib/knee_left", cs)
                time.sleep(0.005)  # on purpose: 200 Hz
            time.sleep(0.5)  # on purpose: the viewer draws what came before its Ctrl-C
            child.send_signal(2)
            out, _ = child.communicate(timeout=30)
            assert child.returncode == 0, out
            assert how in out, out
            assert "SCHED_IDLE" in out or "nice 10" in out, out
            rows = _rows(rrd)
            fused = rows[f"/{ROOT}/angle/knee_left/fused"]
            if not extra:
                assert relay.frames > 0
                # Every sample, unless the viewer (SCHED_IDLE) was starved for
                # longer than its 8 frame slots on a busy machine, which it says.
                assert len(fused) == 400 or "(0 missed)" not in out, out
                assert len(fused) > 100, out
            else:
                assert len(fused) > 100, out  # newest-wins may supersede some
            # 4 calibrations 0.5 s apart, drawn as a series; newest-wins lets a
            # viewer starved (SCHED_IDLE) for over 0.5 s on a busy machine lose one
            # (a CI run: 2 of 4 with --direct)
            assert len(rows[f"/{ROOT}/calib/knee_left/gyro_bias_deg_s"]) >= 2
        node.stop()
    finally:
        session.close()  # type: ignore[no-untyped-call]


@pytest.mark.parametrize("period_s, capacity", [(0.0, 100), (0.1, 4)])
def test_relay_params_are_checked(session: zenoh.Session, period_s: float, capacity: int) -> None:
    with pytest.raises(ValueError):
        ViewRelay(session, SITE, SUBJECT, period_s=period_s, capacity=capacity)
