"""What the shipped router does with a home's puts (issue 21, item 2): zenoh's
own QoS and size filter, from deploy/zenoh/router.json5, on a router of this
process listening on 127.0.0.1 (plain TCP: the file's TLS and access control
are tests/test_security_acl.py's). The file applies them on the interface that
faces the homes ("eth0"); here that interface is the loopback, so that both
what is held back and what passes can be seen. Denial in zenoh is silent:
each case checks both."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import pytest
import zenoh

from tests.support import REPO, free_port, wait_for, wait_until

HOME = "jf/home-0412/s-0412"
CLINIC = "jf/clinic-a/s-0977"
QUIET = {"scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}


def shipped(section: str) -> Any:
    config = zenoh.Config.from_file(str(REPO / "deploy" / "zenoh" / "router.json5"))
    return json.loads(config.get_json(section))


@pytest.fixture
def router() -> Iterator[str]:
    qos, low_pass = shipped("qos"), shipped("low_pass_filter")
    for item in qos["network"] + low_pass:
        assert item["interfaces"] == ["eth0"]
        item["interfaces"] = ["lo"]  # the homes' interface, in this test
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = {
        **QUIET,
        "mode": "router",
        "listen": {"endpoints": [endpoint]},
        "connect": {"endpoints": []},
        "qos": qos,
        "low_pass_filter": low_pass,
    }
    assert "downsampling" not in json.dumps(config)
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(config)))
    yield endpoint
    session.close()  # type: ignore[no-untyped-call]


def client(endpoint: str) -> zenoh.Session:
    config = {**QUIET, "mode": "client", "connect": {"endpoints": [endpoint]}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(config)))


def test_a_homes_puts_yield_to_the_clinics_and_a_huge_one_is_refused(router: str) -> None:
    hub, clinic = client(router), client(router)
    got: list[tuple[str, int, str]] = []
    sub = clinic.declare_subscriber(
        "jf/**", lambda s: got.append((str(s.key_expr), len(s.payload), str(s.priority)))
    )
    # the subscription reaches the hub through the router: a marker subscribed
    # after it arrives (declarations travel in order)
    marker: list[int] = []
    marker_sub = clinic.declare_subscriber("marker", lambda s: marker.append(1))
    try:
        wait_until(lambda: marker or hub.put("marker", b""), 30, "the clinic's subscriptions")
        # BLOCK: on a loaded machine zenoh's default (DROP) may drop a large put
        # whose fragments find the queue full; what is tested is the router's
        # refusal and priorities, not that
        block = zenoh.CongestionControl.BLOCK
        for key in (f"{HOME}/imu/thigh_right", f"{CLINIC}/imu/thigh_right"):
            hub.put(key, b"x" * 100, congestion_control=block)
            hub.put(key, b"y" * 2_000_000, congestion_control=block)  # over 1 MiB
            # an ImuBatch of 4096 samples is ~600 kB
            hub.put(key, b"z" * 500_000, congestion_control=block)
        assert wait_for(lambda: len(got) >= 5, timeout=30)
        time.sleep(0.3)  # on purpose: what else would come (an absence)
    finally:
        marker_sub.undeclare()  # type: ignore[no-untyped-call]
        sub.undeclare()  # type: ignore[no-untyped-call]
        hub.close()  # type: ignore[no-untyped-call]
        clinic.close()  # type: ignore[no-untyped-call]
    home = [(n, p) for k, n, p in got if k.startswith(HOME)]
    theirs = [(n, p) for k, n, p in got if k.startswith(CLINIC)]
    assert [n for n, _ in home] == [100, 500_000]  # the 2 MB one refused by the router
    assert [n for n, _ in theirs] == [100, 2_000_000, 500_000]  # the clinic's all pass
    assert {p for _, p in home} == {str(zenoh.Priority.DATA_LOW)}
    assert {p for _, p in theirs} == {str(zenoh.Priority.DATA)}
