"""deploy/clinic.toml across network namespaces (issue 5 item 5, issue 8 item 1).

The test makes its own namespaces (tests/support/netns.py): the clinic (the router and
the clinic server's operators), the wearable hub, the Kinect PC, and subject
s-0412's home hub, each hub joined to the clinic by its own veth pair
(10.231.i.0/24, addresses only inside the namespaces). Every machine runs
``jointflow up clinic.toml --machine NAME`` on the shipped dataflow and zenoh
files (tests/support/zenoh_deploy.py ``install_clinic``: only certificate paths,
addresses and the simulator's pty paths changed); the inertial units are
``jointflow sim imu`` pseudo-terminals.

Proven:
- data flows end to end over TLS: fused angles of the clinic's subject
  (s-0977: wearable hub + Kinect PC -> clinic estimation) and of the home
  subject (s-0412, estimated at home) come out at the clinic;
- the home hub of subject A (s-0412) can neither publish nor read subject B's
  (s-0977) keys: a probe with A's certificate in the home namespace publishes
  on B's keys and subscribes to them while B's data flows, and nothing passes
  either way; a client without a certificate is refused from there;
- the home hub's link is cut inside its namespace for JF_NETNS_OUTAGE_S
  (default 12 s, past zenoh's 10 s lease, so the link really drops; 600 for
  issue 8's ten minutes): the hub goes on estimating and recording, and after
  the link returns the clinic's recording holds every IMU sample and angle of
  the hub's recording, none twice (by (key, seq) and (key, payload)); what the
  clinic still misses is exactly what the hub itself never received.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from operators.forwarder import Range, RecordingIndex, recording_files
from pipeline.mcap_io import ChannelStats, iter_messages, read_info, stats_from_metadata
from tests.support import netns, wait_until
from tests.support.zenoh_deploy import (
    REPO,
    SQUAT_UNITS,
    Certs,
    Proc,
    compare_recordings,
    install_clinic,
    jointflow,
    make_certs,
    shipped_config,
    sim_imus,
    write_config,
)

pytestmark = pytest.mark.netns

REASON = netns.unavailable()
OUTAGE_S = float(os.environ.get("JF_NETNS_OUTAGE_S", "12"))
AGENT = str(Path(__file__).resolve().parent / "support" / "netns_agent.py")
A = "jf/home-0412/s-0412"  # subject A, at home
B = "jf/clinic-a/s-0977"  # subject B, at the clinic
HUBS = ["wearable-hub", "kinect-pc", "home-hub"]
PORT = 7447


@pytest.fixture
def deployment(tmp_path: Path) -> Iterator[tuple[netns.Topology, Certs, Path]]:
    if REASON is not None:
        pytest.skip(REASON)
    with netns.topology(HUBS) as topo:
        sans = ["IP:127.0.0.1"] + [f"IP:{topo.clinic_address(h)}" for h in topo.hubs]
        certs = make_certs(tmp_path / "certs", router_sans=sans)
        yield topo, certs, tmp_path


def _gaps_ms(path: Path, key: str, t0: int, t1: int) -> tuple[int, float, float]:
    """(messages, largest t_ns gap, largest log-time gap) on ``key`` in [t0, t1]."""
    ts, logs = [], []
    for m in iter_messages(path, topics=lambda t: t == key):
        if t0 <= m.publish_ns <= t1:
            ts.append(m.publish_ns)
            logs.append(m.log_ns)

    def biggest(xs: list[int]) -> float:
        return max((b - a for a, b in itertools.pairwise(xs)), default=0) / 1e6

    return len(ts), biggest(ts), biggest(logs)


def _arrivals(path: Path, prefix: str, t_cut: int, t_back: int) -> tuple[int, int]:
    """When ``prefix``'s samples came live again after the link's return (the
    first IMU sample at the clinic sampled and received after it), and when
    the last message of the cut (sampled in it) was recorded: log times, ns."""
    back, done = 2**63, 0
    for m in iter_messages(path, topics=lambda t: t.startswith(prefix + "/")):
        if t_cut <= m.publish_ns <= t_back:
            done = max(done, m.log_ns)
        elif m.publish_ns > t_back and "/imu/" in m.topic:
            back = min(back, m.log_ns)
    return back, done


def test_clinic_deployment_across_namespaces_with_home_outage(
    deployment: tuple[netns.Topology, Certs, Path],
) -> None:
    topo, certs, tmp = deployment
    listen = [f"tls/{topo.clinic_address(h)}:{PORT}" for h in topo.hubs] + [f"tls/127.0.0.1:{PORT}"]
    connect = {h: f"tls/{topo.clinic_address(h)}:{PORT}" for h in topo.hubs}
    connect["clinic-server"] = f"tls/127.0.0.1:{PORT}"
    sim = tmp / "sim"
    flow = install_clinic(tmp / "etc", certs, router_listen=listen, connect=connect, sim_dir=sim)
    logs = tmp / "logs"
    logs.mkdir()
    procs: list[Proc] = sim_imus(sim, SQUAT_UNITS, logs) + sim_imus(
        sim / "home", SQUAT_UNITS, logs, seed=1
    )
    where = {"clinic-router": topo.clinic, "clinic-server": topo.clinic, **topo.hubs}

    def up(machine: str) -> Proc:
        argv = topo.exec(where[machine], jointflow("up", str(flow), "--machine", machine))
        p = Proc(argv, logs / f"{machine}.log")
        procs.append(p)
        return p

    def agent(ns: str, *args: str, log: str) -> Proc:
        p = Proc(topo.exec(ns, [sys.executable, AGENT, *args]), logs / log)
        procs.append(p)
        return p

    clinic_rec = tmp / "etc" / "recordings" / "clinic.mcap"
    home_rec = tmp / "etc" / "recordings" / "home.mcap"
    home_ns = topo.hubs["home-hub"]
    try:
        running = {m: up(m) for m in ["clinic-router", "clinic-server", *HUBS]}
        index = RecordingIndex(lambda: recording_files(clinic_rec))

        def fused(prefix: str) -> bool:
            want = Range(f"{prefix}/angle/*/fused", 0, 2**62, 10)
            return any(True for _ in index.messages(want))

        t_a = wait_until(lambda: fused(A), 60, "home (A) fused angles at the clinic", period=0.1)
        t_b = wait_until(lambda: fused(B), 30, "clinic (B) fused angles at the clinic", period=0.1)
        print(f"fused angles at the clinic: A after {t_a:.1f} s, B {t_b:.1f} s later")

        # A's certificate, from A's home: B's keys neither written nor read
        home_cfg = tmp / "etc" / "zenoh" / "home-hub.json5"
        read_b = tmp / "a-reads-b.txt"
        agent(
            home_ns,
            "sub",
            str(home_cfg),
            str(read_b),
            f"jf/*/{B.split('/')[2]}/**",
            log="a-sub.log",
        )
        agent(home_ns, "sub", str(home_cfg), str(read_b), "jf/**", log="a-sub-all.log")
        forged = [f"{B}/imu/thigh_right", f"{B}/angle/knee_right/fused", f"{B}/calib/knee_right"]
        agent(home_ns, "pub", str(home_cfg), "50", *forged, log="a-pub.log")
        nocert = shipped_config(
            "home-hub",
            certs.dir,
            {
                "connect/endpoints": [connect["home-hub"]],
                "mode": "client",
                "connect/timeout_ms": 0,
                "transport/link/tls/connect_certificate": None,
                "transport/link/tls/connect_private_key": None,
            },
        )
        probe = subprocess.run(
            topo.exec(
                home_ns,
                [sys.executable, AGENT, "open", str(write_config(tmp / "nocert.json5", nocert))],
            ),
            capture_output=True,
            timeout=30,
            cwd=REPO,
        )
        assert probe.returncode == 3, probe.stdout + probe.stderr
        time.sleep(3.0)  # on purpose: B's data flows meanwhile (100 Hz x 3 units + angles)

        # the outage: A's home link, cut inside its namespace
        topo.set_link("home-hub", up=False)
        t_cut = time.time_ns()
        time.sleep(OUTAGE_S)  # on purpose: the outage
        topo.set_link("home-hub", up=True)
        t_back = time.time_ns()
        # the hub's token returns, the catch-up asks lag_s (3 s) after the
        # gap's end (margin 2 s past the return): wait until the clinic's
        # recording holds the hub's samples from the middle of the cut
        # (as many as the hub's own recording holds there: its drivers lose
        # a little now and then, outage or not)
        mid = Range(f"{A}/imu/thigh_right", t_cut + 2 * 10**9, t_back - 2 * 10**9, 2**62)
        at_hub = RecordingIndex(lambda: recording_files(home_rec))
        hub_n: list[int] = []  # the hub's recording of the cut is complete: counted once
        seen: set[tuple[Path, int]] = set()
        at_clinic = [0]  # counted as the clinic's recording grows, each chunk once

        def caught_up() -> bool:
            if not hub_n:
                hub_n.append(sum(1 for _ in at_hub.messages(mid)))
            at_clinic[0] += index.count_new(mid, seen)
            return hub_n[0] > 0 and at_clinic[0] >= hub_n[0]

        # a page of 20 000 replies per query; 10 minutes are ~60 pages
        took = wait_until(caught_up, 120 + OUTAGE_S / 2, "catch-up at the clinic", period=1.0)
        print(f"the clinic had caught up {took:.1f} s after the link returned")
        time.sleep(3.0)  # on purpose: live data after the catch-up
        for m, p in running.items():
            assert p.alive(), f"{m} died: {p.tail()}"
        for m in HUBS:  # the hubs first: their last samples go out live
            running[m].stop()
        # on purpose: their last samples reach the clinic's recorder (in
        # another process, read once it has exited)
        time.sleep(1.0)
        assert running["clinic-server"].stop() == 0, running["clinic-server"].tail()

        # nothing of A's probe reached B's keys, and it read nothing of B
        clinic_keys = {m.topic for m in iter_messages(clinic_rec)}
        assert {k for k in clinic_keys if k.startswith(B)} >= {f"{B}/imu/thigh_right"}
        got_b = read_b.read_text().splitlines() if read_b.exists() else []
        assert [ln for ln in got_b if "s-0977" in ln] == []
        forged_at_clinic = [
            msg
            for msg in iter_messages(clinic_rec, topics=lambda t: t in forged)
            if msg.data.isdigit()
        ]
        assert forged_at_clinic == []

        # the home hub went on estimating and recording through the outage
        n, gap_t_ms, gap_log_ms = _gaps_ms(home_rec, f"{A}/angle/knee_right/fused", t_cut, t_back)
        print(
            f"outage {OUTAGE_S:.0f} s: hub's fused knee {n} angles, largest gap "
            f"{gap_t_ms:.0f} ms sensor time, {gap_log_ms:.0f} ms recorded time"
        )
        assert n > 0.9 * 100 * OUTAGE_S
        assert gap_t_ms < 500  # the hub's own driver drops ~0.2 s now and then, outage or not
        assert gap_log_ms < 500  # zenoh's default wait_before_close stalled it 5 s
        # and subject B at the clinic was not held back by A's dead link
        # (measured: held back up to ~2.3 s once, when A's link died; nothing lost)
        nb, gap_b, gap_b_log = _gaps_ms(clinic_rec, f"{B}/imu/thigh_right", t_cut, t_back)
        print(f"B at the clinic meanwhile: {nb} samples, largest gap {gap_b_log:.0f} ms received")
        assert nb > 0.9 * 100 * OUTAGE_S and gap_b < 100 and gap_b_log < 3000

        # the clinic holds every sample of the outage, none twice
        report = compare_recordings(home_rec, clinic_rec, A)
        notes: dict[str, str] = {}
        for diag in iter_messages(clinic_rec, topics=lambda t: t == f"{B}/diag/catch-up"):
            notes = json.loads(diag.data).get("notes", {})
        print(f"clinic vs hub: {json.dumps(report)}; catch-up: {notes}")
        for kind in ("imu", "angle"):
            r = report[kind]
            assert r["hub"] > 0 and r["missing"] == 0 and r["twice"] == 0 and r["hub_twice"] == 0, r
        outage = [
            ts
            for (key, _i), ts in __import__("tests.support.zenoh_deploy")
            .support.zenoh_deploy.recorded_ids(home_rec, A)
            .items()
            if "/imu/" in key and t_cut + 1_000_000_000 < ts[0] < t_back
        ]
        print(f"IMU samples the hub recorded during the cut: {len(outage)}")
        back, done = _arrivals(clinic_rec, A, t_cut, t_back)
        print(
            f"at the clinic: A live again {(back - t_back) / 1e9:.1f} s after the link returned, "
            f"the last of the cut recorded {(done - t_back) / 1e9:.1f} s after it"
        )
        assert back - t_back < 5 * 10**9  # not the kernel's next retransmission (netns.SYSCTL)
        assert int(notes.get("caught_up", "0")) >= len(outage) > 0

        def stats(path: Path) -> dict[str, ChannelStats]:
            record = stats_from_metadata(read_info(path).metadata["jointflow.statistics"])
            return {k: s for k, s in record.items() if k.startswith(f"{A}/imu/")}

        # the clinic's statistics miss exactly what the hub's do, from the
        # clinic's first sample on (it may have joined after the hub's first losses)
        clinic_stats, hub_stats = stats(clinic_rec), stats(home_rec)
        assert clinic_stats.keys() == hub_stats.keys()
        for key, c in clinic_stats.items():
            hub_lost = [r for r in hub_stats[key].missing if r[0] > (c.seq_first or 0)]
            assert (key, c.missing) == (key, hub_lost)
    finally:
        topo.set_link("home-hub", up=True)
        for p in reversed(procs):
            p.stop()
