"""The clinic deployment across network namespaces (issue 5 item 5, issue 8 item 1).

The test makes its own namespaces (tests/netns.py): the clinic (router and
the clinic server's operators), subject A's home hub, subject B's home hub.
Every process runs a shipped configuration (only certificate paths and
addresses changed). Proven: data flows end to end over TLS from both homes
to the clinic; A's hub cannot publish B's keys; a client without a
certificate is refused from a home namespace; A's link is cut inside its
namespace for JF_NETNS_OUTAGE_S (default 3 s; 600 for issue 8's ten minutes)
and its samples reach the clinic again shortly after the link returns.

Not yet here (needs the lead's operators): fused angles at the clinic, and
the catch-up of what the clinic missed during the outage
(docs/deployment.md, "Outages and catch-up").
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests import netns
from tests.zenoh_deploy import (
    CN_B,
    REPO,
    Certs,
    RouterProcess,
    hub_overrides,
    make_certs,
    shipped_config,
    write_config,
)

pytestmark = pytest.mark.netns

REASON = netns.unavailable()
OUTAGE_S = float(os.environ.get("JF_NETNS_OUTAGE_S", "3"))
AGENT = str(Path(__file__).resolve().parent / "netns_agent.py")
A = "jf/home-0412/s-0412"
B = "jf/home-0977/s-0977"
PORT = 7447


def _read(path: Path) -> list[tuple[str, int, int]]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 3:
            out.append((parts[0], int(parts[1]), int(parts[2])))
    return out


def _wait(pred: object, timeout: float) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if pred():  # type: ignore[operator]
            return time.monotonic() - t0
        time.sleep(0.02)
    raise TimeoutError(f"not within {timeout} s")


@pytest.fixture
def deployment(tmp_path: Path) -> Iterator[tuple[netns.Topology, Certs, Path]]:
    if REASON is not None:
        pytest.skip(REASON)
    with netns.topology(["home-a", "home-b"]) as topo:
        sans = ["IP:127.0.0.1"] + [f"IP:{topo.clinic_address(h)}" for h in topo.hubs]
        certs = make_certs(tmp_path / "certs", router_sans=sans)
        yield topo, certs, tmp_path


def test_homes_to_clinic_over_tls_with_outage(
    deployment: tuple[netns.Topology, Certs, Path],
) -> None:
    topo, certs, tmp = deployment
    listen = [f"tls/{topo.clinic_address(h)}:{PORT}" for h in topo.hubs] + [f"tls/127.0.0.1:{PORT}"]
    router_cfg = shipped_config("router", certs.dir, {"listen/endpoints": listen})
    router = RouterProcess(
        write_config(tmp / "router.json5", router_cfg), netns=topo.clinic, log=tmp / "router.log"
    )
    procs: list[subprocess.Popen[bytes]] = []

    def run(ns: str, *args: str, log: str) -> subprocess.Popen[bytes]:
        with open(tmp / log, "wb") as f:
            p = subprocess.Popen(
                topo.exec(ns, [sys.executable, AGENT, *args]), stdout=f, stderr=f, cwd=REPO
            )
        procs.append(p)
        return p

    try:
        router.wait_ready()
        clinic_cfg = write_config(
            tmp / "clinic.json5",
            shipped_config("clinic-server", certs.dir, hub_overrides(f"tls/127.0.0.1:{PORT}")),
        )
        got = tmp / "clinic.txt"
        run(topo.clinic, "sub", str(clinic_cfg), str(got), "jf/**", log="clinic.log")
        a_ep = f"tls/{topo.clinic_address('home-a')}:{PORT}"
        b_ep = f"tls/{topo.clinic_address('home-b')}:{PORT}"
        a_cfg = write_config(
            tmp / "a.json5", shipped_config("home-hub", certs.dir, hub_overrides(a_ep))
        )
        b_cfg = write_config(
            tmp / "b.json5",
            shipped_config("home-hub", certs.dir, hub_overrides(b_ep, name=CN_B, certs=certs)),
        )
        forged = f"{B}/imu/forged-by-a"
        run(topo.hubs["home-a"], "pub", str(a_cfg), "100", f"{A}/imu/thigh", forged, log="a.log")
        run(topo.hubs["home-b"], "pub", str(b_cfg), "100", f"{B}/imu/thigh", log="b.log")

        first = _wait(
            lambda: {k for k, _, _ in _read(got)} >= {f"{A}/imu/thigh", f"{B}/imu/thigh"}, 15
        )
        print(f"both homes at the clinic {first:.2f} s after start")

        # a client without a certificate, from A's namespace: refused
        nocert = shipped_config(
            "home-hub",
            certs.dir,
            {
                **hub_overrides(a_ep),
                "mode": "client",
                "connect/timeout_ms": 0,
                "transport/link/tls/connect_certificate": None,
                "transport/link/tls/connect_private_key": None,
            },
        )
        probe = subprocess.run(
            topo.exec(
                topo.hubs["home-a"],
                [sys.executable, AGENT, "open", str(write_config(tmp / "nocert.json5", nocert))],
            ),
            capture_output=True,
            timeout=20,
            cwd=REPO,
        )
        assert probe.returncode == 3, probe.stdout + probe.stderr

        # cut A's link inside its namespace
        topo.set_link("home-a", up=False)
        cut_ns = time.time_ns()
        time.sleep(OUTAGE_S)
        topo.set_link("home-a", up=True)
        back_ns = time.time_ns()
        during = [
            r
            for k, _, r in _read(got)
            if k == f"{A}/imu/thigh" and cut_ns + 200_000_000 < r < back_ns
        ]
        assert during == [], "samples arrived while the link was down"
        resumed = _wait(
            lambda: any(k == f"{A}/imu/thigh" and r > back_ns for k, _, r in _read(got)), 10
        )
        print(f"A's samples back {resumed:.2f} s after its link returned (outage {OUTAGE_S} s)")
        assert resumed < 2.0 + (0 if OUTAGE_S < 10 else 1.0)
        b_during = [r for k, _, r in _read(got) if k == f"{B}/imu/thigh" and cut_ns < r < back_ns]
        assert len(b_during) > 50 * OUTAGE_S, "B's home must be unaffected by A's outage"

        keys = {k for k, _, _ in _read(got)}
        assert forged not in keys
        assert keys == {f"{A}/imu/thigh", f"{B}/imu/thigh"}
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(3)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        router.stop()
