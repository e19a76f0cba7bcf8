"""``jointflow bench pipeline [--json FILE]``: issue 9, in one run.

Every figure is a ratio against a limit measured in the same run, on the same
machine, with the same messages (absolute times drift on shared machines):

1. latency — source → router → estimation → router → sink at 1 kHz per unit,
   receive time − ``t_ns`` of each fused angle (``t_ns`` is the wall clock at
   the publish of the distal sample, the latest that contributes), p50/p99,
   next to source → router → bare relay (subscribe + republish the same bytes
   in the callback) → router → sink;
2. throughput — one estimation process (``jointflow up`` of a one-operator
   dataflow, all joints of the subject in it), fed as fast as one Python
   publisher can, its fused angles counted by a sink: samples/s and loss, next
   to the raw rate at which one Python zenoh subscriber receives the same
   messages from the same publisher;
3. filter step — jointflow's step per joint-sample (Eq. 3 and Eq. 5 of the
   distal unit, Eq. 4, Eq. 6 predict, the correction, the bounded history)
   next to a closed-form pure-Python predict + update and a plain filterpy
   ``KalmanFilter``, the three checked equal in lockstep first;
4. offline — ``apps.process.process_file`` over a recording of the same
   units at 1 kHz, next to ``apps.process.bare_pass`` (mcap library read
   + write of process's output payloads), and the real-time factor;
5. recording — the recorder operator in a process of its own, fed over
   loopback, next to the mcap library writing the same messages directly;
6. memory — resident size (VmRSS, VmHWM) of every process of a 16 units ×
   1 kHz run (source, router, estimation, recorder, sink).

Every child process is bounded in time and stops by itself; every session
uses explicit 127.0.0.1 endpoints (apps/bench/peers.py).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgspec

from apps.bench import peers
from pipeline import keys
from pipeline import session as session_mod
from pipeline.session import Filter, Joint, Session, Unit

SITE, SUBJECT = "bench", "p01"
UNITS3 = ("thigh_right", "shank_right", "foot_right")
REPO = Path(__file__).resolve().parents[2]

GOALS = {
    "latency_p50_ratio": ("<=", 1.5),
    "latency_p99_ratio": ("<=", 2.0),
    "throughput_samples_s": (">=", 80_000.0),
    "throughput_ratio": (">=", 0.15),
    "filter_step_ratio_closed_form": ("<=", 3.0),
    "filter_speedup_vs_filterpy": (">=", 10.0),
    "process_ratio": (">=", 0.8),
    "process_realtime_factor": (">=", 20.0),
    "record_ratio": (">=", 0.5),
    "record_lost": ("<=", 0.0),
    # issue 17's raised goals: 16 units at 1 kHz through process, batched; the
    # per-sample path (one ImuSample per message) through the bus
    "process_realtime_factor_16x1k": (">=", 100.0),
    "per_sample_throughput_samples_s": (">=", 50_000.0),
}


#: what a flood (the throughput runs) stamps its samples at and tells the
#: estimation's rate check, per unit: at least what one Python publisher
#: reaches, so that message time never runs ahead of the receive clock (the
#: adapter refuses that) and the rate check passes the flood it was told of
FLOOD_HZ = 50_000.0
#: messages of one flood: within an input's bounded queue (pipeline/core.py
#: Input.max_queue, 65 536), so that a flood faster than the estimation waits
#: there instead of being shed: the rate measured is the estimation's own
FLOOD_MESSAGES = 60_000


@dataclass
class Sizes:
    """How much each measurement does (``--quick`` for the smoke test)."""

    latency_s: float = 5.0
    throughput_ticks: int = 40_000  # x 3 units
    filter_steps: int = 100_000
    offline_s: float = 60.0
    # x 3 units: FLOOD_MESSAGES in all, within the recorder's bounded queue, so
    # that a burst faster than the file is written waits there, not shed
    record_ticks: int = FLOOD_MESSAGES // 3
    memory_s: float = 5.0
    repeats: int = 2
    # samples per message: a driver's batch_ms = 4 at 1 kHz, where both of the
    # throughput's goals hold (docs/performance.md: 10 gives more samples/s and
    # a lower ratio to the raw receive, which batches make cheaper faster)
    batch: int = 4
    #: seconds of the 16-unit recording, and its samples per message (100 ms
    #: at 1 kHz: a recording's batches, not a live link's)
    offline16_s: float = 10.0
    batch16: int = 100

    @classmethod
    def quick(cls) -> Sizes:
        return cls(
            latency_s=0.6,
            throughput_ticks=2_000,
            filter_steps=2_000,
            offline_s=2.0,
            offline16_s=0.5,
            record_ticks=2_000,
            memory_s=0.6,
            repeats=1,
        )


# -- sessions ------------------------------------------------------------------------


#: the sessions' front end, pinned: the paper's (the reference mode, docs/contract.md
#: §1.7), the one issue 9's goals and docs/performance.md's figures are of, whatever
#: the default is
PAPER = Filter(method="paper")


def session3() -> Session:
    """The subject's knee + ankle: 3 units (the simulator's squat session)."""
    return Session(
        site=SITE,
        subject=SUBJECT,
        task="squat",
        filter=PAPER,
        units={u: Unit(segment=u) for u in UNITS3},  # type: ignore[arg-type]
        joints={
            "knee_right": Joint(kind="knee", proximal="thigh_right", distal="shank_right"),
            "ankle_right": Joint(kind="ankle", proximal="shank_right", distal="foot_right"),
        },
    )


def session16() -> Session:
    """16 units: five legs' thigh/shank/foot (knee + ankle each) and one upper arm."""
    units: dict[str, Unit] = {}
    joints: dict[str, Joint] = {}
    for i in range(5):
        side = "right" if i % 2 == 0 else "left"
        th, sh, ft = f"thigh_{i}", f"shank_{i}", f"foot_{i}"
        units[th] = Unit(segment=f"thigh_{side}")  # type: ignore[arg-type]
        units[sh] = Unit(segment=f"shank_{side}")  # type: ignore[arg-type]
        units[ft] = Unit(segment=f"foot_{side}")  # type: ignore[arg-type]
        joints[f"knee_{i}"] = Joint(kind="knee", proximal=th, distal=sh)
        joints[f"ankle_{i}"] = Joint(kind="ankle", proximal=sh, distal=ft)
    units["upper_arm_0"] = Unit(segment="upper_arm_right")
    joints["shoulder_abduction_0"] = Joint(
        kind="shoulder_abduction", proximal="trunk", distal="upper_arm_0"
    )
    return Session(
        site=SITE, subject=SUBJECT, task="bench", units=units, joints=joints, filter=PAPER
    )


def fused_per_tick(s: Session) -> int:
    """Fused angles per tick of every unit (one per joint, on its distal sample)."""
    return len(s.joints)


def write_dataflow(
    tmp: Path, s: Session, *, publish: Sequence[str], rate_hz: float = 1000.0
) -> Path:
    """A one-operator dataflow: the estimation of ``s``, each IMU key's rate
    (the adapter's rate check) ``rate_hz``, what the bench's source sends."""
    tmp.mkdir(parents=True, exist_ok=True)
    (tmp / "session.toml").write_text(session_mod.dumps(s))
    flow = tmp / "flow.toml"
    pub = ", ".join(f'"{p}"' for p in publish)
    flow.write_text(
        f"""site = "{SITE}"
subject = "{SUBJECT}"
session = "session.toml"
external = ["jf/{SITE}/{SUBJECT}/imu/*", "jf/{SITE}/{SUBJECT}/skeleton/*"]

[machines.server.bus]
mode = "peer"

# the adapter's rate check is told the rate the bench's source sends at
[[machines.server.operators]]
name = "estimation"
kind = "estimation"
params = {{ publish = [{pub}], persist = false, rate_hz = {rate_hz!r} }}
"""
    )
    return flow


# -- child processes -------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    result: Path | None = None
    stderr: Path | None = None

    def rss_kib(self) -> tuple[int, int]:
        return rss_of(self.proc.pid)


@dataclass
class Cluster:
    """Child processes of one measurement; all are ended (by pid) at exit."""

    tmp: Path
    children: list[Child] = field(default_factory=list)

    def start(
        self,
        name: str,
        argv: Sequence[str],
        *,
        wait: str = "ready",
        timeout: float = 20.0,
    ) -> Child:
        result = self.tmp / f"{name}.json"
        err = self.tmp / f"{name}.err"
        self.tmp.mkdir(parents=True, exist_ok=True)
        with open(err, "wb") as errf:
            proc = subprocess.Popen(
                [sys.executable, *argv],
                cwd=REPO,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=errf,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        child = Child(name, proc, result, err)
        self.children.append(child)
        if wait == "ready":
            assert proc.stdout is not None
            ok = _wait_line(proc.stdout, b"ready", timeout)
        else:  # ``jointflow up`` says so on stderr once its operators run
            ok = _wait_file(err, b"jointflow up: server:", timeout, proc)
        if not ok:
            raise RuntimeError(f"{name} did not start: {self.log(child)}")
        return child

    def peers(self, name: str, role: str, *args: str, timeout: float = 20.0) -> Child:
        result = self.tmp / f"{name}.json"
        return self.start(
            name,
            ["-m", "apps.bench.peers", role, "--result", str(result), *args],
            timeout=timeout,
        )

    def log(self, child: Child) -> str:
        text = ""
        if child.stderr is not None and child.stderr.exists():
            text = child.stderr.read_text()[-2000:]
        return text

    def wait_result(self, child: Child, timeout: float) -> dict[str, Any]:
        try:
            child.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            child.proc.kill()
            child.proc.wait()
            raise RuntimeError(f"{child.name} did not finish in {timeout:.0f} s") from None
        assert child.result is not None
        if not child.result.exists():
            raise RuntimeError(f"{child.name} wrote no result: {self.log(child)}")
        data: dict[str, Any] = json.loads(child.result.read_text())
        return data

    def stop(self, child: Child, timeout: float = 5.0) -> None:
        proc = child.proc
        if proc.poll() is None:
            with contextlib.suppress(OSError):
                if proc.stdin is not None:
                    proc.stdin.close()
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def close(self) -> None:
        for child in reversed(self.children):
            self.stop(child)
            for stream in (child.proc.stdout, child.proc.stderr, child.proc.stdin):
                if stream is not None:
                    with contextlib.suppress(OSError):
                        stream.close()


@contextlib.contextmanager
def cluster(tmp: Path) -> Iterator[Cluster]:
    c = Cluster(tmp)
    try:
        yield c
    finally:
        c.close()


def _wait_line(stream: IO[bytes], needle: bytes, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    fd = stream.fileno()
    buf = b""
    while time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not r:
            break
        chunk = os.read(fd, 4096)
        if not chunk:
            return False
        buf += chunk
        if needle in buf:
            return True
    return False


def _wait_file(path: Path, needle: bytes, timeout: float, proc: subprocess.Popen[bytes]) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if needle in path.read_bytes():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.02)
    return False


def rss_of(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM) of a process in KiB, from /proc (0 when it is gone)."""
    rss = hwm = 0
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
            elif line.startswith("VmHWM:"):
                hwm = int(line.split()[1])
    except (FileNotFoundError, ProcessLookupError):
        pass
    return rss, hwm


def wait_operator(ep: str, *, mode: str, name: str = "estimation", timeout: float = 20.0) -> bool:
    """Wait for an operator's first diagnostics: it is published from the
    operator's loop, so its startup queries are done and it is stepping."""
    import threading

    import zenoh

    from pipeline import keys
    from pipeline.bus import BusOptions, build_config

    seen = threading.Event()
    session = zenoh.open(build_config(BusOptions(mode=mode, connect=(ep,))))  # type: ignore[arg-type]
    try:
        sub = session.declare_subscriber(keys.diag(SITE, SUBJECT, name), lambda s: seen.set())
        ok = seen.wait(timeout)
        sub.undeclare()  # type: ignore[no-untyped-call]
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return ok


def up_argv(flow: Path, *bus: str) -> list[str]:
    return ["-m", "pipeline.cli", "up", str(flow), "--machine", "server", *bus]


# -- 1. latency ---------------------------------------------------------------------------


def percentile(values: Sequence[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    k = min(len(s) - 1, max(0, round(q / 100.0 * (len(s) - 1))))
    return float(s[k])


def latency_run(tmp: Path, kind: str, seconds: float) -> dict[str, Any]:
    """One latency run through a router: ``kind`` is ``relay`` or ``estimation``."""
    s = session3()
    port = free_port()
    ep = endpoint(port)
    ticks = int(seconds * 1000)
    n_out = ticks * (len(UNITS3) if kind == "relay" else fused_per_tick(s))
    key = f"jf/{SITE}/{SUBJECT}/angle/*/" + ("relay" if kind == "relay" else "fused")
    deadline = seconds + 20
    with cluster(tmp) as c:
        c.peers("router", "router", "--mode", "router", "--listen", ep, "--seconds", str(deadline))
        sink = c.peers(
            f"sink-{kind}",
            "sink",
            "--mode", "client", "--connect", ep, "--keyexpr", key, "--latency",
            "--expect", str(n_out), "--seconds", str(deadline),
        )  # fmt: skip
        if kind == "relay":
            c.peers(
                "relay", "relay", "--mode", "client", "--connect", ep, "--seconds", str(deadline)
            )
        else:
            flow = write_dataflow(tmp, s, publish=["fused", "calib"])
            c.start("estimation", up_argv(flow, "--mode", "client", "--connect", ep), wait="stderr")
            if not wait_operator(ep, mode="client"):
                raise RuntimeError("the estimation operator did not start stepping")
        source = c.peers(
            f"source-{kind}",
            "source",
            "--mode", "client", "--connect", ep, "--paced", "--rate-hz", "1000",
            "--seconds", str(seconds), "--units", ",".join(UNITS3),
        )  # fmt: skip
        src = c.wait_result(source, seconds + 15)
        out = c.wait_result(sink, deadline + 5)
    lat = out.pop("latency_ns")
    skip = len(lat) // 10  # warm-up
    kept = [v / 1e3 for v in lat[skip:]]
    return {
        "received": out["n"],
        "expected": n_out,
        "p50_us": percentile(kept, 50),
        "p99_us": percentile(kept, 99),
        "max_us": max(kept) if kept else math.nan,
        "late_ticks": src.get("late_ticks", 0),
    }


def bench_latency(tmp: Path, sz: Sizes, log: Callable[[str], None]) -> dict[str, Any]:
    relay = latency_run(tmp / "lat-relay", "relay", sz.latency_s)
    log(f"  bare relay  p50 {relay['p50_us']:.0f} µs  p99 {relay['p99_us']:.0f} µs")
    est = latency_run(tmp / "lat-est", "estimation", sz.latency_s)
    log(f"  estimation  p50 {est['p50_us']:.0f} µs  p99 {est['p99_us']:.0f} µs")
    return {
        "relay": relay,
        "estimation": est,
        "latency_p50_ratio": est["p50_us"] / relay["p50_us"],
        "latency_p99_ratio": est["p99_us"] / relay["p99_us"],
    }


# -- 2. throughput ----------------------------------------------------------------------------


def _imu_keyexpr(batch: int) -> str:
    k = f"jf/{SITE}/{SUBJECT}/imu/*"
    return keys.batch(k) if batch > 1 else k


def raw_receive(tmp: Path, ticks: int, batch: int = 1) -> dict[str, Any]:
    """One Python subscriber receiving the same messages (a batch counts as
    its samples; it is received, not decoded: the limit)."""
    port = free_port()
    ep = endpoint(port)
    n = ticks * len(UNITS3)
    n_msgs = len(UNITS3) * -(-ticks // batch)
    with cluster(tmp) as c:
        sink = c.peers(
            "raw-sink", "sink",
            "--listen", ep, "--keyexpr", _imu_keyexpr(batch),
            "--expect", str(n_msgs), "--seconds", "60",
        )  # fmt: skip
        source = c.peers(
            "raw-source", "source",
            "--connect", ep, "--count", str(ticks), "--units", ",".join(UNITS3),
            "--batch", str(batch), "--rate-hz", str(FLOOD_HZ),
        )  # fmt: skip
        src = c.wait_result(source, 60)
        out = c.wait_result(sink, 60)
    span = (out["last_ns"] - src["first_ns"]) / 1e9 if out["last_ns"] else math.inf
    received = out["n"] * n // n_msgs
    return {
        "batch": batch,
        "received": received,
        "expected": n,
        "samples_s": received / span,
        "publish_samples_s": src["rate"],
    }


def estimation_throughput(
    tmp: Path, ticks: int, *, publish: Sequence[str], batch: int = 1
) -> dict[str, Any]:
    s = session3()
    port = free_port()
    ep = endpoint(port)
    n_in = ticks * len(UNITS3)
    n_out = ticks * fused_per_tick(s)
    flow = write_dataflow(tmp, s, publish=publish, rate_hz=FLOOD_HZ)
    with cluster(tmp) as c:
        est = c.start("estimation", up_argv(flow, "--listen", ep), wait="stderr")
        if not wait_operator(ep, mode="peer"):
            raise RuntimeError("the estimation operator did not start stepping")
        fused = f"jf/{SITE}/{SUBJECT}/angle/*/fused"
        sink = c.peers(
            "est-sink", "sink",
            "--connect", ep, "--keyexpr", keys.batch(fused) if batch > 1 else fused,
            *(["--samples"] if batch > 1 else []),
            "--expect", str(n_out), "--seconds", "60",
            "--diag", f"jf/{SITE}/{SUBJECT}/diag/*", "--diag-wait", "1.2",
        )  # fmt: skip
        source = c.peers(
            "est-source", "source",
            "--connect", ep, "--count", str(ticks), "--units", ",".join(UNITS3),
            "--batch", str(batch), "--rate-hz", str(FLOOD_HZ),
        )  # fmt: skip
        src = c.wait_result(source, 60)
        out = c.wait_result(sink, 70)
        rss = est.rss_kib()
    span = (out["last_ns"] - src["first_ns"]) / 1e9 if out["last_ns"] else math.inf
    diag = out["diag"].get(f"jf/{SITE}/{SUBJECT}/diag/estimation", {})
    return {
        "batch": batch,
        "input_samples": n_in,
        "fused_expected": n_out,
        "fused_received": out["n"],
        "lost": n_out - out["n"],
        "samples_s": n_in / span,
        "publish_samples_s": src["rate"],
        "operator_received": diag.get("received"),
        "operator_bad": diag.get("bad"),
        "queue_high_water": diag.get("queue_high_water"),
        "operator_dropped": diag.get("dropped"),
        "rss_kib": rss[0],
    }


def _best_pair(
    tmp: Path, sz: Sizes, batch: int, log: Callable[[str], None]
) -> tuple[dict[str, Any], dict[str, Any]]:
    raws, ests = [], []
    ticks = flood_ticks(sz, batch)
    for i in range(sz.repeats):
        raws.append(raw_receive(tmp / f"raw{batch}-{i}", ticks, batch))
        ests.append(
            estimation_throughput(tmp / f"est{batch}-{i}", ticks, publish=["fused"], batch=batch)
        )
    raw = max(raws, key=lambda r: float(r["samples_s"]))
    est = max(ests, key=lambda r: float(r["samples_s"]) if r["lost"] == 0 else 0.0)
    log(
        f"  batch {batch}: raw receive {raw['samples_s']:,.0f}/s (publisher "
        f"{raw['publish_samples_s']:,.0f}/s)   estimation {est['samples_s']:,.0f}/s, "
        f"lost {est['lost']}"
    )
    return raw, est


def flood_ticks(sz: Sizes, batch: int) -> int:
    """Ticks of every unit in one flood: long enough to measure (batches: 4
    times the samples), no more than FLOOD_MESSAGES messages in all."""
    ticks = sz.throughput_ticks * (4 if batch > 1 else 1)
    return min(ticks, FLOOD_MESSAGES // len(UNITS3) * max(batch, 1))


def bench_throughput(tmp: Path, sz: Sizes, log: Callable[[str], None]) -> dict[str, Any]:
    """The headline with the drivers' batches of ``sz.batch`` samples (4 ms at
    1 kHz), and the same with one message per sample."""
    raw, est = _best_pair(tmp, sz, sz.batch, log)
    raw1, est1 = _best_pair(tmp, sz, 1, log)
    full = estimation_throughput(
        tmp / "est-full", flood_ticks(sz, sz.batch), publish=PUBLISH_ALL, batch=sz.batch
    )
    log(f"  estimation publishing everything: {full['samples_s']:,.0f}/s, lost {full['lost']}")
    return {
        "raw": raw,
        "estimation": est,
        "raw_per_sample": raw1,
        "estimation_per_sample": est1,
        "throughput_per_sample_samples_s": est1["samples_s"] if est1["lost"] == 0 else 0.0,
        "per_sample_throughput_samples_s": est1["samples_s"] if est1["lost"] == 0 else 0.0,
        "throughput_per_sample_ratio": (est1["samples_s"] if est1["lost"] == 0 else 0.0)
        / raw1["samples_s"],
        "estimation_all_outputs": full,
        "throughput_samples_s": est["samples_s"] if est["lost"] == 0 else 0.0,
        "throughput_ratio": (est["samples_s"] if est["lost"] == 0 else 0.0) / raw["samples_s"],
        "throughput_lost": est["lost"],
    }


PUBLISH_ALL = ("gyro", "accel", "fused", "diag", "calib")


# -- 3. the filter step ------------------------------------------------------------------------


class ClosedForm:
    """A pure-Python 3-state predict + update (docs/contract.md §1), P as six floats."""

    __slots__ = ("b", "e", "p00", "p01", "p02", "p11", "p12", "p22", "qb", "qe", "qt", "th")

    def __init__(self, p0: Sequence[float], q: Sequence[float]) -> None:
        self.th = self.b = self.e = 0.0
        self.p00, self.p11, self.p22 = p0
        self.p01 = self.p02 = self.p12 = 0.0
        self.qt, self.qb, self.qe = q

    def step(self, T: float, w: float, z: float, r: float) -> None:
        p01, p11, p12 = self.p01, self.p11, self.p12
        self.th += (w - self.b) * T
        p00 = self.p00 + T * (T * p11 - 2.0 * p01 + self.qt)
        p01 = p01 - T * p11
        p02 = self.p02 - T * p12
        p11 = p11 + self.qb * T
        p22 = self.p22 + self.qe * T
        # H = [1, 0, -1]: v = P Hᵀ
        v0 = p00 - p02
        v1 = p01 - p12
        v2 = p02 - p22
        S = v0 - v2 + r
        y = z - self.th + self.e
        k0, k1, k2 = v0 / S, v1 / S, v2 / S
        self.th += k0 * y
        self.b += k1 * y
        self.e += k2 * y
        self.p00 = p00 - k0 * v0
        self.p01 = p01 - k0 * v1
        self.p02 = p02 - k0 * v2
        self.p11 = p11 - k1 * v1
        self.p12 = p12 - k1 * v2
        self.p22 = p22 - k2 * v2


class ClosedFormAccel:
    """Eq. 3 (the session's form), Eq. 5 and Eq. 4 of one unit in pure
    Python, from the unit's axes: the distal unit's share of the step the
    filter's bench measures on both sides (``bench_filter``)."""

    __slots__ = ("a", "alpha", "atan2", "beta", "g", "lam", "n", "r")

    def __init__(self, s: Session, unit: str) -> None:
        from operators.joints import unit_axes

        ax, f = unit_axes(s)[unit], s.filter
        self.a, self.n = ax.v_along, ax.v_normal
        self.alpha, self.atan2 = ax.alpha, f.accel_form == "atan2"
        self.g, self.r, self.lam, self.beta = f.gravity_m_s2, f.r_accel, f.lambda_, f.beta

    def __call__(self, f: Sequence[float]) -> tuple[float, float]:
        a, n, g = self.a, self.n, self.g
        fx, fy, fz = f[0], f[1], f[2]
        f_along = a[0] * fx + a[1] * fy + a[2] * fz
        f_normal = n[0] * fx + n[1] * fy + n[2] * fz
        if self.atan2:
            phi = math.atan2(f_normal, f_along)
        else:
            ac = math.acos(min(max(f_along / g, -1.0), 1.0))
            ac = -ac if f_normal < 0.0 else ac
            phi = self.alpha * ac + (1.0 - self.alpha) * math.asin(
                min(max(f_normal / g, -1.0), 1.0)
            )
        ri = (g - math.sqrt(fx * fx + fy * fy + fz * fz)) / g  # Eq. 5
        r = self.r + self.lam * (math.exp(min(self.beta * abs(ri), 60.0)) - 1.0) / math.exp(
            self.beta
        )
        return phi, r


def _filter_inputs(n: int) -> list[tuple[int, float, float, float, Any]]:
    """``n`` joint-samples of the knee: (t_ns, ω, θ_a, r, distal acc) from the
    synthetic squat, with the same Eq. 3-5 pieces the estimation uses."""
    from operators.accel_angle import segment_angles

    s = session3()
    seg = segment_angles(s)
    out = []
    step = 1_000_000
    for k in range(n):
        acc_t, gyr_t = peers.synthetic("thigh_right", k, 1000.0)
        acc_s, gyr_s = peers.synthetic("shank_right", k, 1000.0)
        phi_t, r_t = seg["thigh_right"](acc_t)
        phi_s, r_s = seg["shank_right"](acc_s)
        # jitter the interval a little (real T_s is irregular)
        t_ns = 1_000_000_000 + k * step + (k * 7919 % 200) * 1000
        out.append((t_ns, gyr_t[1] - gyr_s[1], phi_t - phi_s, r_t + r_s, (phi_t, r_t, acc_s)))
    return out


def bench_filter(sz: Sizes, log: Callable[[str], None]) -> dict[str, Any]:
    import numpy as np
    from filterpy.kalman import KalmanFilter

    from operators.accel_angle import segment_angles
    from operators.kalman import CALIBRATING, JointFilter

    s = session3()
    f = s.filter
    q = (f.q_theta, f.q_b, f.q_e)
    p0 = (f.p0_theta_rest, f.p0_b, f.p0_e)
    n = sz.filter_steps
    data = _filter_inputs(n + 1)

    def make_jf() -> JointFilter:
        jf = JointFilter(
            q_theta=f.q_theta,
            q_b=f.q_b,
            q_e=f.q_e,
            q_b_inertial=f.q_b_inertial,
            gate_nis=f.gate_nis,
            history_ns=int(f.history_ms * 1e6),
        )
        jf.set_mode(CALIBRATING)
        t0, w0 = data[0][0], data[0][1]
        jf.initialise(t0, theta=0.0, p_theta=p0[0], b=0.0, p_b=p0[1], e=0.0, p_e=p0[2], w=w0)
        return jf

    # lockstep: jointflow's filter, the closed form and filterpy, same inputs
    n_check = min(n, 2000)
    jf = make_jf()
    cf = ClosedForm(p0, q)
    kf = KalmanFilter(dim_x=3, dim_z=1)
    kf.x = np.zeros((3, 1))
    kf.P = np.diag(p0)
    kf.H = np.array([[1.0, 0.0, -1.0]])
    max_dx = max_dp = max_dkf = 0.0
    prev_t, prev_w = data[0][0], data[0][1]
    for t_ns, w, z, r, _ in data[1 : n_check + 1]:
        T = (t_ns - prev_t) * 1e-9
        jf.step(t_ns, w, z, r)
        cf.step(T, prev_w, z, r)
        kf.F = np.array([[1.0, -T, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        kf.Q = np.diag(q) * T
        kf.B = np.array([[T], [0.0], [0.0]])
        kf.predict(u=np.array([[prev_w]]))
        kf.update(np.array([[z]]), R=np.array([[r]]))
        prev_t, prev_w = t_ns, w
        x_cf = (cf.th, cf.b, cf.e)
        P_cf = np.array(
            [[cf.p00, cf.p01, cf.p02], [cf.p01, cf.p11, cf.p12], [cf.p02, cf.p12, cf.p22]]
        )
        max_dx = max(max_dx, max(abs(a - b) for a, b in zip(jf.x, x_cf, strict=True)))
        max_dp = max(max_dp, float(np.max(np.abs(jf.P - P_cf))))
        max_dkf = max(
            max_dkf,
            float(np.max(np.abs(kf.x[:, 0] - np.array(x_cf)))),
            float(np.max(np.abs(kf.P - P_cf))),
        )
    seg = segment_angles(s)["shank_right"]
    acf = ClosedFormAccel(s, "shank_right")
    max_da = 0.0
    for *_, (_, _, acc) in data[1 : n_check + 1]:
        max_da = max(max_da, *(abs(a - b) for a, b in zip(seg(acc), acf(acc), strict=True)))
    tol = 1e-9
    verified = max_dx < tol and max_dp < tol and max_dkf < tol and max_da < tol
    rest = data[1 : n + 1]

    def run_jointflow() -> float:
        jf = make_jf()
        step = jf.step
        seg_ = seg
        t0 = time.perf_counter()
        for t_ns, w, _, _, (phi_p, r_p, acc) in rest:
            phi, r = seg_(acc)  # Eq. 3, Eq. 5, Eq. 4 of the distal unit
            step(t_ns, w, phi_p - phi, r_p + r)  # Eq. 6, the correction, the history
        return (time.perf_counter() - t0) / n

    def run_closed() -> float:
        """The same work as ``run_jointflow``: the distal unit's Eq. 3-5, then
        the predict + update."""
        cf = ClosedForm(p0, q)
        step, accel = cf.step, acf
        prev = data[0][0]
        t0 = time.perf_counter()
        for t_ns, w, _, _, (phi_p, r_p, acc) in rest:
            phi, r = accel(acc)
            step((t_ns - prev) * 1e-9, w, phi_p - phi, r_p + r)
            prev = t_ns
        return (time.perf_counter() - t0) / n

    def run_closed_filter_only() -> float:
        """The predict + update alone, Eq. 3-5 given (the fifth round's limit)."""
        cf = ClosedForm(p0, q)
        step = cf.step
        prev = data[0][0]
        t0 = time.perf_counter()
        for t_ns, w, z, r, _ in rest:
            step((t_ns - prev) * 1e-9, w, z, r)
            prev = t_ns
        return (time.perf_counter() - t0) / n

    m = min(n, 5000)

    def run_filterpy() -> float:
        kf = KalmanFilter(dim_x=3, dim_z=1)
        kf.x = np.zeros((3, 1))
        kf.P = np.diag(p0)
        kf.H = np.array([[1.0, 0.0, -1.0]])
        qd = np.diag(q)
        prev = data[0][0]
        t0 = time.perf_counter()
        for t_ns, w, z, r, _ in rest[:m]:
            T = (t_ns - prev) * 1e-9
            prev = t_ns
            kf.F = np.array([[1.0, -T, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
            kf.Q = qd * T
            kf.B = np.array([[T], [0.0], [0.0]])
            kf.predict(u=np.array([[w]]))
            kf.update(np.array([[z]]), R=np.array([[r]]))
        return (time.perf_counter() - t0) / m

    reps = max(3, sz.repeats + 1)
    # interleaved, best of each: load from other processes hits both alike
    runs = [(run_jointflow(), run_closed(), run_closed_filter_only()) for _ in range(reps)]
    t_jf = min(p[0] for p in runs)
    t_cf = min(p[1] for p in runs)
    t_cf_only = min(p[2] for p in runs)
    t_fp = min(run_filterpy() for _ in range(max(1, sz.repeats)))
    # the whole estimation core per joint-sample (the supervisor, modes, the
    # proximal unit's hold and the swap check's ring on top of the filter step),
    # nothing built (``publish=()``) and with the outputs built, interleaved
    # with the closed form again: the ratio of the whole operator's arithmetic
    ticks = min(n, 30_000)
    t_core = t_bare = t_cf2 = math.inf
    for _ in range(reps):
        t_bare = min(t_bare, estimation_core_step(ticks, publish=()))
        t_cf2 = min(t_cf2, run_closed())
        t_core = min(t_core, estimation_core_step(ticks))
    log(
        f"  [filter] method {s.filter.method!r}: jointflow {t_jf * 1e6:.2f} µs   closed form "
        f"{t_cf * 1e6:.2f} µs (Eq. 3-5 + 6; {t_cf_only * 1e6:.2f} µs Eq. 6 alone)   filterpy "
        f"{t_fp * 1e6:.1f} µs   (lockstep max |Δ| {max(max_dx, max_dp, max_dkf, max_da):.1e})"
    )
    log(
        f"  whole estimation core per joint-sample {t_bare * 1e6:.2f} µs "
        f"({t_bare / t_cf2:.2f}× the closed form {t_cf2 * 1e6:.2f} µs; outputs built "
        f"{t_core * 1e6:.2f} µs)"
    )
    return {
        "filter_method": s.filter.method,
        "jointflow_step_us": t_jf * 1e6,
        "closed_form_step_us": t_cf * 1e6,
        "closed_form_filter_only_step_us": t_cf_only * 1e6,
        "filter_step_ratio_closed_form_filter_only": t_jf / t_cf_only,
        "filterpy_step_us": t_fp * 1e6,
        "estimation_core_per_joint_sample_us": t_core * 1e6,
        "estimation_core_nothing_built_us": t_bare * 1e6,
        "estimation_core_closed_form_us": t_cf2 * 1e6,
        "estimation_core_ratio_closed_form": t_bare / t_cf2,
        "lockstep_steps": n_check,
        "lockstep_max_abs_diff": max(max_dx, max_dp, max_dkf, max_da),
        "lockstep_verified": verified,
        "filter_step_ratio_closed_form": t_jf / t_cf,
        "filter_speedup_vs_filterpy": t_fp / t_jf,
    }


def estimation_core_step(ticks: int, *, publish: Sequence[str] | None = None) -> float:
    """Seconds per joint-sample of the whole estimation core (``step`` of every
    IMU sample; by default every output built but not published, ``publish=()``
    nothing built), for the table."""
    from operators.estimation import EstimationCore
    from pipeline.messages import ImuSample, decoder

    s = session3()
    with tempfile.TemporaryDirectory(prefix="jointflow-bench-") as state:
        if publish is None:
            core = EstimationCore("estimation", s, store_dir=state, persist=False)
        else:
            core = EstimationCore(
                "estimation", s, store_dir=state, persist=False, publish=tuple(publish)
            )
        dec = decoder(ImuSample).decode
        items = peers.samples(UNITS3, ticks, rate_hz=1000.0, t0_ns=1_700_000_000_000_000_000)
        msgs = [(f"jf/{SITE}/{SUBJECT}/imu/{u}", dec(b)) for u, b in items]
        step = core.step
        t0 = time.perf_counter()
        for key, m in msgs:
            for _ in step(key, m, 0):
                pass
        dt = time.perf_counter() - t0
    return dt / (ticks * fused_per_tick(s))


# -- 4. offline -------------------------------------------------------------------------------


def write_recording(
    path: Path, seconds: float, batch: int = 1, units: Sequence[str] = UNITS3
) -> int:
    """An MCAP recording of ``units`` at 1 kHz, as the recorder writes one
    (``batch`` > 1: the drivers' ImuBatch of that many samples); returns the
    number of samples."""
    from pipeline.mcap_io import McapSink

    ticks = int(seconds * 1000)
    t0 = 1_700_000_000_000_000_000
    items = peers.samples(units, ticks, rate_hz=1000.0, t0_ns=t0, batch=batch)
    per_tick = len(units) if batch <= 1 else len(units) / batch
    with McapSink(path) as sink:
        for i, (u, payload) in enumerate(items):
            key = f"jf/{SITE}/{SUBJECT}/imu/{u}"
            # received 0.3 ms after the (last) sample of the message
            log_ns = t0 + int(i // per_tick) * 1_000_000 + 300_000 + i % len(units)
            sink.write(keys.batch(key) if batch > 1 else key, payload, log_ns)
    return ticks * len(units)


def _offline(
    tmp: Path, sz: Sizes, batch: int, session: Session | None = None, seconds: float = 0.0
) -> dict[str, Any]:
    from apps.process import bare_pass, floor_pass, process_file

    s = session or session3()
    tmp.mkdir(parents=True, exist_ok=True)
    rec = tmp / f"input-{len(s.units)}-{batch}.mcap"
    n = write_recording(rec, seconds or sz.offline_s, batch, list(s.units))
    cfg = tmp / f"session-{len(s.units)}.toml"
    cfg.write_text(session_mod.dumps(s))
    best = None
    bare = floor = math.inf
    for i in range(sz.repeats):
        out = tmp / f"out{batch}-{i}.mcap"
        st = process_file(rec, cfg, out)
        if best is None or st.seconds < best.seconds:
            best = st
        bare = min(bare, bare_pass(rec, tmp / f"bare{batch}-{i}.mcap", out))
        floor = min(floor, floor_pass(rec, tmp / f"floor{batch}-{i}.mcap", out))
    assert best is not None
    return {
        "batch": batch,
        "input_samples": n,
        "input_messages": best.input_messages,
        "output_messages": best.output_messages,
        "process_seconds": best.seconds,
        "bare_seconds": bare,
        "process_samples_s": n / best.seconds,
        "bare_samples_s": n / bare,
        "process_ratio": bare / best.seconds,
        "process_realtime_factor": best.realtime_factor,
        # process less its estimation: read, decode, encode, write (floor_pass)
        "floor_seconds": floor,
        "floor_realtime_factor": best.recording_s / floor,
        "bad": dict(best.bad),
    }


def bench_offline(tmp: Path, sz: Sizes, log: Callable[[str], None]) -> dict[str, Any]:
    """``process`` over a recording of the drivers' batches (the headline), and
    over one message per sample."""
    res = _offline(tmp, sz, sz.batch)
    one = _offline(tmp, sz, 1)
    many = _offline(tmp, sz, sz.batch16, session16(), sz.offline16_s)
    for r, what in ((res, ""), (one, ""), (many, "16 units: ")):
        log(
            f"  {what}batch {r['batch']}: process {r['process_samples_s']:,.0f} samples/s "
            f"({r['process_realtime_factor']:.1f}× real time)   bare read+write "
            f"{r['bare_samples_s']:,.0f}/s   ({r['input_messages']} messages in, "
            f"{r['output_messages']} out)   without the estimation "
            f"{r['floor_realtime_factor']:.1f}× real time"
        )
    return {
        **res,
        "per_sample": one,
        "units_16": many,
        "process_realtime_factor_16x1k": many["process_realtime_factor"],
    }


# -- 5. recording -----------------------------------------------------------------------------


def direct_write(path: Path, ticks: int) -> float:
    """Seconds for the mcap library to write the same messages directly."""
    from mcap.writer import CompressionType, Writer

    from pipeline.mcap_io import CHUNK_SIZE

    items = peers.samples(UNITS3, ticks, rate_hz=1000.0, t0_ns=1_700_000_000_000_000_000)
    t0 = time.perf_counter()
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start(profile="", library="bench direct")
        sid = w.register_schema("ImuSample", "jsonschema", b"{}")
        chans = {u: w.register_channel(f"jf/{SITE}/{SUBJECT}/imu/{u}", "json", sid) for u in UNITS3}
        for i, (u, payload) in enumerate(items):
            w.add_message(chans[u], 1_700_000_000_000_000_000 + i, payload, i, sequence=i)
        w.finish()  # type: ignore[no-untyped-call]
    return time.perf_counter() - t0


def recording_run(tmp: Path, ticks: int) -> dict[str, Any]:
    port = free_port()
    ep = endpoint(port)
    n = ticks * len(UNITS3)
    with cluster(tmp) as c:
        rec = c.peers(
            "recorder", "recorder",
            "--listen", ep, "--keyexpr", f"jf/{SITE}/{SUBJECT}/imu/*",
            "--out", str(tmp / "rec.mcap"), "--expect", str(n), "--seconds", "60",
        )  # fmt: skip
        source = c.peers(
            "rec-source", "source",
            "--connect", ep, "--count", str(ticks), "--units", ",".join(UNITS3),
            "--rate-hz", str(FLOOD_HZ),
        )  # fmt: skip
        src = c.wait_result(source, 60)
        out = c.wait_result(rec, 70)
    span = (out["end_ns"] - src["first_ns"]) / 1e9
    return {
        "messages": n,
        "written": out["written"],
        "lost": n - out["written"] + out["missed"],
        "samples_s": out["written"] / span,
        "publish_samples_s": src["rate"],
        "queue_high_water": out["high_water"],
    }


def bench_recording(tmp: Path, sz: Sizes, log: Callable[[str], None]) -> dict[str, Any]:
    tmp.mkdir(parents=True, exist_ok=True)
    direct = min(direct_write(tmp / f"direct{i}.mcap", sz.record_ticks) for i in range(2))
    direct_rate = sz.record_ticks * len(UNITS3) / direct
    runs = [recording_run(tmp / f"rec{i}", sz.record_ticks) for i in range(sz.repeats)]
    best = max(runs, key=lambda r: float(r["samples_s"]) if r["lost"] == 0 else 0.0)
    log(
        f"  recorder {best['samples_s']:,.0f} msgs/s, lost {best['lost']}"
        f"   mcap direct {direct_rate:,.0f}/s"
    )
    return {
        "recorder": best,
        "direct_samples_s": direct_rate,
        "record_ratio": best["samples_s"] / direct_rate,
        "record_lost": max(r["lost"] for r in runs),
    }


# -- 6. memory --------------------------------------------------------------------------------


def bench_memory(tmp: Path, sz: Sizes, log: Callable[[str], None]) -> dict[str, Any]:
    s = session16()
    units = list(s.units)
    port = free_port()
    ep = endpoint(port)
    ticks = int(sz.memory_s * 1000)
    n_fused = ticks * fused_per_tick(s)
    batch = sz.batch
    fused = f"jf/{SITE}/{SUBJECT}/angle/*/fused"
    # the sink times each message: with batches, one per joint per batch
    n_msgs = n_fused if batch <= 1 else -(-ticks // batch) * fused_per_tick(s)
    deadline = sz.memory_s + 20
    flow = write_dataflow(tmp, s, publish=["fused", "calib"])
    with cluster(tmp) as c:
        router = c.peers("router", "router", "--mode", "router", "--listen", ep,
                         "--seconds", str(deadline))  # fmt: skip
        sink = c.peers(
            "sink", "sink", "--mode", "client", "--connect", ep, "--latency",
            "--keyexpr", keys.batch(fused) if batch > 1 else fused,
            "--expect", str(n_msgs), "--seconds", str(deadline),
        )  # fmt: skip
        rec = c.peers(
            "recorder", "recorder", "--mode", "client", "--connect", ep,
            "--keyexpr", f"jf/{SITE}/{SUBJECT}/**", "--out", str(tmp / "rec16.mcap"),
            "--expect", str(10**9), "--seconds", str(deadline),
        )  # fmt: skip
        est = c.start(
            "estimation", up_argv(flow, "--mode", "client", "--connect", ep), wait="stderr"
        )
        if not wait_operator(ep, mode="client"):
            raise RuntimeError("the estimation operator did not start stepping")
        source = c.peers(
            "source", "source", "--mode", "client", "--connect", ep, "--paced", "--rate-hz", "1000",
            "--seconds", str(sz.memory_s), "--units", ",".join(units), "--linger", "0.0",
            "--batch", str(batch),
        )  # fmt: skip
        procs = {"source": source, "router": router, "estimation": est, "recorder": rec,
                 "sink": sink}  # fmt: skip
        peak: dict[str, tuple[int, int]] = {k: (0, 0) for k in procs}
        t_end = time.monotonic() + sz.memory_s + 1.0
        while time.monotonic() < t_end and source.proc.poll() is None:
            for k, ch in procs.items():
                rss, hwm = ch.rss_kib()
                if rss:
                    peak[k] = (max(peak[k][0], rss), max(peak[k][1], hwm))
            time.sleep(0.1)
        src = c.wait_result(source, deadline)
        out = c.wait_result(sink, deadline + 5)
        assert rec.proc.stdin is not None
        rec.proc.stdin.close()  # the recorder drains, closes its file, reports
        recout = c.wait_result(rec, deadline + 5)
    lat = out.pop("latency_ns")
    kept = [v / 1e3 for v in lat[len(lat) // 10 :]]
    res: dict[str, Any] = {
        "units": len(units),
        "rate_hz_per_unit": 1000,
        "rss_mib": {k: round(v[0] / 1024, 1) for k, v in peak.items()},
        "hwm_mib": {k: round(v[1] / 1024, 1) for k, v in peak.items()},
        "batch": batch,
        "fused_expected": n_fused,
        "fused_messages_expected": n_msgs,
        "fused_messages_received": out["n"],
        "fused_p50_us": percentile(kept, 50),
        "fused_p99_us": percentile(kept, 99),
        "recorded": recout["written"],
        "recorder_missed": recout["missed"],
        "source_late_ticks": src.get("late_ticks", 0),
    }
    log(
        "  RSS MiB: "
        + ", ".join(f"{k} {v}" for k, v in res["rss_mib"].items())
        + f"   fused messages {out['n']}/{n_msgs} (batch {batch}), "
        f"p50 {res['fused_p50_us']:.0f} µs"
    )
    return res


# -- the run ------------------------------------------------------------------------------------


def run(sz: Sizes, log: Callable[[str], None], only: Sequence[str] = ()) -> dict[str, Any]:
    # the sessions' [filter] method (PAPER): the one measured
    method = session3().filter.method
    report: dict[str, Any] = {
        "filter_method": method,
        "sizes": msgspec.to_builtins(sz.__dict__),
        "cpus": os.cpu_count(),
        "loadavg_before": os.getloadavg(),
    }
    log(f"[filter] method = {method!r} (the sessions'), load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory(prefix="jointflow-bench-") as d:
        tmp = Path(d)
        steps: list[tuple[str, Callable[[], dict[str, Any]]]] = [
            ("filter", lambda: bench_filter(sz, log)),
            ("latency", lambda: bench_latency(tmp / "latency", sz, log)),
            ("throughput", lambda: bench_throughput(tmp / "throughput", sz, log)),
            ("offline", lambda: bench_offline(tmp / "offline", sz, log)),
            ("recording", lambda: bench_recording(tmp / "recording", sz, log)),
            ("memory", lambda: bench_memory(tmp / "memory", sz, log)),
        ]
        for name, step in steps:
            if only and name not in only:
                continue
            log(f"{name}:")
            t0 = time.monotonic()
            (tmp / name).mkdir(parents=True, exist_ok=True)
            for sub in ("lat-relay", "lat-est"):
                (tmp / name / sub).mkdir(exist_ok=True)
            for i in range(max(sz.repeats, 1)):
                for sub in (f"raw{i}", f"est{i}", f"rec{i}"):
                    (tmp / name / sub).mkdir(exist_ok=True)
            (tmp / name / "est-full").mkdir(exist_ok=True)
            try:
                report[name] = step()
            except Exception as e:  # one broken measurement does not stop the others
                log(f"  FAILED: {type(e).__name__}: {e}")
                report[name] = {"error": f"{type(e).__name__}: {e}"}
            report[name]["seconds"] = round(time.monotonic() - t0, 1)
    summary: dict[str, Any] = {}
    for section in ("latency", "throughput", "filter", "offline", "recording"):
        for key in GOALS:
            if section in report and key in report[section]:
                summary[key] = report[section][key]
    report.update(summary)
    report["loadavg_after"] = os.getloadavg()
    report["goals"] = {
        k: {"value": summary[k], "goal": f"{op} {v}", "met": _met(summary[k], op, v)}
        for k, (op, v) in GOALS.items()
        if k in summary
    }
    return report


def _met(value: float, op: str, goal: float) -> bool:
    if isinstance(value, float) and math.isnan(value):
        return False
    return value <= goal if op == "<=" else value >= goal


def table(report: dict[str, Any]) -> str:
    rows = [("figure", "value", "goal", "met")]
    for k, g in report.get("goals", {}).items():
        v = g["value"]
        rows.append((k, f"{v:,.3f}" if isinstance(v, float) else str(v), g["goal"],
                     "yes" if g["met"] else "NO"))  # fmt: skip
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    return "\n".join("  ".join(c.ljust(widths[i]) for i, c in enumerate(r)) for r in rows)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", default=None, help="write the figures here")
    parser.add_argument(
        "--quick", action="store_true", help="tiny sizes (a smoke test, not a measurement)"
    )
    parser.add_argument(
        "--only",
        action="append",
        default=[],
        choices=["filter", "latency", "throughput", "offline", "recording", "memory"],
        help="run only this measurement (repeatable)",
    )
    parser.add_argument(
        "--batch",
        type=int,
        default=Sizes.batch,
        metavar="N",
        help=f"samples per IMU message of the batched runs (a driver's batch_ms at 1 kHz; "
        f"default {Sizes.batch})",
    )


def main(args: argparse.Namespace) -> int:
    sz = Sizes.quick() if args.quick else Sizes()
    sz.batch = getattr(args, "batch", sz.batch)
    if sz.batch < 2:
        raise ValueError(
            f"--batch must be >= 2 (the per-sample runs are beside it), got {sz.batch}"
        )
    t0 = time.monotonic()

    def log(line: str) -> None:
        print(line, flush=True)

    report = run(sz, log, args.only)
    report["seconds"] = round(time.monotonic() - t0, 1)
    print()
    print(table(report))
    print(
        f"\n(one run, {report['seconds']} s, {os.cpu_count()} CPUs, [filter] method "
        f"{report['filter_method']!r}, load average {report['loadavg_before'][0]:.1f} before, "
        f"{report['loadavg_after'][0]:.1f} after)"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, default=str) + "\n")
    return 0
