"""``jointflow bench load [--units 16] [--rate 1000] [--duration S] [--batch-ms 10]``:
the load benchmark of issue 8 item 3 — N units at R Hz end to end on one machine.

What runs, all on 127.0.0.1 (a router and clients: a zenoh 1.9 router does
not forward between peers, docs/deviations.md 1):

* this process: N simulated devices, each a real pseudo-terminal
  (drivers/sim/device.PtyDevice) fed binary frames (docs/imu-frame-format.md)
  in real time, 5 frames per write (a USB adapter delivers in bursts too);
* ``jointflow up`` machine ``router`` (bus mode router);
* ``jointflow up`` machine ``drivers``: N IMU drivers (drivers/imu.py) reading
  the ptys, in one process (``--driver-procs K`` splits them over K), each
  publishing ImuBatch of ``--batch-ms`` (default 10) on ``imu/{unit}/batch``
  (``--batch-ms 0``: one ImuSample per sample on ``imu/{unit}``);
* ``jointflow up`` machine ``estimation``: one estimation operator, one
  inclination joint per unit (fused + calib published; ``--publish`` for more);
* ``jointflow up`` machine ``recorder``: the recorder of ``jf/{site}/{subject}/**``.

Checked at the end, from the recording, in samples (a batch counts its
samples, whichever key brought them): every unit's ``seq`` coverage is
exactly what was written to its device (count, first, last, no gap, no
duplicate), every fused angle is there (one per sample), and the resident
size (VmRSS) of every process grows less than 10 % from the first minute to
the end (for runs shorter than two minutes: from the middle). Figures are
printed; the exit status is 1 when a property fails.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgspec

from drivers.calibration import Calibration
from drivers.frames import encode_frame
from drivers.imu import ImuDriver, ImuParams
from drivers.sim.device import PtyDevice, to_raw
from pipeline import keys
from pipeline.core import Context, Core, Outputs, SourceIO
from pipeline.mcap_io import iter_messages
from pipeline.messages import TimesColumn, sample_count

SITE, SUBJECT = "bench", "load"
G = 9.80665
SEGMENTS = ("thigh_right", "shank_right", "foot_right", "thigh_left", "shank_left", "foot_left")
BATCH = 5  # frames per write


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--units", type=int, default=16, help="simulated units (default 16)")
    parser.add_argument("--rate", type=float, default=1000.0, help="Hz per unit (default 1000)")
    parser.add_argument(
        "--duration", type=float, default=180.0, metavar="S", help="seconds (default 180)"
    )
    parser.add_argument(
        "--driver-procs", type=int, default=1, help="processes the drivers are spread over"
    )
    parser.add_argument(
        "--publish",
        default="fused,calib",
        help="what the estimation publishes (of gyro,accel,fused,diag,calib)",
    )
    parser.add_argument(
        "--path",
        choices=["pty", "parser"],
        default="pty",
        help="pty: real pseudo-terminals read by the IMU drivers; parser: the same frames "
        "fed to the driver's parser (drivers.imu.Assembler) in the drivers' process",
    )
    parser.add_argument(
        "--batch-ms",
        type=float,
        default=10.0,
        metavar="MS",
        help="the drivers publish ImuBatch of MS (default 10; 0: one ImuSample per sample)",
    )
    parser.add_argument("--out", default=None, metavar="DIR", help="keep files here")


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log: IO[bytes]
    rss_kib: list[tuple[float, int]] = field(default_factory=list)


def rss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError):
        pass
    return 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def unit_names(n: int) -> list[str]:
    return [f"u{i:02d}" for i in range(n)]


def session_text(units: list[str]) -> str:
    lines = [f'site = "{SITE}"', f'subject = "{SUBJECT}"', ""]
    for i, u in enumerate(units):
        lines += [f"[units.{u}]", f'segment = "{SEGMENTS[i % len(SEGMENTS)]}"', ""]
    for u in units:
        lines += [f"[joints.{u}_incl]", 'kind = "inclination"', f'distal = "{u}"', ""]
    return "\n".join(lines)


def dataflow_text(
    port: int,
    devices: dict[str, str],
    procs: int,
    publish: list[str],
    recording: Path,
    *,
    parser_dir: Path | None = None,
    rate_hz: float = 1000.0,
    batch_ms: float = 0.0,
) -> str:
    ep = f"tcp/127.0.0.1:{port}"
    client = f'[machines.{{m}}.bus]\nmode = "client"\nconnect = ["{ep}"]\n'
    out = [
        f'site = "{SITE}"',
        f'subject = "{SUBJECT}"',
        'session = "session.toml"',
        f'external = ["jf/{SITE}/{SUBJECT}/skeleton/*"]',
        "",
        "[machines.router.bus]",
        'mode = "router"',
        f'listen = ["{ep}"]',
        "",
    ]
    names = list(devices)
    for k in range(procs):
        m = f"drivers{k}"
        out.append(client.format(m=m))
        for u in names[k::procs]:
            if parser_dir is None:
                kind = "imu"
                params = f'port = "{devices[u]}", unit = "{u}", batch_ms = {batch_ms}'
            else:
                kind = "apps.bench.load:parser_unit"
                params = (
                    f'unit = "{u}", unit_number = {names.index(u)}, rate_hz = {rate_hz}, '
                    f'sent_file = "{parser_dir / f"sent-{u}.txt"}", batch_ms = {batch_ms}, '
                    f'start_file = "{parser_dir / START_FILE}"'
                )
            out += [
                f"[[machines.{m}.operators]]",
                f'name = "imu-{u}"',
                f'kind = "{kind}"',
                f"params = {{ {params} }}",
                "",
            ]
    pub = ", ".join(f'"{p}"' for p in publish)
    out += [
        client.format(m="estimation"),
        "[[machines.estimation.operators]]",
        'name = "estimation"',
        'kind = "estimation"',
        f"params = {{ persist = false, publish = [{pub}] }}",
        "",
        client.format(m="recorder"),
        "[[machines.recorder.operators]]",
        'name = "recorder"',
        'kind = "recorder"',
        f'params = {{ out = "{recording}", query_calibration = false }}',
        "",
    ]
    return "\n".join(out)


Raw = tuple[tuple[int, int, int], tuple[int, int, int]]


def swing_table(rate_hz: float) -> list[Raw]:
    """Raw counts of one 0.5 Hz swing of a segment (2 s), sampled at ``rate_hz``."""
    cal = Calibration(fmt="binary")
    w = 2 * math.pi * 0.5
    table: list[Raw] = []
    for k in range(round(rate_hz * 2.0)):
        t = k / rate_hz
        phi = 0.5 * math.sin(w * t)
        rate = 0.5 * w * math.cos(w * t)
        acc = cal.acc.from_si((G * math.cos(phi), 0.0, G * math.sin(phi)))
        gyr = cal.gyr.from_si((0.0, rate, 0.0))
        table.append(
            (
                (to_raw(acc[0]), to_raw(acc[1]), to_raw(acc[2])),
                (to_raw(gyr[0]), to_raw(gyr[1]), to_raw(gyr[2])),
            )
        )
    return table


def frames(i: int, n: int, rate_hz: float, table: list[Raw]) -> bytes:
    """Frames ``n`` .. ``n + BATCH - 1`` of unit number ``i``."""
    out = []
    size = len(table)
    for k in range(n, n + BATCH):
        acc, gyr = table[(k + 97 * i) % size]
        out.append(encode_frame(unit=i, seq=k, t_us=int(k * 1e6 / rate_hz), acc=acc, gyr=gyr))
    return b"".join(out)


START_FILE = "start"


class ParserParams(msgspec.Struct, forbid_unknown_fields=True):
    unit: str
    unit_number: int
    rate_hz: float
    sent_file: str
    batch_ms: float = 0.0
    #: generate only once this file exists (the harness makes it when every
    #: process is up, as it starts the ptys' writer: the estimation's
    #: subscription has reached the router by then, so it sees sample 0)
    start_file: str = ""


class ParserUnit(Core):
    """``--path parser``: a unit's frames, generated in real time, fed straight to
    the IMU driver's parser and clock mapping (drivers.imu.Assembler), as the
    driver does with what it reads from the port, and batched as the driver
    batches (drivers.imu.Batcher, its deadline kept); ``sent_file`` gets the count
    and the seconds it ran (from its own start, before the measured span)."""

    def __init__(self, name: str, p: ParserParams, ctx: Context) -> None:
        super().__init__(name)
        self.p = p
        self.driver = ImuDriver(
            name,
            ImuParams(port="none", unit=p.unit, batch_ms=p.batch_ms),
            site=ctx.site,
            subject=ctx.subject,
        )
        self.sent = 0
        self._began = time.monotonic()

    def outputs(self) -> Sequence[str]:
        return self.driver.outputs()

    def run(self, io: SourceIO) -> None:
        asm = self.driver._new_assembler(io.bad)
        batcher = self.driver.new_batcher()
        table = swing_table(self.p.rate_hz)
        key, publish, mono = self.driver.key, io.publish, time.monotonic_ns
        while self.p.start_file and not Path(self.p.start_file).exists():
            if io.stop.wait(0.02):
                return
        start = self._began = time.monotonic()
        try:
            while not io.stopped:
                delay = start + (self.sent + BATCH) / self.p.rate_hz - time.monotonic()
                deadline = None if batcher is None else batcher.deadline_ns
                if deadline is not None and (deadline - mono()) * 1e-9 < delay:
                    io.stop.wait(max(0.0, (deadline - mono()) * 1e-9))
                    if batcher is not None and (done := batcher.flush()) is not None:
                        publish(key, done)
                    continue
                if delay > 0:
                    io.stop.wait(delay)
                data = frames(self.p.unit_number, self.sent, self.p.rate_hz, table)
                samples = asm.feed(data, time.time_ns())
                self.sent += BATCH
                if batcher is None:
                    for sample in samples:
                        publish(key, sample)
                    continue
                read_ns = mono()
                for sample in samples:
                    if (done := batcher.add(sample, read_ns)) is not None:
                        publish(key, done)
        finally:
            if batcher is not None and (done := batcher.flush()) is not None:
                publish(key, done)

    def close(self) -> Outputs:
        Path(self.p.sent_file).write_text(f"{self.sent} {time.monotonic() - self._began:.3f}")
        return ()


def parser_unit(name: str, params: dict[str, Any], ctx: Context) -> ParserUnit:
    """Factory of ``kind = "apps.bench.load:parser_unit"``."""
    return ParserUnit(name, msgspec.convert(params, ParserParams), ctx)


class Devices:
    """N ptys fed frames of a swinging segment in real time, from one thread."""

    def __init__(self, units: list[str], rate_hz: float) -> None:
        self.units = units
        self.rate = rate_hz
        self.devices = {u: PtyDevice() for u in units}
        self.sent = dict.fromkeys(units, 0)
        #: --path parser: the longest a parser unit ran (it starts with its process)
        self.ran_s = 0.0
        self.late_max_s = 0.0
        self.stop = threading.Event()
        self.table = swing_table(rate_hz)
        self.thread = threading.Thread(target=self._run, name="devices", daemon=True)

    def paths(self) -> dict[str, str]:
        return {u: d.path for u, d in self.devices.items()}

    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        start = time.monotonic()
        n = 0
        table = self.table
        while not self.stop.is_set():
            due = start + (n + BATCH) / self.rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                self.late_max_s = max(self.late_max_s, -delay)
            for i, (u, dev) in enumerate(self.devices.items()):
                data = frames(i, n, self.rate, table)
                if dev.write(data) != len(data):
                    raise RuntimeError(f"pty of {u} is full: its driver does not keep up")
                self.sent[u] += BATCH
            n += BATCH

    def close(self) -> None:
        self.stop.set()
        if self.thread.is_alive():
            self.thread.join(2.0)
        for d in self.devices.values():
            d.close()


@contextlib.contextmanager
def workdir(out: str | None) -> Iterator[Path]:
    if out is not None:
        p = Path(out)
        p.mkdir(parents=True, exist_ok=True)
        yield p
    else:
        with tempfile.TemporaryDirectory(prefix="jf-load-") as d:
            yield Path(d)


def run(args: argparse.Namespace) -> dict[str, Any]:
    if not 1 <= args.units <= 255:
        raise ValueError(f"--units must be in 1..255, got {args.units}")
    if not 1 <= args.rate <= 10_000:
        raise ValueError(f"--rate must be in 1..10000, got {args.rate}")
    if not args.duration > 0:
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    batch_ms = float(getattr(args, "batch_ms", 10.0))
    if not 0.0 <= batch_ms <= 1000.0:
        raise ValueError(f"--batch-ms must be in 0..1000, got {batch_ms}")
    publish = [p for p in args.publish.split(",") if p]
    units = unit_names(args.units)
    procs: list[Proc] = []
    with workdir(args.out) as d:
        recording = d / "load.mcap"
        recording.unlink(missing_ok=True)
        (d / "session.toml").write_text(session_text(units))
        pty = args.path == "pty"
        devices = Devices(units if pty else [], args.rate)
        port = free_port()
        flow = d / "flow.toml"
        flow.write_text(
            dataflow_text(
                port,
                devices.paths() if pty else dict.fromkeys(units, ""),
                max(1, min(args.driver_procs, args.units)),
                publish,
                recording,
                parser_dir=None if pty else d,
                rate_hz=args.rate,
                batch_ms=batch_ms,
            )
        )

        def up(machine: str) -> Proc:
            log = open(d / f"{machine}.log", "wb")  # noqa: SIM115 - closed at the end
            p = subprocess.Popen(
                [sys.executable, "-m", "pipeline.cli", "up", str(flow), "--machine", machine],
                stdout=log,
                stderr=subprocess.STDOUT,
            )
            proc = Proc(machine, p, log)
            procs.append(proc)
            return proc

        def logs() -> str:
            return "\n".join(
                f"--- {p.name}\n{(d / f'{p.name}.log').read_text()[-2000:]}" for p in procs
            )

        try:
            up("router")
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                with socket.socket() as s:
                    if s.connect_ex(("127.0.0.1", port)) == 0:
                        break
                time.sleep(0.05)
            up("recorder")
            up("estimation")
            for k in range(max(1, min(args.driver_procs, args.units))):
                up(f"drivers{k}")
            # all sessions up and the estimation past its start (its startup
            # query waits up to 2 s): the logs say "jointflow up:" each
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                if all(b"jointflow up:" in (d / f"{p.name}.log").read_bytes() for p in procs):
                    break
                for p in procs:
                    if p.popen.poll() is not None:
                        raise RuntimeError(f"{p.name} exited early\n{logs()}")
                time.sleep(0.1)
            time.sleep(3.0)
            if pty:
                devices.start()
            else:
                (d / START_FILE).touch()
            t0 = time.monotonic()
            next_sample = t0
            while time.monotonic() - t0 < args.duration:
                if pty and not devices.thread.is_alive():
                    raise RuntimeError(f"the device writer stopped\n{logs()}")
                for p in procs:
                    if p.popen.poll() is not None:
                        raise RuntimeError(f"{p.name} exited\n{logs()}")
                now = time.monotonic()
                if now >= next_sample:
                    for p in procs:
                        p.rss_kib.append((now - t0, rss_kib(p.popen.pid)))
                    next_sample = now + 1.0
                time.sleep(0.05)
            elapsed = time.monotonic() - t0
            devices.stop.set()
            if pty:
                devices.thread.join(2.0)
            time.sleep(1.0)  # the last frames through drivers and estimation
            for group in (
                [p for p in procs if p.name.startswith("drivers")],
                [p for p in procs if p.name == "estimation"],
                [p for p in procs if p.name == "recorder"],
                [p for p in procs if p.name == "router"],
            ):
                for p in group:
                    p.popen.send_signal(signal.SIGTERM)
                for p in group:
                    p.popen.wait(timeout=60)
                time.sleep(0.3)
        finally:
            devices.close()
            if not pty:
                for u in units:
                    f = d / f"sent-{u}.txt"
                    sent, ran = f.read_text().split() if f.exists() else ("0", "0")
                    devices.sent[u] = int(sent)
                    devices.ran_s = max(devices.ran_s, float(ran))
            for p in procs:
                if p.popen.poll() is None:
                    p.popen.kill()
                    p.popen.wait()
                p.log.close()
        return analyse(recording, units, devices, procs, elapsed, args, logs(), batch_ms)


class _Span(msgspec.Struct):
    """What the check needs of an ImuSample or ImuBatch, a JointAngle or a
    JointAngleBatch: ``seq`` and the number of samples (``ts_ns``)."""

    seq: int = 0
    ts_ns: TimesColumn = b""


def recorded_samples(
    recording: Path, units: list[str]
) -> tuple[dict[str, list[tuple[int, int]]], dict[str, int]]:
    """Per unit, the ``(seq, samples)`` of every IMU message in log order
    (per-sample or batch key), and per fused topic (without ``/batch``) the
    number of fused angles."""
    dec = msgspec.json.Decoder(_Span)
    runs: dict[str, list[tuple[int, int]]] = {u: [] for u in units}
    fused: dict[str, int] = {}
    for m in iter_messages(recording):
        try:
            k = keys.parse(m.topic)
        except keys.KeyError_:
            continue
        if k.kind == "imu" and k.rest[0] in runs:
            span = dec.decode(m.data)
            runs[k.rest[0]].append((span.seq, sample_count(span.ts_ns) if k.batch else 1))
        elif k.kind == "angle" and k.rest[1] == "fused":
            topic = m.topic.removesuffix("/batch")
            n = sample_count(dec.decode(m.data).ts_ns) if k.batch else 1
            fused[topic] = fused.get(topic, 0) + n
    return runs, fused


def coverage(runs: list[tuple[int, int]]) -> tuple[int, int | None, int | None, int, int]:
    """(samples, first seq, last seq, missed, duplicated) of ``(seq, n)`` runs."""
    total = sum(n for _, n in runs)
    if not runs:
        return 0, None, None, 0, 0
    missed = dup = 0
    nxt: int | None = None
    for seq, n in runs:
        if nxt is not None:
            if seq > nxt:
                missed += seq - nxt
            elif seq < nxt:
                dup += min(nxt - seq, n)
        nxt = max(nxt or 0, seq + n)
    return total, runs[0][0], runs[-1][0] + runs[-1][1] - 1, missed, dup


def analyse(
    recording: Path,
    units: list[str],
    devices: Devices,
    procs: list[Proc],
    elapsed: float,
    args: argparse.Namespace,
    logs: str,
    batch_ms: float = 0.0,
) -> dict[str, Any]:
    runs, fused = recorded_samples(recording, units)
    per_unit = {}
    lost = 0
    problems: list[str] = []
    messages = 0
    for u in units:
        got, first, last, missed, dup = coverage(runs[u])
        messages += len(runs[u])
        sent = devices.sent[u]
        f = fused.get(f"jf/{SITE}/{SUBJECT}/angle/{u}_incl/fused", 0)
        per_unit[u] = {"sent": sent, "recorded": got, "fused": f, "messages": len(runs[u])}
        lost += sent - got
        if (first, last, missed, dup) != (0, sent - 1, 0, 0):
            problems.append(
                f"{u}: sent seq 0-{sent - 1}, recorded {first}-{last}, "
                f"{missed} missed, {dup} duplicated"
            )
        if got != sent:
            problems.append(f"{u}: {sent} sent, {got} recorded")
        if f != sent:
            problems.append(f"{u}: {sent} samples, {f} fused angles")
    mem: dict[str, dict[str, float]] = {}
    ref_t = 60.0 if elapsed >= 120 else elapsed / 2
    for p in procs:
        if not p.rss_kib:
            continue
        ref = next((r for t, r in p.rss_kib if t >= ref_t), p.rss_kib[-1][1])
        end = p.rss_kib[-1][1]
        growth = (end - ref) / ref * 100 if ref else 0.0
        mem[p.name] = {"rss_ref_mib": ref / 1024, "rss_end_mib": end / 1024, "growth_pct": growth}
        if growth >= 10.0:
            problems.append(f"{p.name}: resident size grew {growth:.1f} % after {ref_t:.0f} s")
    total = sum(devices.sent.values())
    return {
        "units": args.units,
        "path": "ptys" if args.path == "pty" else "driver parser",
        "rate_hz": args.rate,
        "batch_ms": batch_ms,
        "imu_messages": messages,
        "duration_s": elapsed,
        "samples_sent": total,
        "samples_lost": lost,
        "throughput_per_s": total / max(elapsed, devices.ran_s),
        "writer_late_max_ms": devices.late_max_s * 1e3,
        "memory_ref_s": ref_t,
        "memory": mem,
        "per_unit": per_unit,
        "problems": problems,
        "logs": logs if problems else "",
    }


def format_result(r: dict[str, Any]) -> str:
    lines = [
        f"load: {r['units']} units x {r['rate_hz']:.0f} Hz for {r['duration_s']:.1f} s "
        f"({r['path']} -> IMU drivers -> estimation -> recorder, through a router on 127.0.0.1)",
        "  "
        + (
            f"batches of {r['batch_ms']:g} ms: {r['imu_messages']} IMU messages"
            if r["batch_ms"] > 0
            else f"one message per sample: {r['imu_messages']} IMU messages"
        ),
        f"  samples sent {r['samples_sent']}  lost end to end {r['samples_lost']}  "
        f"({r['throughput_per_s']:.0f}/s; device writer at most "
        f"{r['writer_late_max_ms']:.1f} ms late)",
        f"  resident size, from {r['memory_ref_s']:.0f} s to the end:",
    ]
    for name, m in r["memory"].items():
        lines.append(
            f"    {name:12s} {m['rss_ref_mib']:7.1f} MiB -> {m['rss_end_mib']:7.1f} MiB "
            f"({m['growth_pct']:+.1f} %)"
        )
    lines.append(
        "  per unit (sent / recorded / fused): "
        + ", ".join(
            f"{u} {v['sent']}/{v['recorded']}/{v['fused']}" for u, v in r["per_unit"].items()
        )
    )
    if r["problems"]:
        lines.append("  FAILED:")
        lines += [f"    {p}" for p in r["problems"]]
        if r["logs"]:
            lines.append(r["logs"])
    else:
        lines.append("  OK: 0 samples lost, every fused angle there, memory flat (< 10 %)")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    result = run(args)
    print(format_result(result), flush=True)
    return 1 if result["problems"] else 0
