"""deploy/clinic.toml end to end on 127.0.0.1, each machine its own process (issue 5 items 2, 4).

The shipped dataflow and zenoh files, installed in a temporary directory with
certificates made by deploy/certs/make-certs.sh (tests/support/zenoh_deploy.py
``install_clinic``: only certificate paths, endpoints and the simulator's
pty paths change). Five ``jointflow up deploy/clinic.toml --machine NAME``
processes: the router (TLS, access control), the clinic server (a client:
estimation, recorder of jf/**, catch-up), the wearable hub and the Kinect PC
(peers: three IMU drivers on `jointflow sim imu` ptys, the simulated camera),
and subject s-0412's home hub (a peer: drivers, estimation, local recorder,
forwarder).

Proven: fused angles of the clinic's subject and of the home subject come out
at the clinic; then the router is stopped for ``JF_ROUTER_OUTAGE_S`` (default
3 s: every link to the clinic is down, the home hub goes on alone) and started
again; after it, the clinic's recording holds every IMU sample and angle the
home hub recorded, none twice, and the hub's own recording holds nothing twice
(no echo of the catch-up).
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from operators.forwarder import Range, RecordingIndex, recording_files
from pipeline.mcap_io import iter_messages, read_info, stats_from_metadata
from tests.support import wait_until
from tests.support.zenoh_deploy import (
    SQUAT_UNITS,
    Proc,
    compare_recordings,
    free_port,
    install_clinic,
    jointflow,
    make_certs,
    sim_imus,
)

OUTAGE_S = float(os.environ.get("JF_ROUTER_OUTAGE_S", "3"))
HOME = "jf/home-0412/s-0412"
CLINIC = "jf/clinic-a/s-0977"


def diag_notes(recording: Path, key: str) -> dict[str, str]:
    last: dict[str, str] = {}
    for m in iter_messages(recording, topics=lambda t: t == key):
        last = json.loads(m.data).get("notes", {})
    return last


def test_clinic_deployment_on_loopback_with_router_outage(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    certs = make_certs(tmp_path / "certs")
    sim = tmp_path / "sim"
    machines = ["clinic-server", "wearable-hub", "kinect-pc", "home-hub"]
    flow = install_clinic(
        tmp_path / "etc",
        certs,
        router_listen=[endpoint],
        connect=dict.fromkeys(machines, endpoint),
        sim_dir=sim,
    )
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: list[Proc] = []
    procs += sim_imus(sim, SQUAT_UNITS, logs)
    procs += sim_imus(sim / "home", SQUAT_UNITS, logs, seed=1)

    def up(machine: str) -> Proc:
        p = Proc(jointflow("up", str(flow), "--machine", machine), logs / f"{machine}.log")
        procs.append(p)
        return p

    router = up("clinic-router")
    up_ = {m: up(m) for m in machines}
    clinic_rec = tmp_path / "etc" / "recordings" / "clinic.mcap"
    home_rec = tmp_path / "etc" / "recordings" / "home.mcap"
    try:
        # both subjects' fused angles reach the clinic: read its recorder's
        # files while they are written (the forwarder's reader)
        index = RecordingIndex(lambda: recording_files(clinic_rec))

        def fused(prefix: str) -> bool:
            want = Range(f"{prefix}/angle/*/fused", 0, 2**62, 10)
            return any(True for _ in index.messages(want))

        t_home = wait_until(lambda: fused(HOME), 40, "home fused angles at the clinic", period=0.1)
        t_clinic = wait_until(lambda: fused(CLINIC), 20, "clinic fused angles", period=0.1)
        print(f"fused at the clinic: home {t_home:.1f} s, clinic subject +{t_clinic:.1f} s")
        time.sleep(2.0)  # on purpose: data flows for 2 s before the outage

        # the outage: the router goes, and comes back on the same port
        router.stop()
        t_cut = time.time_ns()
        time.sleep(OUTAGE_S)  # on purpose: the outage
        router = up("clinic-router")
        t_back = time.time_ns()
        # the catch-up asks lag_s (3 s) after the gap's end: wait until the
        # clinic's recording holds the hub's samples from the middle of the outage
        mid = Range(f"{HOME}/imu/thigh_right", t_cut + 10**9, t_back - 10**9, 2**62)
        expected = 0.9 * 100 * max(0.5, OUTAGE_S - 2)
        took = wait_until(
            lambda: sum(1 for _ in index.messages(mid)) >= expected, 60, "catch-up", period=0.1
        )
        print(f"the clinic had caught up {took:.1f} s after the router returned")
        time.sleep(3.0)  # on purpose: live data after the catch-up
        for m, p in up_.items():
            assert p.alive(), f"{m} died: {p.tail()}"
        # the hub first (its last samples go out live), then the clinic
        for m in ("home-hub", "wearable-hub", "kinect-pc"):
            up_[m].stop()
        # on purpose: their last samples reach the clinic's recorder (in
        # another process, read once it has exited)
        time.sleep(1.0)
        assert up_["clinic-server"].stop() == 0, up_["clinic-server"].tail()

        report = compare_recordings(home_rec, clinic_rec, HOME)
        notes = diag_notes(clinic_rec, "jf/clinic-a/s-0977/diag/catch-up")
        print(f"outage {OUTAGE_S} s: {json.dumps(report)}; catch-up {notes}")
        for kind in ("imu", "angle"):
            r = report[kind]
            assert r["hub"] > 0
            assert r["missing"] == 0, r
            assert r["twice"] == 0, r
            assert r["hub_twice"] == 0, r
        # the outage really lost samples live, which the catch-up brought
        assert int(notes.get("caught_up", "0")) > 0, notes

        # the clinic's recorder: what it still misses of the home hub's IMU
        # samples is exactly what the hub itself never received (from its driver)
        def missing(path: Path) -> dict[str, list[tuple[int, int]]]:
            stats = stats_from_metadata(read_info(path).metadata["jointflow.statistics"])
            return {k: s.missing for k, s in stats.items() if k.startswith(f"{HOME}/imu/")}

        at_clinic, at_hub = missing(clinic_rec), missing(home_rec)
        print(f"IMU seq ranges never received: hub {at_hub}, clinic {at_clinic}")
        assert at_clinic and at_clinic == at_hub
        during = [
            t
            for t_list in (
                ts for (k, _), ts in _ids(home_rec).items() if k.endswith("/angle/knee_right/fused")
            )
            for t in t_list
            if t_cut < t < t_back
        ]
        # the home hub went on estimating through the outage (100 Hz)
        assert len(during) > 50 * OUTAGE_S
    finally:
        for p in reversed(procs):
            p.stop()
        router.stop()


def _ids(path: Path) -> dict[tuple[str, tuple[str, int]], list[int]]:
    from tests.support.zenoh_deploy import recorded_ids

    return recorded_ids(path, HOME)
