"""The IMU driver with ``batch_ms``: ImuBatch on ``imu/{unit}/batch``.

The batcher alone (splits, the deadline), then end to end through a real
pseudo-terminal and the adapter onto an isolated zenoh session: frames with
some corrupted and garbage between them reach the bus as exactly the good
samples, in batches whose items are, to the bit, what the per-sample path
makes of the same reads (replayed through a fresh Assembler), each batch a
contiguous seq range, no sample twice, and no sample held in the driver
longer than ``batch_ms`` (plus scheduling).
"""

from __future__ import annotations

import itertools
import statistics
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from drivers.calibration import Calibration
from drivers.frames import encode_frame
from drivers.imu import Assembler, Batcher, ImuDriver, ImuParams, make
from drivers.sim.device import PtyDevice, render, stream, swinging_leg
from pipeline import keys
from pipeline.adapter import Node
from pipeline.core import Context, SourceIO
from pipeline.messages import MAX_BATCH, ImuBatch, ImuSample, decode
from tests.support import wait_for

SITE, SUBJECT, UNIT = "lab", "p01", "thigh_right"
KEY = keys.batch(keys.imu(SITE, SUBJECT, UNIT))
MS = 1_000_000


def _s(seq: int, t_ms: float) -> ImuSample:
    return ImuSample(round(t_ms * MS), seq, "u", (0.0, 0.0, 9.8), (0.01 * seq, 0.0, 0.0))


def test_batcher_splits_on_window_seq_gap_time_and_size() -> None:
    b = Batcher("u", 10 * MS)
    out: list[ImuBatch] = []
    # 0..9 ms: one window; 10 ms starts the next; seq 13 after 11 is a gap;
    # 14 at a time not after 13's starts another
    for seq, t in [(0, 0), (1, 1), (2, 9.9), (3, 10), (4, 11), (6, 12), (7, 12)]:
        done = b.add(_s(seq, t), read_ns=0)
        if done is not None:
            out.append(done)
    last = b.flush()
    assert last is not None and b.flush() is None and b.deadline_ns is None
    out.append(last)
    assert [(x.seq, len(x.ts_ns)) for x in out] == [(0, 3), (3, 2), (6, 1), (7, 1)]
    assert [x.t_ns for x in out] == [x.ts_ns[-1] for x in out]
    assert [s.seq for x in out for s in x.items()] == [0, 1, 2, 3, 4, 6, 7]
    # a batch never holds more than its maximum: full, it goes out at once
    small = Batcher("u", 10_000 * MS, max_samples=4)
    sizes = [len(d.ts_ns) for k in range(10) if (d := small.add(_s(k, k), 0)) is not None]
    assert sizes == [4, 4] and small.pending == 2
    with pytest.raises(ValueError):
        Batcher("u", 0)
    with pytest.raises(ValueError):
        Batcher("u", MS, max_samples=MAX_BATCH + 1)


def test_batcher_deadline_is_the_window_after_the_first_read() -> None:
    b = Batcher("u", 10 * MS)
    assert b.deadline_ns is None
    b.add(_s(0, 0), read_ns=5 * MS)
    b.add(_s(1, 1), read_ns=7 * MS)
    assert b.deadline_ns == 15 * MS  # from the first sample's read, not the last's
    b.flush()
    b.add(_s(2, 2), read_ns=20 * MS)
    assert b.deadline_ns == 30 * MS


def test_params_and_keys(tmp_path: Path) -> None:
    ctx = Context(site=SITE, subject=SUBJECT, base_dir=str(tmp_path))
    core = make("imu", {"port": "/dev/null", "unit": UNIT, "batch_ms": 10}, ctx)
    assert core.outputs() == [KEY] and core.key == KEY
    assert make("imu", {"port": "/dev/null", "unit": UNIT}, ctx).outputs() == [
        keys.imu(SITE, SUBJECT, UNIT)
    ]
    for bad in (-1.0, 1000.5, float("nan")):
        with pytest.raises(ValueError, match="batch_ms"):
            ImuParams(port="x", unit=UNIT, batch_ms=bad)


# -- end to end through a pseudo-terminal -------------------------------------------------


class SpyAssembler(Assembler):
    """An Assembler that keeps every read it is fed (bytes, arrival, when)."""

    def __init__(self, **kw: object) -> None:
        super().__init__(**kw)  # type: ignore[arg-type]
        self.reads: list[tuple[bytes, int, int, int]] = []  # data, arrival_ns, mono_ns, samples

    def feed(self, data: bytes | bytearray | memoryview, arrival_ns: int) -> list[ImuSample]:
        out = super().feed(data, arrival_ns)
        self.reads.append((bytes(data), arrival_ns, time.monotonic_ns(), len(out)))
        return out


class SpyDriver(ImuDriver):
    def _new_assembler(self, counts: Counter[str]) -> Assembler:
        p = self.params
        self.spy = SpyAssembler(
            unit=p.unit, fmt=p.format, calibration=self.calibration, clock=p.clock, counts=counts
        )
        return self.spy


class Bus:
    def __init__(self, session: zenoh.Session, core: ImuDriver) -> None:
        self.batches: list[tuple[ImuBatch, int]] = []  # (batch, monotonic ns received)
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(KEY, self._on)
        self.per_sample = session.declare_subscriber(keys.imu(SITE, SUBJECT, UNIT), self._wrong)
        self.wrong = 0
        self.node = Node(session)
        self.host = self.node.add(core, site=SITE, subject=SUBJECT)
        self.core = core

    def _on(self, sample: zenoh.Sample) -> None:
        msg = decode(ImuBatch, sample.payload.to_bytes())
        with self._lock:
            self.batches.append((msg, time.monotonic_ns()))

    def _wrong(self, sample: zenoh.Sample) -> None:
        self.wrong += 1

    def samples(self) -> int:
        with self._lock:
            return sum(len(b.ts_ns) for b, _ in self.batches)

    def __enter__(self) -> Bus:
        self.node.start()
        assert wait_for(self.core.connected.is_set, 5.0), "the driver did not open the port"
        return self

    def __exit__(self, *exc: object) -> None:
        self.node.stop()
        self.sub.undeclare()  # type: ignore[no-untyped-call]
        self.per_sample.undeclare()  # type: ignore[no-untyped-call]


@pytest.fixture
def device(tmp_path: Path) -> Iterator[PtyDevice]:
    d = PtyDevice(tmp_path / "ttyIMU")
    yield d
    d.close()


@pytest.mark.slow
@pytest.mark.parametrize(("fmt", "batch_ms"), [("binary", 10.0), ("csv", 25.0)])
def test_batches_through_a_pty_are_the_per_sample_path_grouped(
    session: zenoh.Session, device: PtyDevice, fmt: str, batch_ms: float
) -> None:
    motion = list(swinging_leg(unit=UNIT, rate_hz=1000.0, duration_s=1.5, seed=3))
    chunks = list(render(motion, fmt=fmt, corrupt_rate=0.05, garbage_rate=0.05, seed=4))  # type: ignore[arg-type]
    want = [c.expected for c in chunks if c.expected is not None]
    assert 40 <= len(chunks) - len(want) <= 120
    params = ImuParams(port=device.path, unit=UNIT, format=fmt, batch_ms=batch_ms)  # type: ignore[arg-type]
    core = SpyDriver("imu-thigh", params, site=SITE, subject=SUBJECT)
    with Bus(session, core) as bus:
        stream(device, chunks)
        assert wait_for(lambda: bus.samples() >= len(want), 5.0)
        time.sleep(0.1)  # on purpose: nothing more may come (an absence)
        got = list(bus.batches)
        reads = list(core.spy.reads)
        wrong = bus.wrong
    assert wrong == 0, "nothing on the per-sample key"
    items = [s for b, _ in got for s in b.items()]
    # exactly the good samples, each once, with their values
    assert len(items) == len(want)
    offset = items[0].seq - want[0].seq
    for g, w in zip(items, want, strict=True):
        assert g.seq - offset == w.seq
        for a, b in zip((*g.acc_m_s2, *g.gyr_rad_s), (*w.acc_m_s2, *w.gyr_rad_s), strict=True):
            assert abs(a - b) <= 1e-9
    assert len({s.seq for s in items}) == len(items)
    assert all(b.t_ns > a.t_ns for a, b in itertools.pairwise(items))
    # a batch is a contiguous run of device samples: no corrupted frame inside one
    pos = {c.expected.seq: k for k, c in enumerate(chunks) if c.expected is not None}
    for batch, _ in got:
        first = pos[batch.seq - offset]
        run = [pos[s.seq - offset] for s in batch.items()]
        assert run == list(range(first, first + len(batch.ts_ns)))
        assert batch.ts_ns[-1] - batch.ts_ns[0] < batch_ms * MS
    # the per-sample path on the same reads gives the very same samples (t_ns too)
    fresh = Assembler(unit=UNIT, fmt=fmt, calibration=Calibration(fmt=fmt))  # type: ignore[arg-type]
    replay = [s for data, arrival, _, _ in reads for s in fresh.feed(data, arrival)]
    assert replay == items
    # no sample held longer than batch_ms: batch received - its samples' read
    read_at = [mono for _, _, mono, n in reads for _ in range(n)]
    received = [rx for b, rx in got for _ in b.ts_ns]
    held_ms = [(rx - rd) / MS for rx, rd in zip(received, read_at, strict=True)]
    first_held = [(rx - read_at[i]) / MS for i, (_, rx) in zip(_firsts(got), got, strict=True)]
    sizes = [len(b.ts_ns) for b, _ in got]
    print(
        f"{fmt} batch_ms {batch_ms:g}: {len(items)} samples of {len(chunks)} frames in "
        f"{len(got)} batches (median {statistics.median(sizes):g}, max {max(sizes)}); "
        f"held in the driver median {statistics.median(held_ms):.1f} ms, first sample of a "
        f"batch max {max(first_held):.1f} ms"
    )
    # the bound, plus scheduling: the 95th percentile, as a stall of the whole
    # process under a full parallel suite held one batch 40-50 ms past it
    assert statistics.quantiles(held_ms, n=20)[-1] <= batch_ms + 15.0
    assert statistics.median(first_held) <= batch_ms + 2.0


def _firsts(got: list[tuple[ImuBatch, int]]) -> list[int]:
    out, k = [], 0
    for b, _ in got:
        out.append(k)
        k += len(b.ts_ns)
    return out


def test_a_stalled_stream_still_flushes_on_time(session: zenoh.Session, device: PtyDevice) -> None:
    """Three frames then silence: the batch goes out batch_ms after the first
    was read (the read does not wait for more), and once the port vanishes
    nothing pending is lost."""
    params = ImuParams(port=device.path, unit=UNIT, batch_ms=50.0)
    core = SpyDriver("imu-thigh", params, site=SITE, subject=SUBJECT)
    frames = [
        encode_frame(unit=0, seq=k, t_us=1000 * k, acc=(0, 0, 2048), gyr=(0, 0, 0))
        for k in range(6)
    ]
    with Bus(session, core) as bus:
        device.write(b"".join(frames[:3]))
        assert wait_for(lambda: bus.samples() == 3, 2.0)
        batch, rx = bus.batches[0]
        held = (rx - core.spy.reads[0][2]) / MS
        device.write(b"".join(frames[3:5]))
        assert wait_for(lambda: len(core.spy.reads) >= 2 and core.spy.reads[-1][3] > 0, 2.0)
        time.sleep(0.005)  # on purpose: into the batch's 50 ms
        device.unplug()  # before the 50 ms are up: the pending two go out at once
        assert wait_for(lambda: bus.samples() == 5, 1.0)
        unplugged = [len(b.ts_ns) for b, _ in bus.batches]
    print(f"stalled: held {held:.1f} ms for batch_ms 50")
    assert len(batch.ts_ns) == 3 and 45.0 <= held <= 50.0 + 15.0
    assert unplugged == [3, 2]


def test_a_port_without_a_descriptor_is_polled(tmp_path: Path) -> None:
    """A port with no fileno (rfc2217://, a test double): the read loop polls
    and the batch still goes out near its deadline."""

    class Port:
        def __init__(self) -> None:
            self.buf = bytearray()
            self.lock = threading.Lock()

        @property
        def in_waiting(self) -> int:
            with self.lock:
                return len(self.buf)

        def read(self, size: int = 1) -> bytes:
            with self.lock:
                data = bytes(self.buf[:size])
                del self.buf[:size]
            if not data:
                time.sleep(0.01)  # on purpose: a blocking read's timeout
            return data

        def reset_input_buffer(self) -> None:
            pass

        def close(self) -> None:
            pass

    port = Port()
    params = ImuParams(port="fake", unit=UNIT, batch_ms=20.0)
    core = ImuDriver("imu", params, site=SITE, subject=SUBJECT, opener=lambda p: port)
    got: list[tuple[object, int]] = []
    stop = threading.Event()
    io = SourceIO(lambda k, m: got.append((m, time.monotonic_ns())), stop, Counter())
    runner = threading.Thread(target=core.run, args=(io,))
    runner.start()
    try:
        assert wait_for(core.connected.is_set, 2.0)
        frame = encode_frame(unit=0, seq=1, t_us=5, acc=(0, 0, 2048), gyr=(0, 0, 0))
        with port.lock:
            port.buf += frame
        t0 = time.monotonic_ns()
        assert wait_for(lambda: len(got) == 1, 2.0)
    finally:
        stop.set()
        runner.join(2.0)
    assert not runner.is_alive()
    msg, rx = got[0]
    assert isinstance(msg, ImuBatch) and len(msg.ts_ns) == 1
    assert (rx - t0) / MS <= 20.0 + 15.0


def test_a_dataflow_of_batching_drivers_validates(tmp_path: Path) -> None:
    """The estimation takes imu/*/batch as an alternative form of imu/*: a
    dataflow whose drivers publish batches only is wired; a core that takes
    only per-sample messages is still refused (it would receive nothing)."""
    from pipeline import dataflow

    (tmp_path / "session.toml").write_text(
        'site = "lab"\nsubject = "p01"\n\n[units.u1]\nsegment = "thigh_right"\n\n'
        '[joints.u1_incl]\nkind = "inclination"\ndistal = "u1"\n'
    )
    head = (
        'site = "lab"\nsubject = "p01"\nsession = "session.toml"\n'
        'external = ["jf/lab/p01/skeleton/*"]\n'
    )
    driver = (
        '[[machines.hub.operators]]\nname = "imu-u1"\nkind = "imu"\n'
        'params = { port = "/dev/null", unit = "u1", batch_ms = 10 }\n'
    )
    ok = tmp_path / "ok.toml"
    ok.write_text(
        head + driver + '[[machines.hub.operators]]\nname = "estimation"\nkind = "estimation"\n'
    )
    cores = dataflow.validate(dataflow.load(ok))["hub"]
    assert cores[0].outputs() == [keys.batch(keys.imu("lab", "p01", "u1"))]
    bad = tmp_path / "bad.toml"
    bad.write_text(
        head
        + driver
        + '[[machines.hub.operators]]\nname = "tally"\nkind = "tests.support.ops:tally"\n'
        'params = { out = "count.txt", units = "u1" }\n'
    )
    with pytest.raises(ValueError, match=r"operator 'tally': input jf/lab/p01/imu/u1 matches no"):
        dataflow.validate(dataflow.load(bad))
