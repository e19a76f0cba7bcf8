"""``jointflow bench view-overhead``: what a live viewer costs the estimation.

Rounds of ``--seconds`` S in pairs: the estimation alone on a node
listening on 127.0.0.1, then with ``jointflow view --connect`` in its own
process and a view relay (operators/viewrelay.py) beside the estimation,
fed a paced simulated squat; the fused angles' latency (receive − ``t_ns``)
is compared, p50, mean and p95 (docs/viewing.md, "What the viewer costs
the estimation"). ``--put-cost`` measures instead what one ``put`` costs
the publishing thread, by who else is subscribed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np
import zenoh

from drivers.sim import simulate
from operators.estimation import EstimationCore
from operators.viewer import ViewerCore, ViewerParams, stream_factory
from operators.viewrelay import ViewRelayCore, ViewRelayParams
from pipeline import cpus, keys
from pipeline.adapter import Node
from pipeline.bus import BusOptions, build_config
from pipeline.messages import JointAngle, decoder, encode
from pipeline.up import free_loopback_port


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--seconds",
        type=float,
        default=8.0,
        metavar="S",
        help="length of a round (default: 8)",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=3,
        metavar="N",
        help="N counted pairs of rounds without/with the viewer (default: 3)",
    )
    parser.add_argument(
        "--max-other-cpu",
        type=float,
        default=0.1,
        metavar="F",
        help="a pair of rounds in which other processes took more than this share of the "
        "machine's CPU is not counted, and run again (default: 0.1)",
    )
    parser.add_argument(
        "--direct",
        action="store_true",
        help="no relay: the viewer subscribes to the full-rate keys (jointflow view --direct)",
    )
    parser.add_argument(
        "--in-process",
        action="store_true",
        help="the viewer on the estimation's node (worst case)",
    )
    parser.add_argument(
        "--viewer-cpus",
        default="last",
        metavar="CPUS",
        help="the viewer's --cpus (default: last)",
    )
    parser.add_argument(
        "--estimation-cpus",
        default="all-but-last",
        metavar="CPUS",
        help="the estimation's CPUs in every round, as --cpus (default: all-but-last)",
    )
    parser.add_argument(
        "--put-cost",
        action="store_true",
        help="measure instead what one put costs the publishing thread, by who else subscribes",
    )
    parser.add_argument("--json", metavar="FILE", help="also write the figures as JSON")


def main(args: argparse.Namespace) -> int:
    if args.put_cost:
        result = measure_put_cost()
        print(json.dumps(result, indent=2))
    else:
        result = measure_overhead(
            round_s=args.seconds,
            rounds=args.rounds,
            in_process=args.in_process,
            direct=args.direct,
            max_other_cpu=args.max_other_cpu,
            viewer_cpus=args.viewer_cpus,
            estimation_cpus=args.estimation_cpus,
            progress=lambda line: print(line, file=sys.stderr, flush=True),
        )
        print(json.dumps(result, indent=2))
        for i, pair in enumerate(result["pairs"]):
            print(_pair_line(i, pair))
        ratios = []
        for q in ("p50", "mean", "p95"):
            r = result[f"{q}_ratio"]
            ratios.append(f"{q} x{r:.3f} ({'within' if r <= 1.1 else 'OVER'} 10 %)")
        print(
            f"latency with viewer / without ({result['viewer']}, {result['counted_pairs']} "
            f"counted pairs of {args.seconds:g} s rounds): {', '.join(ratios)}"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


def measure_overhead(
    *,
    task: str = "squat",
    seed: int = 1,
    round_s: float = 6.0,
    rounds: int = 3,
    in_process: bool = False,
    direct: bool = False,
    warmup_s: float = 2.5,
    quiet_wait_s: float = 120.0,
    max_other_cpu: float = 0.1,
    max_pairs: int | None = None,
    viewer_cpus: str = "last",
    estimation_cpus: str = "all-but-last",
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """The estimation's latency without and with a live viewer, measured.

    A node runs the estimation core on the adapter, listening on 127.0.0.1
    only; a paced source publishes a simulated session's IMU samples and
    camera frames in real time with ``t_ns`` = the wall clock at publication;
    a probe takes latency = receive time − ``t_ns`` of every ``angle/*/fused``
    (after ``warmup_s``, which holds the camera initialisation's re-run).
    Rounds alternate without and with the viewer, a fresh node each round.

    The viewer is ``jointflow view --connect tcp/127.0.0.1:PORT --save X.rrd`` in
    its own process (how it is used on a live demo) and, in the rounds with
    it, a view relay (operators/viewrelay.py) on the estimation's session, as
    the live demo has: the viewer finds it and takes its frames, and whatever
    the relay costs counts against the viewer. With ``direct`` there is no
    relay and the viewer subscribes to the full-rate keys (``--direct``); with
    ``in_process`` it is a second core on the same node (direct, sharing the
    interpreter).

    CPU placement (pipeline/cpus.py), the same in every round: this process
    (the estimation's node and the source) on ``estimation_cpus``, the
    viewer's process on ``viewer_cpus`` (its ``--cpus``); ``"all"`` for both
    measures it unplaced.

    A shared machine: before each pair of rounds (without, with) the machine
    is given up to ``quiet_wait_s`` to be idle, every round records the share
    of the machine's CPU that went to other processes, and a pair in which
    that share exceeded ``max_other_cpu`` in either round is reported but not
    counted, and run again, up to ``max_pairs`` pairs in all (default
    3 x ``rounds``). If no pair was quiet, all pairs are counted (and
    ``counted_pairs`` says 0).

    Returns per round n/p50/p95 (µs) and the CPU shares, per pair the ratios
    and whether it counted, p50/p95/mean per condition over the counted
    rounds and their ratios, and the viewer's figures (messages, frames,
    superseded by newest-wins, buffer high water).
    """
    sim = simulate(task, seed, round_s + warmup_s + 1.0)  # type: ignore[arg-type]
    s = msgspec.structs.replace(
        sim.session,
        supervisor=msgspec.structs.replace(sim.session.supervisor, camera_operator=""),
    )
    events = sim.events()
    tmp = tempfile.mkdtemp(prefix="jf-viewer-overhead-")
    dec = decoder(JointAngle)
    use_relay = not direct and not in_process

    def one_round(r: int, with_viewer: bool) -> tuple[list[float], dict[str, Any]]:
        port = free_loopback_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        session = zenoh.open(build_config(BusOptions(listen=(endpoint,))))
        # The node's view relay only in the rounds with a viewer: whatever it
        # costs, idle or relaying, is counted against the viewer.
        node = Node(session)
        node.add(EstimationCore("estimation", s, persist=False), site=s.site, subject=s.subject)
        if use_relay and with_viewer:
            relay = ViewRelayCore("view-relay", s.site, s.subject, ViewRelayParams())
            node.add(relay, site=s.site, subject=s.subject)
        viewer: ViewerCore | None = None
        child: subprocess.Popen[str] | None = None
        if with_viewer and in_process:
            viewer = ViewerCore(
                "viewer",
                ViewerParams(site=s.site, subject=s.subject),
                stream_factory(save=f"{tmp}/round{r}.rrd", connect=None, spawn=False),
            )
            node.add(viewer, site=s.site, subject=s.subject)
        lat: list[float] = []
        warm = [time.time_ns() + int(warmup_s * 1e9)]

        def probe(sample: zenoh.Sample) -> None:
            now = time.time_ns()
            t_ns = dec.decode(sample.payload.to_bytes()).t_ns
            if t_ns >= warm[0]:
                lat.append((now - t_ns) / 1e3)

        sub = session.declare_subscriber(f"{keys.prefix(s.site, s.subject)}/angle/*/fused", probe)
        node.start()
        if with_viewer and not in_process:
            child = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "pipeline.cli",
                    "view",
                    "--connect",
                    endpoint,
                    "--save",
                    f"{tmp}/round{r}.rrd",
                    "--site",
                    s.site,
                    "--subject",
                    s.subject,
                    "--duration",
                    str(round_s + warmup_s + 30),
                    "--cpus",
                    viewer_cpus,
                    *(["--direct"] if direct else []),
                ],
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
            )
            alive = keys.alive(s.site, s.subject, "viewer")
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                if list(session.liveliness().get(alive, timeout=0.5)):
                    break
                time.sleep(0.1)
            else:
                child.kill()
                said = child.communicate(timeout=10)[0].strip()
                node.stop()
                session.close()  # type: ignore[no-untyped-call]
                raise RuntimeError(f"the viewer process did not come up: {said[-2000:]!r}")
        start_wall = time.time_ns()
        warm[0] = start_wall + int(warmup_s * 1e9)
        cpu0 = _cpu_ticks(child.pid if child is not None else None)
        pubs: dict[str, Any] = {}
        first = events[0][0]
        for arrival, kind, msg in events:
            due = start_wall + (arrival - first)
            delay = (due - time.time_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            now = time.time_ns()
            if kind == "imu":
                key = keys.imu(s.site, s.subject, msg.unit)  # type: ignore[union-attr]
                out: msgspec.Struct = msgspec.structs.replace(msg, t_ns=now)
            else:
                key = keys.skeleton(s.site, s.subject, sim.camera_name)
                out = msgspec.structs.replace(msg, t_ns=now - (arrival - msg.t_ns))
            pub = pubs.get(key)
            if pub is None:
                pub = pubs[key] = session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
            pub.put(encode(out))
            if (now - start_wall) / 1e9 > round_s + warmup_s:
                break
        cpu1 = _cpu_ticks(child.pid if child is not None else None)
        time.sleep(0.2)
        sub.undeclare()  # type: ignore[no-untyped-call]
        for pub in pubs.values():
            pub.undeclare()
        figures = ""
        if viewer is not None:
            viewer.close()
            figures = json_notes(viewer.notes())
        if child is not None:
            child.send_signal(2)  # SIGINT: the viewer flushes and prints its figures
            out_text, _ = child.communicate(timeout=20)
            figures = out_text.strip().splitlines()[-1] if out_text.strip() else ""
        node.stop()
        session.close()  # type: ignore[no-untyped-call]
        total, busy, own, other = (b - a for a, b in zip(cpu0, cpu1, strict=True))
        a = np.asarray(lat) if lat else np.zeros(1)
        return lat, {
            "with": with_viewer,
            "n": len(lat),
            "p50_us": round(float(np.percentile(a, 50)), 1),
            "p95_us": round(float(np.percentile(a, 95)), 1),
            # shares of the whole machine's CPU (all cores) during the round
            "estimation_cpu": round(own / max(1, total), 3),
            "viewer_cpu": round(other / max(1, total), 3),
            "other_cpu": round(max(0, busy - own - other) / max(1, total), 3),
            **({"viewer": figures} if figures else {}),
        }

    pairs: list[dict[str, Any]] = []
    lats: list[tuple[list[float], list[float]]] = []
    limit = max_pairs if max_pairs is not None else 3 * rounds
    own_cpus = os.sched_getaffinity(0)
    placed = cpus.place(estimation_cpus)
    try:
        while sum(p["counted"] for p in pairs) < rounds and len(pairs) < limit:
            wait_for_quiet(quiet_wait_s)
            lat0, without = one_round(2 * len(pairs), False)
            lat1, with_ = one_round(2 * len(pairs) + 1, True)
            quiet = max(without["other_cpu"], with_["other_cpu"]) <= max_other_cpu
            pairs.append(
                {
                    "without": without,
                    "with": with_,
                    "p50_ratio": round(with_["p50_us"] / max(1e-9, without["p50_us"]), 3),
                    "p95_ratio": round(with_["p95_us"] / max(1e-9, without["p95_us"]), 3),
                    "counted": quiet,
                }
            )
            lats.append((lat0, lat1))
            if progress is not None:
                progress(_pair_line(len(pairs) - 1, pairs[-1]))
    finally:
        cpus.pin(own_cpus)
    counted = [i for i, p in enumerate(pairs) if p["counted"]] or list(range(len(pairs)))

    def stats(x: list[float]) -> dict[str, float]:
        a = np.asarray(x) if x else np.zeros(1)
        return {
            "n": float(len(x)),
            "p50_us": float(np.percentile(a, 50)),
            "p95_us": float(np.percentile(a, 95)),
            "mean_us": float(a.mean()),
        }

    without_all = stats([v for i in counted for v in lats[i][0]])
    with_all = stats([v for i in counted for v in lats[i][1]])
    return {
        "viewer": "in process (direct)"
        if in_process
        else f"own process ({'direct' if direct else 'view relay'}, --cpus {viewer_cpus}; "
        f"estimation {placed})",
        "round_s": round_s,
        "max_other_cpu": max_other_cpu,
        "pairs": pairs,
        "counted_pairs": sum(p["counted"] for p in pairs),
        "without": without_all,
        "with": with_all,
        "p50_ratio": with_all["p50_us"] / without_all["p50_us"],
        "mean_ratio": with_all["mean_us"] / without_all["mean_us"],
        "p95_ratio": with_all["p95_us"] / without_all["p95_us"],
    }


def measure_put_cost(*, n: int = 3000, rate_hz: float = 470.0, keys_n: int = 8) -> dict[str, Any]:
    """What one ``put`` costs the publishing thread, by who else is subscribed.

    A session listening on 127.0.0.1 puts one JointAngle payload on each of
    ``keys_n`` keys ``n`` times at ``rate_hz`` (the estimation's pattern: a
    burst of puts per IMU sample), with a little Python work between puts,
    and times each ``put`` (wall clock and this thread's CPU). Conditions:
    nobody else; a second session (connected over TCP loopback, a zenoh ring
    channel: no Python per sample) subscribed to the keys, to other keys, or
    to the keys with zenoh's egress ``downsampling`` at 30 Hz on the
    publisher; and local ring-channel subscribers (what a view relay adds).
    """
    names = [f"jf/m/p/angle/j{i}/fused" for i in range(keys_n)]
    angles = "jf/m/p/angle/*/*"
    payload = encode(JointAngle(1, "j0", "fused", 0.1, var_rad2=1e-3))
    rule = {"key_expr": angles, "freq": 30.0}
    ds = [{"flows": ["egress"], "messages": ["put"], "rules": [rule]}]
    conditions: list[tuple[str, dict[str, Any], str | None, bool]] = [
        ("alone", {}, None, False),
        ("remote subscriber of the keys", {}, angles, False),
        ("remote subscriber of other keys", {}, "jf/m/p/other/*", False),
        (
            "remote subscriber, egress downsampling 30 Hz",
            {"downsampling": ds},
            angles,
            False,
        ),
        ("local ring subscribers (a view relay)", {}, None, True),
    ]
    out: dict[str, Any] = {}
    for label, overrides, remote, local in conditions:
        endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        pub_s = zenoh.open(build_config(BusOptions(listen=(endpoint,), overrides=overrides)))
        sub_s = zenoh.open(build_config(BusOptions(connect=(endpoint,)))) if remote else None
        subs: list[Any] = []
        if sub_s is not None and remote is not None:
            subs.append(sub_s.declare_subscriber(remote, zenoh.handlers.RingChannel(1)))
            deadline = time.monotonic() + 5
            while not list(pub_s.info.peers_zid()) and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.5)  # the subscription reaches the publisher
        if local:
            subs += [pub_s.declare_subscriber(k, zenoh.handlers.RingChannel(64)) for k in names]
        pubs = [
            pub_s.declare_publisher(
                k,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for k in names
        ]
        wall: list[int] = []
        cpu: list[int] = []
        t0 = time.perf_counter()
        for i in range(n):
            delay = t0 + i / rate_hz - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            for p in pubs:
                sum(range(300))  # the step's own work between puts
                c, w = time.thread_time_ns(), time.perf_counter_ns()
                p.put(payload)
                wall.append(time.perf_counter_ns() - w)
                cpu.append(time.thread_time_ns() - c)
        for entity in (*pubs, *subs):
            entity.undeclare()
        for sess in (sub_s, pub_s):
            if sess is not None:
                sess.close()  # type: ignore[no-untyped-call]
        w_us, c_us = np.asarray(wall) / 1e3, np.asarray(cpu) / 1e3
        out[label] = {
            "cpu_us_mean": round(float(c_us.mean()), 2),
            "wall_us_p50": round(float(np.percentile(w_us, 50)), 2),
            "wall_us_p90": round(float(np.percentile(w_us, 90)), 2),
            "wall_us_p99": round(float(np.percentile(w_us, 99)), 2),
        }
    return out


def _pair_line(i: int, pair: dict[str, Any]) -> str:
    wo, w = pair["without"], pair["with"]
    return (
        f"pair {i}: p50 {wo['p50_us']:.0f} -> {w['p50_us']:.0f} us "
        f"(x{pair['p50_ratio']:.3f}), p95 {wo['p95_us']:.0f} -> {w['p95_us']:.0f} us "
        f"(x{pair['p95_ratio']:.3f}); other processes "
        f"{100 * wo['other_cpu']:.0f} %/{100 * w['other_cpu']:.0f} % CPU"
        + ("" if pair["counted"] else " (not counted: the machine was busy)")
    )


def _cpu_ticks(child: int | None) -> tuple[int, int, int, int]:
    """(all, busy) clock ticks of the machine, this process's and ``child``'s."""
    with open("/proc/stat") as f:
        fields = [int(x) for x in f.readline().split()[1:9]]
    total = sum(fields)
    busy = total - fields[3] - fields[4]  # not idle, not iowait
    tck = os.sysconf("SC_CLK_TCK")
    times = os.times()
    own = round((times.user + times.system) * tck)
    other = 0
    if child is not None:
        try:
            with open(f"/proc/{child}/stat") as f:
                rest = f.read().rsplit(")", 1)[1].split()
            other = int(rest[11]) + int(rest[12])
        except (OSError, IndexError, ValueError):
            other = 0
    return total, busy, own, other


def wait_for_quiet(max_s: float, *, idle: float = 0.9, window_s: float = 2.0) -> bool:
    """Wait up to ``max_s`` for a ``window_s`` in which the machine is at least
    ``idle`` idle; False if it never was."""
    deadline = time.monotonic() + max_s
    while True:
        t0, b0, _, _ = _cpu_ticks(None)
        time.sleep(window_s)
        t1, b1, _, _ = _cpu_ticks(None)
        if 1 - (b1 - b0) / max(1, t1 - t0) >= idle:
            return True
        if time.monotonic() >= deadline:
            return False


def json_notes(notes: dict[str, str]) -> str:
    return ", ".join(f"{k}={v}" for k, v in notes.items())
