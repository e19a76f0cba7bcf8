"""Helpers for the tests of the shipped deployment (deploy/zenoh, deploy/certs).

The tests load the *shipped* zenoh configurations and change only what a
machine changes when it is installed: where the certificates live
(``/etc/jointflow/certs/`` becomes a temporary directory) and the endpoints
(explicit 127.0.0.1 ports, or addresses inside the test's own network
namespaces). The access-control rules, TLS settings, modes and scouting are
the shipped ones, so a test that passes proves the shipped file.

The router is a real process (``tests/support/zenoh_router.py``), as on the clinic
server.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from tests.support import REPO, free_port, wait_until

ZENOH_DIR = REPO / "deploy" / "zenoh"
MAKE_CERTS = REPO / "deploy" / "certs" / "make-certs.sh"
ROUTER_SCRIPT = Path(__file__).resolve().parent / "zenoh_router.py"
SHIPPED_CERTS = "/etc/jointflow/certs/"

# The two example subjects of deploy/zenoh/router.json5.
SITE_A, SUBJECT_A = "home-0412", "s-0412"
SITE_B, SUBJECT_B = "home-0977", "s-0977"
CLINIC_SITE = "clinic-a"
CN_A = f"hub.{SITE_A}.{SUBJECT_A}"
CN_B = f"hub.{SITE_B}.{SUBJECT_B}"
CN_CLINIC = "clinic-server"
CN_WEARABLE = "wearable-hub.clinic-a"
CN_KINECT = "kinect-pc.clinic-a"
ROUTER_CN = "router.clinic"


@dataclass(frozen=True)
class Certs:
    """Certificates made by deploy/certs/make-certs.sh for a test."""

    dir: Path  # the deployment's CA and every certificate it signed
    rogue: Path  # a second, unrelated CA with a certificate for CN_A

    def name(self, name: str) -> tuple[str, str]:
        """(certificate, key) of ``name`` in the deployment's CA directory."""
        return str(self.dir / f"{name}.pem"), str(self.dir / f"{name}.key")


def make_certs(base: Path, *, router_sans: Sequence[str] = ("IP:127.0.0.1",)) -> Certs:
    """The CA, the router's certificate, one client per machine and subject,
    an expired certificate for subject A (``hub-a-expired``) and a rogue CA
    with its own certificate for subject A's common name (``rogue/rogue-a``)."""
    ca, rogue = base / "ca", base / "rogue"

    def run(*args: str) -> None:
        subprocess.run(
            ["bash", str(MAKE_CERTS), *args], check=True, capture_output=True, timeout=30
        )

    run("--dir", str(ca), "ca")
    run("--dir", str(ca), "server", ROUTER_CN, *router_sans)
    for cn in (CN_A, CN_B, CN_CLINIC, CN_WEARABLE, CN_KINECT):
        run("--dir", str(ca), "client", cn)
    run("--dir", str(ca), "--expired", "client", CN_A, "hub-a-expired")
    run("--dir", str(rogue), "ca", "rogue CA")
    run("--dir", str(rogue), "client", CN_A, "rogue-a")
    run("--dir", str(rogue), "server", ROUTER_CN, *router_sans)
    return Certs(ca, rogue)


def shipped_config(name: str, certs: Path, overrides: dict[str, Any] | None = None) -> zenoh.Config:
    """deploy/zenoh/{name}.json5 with the certificates in ``certs`` and ``overrides``
    (zenoh config paths such as ``connect/endpoints``) applied."""
    text = (ZENOH_DIR / f"{name}.json5").read_text()
    config = zenoh.Config.from_json5(text.replace(SHIPPED_CERTS, f"{certs}/"))
    for key, value in (overrides or {}).items():
        config.insert_json5(key, json.dumps(value))
    return config


def write_config(path: Path, config: zenoh.Config) -> Path:
    """Write a config as JSON (valid JSON5) for another process."""
    path.write_text(str(config))
    return path


def hub_overrides(
    endpoint: str, *, name: str | None = None, certs: Certs | None = None
) -> dict[str, Any]:
    """Point a shipped hub configuration at ``endpoint``; optionally use another
    certificate ``name`` from ``certs`` (the expired or rogue one)."""
    out: dict[str, Any] = {"connect/endpoints": [endpoint]}
    if name is not None and certs is not None:
        base = certs.rogue if name.startswith("rogue") else certs.dir
        out["transport/link/tls/connect_certificate"] = str(base / f"{name}.pem")
        out["transport/link/tls/connect_private_key"] = str(base / f"{name}.key")
    return out


class RouterProcess:
    """A zenoh router in a process of its own, optionally inside a netns."""

    def __init__(self, config_file: Path, *, netns: str | None = None, log: Path) -> None:
        argv = [sys.executable, str(ROUTER_SCRIPT), str(config_file)]
        if netns is not None:
            argv = ["ip", "netns", "exec", netns, *argv]
        self.log = log
        self._log = open(log, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=self._log, cwd=REPO, env=_env()
        )

    def wait_ready(self, timeout: float = 10.0) -> str:
        """Wait for the router's "ready ZID" line; raise with its log if it dies."""
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout
        fd = self.proc.stdout.fileno()
        buf = b""
        while time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.05)
            if ready:
                chunk = os.read(fd, 4096)
                if not chunk:
                    break
                buf += chunk
                if b"\n" in buf:
                    line = buf.split(b"\n", 1)[0].decode()
                    if line.startswith("ready "):
                        return line.split()[1]
            if self.proc.poll() is not None:
                break
        self.stop()
        raise RuntimeError(f"router did not start: {self.log.read_text()[-2000:]}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(3)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._log.close()


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    env.setdefault("RUST_LOG", "warn")
    return env


def open_shipped(
    name: str,
    certs: Certs,
    endpoint: str,
    *,
    cert: str | None = None,
    extra: dict[str, Any] | None = None,
) -> zenoh.Session:
    """Open a session from the shipped ``deploy/zenoh/{name}.json5`` pointed at
    ``endpoint`` (its own mode: peer for every shipped hub)."""
    overrides = hub_overrides(endpoint, name=cert, certs=certs if cert else None)
    overrides.update(extra or {})
    return zenoh.open(shipped_config(name, certs.dir, overrides))


@dataclass
class Network:
    router_zid: str
    endpoint: str
    sessions: list[zenoh.Session]


@contextlib.contextmanager
def shipped_network(
    tmp: Path, certs: Certs, router_file: str, machines: Sequence[tuple[str, str | None]]
) -> Iterator[Network]:
    """A router process running the shipped ``deploy/zenoh/{router_file}.json5``
    on a free TLS port of 127.0.0.1 (only the certificates' directory and the
    port changed), and a session per machine, ``(shipped zenoh file,
    certificate CN or None for the file's own)``, each connected to it; closes
    them and stops the router after."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    cfg = shipped_config(router_file, certs.dir, {"listen/endpoints": [endpoint]})
    router = RouterProcess(write_config(tmp / "router.json5", cfg), log=tmp / "router.log")
    sessions: list[zenoh.Session] = []
    try:
        zid = router.wait_ready()
        for name, cert in machines:
            sessions.append(open_shipped(name, certs, endpoint, cert=cert))
            wait_connected(sessions[-1], zid)
        yield Network(zid, endpoint, sessions)
    finally:
        for s in sessions:
            drop(s)
        router.stop()


@dataclass
class Inbox:
    """Keys a subscriber received (a subscriber's callback), thread-safe."""

    keys: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.keys.append(str(sample.key_expr))

    def has(self, key: str) -> bool:
        with self.lock:
            return key in self.keys

    def matching(self, keyexpr: str) -> list[str]:
        ke = zenoh.KeyExpr(keyexpr)
        with self.lock:
            return [k for k in self.keys if ke.intersects(zenoh.KeyExpr(k))]


def matching(publisher: Any) -> bool:
    """Whether zenoh knows a subscriber for this publisher (the stubs type
    ``matching_status`` as a bool; it is a MatchingStatus)."""
    return bool(publisher.matching_status.matching)


def router_zids(session: zenoh.Session) -> list[str]:
    return [str(z) for z in session.info.routers_zid()]


def wait_connected(session: zenoh.Session, router_zid: str, timeout: float = 5.0) -> float:
    """Seconds until ``session`` has a transport to the router (raises on timeout)."""
    return wait_until(
        lambda: router_zid in router_zids(session), timeout, f"a link to router {router_zid}"
    )


def listening_sockets(pid: int) -> list[str]:
    """The TCP sockets in LISTEN state and the bound UDP sockets a process owns,
    as ``proto address:port`` (from /proc, in the process's network namespace)."""
    inodes: set[str] = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found: list[str] = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        table = Path(f"/proc/{pid}/net/{proto}")
        for line in table.read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if inode not in inodes:
                continue
            if proto.startswith("tcp") and state != "0A":  # 0A = LISTEN
                continue
            found.append(f"{proto} {_address(local)}")
    return sorted(found)


def _address(hex_address: str) -> str:
    host, port = hex_address.split(":")
    raw = bytes.fromhex(host)
    if len(raw) == 4:
        addr = socket.inet_ntop(socket.AF_INET, raw[::-1])
    else:  # /proc prints an IPv6 address as four little-endian 32-bit words
        words = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
        addr = "[" + socket.inet_ntop(socket.AF_INET6, words) + "]"
    return f"{addr}:{int(port, 16)}"


def drop(*things: Any) -> None:
    """Undeclare zenoh entities and close sessions, in order (zenoh's stubs
    leave ``undeclare`` and ``close`` untyped)."""
    for thing in things:
        if isinstance(thing, zenoh.Session):
            thing.close()  # type: ignore[no-untyped-call]
        else:
            thing.undeclare()


# -- the shipped dataflow (deploy/clinic.toml), installed for a test ----------------

DEPLOY = REPO / "deploy"
SIM_PORTS = "/tmp/jointflow-sim/"
#: the zenoh file of each machine of deploy/clinic.toml
MACHINE_ZENOH = {
    "clinic-router": "router",
    "clinic-server": "clinic-server",
    "wearable-hub": "wearable-hub",
    "kinect-pc": "kinect-pc",
    "home-hub": "home-hub",
}


def install_clinic(
    dest: Path,
    certs: Certs,
    *,
    router_listen: Sequence[str],
    connect: dict[str, str],
    sim_dir: Path,
) -> Path:
    """deploy/clinic.toml and what it names, installed in ``dest`` as on the
    machines, with only what an installation changes: the certificates'
    directory, the router's listen endpoints, each machine's connect endpoint
    (``connect[machine]``), and the simulator's pseudo-terminal paths
    (``sim_dir``). Returns the installed dataflow file."""
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "zenoh").mkdir(exist_ok=True)
    (dest / "sessions").mkdir(exist_ok=True)
    for session in (DEPLOY / "sessions").glob("*.toml"):
        (dest / "sessions" / session.name).write_text(session.read_text())
    for machine, name in MACHINE_ZENOH.items():
        if machine == "clinic-router":
            overrides: dict[str, Any] = {"listen/endpoints": list(router_listen)}
        else:
            overrides = {"connect/endpoints": [connect[machine]]}
        write_config(dest / "zenoh" / f"{name}.json5", shipped_config(name, certs.dir, overrides))
    text = (DEPLOY / "clinic.toml").read_text().replace(SIM_PORTS, f"{sim_dir}/")
    flow = dest / "clinic.toml"
    flow.write_text(text)
    return flow


class Proc:
    """A child process with its output in a log file, stopped with SIGTERM."""

    def __init__(self, argv: Sequence[str], log: Path, *, cwd: Path = REPO) -> None:
        self.log = log
        self._out = open(log, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            list(argv), stdout=self._out, stderr=subprocess.STDOUT, cwd=cwd, env=_env()
        )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 8.0) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._out.close()
        return self.proc.returncode

    def tail(self, n: int = 3000) -> str:
        return self.log.read_text(errors="replace")[-n:]


def jointflow(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *args]


def sim_imus(sim_dir: Path, units: Sequence[str], logs: Path, *, seed: int = 0) -> list[Proc]:
    """One ``jointflow sim imu`` per unit (the squat), its pty linked at sim_dir/UNIT."""
    sim_dir.mkdir(parents=True, exist_ok=True)
    return [
        Proc(
            jointflow(
                "sim",
                "imu",
                "--task",
                "squat",
                "--unit",
                u,
                "--loop",
                "--seed",
                str(seed),
                "--link",
                str(sim_dir / u),
            ),
            logs / f"sim-{sim_dir.name}-{u}.log",
        )
        for u in units
    ]


SQUAT_UNITS = ("thigh_right", "shank_right", "foot_right")


def recorded_ids(path: Path, prefix: str) -> dict[tuple[str, tuple[str, int]], list[int]]:
    """``(key, id) -> [publish t_ns, ...]`` of a recording's messages under
    ``prefix`` (``alive/`` left out); the id as the catch-up de-duplicates by
    (operators/forwarder.py: ``seq`` for imu/skeleton, else ``t_ns``)."""
    from operators.forwarder import ident
    from pipeline.mcap_io import iter_messages

    out: dict[tuple[str, tuple[str, int]], list[int]] = {}
    for m in iter_messages(path, topics=lambda t: t.startswith(prefix + "/")):
        kind = m.topic.split("/")[3]
        if kind == "alive":
            continue
        i, _t, _s = ident(kind, m.data)
        out.setdefault((m.topic, i), []).append(m.publish_ns)
    return out


def compare_recordings(
    hub: Path, clinic: Path, prefix: str, *, kinds: Sequence[str] = ("imu", "angle")
) -> dict[str, Any]:
    """What the clinic holds of what the hub recorded, per kind: from the first
    message of each key the clinic received to the hub's last, every
    (key, id) of the hub's file must be in the clinic's, once."""
    h, c = recorded_ids(hub, prefix), recorded_ids(clinic, prefix)
    first: dict[str, int] = {}
    for (key, _i), ts in c.items():
        first[key] = min(first.get(key, ts[0]), *ts)
    report: dict[str, Any] = {}
    for kind in kinds:
        want = {
            k
            for k, ts in h.items()
            if k[0].split("/")[3] == kind and ts[0] >= first.get(k[0], 2**63)
        }
        got = {k for k in c if k[0].split("/")[3] == kind}
        report[kind] = {
            "hub": len(want),
            "missing": len(want - got),
            "missing_examples": sorted(want - got)[:5],
            "twice": sum(1 for k in got if len(c[k]) > 1),
            "hub_twice": sum(
                1 for k, ts in h.items() if k[0].split("/")[3] == kind and len(ts) > 1
            ),
        }
    report["clinic_twice_any"] = sum(1 for v in c.values() if len(v) > 1)
    report["hub_twice_any"] = sum(1 for v in h.values() if len(v) > 1)
    return report
