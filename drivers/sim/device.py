"""Simulated inertial unit behind a pseudo-terminal: ``jointflow sim imu``.

Output: bytes on a pty (a real serial device for pyserial): binary frames or
CSV lines (drivers/frames.py) of ImuSample streams, written in real time.
No bus: the IMU driver (drivers/imu.py) reads the device path this prints, as
it would read a USB serial adapter, so the demo goes through a real serial port.

Samples come from the motion simulator of drivers/sim (``--task``), or from a
built-in swinging-leg signal when no task is given. Device time is the
sample's time since the start, on a device clock with ``--drift-ppm`` and
starting at ``--t0-us`` (near 2^32 to exercise the wrap). Faults on purpose:
``--garbage-rate`` (bytes between frames), ``--corrupt-rate`` (flipped bits in
a frame; a non-numeric byte in a CSV line), and SIGUSR1 toggles unplug/replug
(the device disappears, then a new pty takes the same ``--link`` path).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import random
import signal
import sys
import threading
import time
import tty
import types
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from drivers.calibration import Calibration
from drivers.frames import INT16_MAX, INT16_MIN, encode_frame, format_csv_line
from pipeline.messages import ImuSample

Format = Literal["binary", "csv"]
#: the simulated motion is evaluated this many seconds at a time
WINDOW_S = 10.0


class PtyDevice:
    """A pseudo-terminal pair: the simulator writes the master, a driver opens ``path``.

    The simulator keeps the slave side open too (raw mode), so writes succeed
    while no driver is attached; the master is non-blocking and bytes that do
    not fit are dropped and counted, as a real device sends into the void.
    ``link`` (optional) is a symlink kept pointing at the current device.
    """

    def __init__(self, link: str | Path | None = None) -> None:
        self.link = Path(link) if link is not None else None
        self.dropped_bytes = 0
        self.master = -1
        self.slave = -1
        self.device = ""
        self.plugged = False
        self._lock = threading.Lock()
        self.replug()

    @property
    def path(self) -> str:
        return str(self.link) if self.link is not None else self.device

    def replug(self) -> None:
        with self._lock:
            if self.plugged:
                return
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self.master, self.slave = master, slave
            self.device = os.ttyname(slave)
            if self.link is not None:
                tmp = self.link.with_name(self.link.name + ".new")
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                tmp.symlink_to(self.device)
                tmp.replace(self.link)  # atomic re-point
            self.plugged = True

    def unplug(self) -> None:
        """The cable is pulled: the device goes away, readers get an error."""
        with self._lock:
            if not self.plugged:
                return
            self.plugged = False
            if self.link is not None:
                with contextlib.suppress(FileNotFoundError):
                    self.link.unlink()
            for fd in (self.master, self.slave):
                with contextlib.suppress(OSError):
                    os.close(fd)
            self.master = self.slave = -1

    def toggle(self) -> None:
        if self.plugged:
            self.unplug()
        else:
            self.replug()

    def write(self, data: bytes) -> int:
        """Write what fits; returns the bytes written (the rest is dropped)."""
        with self._lock:
            if not self.plugged:
                self.dropped_bytes += len(data)
                return 0
            view = memoryview(data)
            done = 0
            deadline = time.monotonic() + 0.05
            while done < len(view):
                try:
                    done += os.write(self.master, view[done:])
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        break
                    time.sleep(0.0005)
            self.dropped_bytes += len(data) - done
            return done

    def close(self) -> None:
        self.unplug()


@dataclass(frozen=True)
class Chunk:
    """What the device sends at ``t_ns`` (sample time): one frame or line, maybe
    preceded by garbage. ``expected`` is what a correct driver decodes from it
    (None when the frame was corrupted on purpose)."""

    t_ns: int
    data: bytes
    expected: ImuSample | None


def to_raw(value: float) -> int:
    return max(INT16_MIN, min(INT16_MAX, round(value)))


def render(
    samples: Iterable[ImuSample],
    *,
    fmt: Format = "binary",
    calibration: Calibration | None = None,
    unit_number: int = 0,
    garbage_rate: float = 0.0,
    corrupt_rate: float = 0.0,
    seed: int = 0,
    t0_us: int = 0,
    drift_ppm: float = 0.0,
    device_time: bool = True,
    checksum: bool = False,
) -> Iterator[Chunk]:
    """Encode samples as the device would send them, faults included.

    Binary frames carry raw counts (the calibration's inverse, rounded to
    int16); ``expected`` then holds the values a driver recovers from the
    counts. CSV lines carry SI values (or raw counts if the calibration's
    input is ``raw``) in shortest round-trip form.
    """
    cal = calibration or Calibration(fmt="binary" if fmt == "binary" else "csv")
    rng = random.Random(seed)
    first: int | None = None
    for s in samples:
        if first is None:
            first = s.t_ns
        elapsed_us = (s.t_ns - first) * (1.0 + drift_ppm * 1e-6) / 1000.0
        t_us = (t0_us + int(elapsed_us)) % (1 << 32) if device_time else None
        if fmt == "binary" or cal.input == "raw":
            acc_in = cal.acc.from_si(s.acc_m_s2)
            gyr_in = cal.gyr.from_si(s.gyr_rad_s)
            acc_raw = (to_raw(acc_in[0]), to_raw(acc_in[1]), to_raw(acc_in[2]))
            gyr_raw = (to_raw(gyr_in[0]), to_raw(gyr_in[1]), to_raw(gyr_in[2]))
            acc_si, gyr_si = cal.to_si(
                (float(acc_raw[0]), float(acc_raw[1]), float(acc_raw[2])),
                (float(gyr_raw[0]), float(gyr_raw[1]), float(gyr_raw[2])),
            )
            if fmt == "binary":
                data = encode_frame(
                    unit=unit_number, seq=s.seq, t_us=t_us, acc=acc_raw, gyr=gyr_raw
                )
            else:
                data = format_csv_line(s.seq, t_us, acc_raw, gyr_raw, checksum=checksum)
        else:
            acc_si, gyr_si = s.acc_m_s2, s.gyr_rad_s
            data = format_csv_line(s.seq, t_us, acc_si, gyr_si, checksum=checksum)
        expected: ImuSample | None = ImuSample(
            t_ns=s.t_ns, seq=s.seq, unit=s.unit, acc_m_s2=acc_si, gyr_rad_s=gyr_si
        )
        if corrupt_rate > 0 and rng.random() < corrupt_rate:
            data = corrupt(data, fmt, rng)
            expected = None
        if garbage_rate > 0 and rng.random() < garbage_rate:
            data = garbage(fmt, rng) + data
        yield Chunk(s.t_ns, data, expected)


def corrupt(data: bytes, fmt: Format, rng: random.Random) -> bytes:
    """A frame with 1..3 bits flipped (never none), or a CSV line with a foreign byte."""
    buf = bytearray(data)
    if fmt == "binary":
        positions = rng.sample(range(len(buf) * 8), rng.randint(1, 3))
        for p in positions:
            buf[p // 8] ^= 1 << (p % 8)
        return bytes(buf)
    at = rng.randrange(0, len(buf) - 1)  # before the newline
    buf[at : at + 1] = bytes([rng.choice(b"#?~xZ\xff")])
    return bytes(buf)


def garbage(fmt: Format, rng: random.Random) -> bytes:
    """Noise on the line: random bytes (binary), or a line that cannot parse (CSV)."""
    n = rng.randint(1, 40)
    if fmt == "binary":
        return bytes(rng.randrange(256) for _ in range(n))
    body = bytearray(rng.choice(b"0123456789,.-abcXYZ \t\xfe\xff") for _ in range(n))
    body[rng.randrange(n)] = rng.choice(b"#?~\xff")  # never a number
    return bytes(body) + b"\n"


def stream(
    device: PtyDevice,
    chunks: Iterable[Chunk],
    *,
    stop: threading.Event | None = None,
    speed: float = 1.0,
) -> int:
    """Write chunks at their sample times (real time from now); returns bytes written."""
    start = time.monotonic()
    first: int | None = None
    written = 0
    for c in chunks:
        if first is None:
            first = c.t_ns
        due = start + (c.t_ns - first) * 1e-9 / speed
        delay = due - time.monotonic()
        if delay > 0:
            if stop is not None:
                if stop.wait(delay):
                    break
            else:
                time.sleep(delay)
        elif stop is not None and stop.is_set():
            break
        written += device.write(c.data)
    return written


def swinging_leg(
    *, unit: str = "u1", rate_hz: float = 100.0, duration_s: float | None = None, seed: int = 0
) -> Iterator[ImuSample]:
    """A thigh swinging at 0.5 Hz (±30°) with sensor noise: samples with t_ns from 0."""
    rng = random.Random(seed)
    period_ns = round(1e9 / rate_hz)
    g = 9.80665
    k = 0
    while duration_s is None or k * period_ns < duration_s * 1e9:
        t = k * period_ns * 1e-9
        w = 2 * math.pi * 0.5
        phi = math.radians(30.0) * math.sin(w * t)
        rate = math.radians(30.0) * w * math.cos(w * t)
        yield ImuSample(
            t_ns=k * period_ns,
            seq=k % 65536,
            unit=unit,
            acc_m_s2=(
                g * math.cos(phi) + rng.gauss(0, 0.05),
                rng.gauss(0, 0.05),
                g * math.sin(phi) + rng.gauss(0, 0.05),
            ),
            gyr_rad_s=(rng.gauss(0, 0.01), rate + rng.gauss(0, 0.01), rng.gauss(0, 0.01)),
        )
        k += 1


def simulated_unit(
    task: str, unit: str, seed: int, duration_s: float, *, loop: bool = False
) -> Iterator[ImuSample]:
    """The IMU samples of one unit from the motion simulator (drivers/sim),
    evaluated a window at a time as they are taken; ``loop``: the motion again
    and again, each pass one span later."""
    from drivers.sim import TASKS, plan, windows
    from pipeline.cli import UserError

    chosen = next((t for t in TASKS if t == task), None)
    if chosen is None:
        raise UserError(f"--task {task!r}: one of {', '.join(TASKS)}")
    session = plan(chosen, seed, duration_s)
    if unit not in session.session.units:
        units = ", ".join(session.session.units)
        raise UserError(f"task {task!r} has no unit {unit!r} (units: {units})")
    first = session.imu_window(unit, 0.0, 1.0)[:2]
    last = session.imu_window(unit, max(0.0, duration_s - 1.0), math.inf)[-1]
    span = last.t_ns - first[0].t_ns + (first[-1].t_ns - first[0].t_ns)

    def passes() -> Iterator[ImuSample]:
        n = 0
        while True:
            for t0, t1 in windows(duration_s, WINDOW_S):
                for s in session.imu_window(unit, t0, t1):
                    yield ImuSample(
                        t_ns=s.t_ns + n * span,
                        seq=(s.seq + n * (last.seq + 1)) % 65536,
                        unit=s.unit,
                        acc_m_s2=s.acc_m_s2,
                        gyr_rad_s=s.gyr_rad_s,
                    )
            n += 1
            if not loop:
                return

    return passes()


# -- command line ------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="device", metavar="DEVICE", required=True)
    imu = sub.add_parser("imu", help="an inertial unit behind a pseudo-terminal")
    imu.add_argument("--format", choices=["binary", "csv"], default="binary")
    imu.add_argument("--task", help="motion of the simulator (default: a swinging leg)")
    imu.add_argument("--unit", default="u1", help="unit of the simulated session")
    imu.add_argument("--unit-number", type=int, default=0, help="unit number in binary frames")
    imu.add_argument("--seed", type=int, default=0)
    imu.add_argument("--rate", type=float, default=100.0, help="rate of the swinging leg (Hz)")
    imu.add_argument("--duration", type=float, help="seconds (default: until stopped)")
    imu.add_argument("--loop", action="store_true", help="repeat the task's motion")
    imu.add_argument("--garbage-rate", type=float, default=0.0, help="garbage before a frame, 0..1")
    imu.add_argument("--corrupt-rate", type=float, default=0.0, help="corrupted frames, 0..1")
    imu.add_argument("--calibration", metavar="FILE", help="the unit's calibration (inverse)")
    imu.add_argument("--t0-us", type=int, default=0, help="device clock at the start (µs)")
    imu.add_argument("--drift-ppm", type=float, default=0.0, help="device clock drift")
    imu.add_argument("--no-time", action="store_true", help="a device without a clock")
    imu.add_argument("--checksum", action="store_true", help="CSV: append *CRC32 checksums")
    imu.add_argument("--link", metavar="PATH", help="keep a symlink to the device here")


def main(args: argparse.Namespace) -> int:
    from pipeline.cli import UserError

    for name in ("garbage_rate", "corrupt_rate"):
        v = getattr(args, name)
        if not 0.0 <= v <= 1.0:
            raise UserError(f"--{name.replace('_', '-')} {v}: must be in 0..1")
    if not 0 <= args.unit_number <= 255:
        raise UserError(f"--unit-number {args.unit_number}: must be in 0..255")
    if not 0 <= args.t0_us < 1 << 32:
        raise UserError(f"--t0-us {args.t0_us}: must be in 0..2^32-1")
    cal = Calibration.load(args.calibration, fmt=args.format) if args.calibration else None
    samples = (
        swinging_leg(unit=args.unit, rate_hz=args.rate, duration_s=args.duration, seed=args.seed)
        if args.task is None
        else simulated_unit(args.task, args.unit, args.seed, args.duration or 60.0, loop=args.loop)
    )

    device = PtyDevice(args.link)
    stop = threading.Event()

    def on_stop(signum: int, frame: types.FrameType | None) -> None:
        stop.set()

    def toggle() -> None:
        device.toggle()
        print(f"{'plugged' if device.plugged else 'unplugged'} {device.path}", flush=True)

    def on_toggle(signum: int, frame: types.FrameType | None) -> None:
        # not in the handler: it runs on the main thread, maybe inside device.write's
        # lock, which it would then wait for forever; a thread takes it once free
        threading.Thread(target=toggle, name="toggle", daemon=True).start()

    signal.signal(signal.SIGINT, on_stop)
    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGUSR1, on_toggle)
    print(device.path, flush=True)
    if args.link:
        print(f"(-> {device.device})", file=sys.stderr, flush=True)
    try:
        chunks = render(
            samples,
            fmt=args.format,
            calibration=cal,
            unit_number=args.unit_number,
            garbage_rate=args.garbage_rate,
            corrupt_rate=args.corrupt_rate,
            seed=args.seed,
            t0_us=args.t0_us,
            drift_ppm=args.drift_ppm,
            device_time=not args.no_time,
            checksum=args.checksum,
        )
        stream(device, chunks, stop=stop)
    finally:
        device.close()
    return 0
