"""Network namespaces made by a test, and cleaned up even when it fails.

Topology: one "clinic" namespace and one per hub, each hub joined to the
clinic by its own veth pair: hub i is 10.231.i.2/24, the clinic's end of
that link 10.231.i.1/24. Addresses exist only inside the namespaces; nothing
is added to the host's own network. Needs root and iproute2.

Every namespace gets the TCP setting of deploy/sysctl/60-jointflow-tcp.conf
(``net.ipv4.tcp_retries2``, a per-namespace sysctl), as the machines it stands
for have: without it a hub whose TLS link died with data unsent reconnects
only at the kernel's next retransmission after the link is back, up to
2 minutes later (docs/deployment.md, "Outages and catch-up").
"""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field


def unavailable() -> str | None:
    """Why namespaces cannot be made here, or None."""
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (run the netns tests as root)"
    probe = f"jf-test-probe-{secrets.token_hex(3)}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


#: deploy/sysctl/60-jointflow-tcp.conf
SYSCTL = {"net.ipv4.tcp_retries2": "4"}


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def _sysctl(ns: str) -> None:
    for name, value in SYSCTL.items():
        subprocess.run(
            ["ip", "netns", "exec", ns, "sysctl", "-q", "-w", f"{name}={value}"],
            check=True,
            capture_output=True,
            timeout=10,
        )


@dataclass
class Topology:
    clinic: str
    hubs: dict[str, str] = field(default_factory=dict)  # hub name -> namespace
    links: dict[str, tuple[str, str, str]] = field(default_factory=dict)
    # hub name -> (hub-side veth, hub address, clinic address)

    def hub_address(self, hub: str) -> str:
        return self.links[hub][1]

    def clinic_address(self, hub: str) -> str:
        return self.links[hub][2]

    def exec(self, ns: str, argv: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", ns, *argv]

    def set_link(self, hub: str, up: bool) -> None:
        """Cut (or restore) a hub's link, from inside its namespace."""
        _ip("-n", self.hubs[hub], "link", "set", self.links[hub][0], "up" if up else "down")


@contextmanager
def topology(hubs: Sequence[str]) -> Iterator[Topology]:
    tag = secrets.token_hex(3)
    made: list[str] = []
    try:
        clinic = f"jf-test-{tag}-clinic"
        _ip("netns", "add", clinic)
        made.append(clinic)
        _ip("-n", clinic, "link", "set", "lo", "up")
        _sysctl(clinic)
        topo = Topology(clinic)
        for i, hub in enumerate(hubs, start=1):
            ns = f"jf-test-{tag}-{i}"
            _ip("netns", "add", ns)
            made.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            _sysctl(ns)
            hub_if, clinic_if = f"jfh{i}", f"jfc{i}"
            # created inside the hub namespace, so no name ever lands in the host's
            _ip("-n", ns, "link", "add", hub_if, "type", "veth", "peer", "name", clinic_if)
            _ip("-n", ns, "link", "set", clinic_if, "netns", clinic)
            hub_addr, clinic_addr = f"10.231.{i}.2", f"10.231.{i}.1"
            _ip("-n", ns, "addr", "add", f"{hub_addr}/24", "dev", hub_if)
            _ip("-n", clinic, "addr", "add", f"{clinic_addr}/24", "dev", clinic_if)
            _ip("-n", ns, "link", "set", hub_if, "up")
            _ip("-n", clinic, "link", "set", clinic_if, "up")
            topo.hubs[hub] = ns
            topo.links[hub] = (hub_if, hub_addr, clinic_addr)
        yield topo
    finally:
        for ns in reversed(made):
            r = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
            for pid in r.stdout.split():
                subprocess.run(["kill", "-9", pid], capture_output=True)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
