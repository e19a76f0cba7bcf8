"""The shipped zenoh configurations are secure by default (issue 8 item 4).

Read as written in deploy/zenoh/ (no test changes): TLS with client
certificates on every link, no plaintext endpoint, nothing listening on all
interfaces, multicast scouting and gossip off, access control on and deny by
default, every rule and subject used. Then each shipped session is opened in
a process of its own and what it really listens on is read from /proc.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tests.support.zenoh_deploy import (
    REPO,
    ROUTER_SCRIPT,
    ZENOH_DIR,
    Certs,
    RouterProcess,
    free_port,
    listening_sockets,
    make_certs,
    shipped_config,
    write_config,
)

HUBS = ["wearable-hub", "kinect-pc", "clinic-server", "home-hub"]
#: split-router: the split deployment's router (deploy/split.toml, tests/test_split_acl.py)
ALL = ["router", "split-router", *HUBS]


def load(name: str) -> dict[str, Any]:
    cfg = zenoh.Config.from_file(str(ZENOH_DIR / f"{name}.json5"))
    out: dict[str, Any] = json.loads(str(cfg))
    return out


def test_every_shipped_file_is_tested() -> None:
    assert sorted(p.stem for p in ZENOH_DIR.glob("*.json5")) == sorted(ALL)


@pytest.mark.parametrize("name", ALL)
def test_no_scouting_no_gossip(name: str) -> None:
    c = load(name)
    assert c["scouting"]["multicast"]["enabled"] is False
    assert c["scouting"]["gossip"]["enabled"] is False
    assert c["adminspace"]["enabled"] is False
    assert c["plugins_loading"]["enabled"] is False


@pytest.mark.parametrize("name", HUBS)
def test_hub_listens_nowhere_and_connects_with_a_certificate(name: str) -> None:
    c = load(name)
    assert c["mode"] in ("peer", "client")
    assert c["listen"]["endpoints"] == []
    assert c["connect"]["endpoints"], "a hub must name its router"
    assert all(e.startswith("tls/") for e in c["connect"]["endpoints"])
    # never 0: a peer whose first attempt fails with timeout 0 never retries
    assert c["connect"]["timeout_ms"] == -1
    assert c["connect"]["retry"]["period_max_ms"] <= 1000
    tls = c["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True
    assert tls["verify_name_on_connect"] is True
    assert tls["root_ca_certificate"]
    assert tls["connect_certificate"] and tls["connect_private_key"]


def test_router_is_tls_only_with_deny_by_default() -> None:
    c = load("router")
    assert c["mode"] == "router"
    for endpoint in c["listen"]["endpoints"]:
        proto, _, address = endpoint.partition("/")
        assert proto == "tls", f"plaintext listener {endpoint}"
        host = address.rsplit(":", 1)[0].strip("[]")
        assert host not in ("0.0.0.0", "::", ""), f"{endpoint} listens on all interfaces"
    tls = c["transport"]["link"]["tls"]
    assert tls["enable_mtls"] is True
    assert tls["root_ca_certificate"] and tls["listen_certificate"] and tls["listen_private_key"]
    acl = c["access_control"]
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    used_rules = {r for p in acl["policies"] for r in p["rules"]}
    used_subjects = {s for p in acl["policies"] for s in p["subjects"]}
    assert used_rules == set(rules)
    assert used_subjects == set(subjects)
    for r in rules.values():
        assert r["permission"] == "allow"  # deny by default, allow what is named
        assert "**" not in r["key_exprs"]
    for s in subjects.values():
        # identified by certificate only: an interface or no field at all
        # would match any connection
        named = {k for k, v in s.items() if v is not None}
        assert named == {"id", "cert_common_names"} and s["cert_common_names"]


def _listening_of(config: zenoh.Config, tmp: Path) -> list[str]:
    path = write_config(tmp / "session.json5", config)
    proc = subprocess.Popen(
        [sys.executable, str(ROUTER_SCRIPT), str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        cwd=REPO,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().decode()
        assert line.startswith("ready"), proc.stderr.read().decode() if proc.stderr else ""
        time.sleep(0.2)  # on purpose: a listener opened after open() returns would show here
        return listening_sockets(proc.pid)
    finally:
        proc.terminate()
        proc.wait(5)
        for pipe in (proc.stdout, proc.stderr):
            if pipe is not None:
                pipe.close()


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Certs:
    return make_certs(tmp_path_factory.mktemp("certs"))


@pytest.mark.parametrize("name", HUBS)
def test_hub_process_listens_on_nothing(name: str, certs: Certs, tmp_path: Path) -> None:
    """A hub session from the shipped file (its router absent) owns no listening
    TCP socket and no UDP socket (no scouting)."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    overrides: dict[str, Any] = {"connect/endpoints": [endpoint]}
    router = None
    if load(name)["mode"] == "client":  # a client waits for its router: give it one
        cfg = shipped_config("router", certs.dir, {"listen/endpoints": [endpoint]})
        path = write_config(tmp_path / "router.json5", cfg)
        router = RouterProcess(path, log=tmp_path / "router.log")
        router.wait_ready()
    try:
        found = _listening_of(shipped_config(name, certs.dir, overrides), tmp_path)
    finally:
        if router is not None:
            router.stop()
    assert found == []


def test_router_process_listens_only_where_told(certs: Certs, tmp_path: Path) -> None:
    port = free_port()
    cfg = shipped_config("router", certs.dir, {"listen/endpoints": [f"tls/127.0.0.1:{port}"]})
    assert _listening_of(cfg, tmp_path) == [f"tcp 127.0.0.1:{port}"]
