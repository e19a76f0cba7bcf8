"""The recorder through the bus: lossless, exact gap reports, record → replay
→ record, a full disk, and a kill -9 (issue 6 items 1, 2, 5; issue 8)."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

import pytest
import zenoh
from mcap.reader import make_reader

from apps.recover import recover
from apps.replay import replay
from operators.recorder import Recorder
from pipeline import keys
from pipeline.mcap_io import iter_messages, read_info, stats_from_metadata
from pipeline.messages import ImuSample, encode
from tests.support import REPO, free_port, wait_for
from tests.support.bus import Running, publisher

#: the command line in a child process (``python -m pipeline.cli`` would load
#: pipeline.cli twice, as __main__ and as itself, and UserError with it)
JOINTFLOW = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main())"]


def imu_payload(unit: str, seq: int) -> bytes:
    t = 1_700_000_000_000_000_000 + seq * 1_000_000
    return encode(
        ImuSample(t, seq, unit, (0.1 * (seq % 7), 9.81, 0.2), (0.01, 0.02 * seq % 3, 0.0))
    )


def test_lossless_at_16_units(session: zenoh.Session, tmp_path: Path) -> None:
    """16 units, 600 samples each, published as fast as the bus takes them."""
    out = tmp_path / "rec.mcap"
    rec = Running(session, out, "jf/clinic-a/p1/**")
    units = [f"u{i:02d}" for i in range(16)]
    pubs = {u: publisher(session, keys.imu("clinic-a", "p1", u)) for u in units}
    sent: dict[str, list[bytes]] = {u: [] for u in units}
    for seq in range(600):
        for u in units:
            p = imu_payload(u, seq)
            pubs[u].put(p)
            sent[u].append(p)
    stats = rec.finish()
    for pub in pubs.values():
        pub.undeclare()  # type: ignore[no-untyped-call]
    assert sum(s.messages for s in stats.values()) == 16 * 600
    assert all(s.missed == 0 and s.invalid == 0 for s in stats.values())
    got: dict[str, list[bytes]] = {u: [] for u in units}
    for m in iter_messages(out):
        got[keys.parse(m.topic).rest[0]].append(m.data)
    assert got == sent  # bytes exactly as published, in order
    stored = stats_from_metadata(read_info(out).metadata["jointflow.statistics"])
    assert {k: (s.messages, s.missed) for k, s in stored.items()} == {
        keys.imu("clinic-a", "p1", u): (600, 0) for u in units
    }


def test_gaps_are_reported_exactly(session: zenoh.Session, tmp_path: Path) -> None:
    out = tmp_path / "gaps.mcap"
    rec = Running(session, out)
    key = keys.imu("s", "p", "u1")
    pub = publisher(session, key)
    seqs = [*range(0, 100), *range(120, 200), *range(201, 300)]
    for seq in seqs:
        pub.put(imu_payload("u1", seq))
    stats = rec.finish()
    pub.undeclare()  # type: ignore[no-untyped-call]
    s = stats[key]
    assert (s.messages, s.missed, s.missing) == (len(seqs), 21, [(100, 119), (200, 200)])
    assert rec.core.gaps == [(key, 100, 119), (key, 200, 200)]


def test_record_replay_record_gives_the_same_payloads(
    session: zenoh.Session, tmp_path: Path
) -> None:
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    rec = Running(session, first, "jf/s/**")
    pubs = [publisher(session, keys.imu("s", "p", u)) for u in ("l", "r")]
    for seq in range(300):
        for u, pub in zip(("l", "r"), pubs, strict=True):
            pub.put(imu_payload(u, seq))
    rec.finish()
    for pub in pubs:
        pub.undeclare()  # type: ignore[no-untyped-call]
    rec2 = Running(session, second, "jf/t/**")
    result = replay(first, session, rate=None, remap=[("jf/s", "jf/t")])
    rec2.finish()
    assert result.published == 600
    a = [(m.topic.replace("jf/s/", "jf/t/"), m.data) for m in iter_messages(first)]
    b = [(m.topic, m.data) for m in iter_messages(second)]
    assert a == b and len(a) == 600


def test_replay_keeps_the_timing_and_filters(session: zenoh.Session, tmp_path: Path) -> None:
    from pipeline.mcap_io import McapSink

    path = tmp_path / "timed.mcap"
    with McapSink(path) as sink:
        for seq in range(21):  # 0.2 s of recording at 100 Hz, two units
            for u in ("a", "b"):
                sink.write(keys.imu("s", "p", u), imu_payload(u, seq), seq * 10_000_000)
    got: list[str] = []
    sub = session.declare_subscriber("jf/**", lambda s: got.append(str(s.key_expr)))
    began = time.monotonic()
    r = replay(path, session, rate=0.5, topics=["jf/s/p/imu/a"], start_s=0.05)
    elapsed = time.monotonic() - began
    assert wait_for(lambda: len(got) == 16)
    sub.undeclare()  # type: ignore[no-untyped-call]
    assert r.published == 16 and set(got) == {"jf/s/p/imu/a"}
    assert 0.28 <= elapsed < 1.0  # 0.15 s of recording at half speed


class FullDisk:
    """A file that takes ``room`` bytes, then fails like a full disk."""

    def __init__(self, path: Path, room: int) -> None:
        self.f: IO[bytes] = open(path, "wb")  # noqa: SIM115
        self.room = room

    def write(self, data: bytes) -> int:
        if self.f.tell() + len(data) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self.f.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.f, name)


def test_disk_full_is_a_clear_error_and_the_file_stays_readable(tmp_path: Path) -> None:
    out = tmp_path / "full.mcap"
    core = Recorder("rec", out=out, flush_s=0.05, overwrite=True)
    core.open()
    assert core.sink is not None
    core.sink.close()  # reopen on a "disk" with 200 kB of room
    from pipeline.mcap_io import McapSink

    core.sink = McapSink(out, opener=lambda p: FullDisk(p, 200_000))  # type: ignore[arg-type,return-value]
    key = keys.imu("s", "p", "u")
    error = None
    sent = 0
    for seq in range(100_000):
        try:
            core.step(key, imu_payload("u", seq), 1_000 + seq * 1_000_000)
            sent += 1
        except Exception as e:
            error = e
            break
    assert error is not None and "disk full" in str(error) and "jointflow recover" in str(error)
    with pytest.raises(type(error)):  # it stays stopped, it does not write half records
        core.step(key, imu_payload("u", 0), 0)
    r = recover(out, tmp_path / "whole.mcap")
    assert not r.complete and r.messages > 0
    msgs = list(iter_messages(tmp_path / "whole.mcap"))
    assert [m.data for m in msgs] == [imu_payload("u", s) for s in range(len(msgs))]
    assert sent - len(msgs) <= 60  # at most ~ one flush period (50 ms of 1 kHz) lost


def test_kill_9_loses_at_most_about_a_second(tmp_path: Path) -> None:
    """A real ``jointflow record`` process, fed at 1 kHz over 127.0.0.1, killed."""
    out = tmp_path / "killed.mcap"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = open(tmp_path / "record.log", "wb")  # noqa: SIM115
    child = subprocess.Popen(
        [
            *JOINTFLOW,
            "record",
            "-o",
            str(out),
            "--listen",
            endpoint,
            "jf/**",
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=log,
    )
    from pipeline.bus import BusOptions, build_config

    session = zenoh.open(build_config(BusOptions(connect=(endpoint,))))
    try:
        alive = keys.alive("local", "recorder", "recorder")
        assert wait_for(lambda: len(list(session.liveliness().get(alive, timeout=0.2))) > 0, 10)
        key = keys.imu("s", "p", "u")
        pub = publisher(session, key)
        seq = 0
        began = time.monotonic()
        while time.monotonic() - began < 2.5:
            due = began + seq / 1000
            delay = due - time.monotonic()  # once: a second reading may be negative
            if delay > 0:
                time.sleep(delay)  # on purpose: 1 kHz
            pub.put(imu_payload("u", seq))
            seq += 1
        time.sleep(0.05)  # on purpose: the last samples reach the child before its kill
        child.send_signal(signal.SIGKILL)
        child.wait(5)
        pub.undeclare()  # type: ignore[no-untyped-call]
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        session.close()  # type: ignore[no-untyped-call]
        log.close()
    assert out.exists()
    r = recover(out, tmp_path / "recovered.mcap")
    assert not r.complete
    msgs = list(iter_messages(tmp_path / "recovered.mcap", topics=lambda t: t == key))
    assert [m.data for m in msgs] == [imu_payload("u", s) for s in range(len(msgs))]
    print(f"kill -9 after {seq} samples at 1 kHz: {len(msgs)} recovered, {seq - len(msgs)} lost")
    assert seq - len(msgs) <= 1300, (seq, len(msgs))  # at most about 1 s of 1 kHz lost
    assert len(msgs) >= 1000
    with open(tmp_path / "recovered.mcap", "rb") as f:  # whole: the library reads its summary
        assert make_reader(f).get_summary() is not None


def test_liveliness_is_recorded_as_presence(session: zenoh.Session, tmp_path: Path) -> None:
    from pipeline.core import Presence
    from pipeline.messages import decoder

    out = tmp_path / "alive.mcap"
    before = session.liveliness().declare_token(keys.alive("s", "p", "early"))
    rec = Running(session, out, "jf/s/**")
    token = session.liveliness().declare_token(keys.alive("s", "p", "camera"))
    assert wait_for(lambda: rec.core.sink is not None and len(rec.core.stats) == 2)
    token.undeclare()  # type: ignore[no-untyped-call]
    assert wait_for(lambda: rec.core.stats[keys.alive("s", "p", "camera")].messages == 2)
    rec.finish()
    before.undeclare()  # type: ignore[no-untyped-call]
    seen = [(m.topic, decoder(Presence).decode(m.data).alive) for m in iter_messages(out)]
    assert seen == [
        (keys.alive("s", "p", "early"), True),  # a token there before the recorder
        (keys.alive("s", "p", "camera"), True),
        (keys.alive("s", "p", "camera"), False),
    ]


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Any:
    """A 128 KiB tmpfs of the test's own (needs root, as CI is)."""
    mount = tmp_path / "tiny"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=128k", "tmpfs", str(mount)], capture_output=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_real_full_disk(tiny_disk: Path, tmp_path: Path) -> None:
    """``jointflow record`` onto a disk that fills: exit 2 with a clear error;
    everything flushed before is recovered."""
    import random

    out = tiny_disk / "full.mcap"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    child = subprocess.Popen(
        [*JOINTFLOW, "record", "-o", str(out), "--listen", endpoint],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    from pipeline.bus import BusOptions, build_config

    rng = random.Random(7)
    key = "jf/s/p/blob/x"  # not a contract key: a schemaless channel, any JSON
    sent: list[bytes] = []
    session = zenoh.open(build_config(BusOptions(connect=(endpoint,))))
    try:
        alive = keys.alive("local", "recorder", "recorder")
        assert wait_for(lambda: len(list(session.liveliness().get(alive, timeout=0.2))) > 0, 10)
        pub = publisher(session, key)
        began = time.monotonic()
        while child.poll() is None and time.monotonic() - began < 15:
            payload = b'"%s"' % rng.randbytes(500).hex().encode()
            pub.put(payload)
            sent.append(payload)
            time.sleep(0.005)  # on purpose: 200 Hz
        pub.undeclare()  # type: ignore[no-untyped-call]
        _, err = child.communicate(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
        session.close()  # type: ignore[no-untyped-call]
    text = err.decode()
    assert child.returncode == 2, text[-1000:]
    assert "disk full" in text and "jointflow recover" in text and str(out) in text
    r = recover(out, tmp_path / "whole.mcap")
    got = [m.data for m in iter_messages(r.output, topics=lambda t: t == key)]
    assert len(got) > 50 and got == sent[: len(got)]


def test_replay_honours_ctrl_c(tmp_path: Path) -> None:
    from pipeline.mcap_io import McapSink

    path = tmp_path / "long.mcap"
    with McapSink(path) as sink:
        for seq in range(600):  # 60 s of recording at 10 Hz
            sink.write(keys.imu("s", "p", "u"), imu_payload("u", seq), seq * 100_000_000)
    child = subprocess.Popen(
        [*JOINTFLOW, "replay", str(path), "--rate", "1"],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    time.sleep(1.5)  # on purpose: Ctrl-C in the middle of a replay
    child.send_signal(signal.SIGINT)
    _, err = child.communicate(timeout=5)
    assert child.returncode == 130, err.decode()[-500:]
    assert "interrupted after" in err.decode()


def test_the_dataflow_factory(tmp_path: Path) -> None:
    from operators.recorder import make
    from pipeline.core import Context

    (tmp_path / "SESSION.toml").write_text('site = "clinic-a"\n')
    (tmp_path / "DATAFLOW.toml").write_text('site = "clinic-a"\n')
    ctx = Context(
        site="clinic-a",
        subject="p1",
        session_file=str(tmp_path / "SESSION.toml"),
        base_dir=str(tmp_path),
        state_dir=str(tmp_path / "state"),
    )
    with pytest.raises(msgspec_error()):
        make("rec", {"out": "x.mcap", "nope": 1}, ctx)
    with pytest.raises(ValueError, match="max_duration_s"):
        make("rec", {"out": "x.mcap", "max_duration_s": -1}, ctx)
    core = make("rec", {"out": "rec/s.mcap", "dataflow": "DATAFLOW.toml"}, ctx)
    assert [i.keyexpr for i in core.inputs()] == ["jf/clinic-a/p1/**"] * 2  # samples, tokens
    assert not (tmp_path / "rec").exists()  # no side effects before the first message
    key = keys.imu("clinic-a", "p1", "u")
    core.step(key, imu_payload("u", 0), 1)
    core.close()
    again = make("rec", {"out": "rec/s.mcap"}, ctx)  # a restart must not overwrite
    again.step(key, imu_payload("u", 1), 2)
    again.close()
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == ["s-1.mcap", "s.mcap"]
    meta = read_info(tmp_path / "rec" / "s.mcap").metadata
    assert meta["jointflow.session"]["text"] == 'site = "clinic-a"\n'
    assert meta["jointflow.dataflow"]["path"].endswith("DATAFLOW.toml")
    assert meta["jointflow"]["writer"] == "recorder rec"


def msgspec_error() -> type[Exception]:
    import msgspec

    return msgspec.ValidationError
