"""TLS with client certificates on the shipped configurations (issue 8 item 4).

A real router process runs deploy/zenoh/router.json5 (only the certificate
directory and the listen port changed) on 127.0.0.1. The hubs use the shipped
deploy/zenoh/home-hub.json5. Refused: no client certificate, a certificate
from another CA, an expired certificate, plaintext TCP to the TLS port, and
(the other way) a router whose certificate comes from another CA. Each is
shown twice: in client mode ``zenoh.open`` fails outright, and in the shipped
peer mode the session opens (a hub must run without the network) but never
gets a link to the router, and nothing it publishes reaches the clinic,
while a good certificate links in milliseconds.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from tests.support import wait_until
from tests.support.zenoh_deploy import (
    Certs,
    RouterProcess,
    drop,
    free_port,
    hub_overrides,
    make_certs,
    open_shipped,
    router_zids,
    shipped_config,
    wait_connected,
    write_config,
)

# A refused peer is watched this long for a link or a sample. With a good
# certificate the link is there when ``zenoh.open`` returns and the first
# sample reaches the clinic in about 5 ms (test_good_certificate_links
# prints it), so this is 100 times that.
REFUSED_WATCH_S = 0.5


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Certs:
    return make_certs(tmp_path_factory.mktemp("certs"))


@pytest.fixture(scope="module")
def router(certs: Certs, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    """(endpoint, router zid) of the shipped router on a free 127.0.0.1 port."""
    tmp = tmp_path_factory.mktemp("router")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    cfg = shipped_config("router", certs.dir, {"listen/endpoints": [endpoint]})
    proc = RouterProcess(write_config(tmp / "router.json5", cfg), log=tmp / "router.log")
    try:
        zid = proc.wait_ready()
        yield endpoint, zid
    finally:
        proc.stop()


@pytest.fixture(scope="module")
def clinic(certs: Certs, router: tuple[str, str]) -> Iterator[zenoh.Session]:
    s = open_shipped("clinic-server", certs, router[0])
    wait_connected(s, router[1])
    yield s
    drop(s)


def test_good_certificate_links(
    certs: Certs, router: tuple[str, str], clinic: zenoh.Session
) -> None:
    got: list[str] = []
    sub = clinic.declare_subscriber("jf/**", lambda s: got.append(str(s.key_expr)))
    t0 = time.monotonic()
    hub = open_shipped("home-hub", certs, router[0])
    try:
        open_s = time.monotonic() - t0
        wait_connected(hub, router[1])
        key = "jf/home-0412/s-0412/imu/thigh"
        # again until the route is up
        first_s = wait_until(
            lambda: key in got or hub.put(key, b"{}"), 5, "the first sample", 0.001
        )
        print(
            f"good certificate: open {open_s * 1000:.0f} ms, first sample {first_s * 1000:.1f} ms"
        )
        assert first_s < REFUSED_WATCH_S / 10
    finally:
        drop(sub)
        drop(hub)


def _no_cert() -> dict[str, Any]:
    return {
        "transport/link/tls/connect_certificate": None,
        "transport/link/tls/connect_private_key": None,
    }


def _plaintext(endpoint: str) -> dict[str, Any]:
    return {"connect/endpoints": [endpoint.replace("tls/", "tcp/")]}


REFUSED = ["no certificate", "other CA", "expired", "plaintext tcp"]


def _refused_overrides(case: str, certs: Certs, endpoint: str) -> dict[str, Any]:
    if case == "no certificate":
        return {**hub_overrides(endpoint), **_no_cert()}
    if case == "other CA":
        return hub_overrides(endpoint, name="rogue-a", certs=certs)
    if case == "expired":
        return hub_overrides(endpoint, name="hub-a-expired", certs=certs)
    if case == "plaintext tcp":
        return _plaintext(endpoint)
    raise AssertionError(case)


@pytest.mark.parametrize("case", REFUSED)
def test_refused_client_cannot_open(certs: Certs, router: tuple[str, str], case: str) -> None:
    """In client mode the handshake failure is an error, not silence."""
    overrides = _refused_overrides(case, certs, router[0])
    overrides.update({"mode": "client", "connect/timeout_ms": 0, "connect/exit_on_failure": True})
    cfg = shipped_config("home-hub", certs.dir, overrides)
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        drop(zenoh.open(cfg))


def test_good_client_opens(certs: Certs, router: tuple[str, str]) -> None:
    """The control of the test above: the same client with a good certificate opens."""
    overrides = hub_overrides(router[0])
    overrides.update({"mode": "client", "connect/timeout_ms": 0, "connect/exit_on_failure": True})
    s = zenoh.open(shipped_config("home-hub", certs.dir, overrides))
    try:
        assert router[1] in router_zids(s)
    finally:
        drop(s)


@pytest.mark.parametrize("case", REFUSED)
def test_refused_peer_never_links_and_nothing_passes(
    certs: Certs, router: tuple[str, str], clinic: zenoh.Session, case: str
) -> None:
    """The shipped peer mode: the session opens, but no link and no data."""
    got: list[str] = []
    sub = clinic.declare_subscriber("jf/**", lambda s: got.append(str(s.key_expr)))
    cfg = shipped_config("home-hub", certs.dir, _refused_overrides(case, certs, router[0]))
    hub = zenoh.open(cfg)
    try:
        deadline = time.monotonic() + REFUSED_WATCH_S
        while time.monotonic() < deadline:
            hub.put("jf/home-0412/s-0412/imu/thigh", b"{}")
            time.sleep(0.01)  # on purpose: 100 Hz for the watch
        assert router_zids(hub) == []
        assert got == []
    finally:
        drop(sub)
        drop(hub)


def test_hub_refuses_router_from_another_ca(certs: Certs, tmp_path: Path) -> None:
    """Server authentication: a router whose certificate the hub's CA did not
    sign (a man in the middle) gets no link from the hub."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    cfg = shipped_config(
        "router",
        certs.dir,
        {
            "listen/endpoints": [endpoint],
            # the impostor accepts anyone, so only the hub's check can refuse
            "transport/link/tls/enable_mtls": False,
            "transport/link/tls/listen_certificate": str(certs.rogue / "router.clinic.pem"),
            "transport/link/tls/listen_private_key": str(certs.rogue / "router.clinic.key"),
        },
    )
    proc = RouterProcess(write_config(tmp_path / "rogue.json5", cfg), log=tmp_path / "rogue.log")
    try:
        proc.wait_ready()
        overrides = hub_overrides(endpoint)
        overrides.update({"mode": "client", "connect/timeout_ms": 0})
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            drop(zenoh.open(shipped_config("home-hub", certs.dir, overrides)))
    finally:
        proc.stop()


def test_hub_checks_the_routers_name(certs: Certs, router: tuple[str, str]) -> None:
    """verify_name_on_connect: the router's certificate names 127.0.0.1, not
    localhost; a hub told to reach "localhost" refuses it."""
    port = router[0].rsplit(":", 1)[1]
    overrides = hub_overrides(f"tls/localhost:{port}")
    overrides.update({"mode": "client", "connect/timeout_ms": 0})
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        drop(zenoh.open(shipped_config("home-hub", certs.dir, overrides)))
