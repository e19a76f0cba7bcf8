"""Inertial unit driver: a serial port in, ``ImuSample`` out.

Output: ``jf/{site}/{subject}/imu/{unit}`` — ImuSample (``t_ns`` shared-clock
ns of the sampling instant, ``seq`` the device sequence made monotonic,
``acc_m_s2`` m/s², ``gyr_rad_s`` rad/s); with ``batch_ms`` > 0 instead
``jf/{site}/{subject}/imu/{unit}/batch`` — ImuBatch, the same samples column
by column (docs/deviations.md 9). Inputs: none (a source); the device
is a pyserial port or URL (``/dev/ttyACM0``, ``socket://host:port``,
``rfc2217://host:port``) speaking binary frames or CSV lines
(drivers/frames.py, docs/imu-frame-format.md).

Pipeline per port: bulk reads (what is waiting, never ``readline``) -> frame or
line parser (resync, CRC, reasons counted) -> sequence check (gaps,
duplicates, device restarts) -> device time unwrapped (uint32 µs) -> clock
mapping onto the shared clock (drivers/clock.py; ``seq / rate`` when the
device sends no time) -> calibration to SI (drivers/calibration.py) -> with
``batch_ms`` > 0, batching (``Batcher``): every sample is mapped exactly as
without batching, then consecutive samples are grouped. A batch is published
when the next sample does not belong to it (its ``seq`` is not the last one's
+ 1, its time is not later, or it is ``batch_ms`` of sample time or more after
the batch's first sample), when it holds ``MAX_BATCH`` samples, or at the
latest ``batch_ms`` after its first sample was read, whether more bytes come
or not (the read waits no longer than that): no sample waits more than
``batch_ms`` in the driver.

The port may vanish (cable pulled): the driver logs it, retries with backoff
(0.1 s doubling to 1 s) and resumes by itself. Counts by reason go to
``io.bad`` and so to ``diag/{operator}``; ``notes()`` tells the link state,
reconnections, clock offset and drift.

Command: ``jointflow imu --port DEVICE --unit ID --site S --subject P
[--format binary|csv] [--calibration FILE] [--rate HZ] [--batch-ms MS] [bus flags]``; from a
dataflow file: ``drivers.imu:make`` with the fields of ``ImuParams``.
"""

from __future__ import annotations

import argparse
import logging
import select
import threading
import time
from array import array
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, Protocol

import msgspec

from drivers.calibration import Calibration
from drivers.clock import ClockMapper, ClockParams
from drivers.frames import CsvLineParser, FrameParser, RawRecord
from pipeline import keys
from pipeline.core import Context, Core, SourceIO
from pipeline.messages import MAX_BATCH, ImuBatch, ImuSample, packed_bytes

log = logging.getLogger(__name__)

Format = Literal["binary", "csv"]
_T_MOD = 1 << 32
_STALE = 16  # a sequence this little behind the last is a stale repeat, not a restart


class ImuParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Parameters of one IMU driver (command line or dataflow file)."""

    port: str
    unit: str
    format: Format = "binary"
    calibration: str | None = None
    #: nominal sample rate; smooths arrival times when the device sends no time
    rate_hz: float | None = None
    baudrate: int = 921_600
    #: binary frames: accept only this unit number (several units on one line)
    device_unit: int | None = None
    #: CSV: refuse lines without the ``*XXXXXXXX`` CRC-32 suffix
    require_checksum: bool = False
    read_timeout_s: float = 0.05
    reconnect_initial_s: float = 0.1
    reconnect_max_s: float = 1.0
    clock: ClockParams = ClockParams()
    #: > 0: publish ImuBatch on ``imu/{unit}/batch``, at most this much sample
    #: time per batch and this long held (ms); 0: one ImuSample per sample
    batch_ms: float = 0.0

    def __post_init__(self) -> None:
        keys.chunk(self.unit, "unit")
        if self.rate_hz is not None and not 0.1 <= self.rate_hz <= 100_000:
            raise ValueError(f"rate_hz = {self.rate_hz!r}: must be in 0.1..100000")
        if self.baudrate <= 0:
            raise ValueError(f"baudrate = {self.baudrate!r}: must be > 0")
        if self.device_unit is not None and not 0 <= self.device_unit <= 255:
            raise ValueError(f"device_unit = {self.device_unit!r}: must be in 0..255")
        if not 0.001 <= self.read_timeout_s <= 5.0:
            raise ValueError(f"read_timeout_s = {self.read_timeout_s!r}: must be in 0.001..5")
        if not 0.0 < self.reconnect_initial_s <= self.reconnect_max_s <= 60.0:
            raise ValueError(
                f"reconnect_initial_s = {self.reconnect_initial_s!r}, reconnect_max_s = "
                f"{self.reconnect_max_s!r}: need 0 < initial <= max <= 60"
            )
        if not 0.0 <= self.batch_ms <= 1000.0:
            raise ValueError(f"batch_ms = {self.batch_ms!r}: must be in 0..1000")


class Assembler:
    """Bytes from one port -> ImuSample: parse, check sequence and time, map, calibrate.

    Pure (no port, no clock read): ``feed(data, arrival_ns)`` is driven by the
    driver's read loop and by tests alike. Refusals are counted in ``counts``.
    """

    def __init__(
        self,
        *,
        unit: str,
        fmt: Format,
        calibration: Calibration,
        rate_hz: float | None = None,
        device_unit: int | None = None,
        require_checksum: bool = False,
        clock: ClockParams | None = None,
        counts: Counter[str] | None = None,
    ) -> None:
        self.unit = unit
        self.fmt = fmt
        self.calibration = calibration
        self.period_ns = None if rate_hz is None else round(1e9 / rate_hz)
        self.device_unit = device_unit
        self.counts: Counter[str] = Counter() if counts is None else counts
        self.parser: FrameParser | CsvLineParser = (
            FrameParser() if fmt == "binary" else CsvLineParser(require_checksum=require_checksum)
        )
        self._parser_counts: Counter[str] = Counter()
        self.clock = ClockMapper(clock)
        self.samples = 0
        self._last_seq: int | None = None  # raw
        self._seq_out = 0
        self._last_t: int | None = None  # raw t_us
        self._t_us = 0  # unwrapped
        self._bad_time_run = 0
        self._warned_no_time = False

    def feed(self, data: bytes | bytearray | memoryview, arrival_ns: int) -> list[ImuSample]:
        out: list[ImuSample] = []
        for rec in self.parser.feed(data):
            sample = self._take(rec, arrival_ns)
            if sample is not None:
                out.append(sample)
        self._sync_parser_counts()
        return out

    def link_lost(self) -> None:
        """The port closed: what is left in the parser was cut short."""
        self.parser.end()
        self._sync_parser_counts()

    def _sync_parser_counts(self) -> None:
        pc = self.parser.counts
        if pc != self._parser_counts:
            for reason, n in pc.items():
                d = n - self._parser_counts[reason]
                if d:
                    self.counts[reason] += d
            self._parser_counts = Counter(pc)

    # -- one record ------------------------------------------------------------

    def _take(self, rec: RawRecord, arrival_ns: int) -> ImuSample | None:
        counts = self.counts
        if self.device_unit is not None and rec.unit != self.device_unit:
            counts["other_unit"] += 1
            return None
        if rec.t_us is not None and not 0 <= rec.t_us < _T_MOD:
            counts["bad_time"] += 1
            return None
        step = self._sequence(rec)
        if step is None:
            return None
        d_ns = self._device_ns(rec, step)
        if d_ns is None:
            return None
        if d_ns < 0:  # no device time and no rate: arrival time as it is
            t_ns: int | None = self.clock.last_t_ns
            t_ns = arrival_ns if t_ns is None or arrival_ns > t_ns else t_ns + 1
            self.clock.last_t_ns = t_ns
        else:
            t_ns = self.clock.map(d_ns, arrival_ns)
            if t_ns is None:
                counts["time_jump"] += 1
                self._undo(step)
                return None
        acc, gyr = self.calibration.to_si(rec.acc, rec.gyr)
        try:
            sample = ImuSample(
                t_ns=t_ns, seq=self._seq_out, unit=self.unit, acc_m_s2=acc, gyr_rad_s=gyr
            )
        except ValueError:
            counts["bad_value"] += 1
            return None
        self.samples += 1
        return sample

    def _sequence(self, rec: RawRecord) -> _Step | None:
        """Decide on the sequence number; returns the tentative step (not yet the state)."""
        counts = self.counts
        seq, t = rec.seq, rec.t_us
        if self._last_seq is None:
            return _Step(seq, t, first=True)
        if self.fmt == "binary":
            ds = (seq - self._last_seq) % 65536
            if ds >= 32768:
                ds -= 65536
        else:
            ds = seq - self._last_seq
        dt: int | None = None
        if t is not None and self._last_t is not None:
            dt = (t - self._last_t) % _T_MOD
            if dt >= _T_MOD // 2:
                dt -= _T_MOD
        if ds == 0:
            counts["duplicate_seq"] += 1
            return None
        if ds > 0:
            if dt is not None and dt <= 0:
                self._bad_time_run += 1
                if self._bad_time_run < 3:
                    counts["time_backwards"] += 1
                    return None
                return self._restart(seq, t)
            self._bad_time_run = 0
            if ds > 1:
                counts["seq_missing"] += ds - 1
                counts["seq_gaps"] += 1
            return _Step(seq, t, ds=ds, dt=dt)
        # The sequence went back.
        if dt is not None and 0 < dt < 10_000_000:
            counts["seq_reset"] += 1  # the counter wrapped or was reset; time goes on
            return _Step(seq, t, ds=1, dt=dt)
        if ds >= -_STALE:
            counts["seq_backwards"] += 1
            return None
        return self._restart(seq, t)

    def _restart(self, seq: int, t: int | None) -> _Step:
        self.counts["device_restart"] += 1
        log.warning("unit %s: the device restarted (sequence and time went back)", self.unit)
        self.clock.restart()
        self._bad_time_run = 0
        return _Step(seq, t, ds=1, restart=True)

    def _device_ns(self, rec: RawRecord, step: _Step) -> int | None:
        # Commit the sequence and time state; _undo reverts it if the clock refuses.
        step.saved = (self._last_seq, self._seq_out, self._last_t, self._t_us)
        self._last_seq = step.seq
        self._seq_out = step.seq if step.first else self._seq_out + step.ds
        if step.t is None:
            self._last_t = None
            if self.period_ns is None:
                if not self._warned_no_time:
                    log.warning(
                        "unit %s: the device sends no time; give --rate to smooth arrival times",
                        self.unit,
                    )
                    self._warned_no_time = True
                return -1
            return self._seq_out * self.period_ns
        if step.dt is None:  # first, restart, or the last record had no time
            if not (step.first or step.restart):
                self.clock.restart()
            self._t_us = step.t
        else:
            self._t_us += step.dt
        self._last_t = step.t
        return self._t_us * 1000

    def _undo(self, step: _Step) -> None:
        assert step.saved is not None
        self._last_seq, self._seq_out, self._last_t, self._t_us = step.saved

    def notes(self) -> dict[str, str]:
        out = {"samples": str(self.samples)}
        if self.clock.ready and self.clock.last_t_ns is not None:
            out["clock_drift_ppm"] = f"{self.clock.drift_ppm:.1f}"
            out["clock_resets"] = str(self.clock.resets)
        return out


class _Step:
    __slots__ = ("ds", "dt", "first", "restart", "saved", "seq", "t")

    def __init__(
        self,
        seq: int,
        t: int | None,
        *,
        ds: int = 0,
        dt: int | None = None,
        first: bool = False,
        restart: bool = False,
    ) -> None:
        self.seq, self.t, self.ds, self.dt = seq, t, ds, dt
        self.first, self.restart = first, restart
        self.saved: tuple[int | None, int, int | None, int] | None = None


class Batcher:
    """Consecutive samples of one unit -> ImuBatch (docs/deviations.md 9).

    Pure (no clock read): ``add(sample, read_ns)`` takes each sample as it is
    mapped, with the (monotonic) time it was read, and returns the batch the
    sample closed, if any; ``flush()`` returns what is pending. A batch holds
    samples whose ``seq`` follow one another (sample i has the first's seq +
    i), whose times increase, which lie less than ``window_ns`` of sample time
    after its first sample, at most ``max_samples`` of them; a sample that
    does not fit closes the batch and starts the next. ``deadline_ns`` is when
    the pending batch must go out at the latest: ``window_ns`` after its
    first sample was read (the caller flushes then, whether more samples come
    or not), so no sample is held longer than the window.
    """

    __slots__ = (
        "_acc",
        "_gyr",
        "_next_seq",
        "_seq0",
        "_ts",
        "deadline_ns",
        "max",
        "unit",
        "window_ns",
    )

    def __init__(self, unit: str, window_ns: int, max_samples: int = MAX_BATCH) -> None:
        if window_ns <= 0 or not 1 <= max_samples <= MAX_BATCH:
            raise ValueError(f"Batcher: window_ns {window_ns} > 0, max_samples 1..{MAX_BATCH}")
        self.unit = unit
        self.window_ns = window_ns
        self.max = max_samples
        # the columns as they fill, packed (a batch's bytes without a Python number kept)
        self._ts, self._acc, self._gyr = array("q"), array("d"), array("d")
        self._seq0 = 0
        self._next_seq = 0
        #: monotonic ns by which the pending batch must be published (None: none pending)
        self.deadline_ns: int | None = None

    @property
    def pending(self) -> int:
        return len(self._ts)

    def add(self, sample: ImuSample, read_ns: int) -> ImuBatch | None:
        done = None
        ts = self._ts
        t = sample.t_ns
        if ts and (
            sample.seq != self._next_seq
            or t <= ts[-1]
            or t - ts[0] >= self.window_ns
            or len(ts) >= self.max
        ):
            done = self.flush()
            ts = self._ts
        if not ts:
            self._seq0 = sample.seq
            self.deadline_ns = read_ns + self.window_ns
        ts.append(t)
        self._acc.extend(sample.acc_m_s2)
        self._gyr.extend(sample.gyr_rad_s)
        self._next_seq = sample.seq + 1
        if done is None and len(ts) >= self.max:
            done = self.flush()
        return done

    def flush(self) -> ImuBatch | None:
        ts = self._ts
        if not ts:
            return None
        batch = ImuBatch(ts[-1], self._seq0, self.unit, packed_bytes(ts),
                         packed_bytes(self._acc), packed_bytes(self._gyr))  # fmt: skip
        self._ts, self._acc, self._gyr = array("q"), array("d"), array("d")
        self.deadline_ns = None
        return batch


class SerialLike(Protocol):
    """What the driver needs of a pyserial port (tests may pass their own)."""

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def reset_input_buffer(self) -> None: ...

    def close(self) -> None: ...


def open_serial(params: ImuParams) -> SerialLike:
    import serial  # pyserial

    port: SerialLike = serial.serial_for_url(
        params.port, baudrate=params.baudrate, timeout=params.read_timeout_s
    )
    return port


class ImuDriver(Core):
    """The IMU driver core: a source that reads one port until stopped."""

    def __init__(
        self,
        name: str,
        params: ImuParams,
        *,
        site: str,
        subject: str,
        opener: Callable[[ImuParams], SerialLike] = open_serial,
        calibration: Calibration | None = None,
    ) -> None:
        super().__init__(name)
        self.params = params
        #: the key the driver publishes on (``imu/{unit}``, or ``imu/{unit}/batch``)
        self.key = keys.imu(site, subject, params.unit)
        if params.batch_ms > 0:
            self.key = keys.batch(self.key)
        if calibration is None:
            calibration = (
                Calibration.load(params.calibration, fmt=params.format)
                if params.calibration
                else Calibration(fmt=params.format)
            )
        if calibration.unit is not None and calibration.unit != params.unit:
            raise ValueError(
                f"calibration is for unit {calibration.unit!r}, not for unit {params.unit!r}"
            )
        self.calibration = calibration
        self._opener = opener
        self.assembler: Assembler | None = None
        self.connected = threading.Event()
        self.connects = 0
        self.disconnects = 0
        self.last_error = ""
        self._since_ns = 0

    def outputs(self) -> Sequence[str]:
        return [self.key]

    def _new_assembler(self, counts: Counter[str]) -> Assembler:
        p = self.params
        return Assembler(
            unit=p.unit,
            fmt=p.format,
            calibration=self.calibration,
            rate_hz=p.rate_hz,
            device_unit=p.device_unit,
            require_checksum=p.require_checksum,
            clock=p.clock,
            counts=counts,
        )

    def run(self, io: SourceIO) -> None:
        p = self.params
        asm = self.assembler = self._new_assembler(io.bad)
        backoff = p.reconnect_initial_s
        lost_at: float | None = None
        while not io.stopped:
            try:
                port = self._opener(p)
            except (OSError, ValueError, ImportError) as e:
                # serial.SerialException is an OSError (IOError)
                text = _one_line(e)
                if text != self.last_error:
                    log.warning("%s: cannot open %s: %s (retrying)", self.name, p.port, text)
                self.last_error = text
                io.stop.wait(backoff)
                backoff = min(backoff * 2.0, p.reconnect_max_s)
                continue
            self.connects += 1
            backoff = p.reconnect_initial_s
            if lost_at is None:
                log.info("%s: reading %s (%s)", self.name, p.port, p.format)
            else:
                log.warning(
                    "%s: %s is back after %.1f s", self.name, p.port, time.monotonic() - lost_at
                )
            self.last_error = ""
            self._since_ns = time.time_ns()
            try:
                port.reset_input_buffer()  # what waited there is stale
                self.connected.set()
                self._read(port, asm, io)
            except (OSError, ValueError, TypeError) as e:
                # pyserial raises SerialException (OSError), or TypeError/ValueError
                # from a port closed under it
                self.last_error = _one_line(e)
                self.disconnects += 1
                io.bad["disconnects"] += 1
                lost_at = time.monotonic()
                log.warning(
                    "%s: %s vanished (%s); reconnecting", self.name, p.port, self.last_error
                )
            finally:
                self.connected.clear()
                asm.link_lost()
                _close_quietly(port)

    def new_batcher(self) -> Batcher | None:
        """The batcher of ``batch_ms`` (None: one message per sample)."""
        b = self.params.batch_ms
        return Batcher(self.params.unit, max(1, round(b * 1e6))) if b > 0 else None

    def _read(self, port: SerialLike, asm: Assembler, io: SourceIO) -> None:
        batcher = self.new_batcher()
        if batcher is not None:
            self._read_batches(port, asm, io, batcher)
            return
        publish, key = io.publish, self.key
        while not io.stopped:
            waiting = port.in_waiting
            data = port.read(waiting if waiting > 0 else 1)
            if not data:
                continue
            now = time.time_ns()
            for sample in asm.feed(data, now):
                publish(key, sample)

    def _read_batches(
        self, port: SerialLike, asm: Assembler, io: SourceIO, batcher: Batcher
    ) -> None:
        """The read loop with batching: while a batch is pending, a read waits
        no longer than its deadline (``select`` on the port's descriptor; a
        port without one is polled every millisecond), and the batch goes out
        on time whether bytes come or not. What is pending when the port
        vanishes or the driver stops is published before leaving."""
        publish, key = io.publish, self.key
        mono = time.monotonic_ns
        fd = _fileno(port)
        try:
            while not io.stopped:
                waiting = port.in_waiting
                if waiting <= 0 and batcher.deadline_ns is not None:
                    left = batcher.deadline_ns - mono()
                    if left > 0:
                        if fd is not None:
                            ready = bool(select.select([fd], [], [], left * 1e-9)[0])
                        else:
                            io.stop.wait(min(left * 1e-9, 0.001))
                            ready = port.in_waiting > 0
                        if not ready:
                            continue  # the deadline, or stopped: checked above
                        waiting = port.in_waiting
                    else:
                        done = batcher.flush()
                        if done is not None:
                            publish(key, done)
                        continue
                data = port.read(waiting if waiting > 0 else 1)
                if data:
                    read_ns = mono()
                    for sample in asm.feed(data, time.time_ns()):
                        done = batcher.add(sample, read_ns)
                        if done is not None:
                            publish(key, done)
                deadline = batcher.deadline_ns
                if deadline is not None and mono() >= deadline:
                    done = batcher.flush()
                    if done is not None:
                        publish(key, done)
        finally:
            done = batcher.flush()
            if done is not None:
                publish(key, done)

    def notes(self) -> dict[str, str]:
        out = {
            "port": self.params.port,
            "link": "up" if self.connected.is_set() else "down",
            "connects": str(self.connects),
            "disconnects": str(self.disconnects),
        }
        if self.last_error:
            out["last_error"] = self.last_error
        if self.assembler is not None:
            out.update(self.assembler.notes())
        return out


def _fileno(port: SerialLike) -> int | None:
    """The port's file descriptor where it has one to wait on (a serial
    device, a pty, ``socket://``), else None."""
    get = getattr(port, "fileno", None)
    if get is None:
        return None
    try:
        fd = get()
    except (OSError, ValueError, AttributeError):
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def _close_quietly(port: SerialLike) -> None:
    try:
        port.close()
    except (OSError, ValueError, TypeError) as e:
        log.debug("close: %s", e)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


# -- factory and command line ---------------------------------------------------


def make(name: str, params: dict[str, Any], ctx: Context) -> ImuDriver:
    """Dataflow factory: ``kind = "drivers.imu:make"`` with ImuParams fields."""
    try:
        p = msgspec.convert(params, ImuParams)
    except msgspec.ValidationError as e:
        raise ValueError(f"operator {name}: {e}") from None
    if p.calibration is not None and not Path(p.calibration).is_absolute():
        p = msgspec.structs.replace(p, calibration=str(Path(ctx.base_dir) / p.calibration))
    return ImuDriver(name, p, site=ctx.site, subject=ctx.subject)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.bus import add_bus_arguments

    parser.add_argument("--port", required=True, help="serial device or pyserial URL")
    parser.add_argument("--unit", required=True, help="unit id (the key's last part)")
    parser.add_argument("--site", required=True)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--format", choices=["binary", "csv"], default="binary")
    parser.add_argument("--calibration", metavar="FILE", help="per-unit calibration TOML")
    parser.add_argument(
        "--rate", type=float, metavar="HZ", help="nominal rate (used when the device sends no time)"
    )
    parser.add_argument("--baudrate", type=int, default=921_600)
    parser.add_argument("--device-unit", type=int, help="binary: accept only this unit number")
    parser.add_argument(
        "--require-checksum", action="store_true", help="CSV: refuse lines without *CRC32"
    )
    parser.add_argument(
        "--min-latency-us",
        type=float,
        default=0.0,
        help="least transport latency to subtract from mapped times (µs)",
    )
    parser.add_argument(
        "--batch-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="publish ImuBatch on imu/UNIT/batch, up to MS of samples each (default 0: "
        "one ImuSample per sample on imu/UNIT)",
    )
    parser.add_argument("--name", help="operator name (default imu-UNIT)")
    add_bus_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from pipeline.adapter import Node, serve
    from pipeline.bus import options_from_args
    from pipeline.cli import UserError

    try:
        params = ImuParams(
            port=args.port,
            unit=args.unit,
            format=args.format,
            calibration=args.calibration,
            rate_hz=args.rate,
            baudrate=args.baudrate,
            device_unit=args.device_unit,
            require_checksum=args.require_checksum,
            clock=ClockParams(min_latency_ns=round(args.min_latency_us * 1000)),
            batch_ms=args.batch_ms,
        )
        keys.prefix(args.site, args.subject)
    except ValueError as e:  # keys.KeyError_ too
        raise UserError(str(e)) from None
    name = args.name or f"imu-{args.unit}"

    def build() -> ImuDriver:
        return ImuDriver(name, params, site=args.site, subject=args.subject)

    core = build()
    node = Node(options_from_args(args))
    node.add(core, site=args.site, subject=args.subject, factory=build)
    node.start()
    log.info("publishing on %s", core.key)
    return serve(node)
