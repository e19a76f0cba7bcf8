"""Child processes of ``jointflow bench pipeline`` (apps/bench/perf.py).

``python -m apps.bench.peers ROLE ...``; every role is bounded in time
(``--seconds``) and stops by itself, talks only over explicit 127.0.0.1
endpoints (never zenoh's default configuration), prints ``ready`` on stdout
when it is set up, and writes its figures as JSON to ``--result``.

Roles:

- ``router`` — a zenoh router listening on ``--listen`` (the clinic server's
  router, in one process of its own);
- ``source`` — IMU samples of ``--units`` (synthetic squat-like motion at
  1 kHz, deterministic), on ``imu/{unit}``, RELIABLE + BLOCK: ``--paced`` at
  ``--rate-hz`` per unit with ``t_ns`` = the wall clock at the publish (the
  latency run), or ``--count`` samples as fast as possible with pre-encoded
  payloads (the throughput runs);
- ``relay`` — the bare relay, the limit of the latency run: subscribes to
  ``imu/*`` and republishes the same bytes on ``angle/{unit}/relay`` from the
  subscriber callback (no queue, no thread hop, no decoding);
- ``sink`` — subscribes to ``--keyexpr`` and counts (first and last receive
  time), or with ``--latency`` keeps receive time − ``t_ns`` of every message;
  with ``--diag`` it also keeps the last OperatorDiag of every operator;
- ``recorder`` — jointflow's recorder operator (operators/recorder.py) on a
  Node of its own, until ``--expect`` messages are written, then closes the
  file and reports the time.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from pipeline import keys
from pipeline.bus import BusOptions, build_config
from pipeline.messages import ImuBatch, ImuSample, OperatorDiag, TimesColumn, encode, sample_count

G = 9.80665


class _T(msgspec.Struct):
    t_ns: int


_t_decode = msgspec.json.Decoder(_T).decode


class _Ts(msgspec.Struct):
    ts_ns: TimesColumn


_ts_decode = msgspec.json.Decoder(_Ts).decode


def bus(args: argparse.Namespace) -> zenoh.Config:
    """The session of a child: peer (or router) on explicit loopback endpoints."""
    return build_config(
        BusOptions(mode=args.mode, listen=tuple(args.listen), connect=tuple(args.connect))
    )


def ready() -> None:
    print("ready", flush=True)


def write_result(path: str | None, result: dict[str, Any]) -> None:
    text = json.dumps(result)
    if path:
        Path(path).write_text(text)
    else:
        print(text, flush=True)


# -- synthetic motion --------------------------------------------------------------


def segment_of(unit: str) -> str:
    """Which segment a bench unit name sits on (``shank_right``, ``shank_3``...)."""
    for seg in ("thigh", "shank", "foot", "upper_arm"):
        if unit.startswith(seg):
            return seg
    return "thigh"


def synthetic(unit: str, k: int, rate_hz: float) -> tuple[Vec, Vec]:
    """Accelerometer and gyroscope of sample ``k`` of ``unit``: a 0.5 Hz squat
    (thigh forward, shank back, foot flat), axes along=+x, normal=+z,
    rotation=+y as in the default session, with a little deterministic noise."""
    t = k / rate_hz
    w0 = 2.0 * math.pi * 0.5
    amp, base = {"thigh": (0.6, 0.0), "shank": (-0.4, 0.0), "foot": (0.05, math.pi / 2)}.get(
        segment_of(unit), (0.5, 0.0)
    )
    s = 0.5 * (1.0 - math.cos(w0 * t))
    phi = base + amp * s
    rate = amp * 0.5 * w0 * math.sin(w0 * t)
    noise = 0.02 * math.sin(12.9898 * k + len(unit))
    acc = (G * math.cos(phi) + noise, 0.01, G * math.sin(phi) - noise)
    gyr = (0.001, rate + 0.5 * noise, -0.001)
    return acc, gyr


Vec = tuple[float, float, float]


def samples(
    units: Sequence[str], n: int, *, rate_hz: float, t0_ns: int, batch: int = 1
) -> list[tuple[str, bytes]]:
    """``n`` ticks of every unit, interleaved in time order, pre-encoded; with
    ``batch`` > 1, every ``batch`` ticks one ImuBatch per unit (a driver's
    ``batch_ms``), the units' batches in the order of their last sample."""
    out = []
    step = int(1e9 / rate_hz)
    rows: list[list[ImuSample]] = [[] for _ in units]
    for k in range(n):
        for i, u in enumerate(units):
            acc, gyr = synthetic(u, k, rate_hz)
            m = ImuSample(t_ns=t0_ns + k * step + i, seq=k, unit=u, acc_m_s2=acc, gyr_rad_s=gyr)
            if batch <= 1:
                out.append((u, encode(m)))
                continue
            rows[i].append(m)
            if len(rows[i]) == batch or k == n - 1:
                out.append((u, encode(_batch(rows[i]))))
                rows[i] = []
    return out


def _batch(s: list[ImuSample]) -> ImuBatch:
    return ImuBatch.of(
        s[0].seq, s[0].unit, [m.t_ns for m in s], [m.acc_m_s2 for m in s], [m.gyr_rad_s for m in s]
    )


# -- roles -------------------------------------------------------------------------


def run_router(args: argparse.Namespace) -> int:
    session = zenoh.open(bus(args))
    ready()
    deadline = time.monotonic() + args.seconds
    # stdin closing (the parent went) or the deadline ends the router
    done = threading.Event()

    def watch_stdin() -> None:
        sys.stdin.read()
        done.set()

    threading.Thread(target=watch_stdin, daemon=True).start()
    done.wait(max(0.0, deadline - time.monotonic()))
    session.close()  # type: ignore[no-untyped-call]
    return 0


def _publishers(
    session: zenoh.Session, site: str, subject: str, units: Sequence[str], *, batch: bool = False
) -> dict[str, zenoh.Publisher]:
    return {
        u: session.declare_publisher(
            keys.batch(keys.imu(site, subject, u)) if batch else keys.imu(site, subject, u),
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        for u in units
    }


def _wait_matching(pubs: dict[str, zenoh.Publisher], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(getattr(p.matching_status, "matching", False) for p in pubs.values()):
            return True
        time.sleep(0.01)
    return False


def run_source(args: argparse.Namespace) -> int:
    units = args.units.split(",")
    session = zenoh.open(bus(args))
    pubs = _publishers(session, args.site, args.subject, units, batch=args.batch > 1)
    matched = _wait_matching(pubs, args.wait_match)
    time.sleep(args.settle)  # the rest of the chain (outputs → sink) settles
    ready()
    result: dict[str, Any] = {"matched": matched, "units": len(units)}
    if args.paced:
        period = 1.0 / args.rate_hz
        n = int(args.seconds * args.rate_hz)
        ticks = [[synthetic(u, k, args.rate_hz) for u in units] for k in range(min(n, 2000))]
        t0 = time.monotonic()
        late = 0
        pending: list[list[ImuSample]] = [[] for _ in units]
        for k in range(n):
            due = t0 + k * period
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            elif now - due > period:
                late += 1
            row = ticks[k % len(ticks)]
            for i, u in enumerate(units):
                acc, gyr = row[i]
                m = ImuSample(t_ns=time.time_ns(), seq=k, unit=u, acc_m_s2=acc, gyr_rad_s=gyr)
                if args.batch <= 1:
                    pubs[u].put(encode(m))
                    continue
                pending[i].append(m)
                if len(pending[i]) == args.batch or k == n - 1:
                    pubs[u].put(encode(_batch(pending[i])))
                    pending[i] = []
        result.update(published=n * len(units), late_ticks=late, seconds=time.monotonic() - t0)
    else:
        items = samples(units, args.count, rate_hz=args.rate_hz, t0_ns=args.t0_ns, batch=args.batch)
        puts = [(pubs[u].put, b) for u, b in items]
        first_ns = time.time_ns()
        t0 = time.perf_counter()
        for put, payload in puts:
            put(payload)
        dt = time.perf_counter() - t0
        n = args.count * len(units)  # samples, whether one or a batch per message
        result.update(published=n, messages=len(puts), first_ns=first_ns, seconds=dt, rate=n / dt)
    time.sleep(args.linger)  # let zenoh's tx queue empty before the session goes
    for p in pubs.values():
        p.undeclare()  # type: ignore[no-untyped-call]
    session.close()  # type: ignore[no-untyped-call]
    write_result(args.result, result)
    return 0


def run_relay(args: argparse.Namespace) -> int:
    session = zenoh.open(bus(args))
    pubs: dict[str, zenoh.Publisher] = {}
    for u in args.units.split(","):
        pubs[keys.imu(args.site, args.subject, u)] = session.declare_publisher(
            keys.angle(args.site, args.subject, u, "relay"),
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
    count = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        pubs[str(sample.key_expr)].put(sample.payload)
        count[0] += 1

    sub = session.declare_subscriber(keys.imu(args.site, args.subject, "*"), on_sample)
    ready()
    _wait_stdin_or(args.seconds)
    sub.undeclare()  # type: ignore[no-untyped-call]
    for p in pubs.values():
        p.undeclare()  # type: ignore[no-untyped-call]
    session.close()  # type: ignore[no-untyped-call]
    write_result(args.result, {"relayed": count[0]})
    return 0


def _wait_stdin_or(seconds: float) -> None:
    done = threading.Event()

    def watch() -> None:
        sys.stdin.read()
        done.set()

    threading.Thread(target=watch, daemon=True).start()
    done.wait(seconds)


def run_sink(args: argparse.Namespace) -> int:
    session = zenoh.open(bus(args))
    done = threading.Event()
    expect = args.expect
    state = {"n": 0, "first_ns": 0, "last_ns": 0}
    lat: list[int] = []
    diags: dict[str, bytes] = {}
    subs = []
    if args.latency:
        lat_append = lat.append
        tns = time.time_ns

        def on_sample(sample: zenoh.Sample) -> None:
            now = tns()
            lat_append(now - _t_decode(sample.payload.to_bytes()).t_ns)
            if len(lat) == expect:
                done.set()

        callback = on_sample
    else:
        counter = [0]
        first = [0]
        tns = time.time_ns
        per = (lambda p: sample_count(_ts_decode(p.to_bytes()).ts_ns)) if args.samples else None

        def on_count(sample: zenoh.Sample) -> None:
            c = counter[0] + (1 if per is None else per(sample.payload))
            counter[0] = c
            if not first[0]:
                first[0] = tns()
            if c >= expect and not done.is_set():
                state["last_ns"] = tns()
                done.set()

        callback = on_count
    for k in args.keyexpr:
        subs.append(session.declare_subscriber(k, callback))
    if args.diag:

        def on_diag(sample: zenoh.Sample) -> None:
            diags[str(sample.key_expr)] = sample.payload.to_bytes()

        subs.append(session.declare_subscriber(args.diag, on_diag))
    ready()
    done.wait(args.seconds)
    if args.latency:
        state["n"] = len(lat)
    else:
        state["n"], state["first_ns"] = counter[0], first[0]
    if args.diag and args.diag_wait > 0:
        time.sleep(args.diag_wait)  # the operators' final diagnostics at their stop
    for s in subs:
        s.undeclare()  # type: ignore[no-untyped-call]
    session.close()  # type: ignore[no-untyped-call]
    result: dict[str, Any] = dict(state)
    if args.latency:
        result["latency_ns"] = lat
    result["diag"] = {
        k: msgspec.to_builtins(msgspec.json.decode(v, type=OperatorDiag))
        for k, v in diags.items()
        if k.count("/") == 4  # diag/{operator} itself, not diag/{operator}/filter/...
    }
    write_result(args.result, result)
    return 0


def run_recorder(args: argparse.Namespace) -> int:
    from operators.recorder import Recorder
    from pipeline.adapter import Node

    core = Recorder(
        "recorder",
        out=args.out,
        keyexprs=args.keyexpr,
        query_calibration=False,
        overwrite=True,
    )
    core.open()
    node = Node(BusOptions(mode=args.mode, listen=tuple(args.listen), connect=tuple(args.connect)))
    host = node.add(core, site=args.site, subject=args.subject)
    node.start()
    ready()
    deadline = time.monotonic() + args.seconds
    closed = threading.Event()  # the parent closes stdin: stop now

    def watch() -> None:
        sys.stdin.read()
        closed.set()

    threading.Thread(target=watch, daemon=True).start()
    while time.monotonic() < deadline and host.received < args.expect and not closed.is_set():
        time.sleep(0.0005)
    node.stop(timeout=5.0)  # drains the fifo, closes the file
    end_ns = time.time_ns()
    stats = core.stats
    result = {
        "written": sum(s.messages for s in stats.values()),
        "missed": sum(s.missed for s in stats.values()),
        "invalid": sum(s.invalid for s in stats.values()),
        "received": host.received,
        "end_ns": end_ns,
        "high_water": host.high_water,
    }
    write_result(args.result, result)
    return 0


# -- the command line ----------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m apps.bench.peers")
    p.add_argument("role", choices=["router", "source", "relay", "sink", "recorder"])
    p.add_argument("--mode", choices=["peer", "client", "router"], default="peer")
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--seconds", type=float, default=30.0, help="hard deadline of the role")
    p.add_argument("--result", default=None, help="JSON file for the figures (else stdout)")
    p.add_argument("--site", default="bench")
    p.add_argument("--subject", default="p01")
    p.add_argument("--units", default="thigh_right,shank_right,foot_right")
    p.add_argument("--paced", action="store_true")
    p.add_argument("--rate-hz", type=float, default=1000.0)
    p.add_argument("--count", type=int, default=1000, help="ticks of every unit (unpaced)")
    p.add_argument("--t0-ns", type=int, default=1_700_000_000_000_000_000)
    p.add_argument("--wait-match", type=float, default=10.0)
    p.add_argument("--settle", type=float, default=0.3)
    p.add_argument("--linger", type=float, default=0.5)
    p.add_argument("--keyexpr", action="append", default=[])
    p.add_argument("--expect", type=int, default=0)
    p.add_argument("--latency", action="store_true")
    p.add_argument("--batch", type=int, default=1, help="source: samples per ImuBatch (1: none)")
    p.add_argument("--samples", action="store_true", help="sink: count the samples of batches")
    p.add_argument("--diag", default=None, help="key expression of diagnostics to keep")
    p.add_argument("--diag-wait", type=float, default=0.0)
    p.add_argument("--out", default="bench.mcap")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    run = {
        "router": run_router,
        "source": run_source,
        "relay": run_relay,
        "sink": run_sink,
        "recorder": run_recorder,
    }[args.role]
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
