"""The simulated IMU behind a pseudo-terminal (``jointflow sim imu``)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import serial

from drivers.calibration import Calibration
from drivers.frames import CsvLineParser, FrameParser, RawRecord
from drivers.imu import Assembler
from drivers.sim.device import render, simulated_unit, swinging_leg
from tests.support import wait_for

REPO = Path(__file__).resolve().parents[1]


def test_render_through_the_assembler_wrap_and_drift() -> None:
    """Frames from the simulator's motion, device clock near its wrap and 60 ppm
    fast: the driver's pure path gets back exactly the quantised values."""
    motion = list(simulated_unit("squat", "shank_right", 1, 8.0))
    chunks = list(render(motion, fmt="binary", t0_us=2**32 - 3_000_000, drift_ppm=60.0))
    asm = Assembler(unit="shank_right", fmt="binary", calibration=Calibration())
    got = []
    for c in chunks:
        got += asm.feed(c.data, c.t_ns + 2_000_000)
    assert asm.counts == {}
    assert len(got) == len(motion)
    for g, c in zip(got, chunks, strict=True):
        assert c.expected is not None
        assert g.acc_m_s2 == c.expected.acc_m_s2 and g.gyr_rad_s == c.expected.gyr_rad_s
    # after 5 s the times follow the samples' own (irregular) instants
    late = [
        (g.t_ns - c.t_ns) for g, c in zip(got, chunks, strict=True) if c.t_ns - chunks[0].t_ns > 5e9
    ]
    assert max(late) - min(late) < 200_000


def test_a_simulated_unit_loops_one_span_later_and_is_the_session() -> None:
    """``--task --loop``: the unit's samples of the session (evaluated a
    window at a time), then the same again one span later, the sequence
    numbers going on (mod 2^16)."""
    from itertools import islice

    from drivers.sim import simulate

    once = list(simulated_unit("squat", "thigh_right", 2, 25.0))
    assert once == simulate("squat", 2, 25.0).imu["thigh_right"]
    twice = list(islice(simulated_unit("squat", "thigh_right", 2, 25.0, loop=True), 2 * len(once)))
    assert twice[: len(once)] == once
    span = once[-1].t_ns - once[0].t_ns + (once[1].t_ns - once[0].t_ns)
    again = twice[len(once) :]
    assert [s.t_ns - span for s in again] == [s.t_ns for s in once]
    assert [s.seq for s in again] == [(s.seq + len(once)) % 65536 for s in once]
    assert [s.acc_m_s2 for s in again] == [s.acc_m_s2 for s in once]


def test_csv_render_values_round_trip() -> None:
    motion = list(swinging_leg(rate_hz=100.0, duration_s=1.0))
    p = CsvLineParser()
    recs = []
    for c in render(motion, fmt="csv", checksum=True):
        recs += p.feed(c.data)
    assert [(r.acc, r.gyr) for r in recs] == [(s.acc_m_s2, s.gyr_rad_s) for s in motion]


def test_command_prints_the_device_and_unplugs_on_sigusr1(tmp_path: Path) -> None:
    link = tmp_path / "ttyIMU"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "sim", "imu", "--link", str(link), "--rate", "200"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == str(link)
        port = serial.serial_for_url(str(link), timeout=0.2)
        parser = FrameParser()
        records: list[RawRecord] = []
        deadline = time.monotonic() + 3.0
        while len(records) < 20 and time.monotonic() < deadline:
            records += parser.feed(port.read(max(1, port.in_waiting)))
        assert len(records) >= 20
        assert [r.seq for r in records] == list(
            range(records[0].seq, records[0].seq + len(records))
        )
        os.kill(proc.pid, signal.SIGUSR1)  # unplug
        assert proc.stdout.readline().startswith("unplugged")
        assert wait_for(lambda: not link.exists(), 2.0)
        port.close()
        os.kill(proc.pid, signal.SIGUSR1)  # replug
        assert proc.stdout.readline().startswith("plugged")
        assert link.exists()
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=5.0)
    assert proc.returncode == 0, err
