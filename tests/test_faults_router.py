"""The zenoh router is killed (-9) mid-session and restarted (issue 8, item 1).

Three ``jointflow up`` processes of one dataflow, all on 127.0.0.1: the clinic
router (bus mode ``router``), a hub with its own sensors (a simulated IMU at
200 Hz, the estimation and a local recorder, in one process on one session,
connected to the router in peer mode), and the clinic recorder (a client of
the router, docs/deviations.md 1). Proven from the two recordings:

* the clients resume by themselves within 1 s of the router being back (the
  first sample the clinic records after the router's port accepts again);
* the estimation never stops at the hub: the fused angle goes on through the
  outage, no gap longer than 50 ms beyond its samples' own, and the hub records every sample;
* the clinic recorder reports exactly which samples it missed: its missing
  ``seq`` ranges are the hub's samples absent from the clinic's file, no more,
  no less.
"""

from __future__ import annotations

import itertools
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest
import zenoh

from pipeline import keys
from pipeline.bus import BusOptions, build_config
from pipeline.mcap_io import iter_messages, read_info, stats_from_metadata
from pipeline.messages import ImuSample, JointAngle
from tests.support import REPO, free_port, wait_for
from tests.support.faults import JOINT, session_toml

SITE, SUBJECT = "lab", "p01"
RATE_HZ = 200
OUTAGE_S = 2.0
IMU_KEY = keys.imu(SITE, SUBJECT, "u1")
FUSED_KEY = keys.angle(SITE, SUBJECT, JOINT, "fused")


def write_flow(tmp: Path, port: int) -> Path:
    (tmp / "session.toml").write_text(session_toml(SITE, SUBJECT))
    endpoint = f"tcp/127.0.0.1:{port}"
    path = tmp / "flow.toml"
    path.write_text(f"""
site = "{SITE}"
subject = "{SUBJECT}"
session = "session.toml"
external = ["jf/{SITE}/{SUBJECT}/skeleton/*"]  # no camera at this hub

[machines.router.bus]
mode = "router"
listen = ["{endpoint}"]

[machines.hub]
state_dir = "hub-state"
[machines.hub.bus]
mode = "peer"
connect = ["{endpoint}"]

[[machines.hub.operators]]
name = "imu-u1"
kind = "tests.support.faults:swing"
params = {{ unit = "u1", rate_hz = {RATE_HZ} }}

[[machines.hub.operators]]
name = "estimation"
kind = "estimation"
params = {{ persist = false }}

[[machines.hub.operators]]
name = "hub-recorder"
kind = "recorder"
params = {{ out = "hub.mcap", query_calibration = false }}

[machines.clinic.bus]
mode = "client"  # docs/deviations.md 1: a router forwards to clients, not between peers
connect = ["{endpoint}"]

[[machines.clinic.operators]]
name = "clinic-recorder"
kind = "recorder"
params = {{ out = "clinic.mcap", query_calibration = false }}
""")
    return path


class Procs:
    def __init__(self, flow: Path) -> None:
        self.flow = flow
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.logs: list[object] = []

    def up(self, machine: str, tag: str = "") -> subprocess.Popen[bytes]:
        log = open(self.flow.parent / f"{machine}{tag}.log", "wb")  # noqa: SIM115 - closed in stop
        self.logs.append(log)
        p = subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", "up", str(self.flow), "--machine", machine],
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        self.procs[machine] = p
        return p

    def logs_text(self) -> str:
        return "\n".join(
            f"--- {p.name}\n{p.read_text()[-3000:]}" for p in sorted(self.flow.parent.glob("*.log"))
        )

    def stop_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
            p.wait()
        for log in self.logs:
            log.close()  # type: ignore[attr-defined]


def accepts(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.05)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    ps = Procs(write_flow(tmp_path, free_port()))
    try:
        yield ps
    finally:
        ps.stop_all()


def test_router_killed_and_restarted(procs: Procs, tmp_path: Path) -> None:
    port = int(procs.flow.read_text().split("127.0.0.1:")[1].split('"')[0])
    procs.up("router")
    assert wait_for(lambda: accepts(port), timeout=15), procs.logs_text()
    procs.up("clinic")
    hub = procs.up("hub")
    # A watcher of our own, a client on the defaults behind --connect.
    watcher = zenoh.open(
        build_config(BusOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",)))
    )
    seen: list[int] = []
    sub = watcher.declare_subscriber(IMU_KEY, lambda s: seen.append(time.time_ns()))
    try:
        assert wait_for(lambda: len(seen) > RATE_HZ, timeout=20), procs.logs_text()
        time.sleep(1.0)  # on purpose: a second of data before the kill

        procs.procs["router"].kill()  # kill -9
        procs.procs["router"].wait()
        t_kill = time.time_ns()
        time.sleep(OUTAGE_S)  # on purpose: the outage
        assert not [t for t in seen if t > t_kill + 100_000_000], "samples flowed without router"

        procs.up("router", tag="-2")
        assert wait_for(lambda: accepts(port), timeout=15, period=0.002), procs.logs_text()
        t_back = time.time_ns()
        assert wait_for(lambda: seen[-1] > t_back, timeout=5), procs.logs_text()
        watcher_resume_ms = (min(t for t in seen if t > t_back) - t_back) / 1e6
        time.sleep(2.0)  # on purpose: data flows again for 2 s

        hub.send_signal(signal.SIGTERM)
        assert hub.wait(timeout=10) == 0, procs.logs_text()
        # on purpose: what the hub sent last reaches the clinic (in another
        # process, whose file is read only after it exits)
        time.sleep(0.5)
        procs.procs["clinic"].send_signal(signal.SIGTERM)
        assert procs.procs["clinic"].wait(timeout=10) == 0, procs.logs_text()
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
        watcher.close()  # type: ignore[no-untyped-call]

    dec_imu = msgspec.json.Decoder(ImuSample)
    dec_angle = msgspec.json.Decoder(JointAngle)
    hub_imu = [
        dec_imu.decode(m.data) for m in iter_messages(tmp_path / "hub.mcap") if m.topic == IMU_KEY
    ]
    hub_seq = [s.seq for s in hub_imu]
    fused = [
        dec_angle.decode(m.data).t_ns
        for m in iter_messages(tmp_path / "hub.mcap")
        if m.topic == FUSED_KEY
    ]
    clinic = [
        (m.log_ns, dec_imu.decode(m.data).seq)
        for m in iter_messages(tmp_path / "clinic.mcap")
        if m.topic == IMU_KEY
    ]
    stats = stats_from_metadata(
        read_info(tmp_path / "clinic.mcap").metadata["jointflow.statistics"]
    )[IMU_KEY]

    # The hub recorded everything and estimated all along.
    assert hub_seq == list(range(len(hub_seq))), "the hub's own recording lost samples"

    def window(ts: list[int]) -> list[int]:
        return [t for t in ts if t_kill - 500_000_000 <= t <= t_back + 500_000_000]

    outage = window(fused)
    gaps = [b - a for a, b in itertools.pairwise(outage)]
    # measured against the samples' own gaps: under load the whole hub
    # process stalls now and then (61-183 ms, its driver's stamps show it),
    # outage or not; the estimation must not add to that
    imu_gaps = [b - a for a, b in itertools.pairwise(window([s.t_ns for s in hub_imu]))]
    assert len(outage) >= (OUTAGE_S + 0.9) * RATE_HZ
    assert max(gaps) < max(imu_gaps) + 50_000_000, (
        f"the estimation stopped for {max(gaps) / 1e6:.0f} ms, its input "
        f"for {max(imu_gaps) / 1e6:.0f} ms"
    )

    # The clinic resumed within 1 s of the router being back.
    after = [log for log, _ in clinic if log > t_back]
    assert after, procs.logs_text()
    resume_ms = (after[0] - t_back) / 1e6
    assert resume_ms < 1000, f"the clinic resumed {resume_ms:.0f} ms after the router was back"

    # The clinic knows exactly what it missed.
    got = {seq for _, seq in clinic}
    first, last = min(got), max(got)
    truly_missing = {s for s in hub_seq if first <= s <= last} - got
    reported = {s for a, b in stats.missing for s in range(a, b + 1)}
    assert truly_missing, "the outage lost nothing at the clinic? (the test did not test)"
    assert reported == truly_missing
    assert stats.missed == len(truly_missing)
    print(
        f"router down {OUTAGE_S:.0f} s; clinic resumed {resume_ms:.0f} ms after the router was "
        f"back (watcher {watcher_resume_ms:.0f} ms); hub fused {len(outage)} angles through the "
        f"outage, longest gap {max(gaps) / 1e6:.1f} ms; clinic missed {len(truly_missing)} "
        f"samples, reported exactly as {stats.missing}"
    )
