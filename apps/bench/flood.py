"""``jointflow bench flood [--rate 20000] [--seconds 15] [--unit foot_right]``:
one publisher floods one unit's key of a running demo (issue 21, item 2).

What runs, all on 127.0.0.1:

* ``jointflow demo --listen tcp/127.0.0.1:PORT`` (3 simulated units through
  real ptys and IMU drivers, the camera present throughout, the estimation, the
  recorder), in a process of its own, stopped with SIGTERM at the end;
* this process, a peer of the demo: it watches the fused angles
  (``angle/*/fused``, their age = receive time − ``t_ns``), the diagnostics
  (``diag/*``) and the demo's resident size (VmRSS) and CPU;
* a flooder, in a process of its own (so that its publishing does not delay
  what this process measures): ``--warmup`` seconds after the demo's first
  fused angles and its hinges learned (the estimation learns its keys' rates
  meanwhile) it publishes
  ``--rate`` valid-looking ImuSample a second on ``imu/{--unit}`` for
  ``--seconds`` (RELIABLE, BLOCK: every one is delivered), stamped with its
  own clock, ``seq`` from FLOOD_SEQ.

Checked: the fused angles of every joint whose units are not flooded keep a p99
age under 100 ms during the flood; ``diag/estimation`` keeps coming (no gap
over 2 s); the demo's RSS stays under twice its pre-flood value; every joint
has a fused angle of a sample after the flood within 1 s of its end; and what
was shed is what the diagnostics say: on the flooded key, each of the
estimation and the recorder passed + shed every message (the flood's and the
unit's driver's, from its ``published``), its ``over rate`` drops are the sum
of what it shed on every key, and the recording holds what the recorder
passed. Figures are printed; the exit status is 1 when a check fails.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from pipeline import keys
from pipeline.bus import BusOptions, open_session
from pipeline.mcap_io import iter_messages
from pipeline.messages import JointAngle, OperatorDiag, decode

SITE, SUBJECT = "sim", "s01"  # the demo's
FLOOD_SEQ = 1_000_000_000
AGE_P99_MS = 100.0
DIAG_GAP_S = 2.0
RECOVERY_S = 1.0
START_S = 120.0  # at most this long for the demo's first fused angles


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rate", type=float, default=20_000.0, help="messages/s (default 20000)")
    parser.add_argument("--seconds", type=float, default=15.0, help="flood length (default 15)")
    parser.add_argument(
        "--unit", default="foot_right", help="the flooded unit (default foot_right)"
    )
    parser.add_argument(
        "--warmup",
        type=float,
        default=6.0,
        help="seconds from the first fused angles to the flood (default 6)",
    )
    parser.add_argument(
        "--after", type=float, default=5.0, help="seconds of demo after it (default 5)"
    )
    parser.add_argument("--out", default=None, metavar="DIR", help="keep the demo's files here")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def rss_kib(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except FileNotFoundError:
        pass
    return 0


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except FileNotFoundError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentile(values: list[float], q: float) -> float:
    if not values:
        return math.nan
    s = sorted(values)
    return s[min(len(s) - 1, max(0, round(q / 100.0 * (len(s) - 1))))]


def flood(endpoint: str, key: str, unit: str, rate: float, seconds: float) -> None:
    """The flooder's process: ``rate`` messages a second on ``key`` for
    ``seconds``, paced in steps of 5 ms; prints what it sent as JSON."""
    session = open_session(BusOptions(mode="peer", connect=(endpoint,)))
    # RELIABLE + BLOCK: what is sent is delivered (the count to check against)
    pub = session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    time.sleep(1.0)  # the demo's subscriptions reach this session
    head = f'{{"unit":"{unit}","acc_m_s2":[0.0,0.0,9.81],"gyr_rad_s":[0.0,0.0,0.0],'.encode()
    step_s = 0.005
    per_step = rate * step_s
    sent, owed = 0, 0.0
    start_ns = time.time_ns()
    start = time.monotonic()
    while (now := time.monotonic()) < start + seconds:
        owed += per_step
        n = int(owed)
        owed -= n
        t0 = time.time_ns()
        for i in range(n):
            seq = FLOOD_SEQ + sent + i
            pub.put(head + f'"t_ns":{t0 + i * 1000},"seq":{seq}}}'.encode())
        sent += n
        delay = start + (sent / rate) - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        elif now - start > seconds:
            break
    end_ns = time.time_ns()
    print(json.dumps({"sent": sent, "start_ns": start_ns, "end_ns": end_ns}), flush=True)
    pub.undeclare()  # type: ignore[no-untyped-call]
    session.close()  # type: ignore[no-untyped-call]
    os._exit(0)  # zenoh's threads must not hold the exit


class Watch:
    """What this process sees of the demo: fused angles, diagnostics."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.fused: list[tuple[str, int, int]] = []  # (joint, t_ns, recv_ns)
        self.diag_ns: list[int] = []  # diag/estimation's arrivals
        self.last: dict[str, OperatorDiag] = {}  # per operator, its last diag
        self.stopped_seen: set[str] = set()

    def on_fused(self, sample: Any) -> None:
        recv = time.time_ns()
        a = decode(JointAngle, sample.payload.to_bytes())
        with self.lock:
            self.fused.append((a.joint, a.t_ns, recv))

    def hinges_learned(self) -> bool:
        """The estimation's last diagnostics name no hinge still being learned."""
        with self.lock:
            d = self.last.get("estimation")
        return d is not None and not any(k.startswith("hinge/") for k in d.notes)

    def on_diag(self, sample: Any) -> None:
        d = decode(OperatorDiag, sample.payload.to_bytes())
        with self.lock:
            if d.operator == "estimation":
                self.diag_ns.append(time.time_ns())
                self.stopped_seen |= {k for k in d.notes if k.startswith("stopped/")}
            self.last[d.operator] = d


def run(args: argparse.Namespace) -> dict[str, Any]:
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="jf-flood-"))
    out.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    key = keys.imu(SITE, SUBJECT, args.unit)
    # long enough for a slow start; the demo is stopped (SIGTERM) after the flood
    duration = START_S + args.warmup + args.seconds + args.after + 30
    demo_log = open(out / "demo.log", "wb")  # noqa: SIM115 - closed below
    demo = subprocess.Popen(
        [
            sys.executable, "-m", "pipeline.cli", "demo", "--listen", endpoint,
            "--duration", str(duration), "--camera-until", str(duration), "--quiet",
            "--out", str(out / "demo"),
        ],
        stdout=demo_log,
        stderr=subprocess.STDOUT,
    )  # fmt: skip
    watch = Watch()
    session = open_session(BusOptions(mode="peer", connect=(endpoint,)))
    prefix = keys.prefix(SITE, SUBJECT)
    subs = [
        session.declare_subscriber(f"{prefix}/angle/*/fused", watch.on_fused),
        session.declare_subscriber(keys.diag(SITE, SUBJECT, "*"), watch.on_diag),
    ]
    flooder: subprocess.Popen[str] | None = None
    rss: list[tuple[int, int]] = []
    cpu: list[tuple[int, float]] = []

    def sample_rss(until: float) -> None:
        while time.monotonic() < until and demo.poll() is None:
            rss.append((time.time_ns(), rss_kib(demo.pid)))
            cpu.append((time.time_ns(), cpu_s(demo.pid)))
            time.sleep(0.25)

    try:
        deadline = time.monotonic() + START_S
        while len({j for j, _, _ in watch.fused}) < 2 and time.monotonic() < deadline:
            if demo.poll() is not None:
                raise RuntimeError(f"the demo ended at start: {(out / 'demo.log').read_text()}")
            time.sleep(0.1)
        # The default front end learns each knee's and ankle's hinge from the
        # data first; meanwhile a joint's fused angle is the camera's, aged by
        # the camera's latency. The flood is measured against the steady state.
        while not watch.hinges_learned() and time.monotonic() < deadline:
            if demo.poll() is not None:
                raise RuntimeError(f"the demo ended at start: {(out / 'demo.log').read_text()}")
            time.sleep(0.1)
        # the estimation learns its keys' rates in its first seconds
        sample_rss(time.monotonic() + max(0.0, args.warmup - 1.0))  # the flooder takes 1 s
        pre_rss = max((r for _, r in rss[-8:]), default=0)
        flooder = subprocess.Popen(
            [
                sys.executable, "-c",
                "from apps.bench.flood import flood; import sys; "
                "flood(sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4]), "
                "float(sys.argv[5]))",
                endpoint, key, args.unit, str(args.rate), str(args.seconds),
            ],
            stdout=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        while flooder.poll() is None:
            sample_rss(time.monotonic() + 0.25)
            if demo.poll() is not None:
                time.sleep(0.25)
        assert flooder.stdout is not None
        sent = json.loads(flooder.stdout.read().strip().splitlines()[-1])
        sample_rss(time.monotonic() + args.after)
        demo.send_signal(signal.SIGTERM)  # stops as at the end of its duration
        sample_rss(time.monotonic() + 30)
    finally:
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        if flooder is not None and flooder.poll() is None:
            flooder.kill()
        if demo.poll() is None:
            demo.kill()
        demo.wait(10)
        demo_log.close()
        closer = threading.Thread(target=session.close, daemon=True)
        closer.start()
        closer.join(2.0)
    result = measure(args, out, key, watch, rss, pre_rss, sent, demo.returncode)
    result["demo_cpu"] = {
        what: _cpu_share(cpu, a, b)
        for what, (a, b) in {
            "before": (sent["start_ns"] - 4_000_000_000, sent["start_ns"]),
            "during": (sent["start_ns"], sent["end_ns"]),
        }.items()
    }
    return result


def _cpu_share(cpu: list[tuple[int, float]], a: int, b: int) -> float:
    """The demo's CPU use between a and b, in cores."""
    inside = [(t, c) for t, c in cpu if a <= t <= b]
    if len(inside) < 2:
        return math.nan
    (t0, c0), (t1, c1) = inside[0], inside[-1]
    return (c1 - c0) / ((t1 - t0) / 1e9)


def measure(
    args: argparse.Namespace,
    out: Path,
    key: str,
    watch: Watch,
    rss: list[tuple[int, int]],
    pre_rss: int,
    sent: dict[str, int],
    demo_code: int | None,
) -> dict[str, Any]:
    start, end = sent["start_ns"], sent["end_ns"]
    problems: list[str] = []
    if demo_code != 0:
        problems.append(f"the demo exited with {demo_code} (see {out / 'demo.log'})")
    flooded = [
        j
        for j, spec in _session_joints(out).items()
        if args.unit in (spec["distal"], spec.get("proximal", ""))
    ]
    by_joint: dict[str, list[tuple[int, int]]] = {}
    for joint, t_ns, recv in watch.fused:
        by_joint.setdefault(joint, []).append((t_ns, recv))
    joints: dict[str, dict[str, Any]] = {}
    for joint, rows in sorted(by_joint.items()):
        during = [(recv - t) / 1e6 for t, recv in rows if start <= recv <= end]
        before = [(recv - t) / 1e6 for t, recv in rows if start - 5_000_000_000 <= recv < start]
        after = [recv for t, recv in rows if t > end]
        back_s = (min(after) - end) / 1e9 if after else math.inf
        j = {
            "flooded": joint in flooded,
            "during": len(during),
            "before_p99_ms": percentile(before, 99),
            "age_p50_ms": percentile(during, 50),
            "age_p99_ms": percentile(during, 99),
            "age_max_ms": max(during) if during else math.nan,
            "back_after_s": back_s,
        }
        joints[joint] = j
        if not j["flooded"] and not j["age_p99_ms"] < AGE_P99_MS:
            problems.append(f"{joint}: p99 age {j['age_p99_ms']:.1f} ms during the flood")
        if not back_s <= RECOVERY_S:
            problems.append(f"{joint}: no fused angle of a sample after the flood in {back_s} s")
    diag_in = [t for t in watch.diag_ns if start - 1_000_000_000 <= t <= end + 1_000_000_000]
    gaps = [(b - a) / 1e9 for a, b in itertools.pairwise(diag_in)]
    diag_gap = max(gaps) if gaps else math.inf
    if not diag_gap < DIAG_GAP_S:
        problems.append(f"diag/estimation: a gap of {diag_gap:.1f} s during the flood")
    flood_rss = max((r for t, r in rss if t >= start), default=0)
    if not flood_rss < 2 * pre_rss:
        problems.append(f"RSS {flood_rss} KiB during the flood, {pre_rss} KiB before")
    # what was shed is what the diagnostics say: every message on the key (the
    # flood's and the unit's driver's) passed or was shed, by each operator
    # that reads it; the recording holds what the recorder passed
    real = watch.last[f"imu-{args.unit}"].published if f"imu-{args.unit}" in watch.last else -1
    on_key = sent["sent"] + real
    recorded = flood_recorded = 0
    for m in iter_messages(out / "demo" / "session.mcap", topics=lambda t: t == key):
        recorded += 1
        seq = re.search(rb'"seq":(\d+)', m.data)
        if seq is not None and int(seq.group(1)) >= FLOOD_SEQ:
            flood_recorded += 1
    counts: dict[str, dict[str, int]] = {}
    shed_elsewhere: dict[str, dict[str, str]] = {}
    for op in ("estimation", "recorder"):
        d = watch.last.get(op)
        note = d.notes.get(f"shed/{key}", "") if d is not None else ""
        found = re.match(r"passed (\d+), shed (\d+) over (\d+) Hz", note)
        passed, shed = (int(found.group(1)), int(found.group(2))) if found else (0, 0)
        limit = int(found.group(3)) if found else 0
        over = d.dropped.get("over rate", 0) if d is not None else 0
        counts[op] = {"passed": passed, "shed": shed, "over_rate": over, "limit_hz": limit}
        if passed + shed != on_key:
            problems.append(f"{op}: passed {passed} + shed {shed} != {on_key} on {key}")
        all_shed = sum(
            int(hit.group(1))
            for note, text in (d.notes.items() if d is not None else ())
            if note.startswith("shed/") and (hit := re.search(r"shed (\d+)", text))
        )
        counts[op]["shed_all_keys"] = all_shed
        shed_elsewhere[op] = {
            note.removeprefix("shed/"): text
            for note, text in (d.notes.items() if d is not None else ())
            if note.startswith("shed/") and note != f"shed/{key}"
        }
        if all_shed != over:
            problems.append(f"{op}: shed {all_shed} (all keys), 'over rate' drops {over}")
    if recorded != counts["recorder"]["passed"]:
        problems.append(f"recorded {recorded} on {key}, the recorder passed more or less")
    return {
        "rate": args.rate,
        "seconds": args.seconds,
        "unit": args.unit,
        "sent": sent["sent"],
        "sent_rate": sent["sent"] / ((end - start) / 1e9),
        "joints": joints,
        "diag_max_gap_s": diag_gap,
        "diag_during": len(diag_in),
        "rss_pre_kib": pre_rss,
        "rss_flood_max_kib": flood_rss,
        "real_on_key": real,
        "recorded_on_key": recorded,
        "flood_recorded": flood_recorded,
        "counts": counts,
        "shed_elsewhere": shed_elsewhere,
        "stopped_notes": sorted(watch.stopped_seen),
        "out": str(out),
        "problems": problems,
    }


def _session_joints(out: Path) -> dict[str, dict[str, str]]:
    import tomllib

    s = tomllib.loads((out / "demo" / "session.toml").read_text())
    joints: dict[str, dict[str, str]] = s["joints"]
    return joints


def format_result(r: dict[str, Any]) -> str:
    lines = [
        f"flood: {r['sent']} ImuSample on imu/{r['unit']} in {r['seconds']:g} s "
        f"({r['sent_rate']:,.0f}/s asked {r['rate']:,.0f}/s) into the demo's estimation",
        f"  {'joint':14s} {'flooded':>7s} {'during':>7s} {'age p50':>9s} {'p99':>9s} "
        f"{'max':>9s} {'p99 before':>11s} {'back after':>11s}",
    ]
    for joint, j in r["joints"].items():
        lines.append(
            f"  {joint:14s} {'yes' if j['flooded'] else 'no':>7s} {j['during']:7d} "
            f"{j['age_p50_ms']:7.1f}ms {j['age_p99_ms']:7.1f}ms {j['age_max_ms']:7.1f}ms "
            f"{j['before_p99_ms']:9.1f}ms {j['back_after_s']:10.3f}s"
        )
    lines += [
        f"  diag/estimation: {r['diag_during']} during the flood (±1 s), largest gap "
        f"{r['diag_max_gap_s']:.2f} s",
        f"  demo RSS: {r['rss_pre_kib'] / 1024:.0f} MiB before, "
        f"{r['rss_flood_max_kib'] / 1024:.0f} MiB at most during and after "
        f"({r['rss_flood_max_kib'] / max(1, r['rss_pre_kib']):.2f}x)",
        f"  on imu/{r['unit']}: {r['sent'] + r['real_on_key']} messages ({r['real_on_key']} of "
        f"its driver); {r['recorded_on_key']} recorded ({r['flood_recorded']} of the flood)",
        *(
            f"  {op}: held it to {c['limit_hz']} Hz: passed {c['passed']}, shed {c['shed']}; "
            f"on all keys shed "
            f"{c['shed_all_keys']}, its 'over rate' drops {c['over_rate']}"
            for op, c in r["counts"].items()
        ),
        f"  demo CPU: {r['demo_cpu']['before']:.2f} core(s) before, "
        f"{r['demo_cpu']['during']:.2f} during; load average {os.getloadavg()[0]:.1f}",
        *(f"  {op} shed on other keys: {o}" for op, o in r["shed_elsewhere"].items() if o),
        f"  stopped notes seen: {', '.join(r['stopped_notes']) or 'none'}",
        f"  files: {r['out']}",
        "  all checks pass" if not r["problems"] else "  PROBLEMS: " + "; ".join(r["problems"]),
    ]
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    result = run(args)
    print(format_result(result), flush=True)
    return 1 if result["problems"] else 0
