"""The IMU driver: sequence and time checks, and end to end through a real
pseudo-terminal and the adapter onto an isolated zenoh session.

Done-when of issue 4 checked here: 1000 CSV lines with garbage between them
reach the bus as exactly those 1000 samples (values to 1e-9); the same for
binary frames with 5 % of them corrupted (exactly the good ones); after the
port vanishes for 2 s and comes back, samples flow again within 2 s without a
restart of the driver.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from drivers.calibration import Calibration
from drivers.frames import encode_frame, format_csv_line
from drivers.imu import Assembler, ImuDriver, ImuParams, make
from drivers.sim.device import Chunk, PtyDevice, render, stream, swinging_leg
from pipeline import keys
from pipeline.adapter import Node
from pipeline.core import Context, SourceIO
from pipeline.messages import ImuSample, decode
from tests.support import wait_for, wait_until

SITE, SUBJECT, UNIT = "lab", "p01", "thigh_right"
KEY = keys.imu(SITE, SUBJECT, UNIT)
S0 = 1_700_000_000_000_000_000


def _csv_asm(**kw: object) -> Assembler:
    return Assembler(unit="u", fmt="csv", calibration=Calibration(fmt="csv"), **kw)  # type: ignore[arg-type]


def _line(seq: int, t_us: int | None) -> bytes:
    return format_csv_line(seq, t_us, (0.0, 0.0, 9.8), (0.0, 0.0, 0.0))


def test_sequence_gaps_duplicates_and_restarts_are_counted() -> None:
    asm = _csv_asm()
    out = []
    for seq, t in [(90, 1000), (91, 11000), (91, 11000), (94, 41000), (93, 31000), (95, 51000)]:
        out += asm.feed(_line(seq, t), S0 + t * 1000)
    assert [s.seq for s in out] == [90, 91, 94, 95]
    assert asm.counts == {"duplicate_seq": 1, "seq_missing": 2, "seq_gaps": 1, "seq_backwards": 1}
    # the device reboots: sequence and time start again; published seq goes on
    for seq, t in [(0, 100), (1, 10100)]:
        out += asm.feed(_line(seq, t), S0 + 2_000_000_000 + t * 1000)
    assert [s.seq for s in out[-2:]] == [96, 97]
    assert asm.counts["device_restart"] == 1
    assert out[-1].t_ns > out[-3].t_ns


def test_time_going_back_is_refused() -> None:
    asm = _csv_asm()
    out = []
    for seq, t in [(1, 10_000), (2, 20_000), (3, 15_000), (4, 40_000)]:
        out += asm.feed(_line(seq, t), S0 + t * 1000)
    assert [s.seq for s in out] == [1, 2, 4]
    assert asm.counts["time_backwards"] == 1


def test_binary_frames_of_another_unit_are_dropped() -> None:
    asm = Assembler(unit="u", fmt="binary", calibration=Calibration(), device_unit=2)
    frames = b"".join(
        encode_frame(unit=u, seq=k, t_us=k * 10_000, acc=(0, 0, 2048), gyr=(0, 0, 0))
        for k, u in enumerate([2, 3, 2])
    )
    out = asm.feed(frames, S0)
    assert [s.seq for s in out] == [0, 2]
    assert asm.counts["other_unit"] == 1


def test_binary_sequence_wraps_at_65536() -> None:
    asm = Assembler(unit="u", fmt="binary", calibration=Calibration())
    frames = b"".join(
        encode_frame(unit=0, seq=k, t_us=k * 1000, acc=(0, 0, 1), gyr=(0, 0, 0))
        for k in range(65534, 65539)
    )
    assert [s.seq for s in asm.feed(frames, S0)] == list(range(65534, 65539))
    assert asm.counts == {}


def test_params_and_factory(tmp_path: Path) -> None:
    cal = tmp_path / "cal.toml"
    cal.write_text('unit = "other"\n')
    ctx = Context(site=SITE, subject=SUBJECT, base_dir=str(tmp_path))
    with pytest.raises(ValueError, match="for unit 'other'"):
        make("imu", {"port": "/dev/null", "unit": UNIT, "calibration": "cal.toml"}, ctx)
    with pytest.raises(ValueError, match="unknown field"):
        make("imu", {"port": "/dev/null", "unit": UNIT, "baud": 1}, ctx)
    with pytest.raises(ValueError, match="rate_hz"):
        ImuParams(port="x", unit=UNIT, rate_hz=0.0)
    core = make("imu", {"port": "/dev/null", "unit": UNIT, "format": "csv"}, ctx)
    assert core.outputs() == [KEY]


# -- end to end through a pseudo-terminal -------------------------------------------------


class Bus:
    """An isolated session with the driver hosted by the adapter and a subscriber."""

    def __init__(self, session: zenoh.Session, core: ImuDriver) -> None:
        self.samples: list[ImuSample] = []
        self.arrivals: list[float] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(KEY, self._on)
        self.node = Node(session)
        self.host = self.node.add(core, site=SITE, subject=SUBJECT)
        self.core = core

    def _on(self, sample: zenoh.Sample) -> None:
        msg = decode(ImuSample, sample.payload.to_bytes())
        with self._lock:
            self.samples.append(msg)
            self.arrivals.append(time.monotonic())

    def __enter__(self) -> Bus:
        self.node.start()
        assert wait_for(self.core.connected.is_set, 5.0), "the driver did not open the port"
        return self

    def __exit__(self, *exc: object) -> None:
        self.node.stop()
        self.sub.undeclare()  # type: ignore[no-untyped-call]


@pytest.fixture
def device(tmp_path: Path) -> Iterator[PtyDevice]:
    d = PtyDevice(tmp_path / "ttyIMU")
    yield d
    d.close()


def _driver(device: PtyDevice, fmt: str) -> ImuDriver:
    params = ImuParams(port=device.path, unit=UNIT, format=fmt)  # type: ignore[arg-type]
    return ImuDriver("imu-thigh", params, site=SITE, subject=SUBJECT)


def _assert_same(got: list[ImuSample], chunks: list[Chunk]) -> None:
    want = [c.expected for c in chunks if c.expected is not None]
    assert len(got) == len(want)
    offset = got[0].seq - want[0].seq
    for g, w in zip(got, want, strict=True):
        assert g.seq - offset == w.seq
        for a, b in zip((*g.acc_m_s2, *g.gyr_rad_s), (*w.acc_m_s2, *w.gyr_rad_s), strict=True):
            assert abs(a - b) <= 1e-9


def test_csv_through_a_pty_to_the_bus(session: zenoh.Session, device: PtyDevice) -> None:
    motion = list(swinging_leg(unit=UNIT, rate_hz=1000.0, duration_s=1.0, seed=1))
    chunks = list(render(motion, fmt="csv", garbage_rate=0.3, seed=2))
    assert len(motion) == 1000 and sum(c.data.count(b"\n") == 2 for c in chunks) > 250
    with Bus(session, _driver(device, "csv")) as bus:
        stream(device, chunks)
        # 1 s of samples; a loaded machine (a clean-clone run beside benchmarks)
        # took over 5 s to deliver them
        assert wait_for(lambda: len(bus.samples) >= 1000, 15.0), len(bus.samples)
        time.sleep(0.1)  # on purpose: nothing more may come (an absence)
        got = list(bus.samples)
        bad = Counter(bus.host.bad)
    _assert_same(got, chunks)
    assert bad["malformed"] >= 200 and bad["seq_missing"] == 0
    print(f"CSV: {len(got)} samples, refused {dict(bad)}")


def test_binary_with_5_percent_corrupted_through_a_pty(
    session: zenoh.Session, device: PtyDevice
) -> None:
    motion = list(swinging_leg(unit=UNIT, rate_hz=1000.0, duration_s=1.0, seed=3))
    chunks = list(render(motion, fmt="binary", corrupt_rate=0.05, garbage_rate=0.05, seed=4))
    corrupted = sum(c.expected is None for c in chunks)
    assert 25 <= corrupted <= 80
    with Bus(session, _driver(device, "binary")) as bus:
        stream(device, chunks)
        good = len(chunks) - corrupted
        assert wait_for(lambda: len(bus.samples) >= good, 15.0), (len(bus.samples), good)
        time.sleep(0.1)  # on purpose: nothing more may come (an absence)
        got = list(bus.samples)
        bad = Counter(bus.host.bad)
    _assert_same(got, chunks)
    # every corrupted frame between two good ones shows up as a sequence gap
    inner = [c.expected is None for c in chunks]
    first = inner.index(False)
    last = len(inner) - 1 - inner[::-1].index(False)
    assert bad["seq_missing"] == sum(inner[first:last])
    print(f"binary: {len(got)} of {len(chunks)} frames, {corrupted} corrupted; refused {dict(bad)}")


@pytest.mark.slow
def test_unplug_for_2_s_and_replug(session: zenoh.Session, device: PtyDevice) -> None:
    motion = swinging_leg(unit=UNIT, rate_hz=200.0, duration_s=None, seed=5)
    chunks = render(motion, fmt="binary")
    stop = threading.Event()
    writer = threading.Thread(target=stream, args=(device, chunks), kwargs={"stop": stop})
    core = _driver(device, "binary")
    with Bus(session, core) as bus:
        writer.start()
        try:
            assert wait_for(lambda: len(bus.samples) > 100, 3.0)
            device.unplug()
            assert wait_for(lambda: core.disconnects == 1, 2.0), "the driver missed the unplug"
            time.sleep(2.0)  # on purpose: unplugged for 2 s
            before = len(bus.samples)
            device.replug()
            back = time.monotonic()
            assert wait_for(lambda: len(bus.samples) > before, 3.0)
            delay = bus.arrivals[before] - back
            assert wait_for(lambda: len(bus.samples) > before + 100, 3.0)
        finally:
            stop.set()
            writer.join()
        crashes = bus.host.crashes
        notes = core.notes()
    print(f"unplug 2 s: samples again {delay * 1e3:.0f} ms after the replug")
    assert delay < 2.0
    assert crashes == 0 and core.connects == 2 and notes["link"] == "up"
    times = [s.t_ns for s in bus.samples]
    assert all(b > a for a, b in itertools.pairwise(times))


def test_the_driver_waits_for_a_port_that_is_not_there_yet(tmp_path: Path) -> None:
    link = tmp_path / "later"
    params = ImuParams(port=str(link), unit=UNIT, reconnect_max_s=0.2)
    core = ImuDriver("imu", params, site=SITE, subject=SUBJECT)
    got: list[object] = []
    stop = threading.Event()
    io = SourceIO(lambda k, m: got.append(m), stop, Counter())
    runner = threading.Thread(target=core.run, args=(io,))
    runner.start()
    try:
        wait_until(
            lambda: "later" in core.last_error or "No such file" in core.last_error,
            5,
            "the driver's error on the missing port",
        )
        dev = PtyDevice(link)
        try:
            assert wait_for(core.connected.is_set, 2.0)
            frame = encode_frame(unit=0, seq=1, t_us=5, acc=(0, 0, 2048), gyr=(0, 0, 0))
            dev.write(frame)
            assert wait_for(lambda: len(got) == 1, 2.0)
        finally:
            dev.close()
    finally:
        stop.set()
        runner.join(2.0)
    assert not runner.is_alive()
