"""Disk full while recording (issue 8, item 1): a clear error, and what was
written stays readable.

The test mounts a small tmpfs (``mount -t tmpfs -o size=512k``; skipped when
mounting is not permitted) and records into it until it is full, through the
adapter on an isolated session and through ``jointflow record`` as a user
runs it. The recorder stops with an error naming the disk, the file and the
way out (``jointflow recover``); the operator's diagnostics say so; and
``jointflow recover`` gives back a whole file holding an unbroken prefix of
what was sent (every message decodes, no ``seq`` missing in it).
"""

from __future__ import annotations

import random
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from apps.recover import recover
from operators.recorder import Recorder, RecordingError
from pipeline import keys
from pipeline.adapter import Node
from pipeline.bus import BusOptions, build_config
from pipeline.mcap_io import iter_messages
from pipeline.messages import ImuSample, OperatorDiag, decode, encode
from tests.support import REPO, free_port, wait_for, wait_until

SITE, SUBJECT = "lab", "p01"
KEY = keys.imu(SITE, SUBJECT, "u1")


@pytest.fixture
def full_disk(tmp_path: Path) -> Iterator[Path]:
    mnt = tmp_path / "small"
    mnt.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def noisy(seq: int, rng: random.Random) -> ImuSample:
    """Samples that do not compress well (a 512 kB disk fills quickly)."""
    return ImuSample(
        1_000_000 * (seq + 1),
        seq,
        "u1",
        (rng.gauss(0, 9.8), rng.gauss(0, 9.8), rng.gauss(0, 9.8)),
        (rng.gauss(0, 1), rng.gauss(0, 1), rng.gauss(0, 1)),
    )


def check_recovered(src: Path, out: Path) -> int:
    """Recover ``src`` into ``out``: an unbroken prefix of seq 0.., all decodable."""
    result = recover(src, out)
    seqs = [decode(ImuSample, m.data).seq for m in iter_messages(out) if m.topic == KEY]
    assert seqs == list(range(len(seqs)))
    assert result.messages >= len(seqs) > 0
    return len(seqs)


def test_disk_full_through_the_adapter(
    full_disk: Path, session: zenoh.Session, tmp_path: Path
) -> None:
    path = full_disk / "session.mcap"
    core = Recorder("recorder", out=path, keyexprs=[KEY], flush_s=0.05, query_calibration=False)
    node = Node(session)
    host = node.add(core, site=SITE, subject=SUBJECT, diag_period_s=0.05)
    diags: list[OperatorDiag] = []
    sub = session.declare_subscriber(
        keys.diag(SITE, SUBJECT, "recorder"),
        lambda s: diags.append(decode(OperatorDiag, s.payload.to_bytes())),
    )
    pub = session.declare_publisher(KEY)
    rng = random.Random(1)
    node.start()
    sent = 0
    try:
        while not host.failed and sent < 500_000:
            for _ in range(500):
                pub.put(encode(noisy(sent, rng)))
                sent += 1
            time.sleep(0.002)  # on purpose: the recorder's thread writes meanwhile
        assert host.failed, "the disk never filled"
        assert wait_for(lambda: diags and "error" in diags[-1].notes, timeout=3)
    finally:
        pub.undeclare()  # type: ignore[no-untyped-call]
        sub.undeclare()  # type: ignore[no-untyped-call]
        node.stop()
    assert isinstance(core.error, RecordingError)
    text = str(core.error)
    assert "disk full" in text and str(path) in text and "jointflow recover" in text
    assert diags[-1].notes["error"] == text
    kept = check_recovered(path, tmp_path / "recovered.mcap")
    print(f"disk full after {sent} samples sent; recovered an unbroken prefix of {kept}: {text}")


JOINTFLOW = [str(Path(sys.executable).with_name("jointflow"))]
PYTHON_M = [sys.executable, "-m", "pipeline.cli"]


@pytest.mark.parametrize(
    "launcher",
    [
        pytest.param(JOINTFLOW, id="jointflow"),
        pytest.param(
            PYTHON_M,
            id="python-m",
        ),
    ],
)
def test_disk_full_with_jointflow_record(
    full_disk: Path, tmp_path: Path, launcher: list[str]
) -> None:
    port = free_port()
    session = zenoh.open(build_config(BusOptions(listen=(f"tcp/127.0.0.1:{port}",))))
    path = full_disk / "rec.mcap"
    proc = subprocess.Popen(
        [
            *launcher,
            "record",
            "-o",
            str(path),
            KEY,
            "--connect",
            f"tcp/127.0.0.1:{port}",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    rng = random.Random(2)
    pub = session.declare_publisher(
        KEY,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    sent = 0
    try:
        assert wait_for(path.exists, timeout=20)
        # the file opens before the connection is up
        wait_until(lambda: pub.matching_status.matching, 20, "the recorder's subscription")
        while proc.poll() is None and sent < 1_000_000:
            for _ in range(300):  # ~3000 a second: the recorder flushes every second
                pub.put(encode(noisy(sent, rng)))
                sent += 1
            time.sleep(0.1)  # on purpose: the rate
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        pub.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]
    assert proc.returncode == 2, err
    line = err.strip().splitlines()[-1]  # the last word is one clear line
    assert line.startswith("jointflow record: recording stopped: disk full"), err
    assert str(path) in line and "jointflow recover" in line
    assert shutil.disk_usage(full_disk).free < 64 * 1024
    kept = check_recovered(path, tmp_path / "rec-recovered.mcap")
    print(f"jointflow record: exit 2, {line!r}; recovered {kept} samples")
