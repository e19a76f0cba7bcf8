"""Router access control of the shipped router.json5, per subject (issue 8 item 4).

A real router process runs deploy/zenoh/router.json5 on 127.0.0.1 (only the
certificate directory and the port changed). Sessions use the shipped
configurations: the clinic server (clinic-server.json5, a client) and two home
hubs (home-hub.json5, peers): subject A = s-0412 at home-0412, subject B =
s-0977 at home-0977, each with its own certificate.

zenoh's denial is silent, so a refusal is never shown by waiting alone: every
refused operation is followed by an allowed one on the same path (a marker),
and the refused one is checked once the marker has arrived. The links are
reliable and FIFO, so had the refused message passed it would have been there
first. Each refusal also has its positive control (the same operation by the
owner, or by the clinic, passes).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
import zenoh

from tests.support import wait_until
from tests.support.zenoh_deploy import (
    CLINIC_SITE,
    CN_B,
    SITE_A,
    SITE_B,
    SUBJECT_A,
    SUBJECT_B,
    Certs,
    Inbox,
    drop,
    make_certs,
    matching,
    open_shipped,
    shipped_network,
    wait_connected,
)

A = f"jf/{SITE_A}/{SUBJECT_A}"  # subject A's own prefix
B = f"jf/{SITE_B}/{SUBJECT_B}"
DEADLINE_S = 5.0
BURSTS, BURST_N = 15, 200


@dataclass
class Net:
    router_zid: str
    clinic: zenoh.Session
    hub_a: zenoh.Session
    hub_b: zenoh.Session
    endpoint: str
    certs: Certs


@pytest.fixture(scope="module")
def net(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Net]:
    tmp = tmp_path_factory.mktemp("acl")
    certs = make_certs(tmp / "certs")
    machines = [("clinic-server", None), ("home-hub", None), ("home-hub", CN_B)]
    with shipped_network(tmp, certs, "router", machines) as n:
        yield Net(n.router_zid, *n.sessions, n.endpoint, certs)


def put_until(session: zenoh.Session, key: str, done: Callable[[], object]) -> float:
    """Publish ``key`` until ``done()``: declarations take a moment to reach the
    router, so a first sample may precede the route."""
    return wait_until(lambda: done() or session.put(key, b"{}"), DEADLINE_S, f"{key} to arrive")


def test_broad_clinic_subscription_sees_every_allowed_sample(net: Net) -> None:
    """The clinic subscribes to jf/** only (the recorder's default): every
    sample a home hub publishes on its own keys arrives, each once, also from
    publishers the hub declares after the clinic subscribed. Without the
    router's "hub-hears-subscribers" rule, 3 to 6 of 12 such bursts were lost
    in part or whole (zenoh 1.10), so BURSTS bursts catch that with a
    probability above 99.9 %."""
    inbox = Inbox()
    sub = net.clinic.declare_subscriber("jf/**", inbox)
    lossy: dict[str, int] = {}
    try:
        put_until(net.hub_a, f"{A}/diag/warmup", lambda: inbox.has(f"{A}/diag/warmup"))
        t0 = time.monotonic()
        for burst in range(BURSTS):
            key = f"{A}/imu/unit{burst}"
            pub = net.hub_a.declare_publisher(
                key,
                reliability=zenoh.Reliability.RELIABLE,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            for i in range(BURST_N):
                pub.put(str(i).encode())
            with contextlib.suppress(TimeoutError):
                wait_until(
                    lambda key=key: len(inbox.matching(key)) >= BURST_N, 0.5, "a whole burst"
                )  # type: ignore[misc]
            if len(inbox.matching(key)) != BURST_N:
                lossy[key] = len(inbox.matching(key))
            drop(pub)
        took = time.monotonic() - t0
        print(f"{BURSTS} bursts of {BURST_N} from new publishers: {took:.2f} s, lossy {lossy}")
        assert lossy == {}
    finally:
        drop(sub)


def test_hub_does_not_learn_other_subjects_subscriptions(
    net: Net, tmp_path_factory: pytest.TempPathFactory
) -> None:
    """The declarations the hubs are told of (hub-hears-subscribers) do not
    include another subject's: B subscribes to its keys, and a publisher A
    declares on B's keys finds no one listening (a router of its own, so that
    no clinic subscription is there to match). What A is told of are the
    clinic's subscriptions (docs/security.md)."""
    tmp = tmp_path_factory.mktemp("leak")
    machines = [("home-hub", None), ("home-hub", CN_B)]
    with shipped_network(tmp, net.certs, "router", machines) as n:
        a, b = n.sessions
        sb = b.declare_subscriber(f"{B}/**", lambda s: None)
        pb = b.declare_publisher(f"{B}/imu/probe")
        wait_until(lambda: matching(pb), DEADLINE_S, "B's own subscriber")
        pa = a.declare_publisher(f"{B}/imu/probe")
        # on purpose: an absence, no condition to wait for; A would be told
        # within this time, as B was (the same router, declared after B's)
        time.sleep(0.2)
        assert not matching(pa)
        drop(pa, pb, sb)


def test_broad_clinic_liveliness_subscription_sees_hub_tokens(net: Net) -> None:
    seen = Inbox()
    sub = net.clinic.liveliness().declare_subscriber("jf/**", seen, history=True)
    token = net.hub_a.liveliness().declare_token(f"{A}/alive/imu-thigh")
    try:
        wait_until(lambda: seen.has(f"{A}/alive/imu-thigh"), DEADLINE_S, "A's token")
    finally:
        drop(token, sub)


FORBIDDEN_PUTS = [
    f"{B}/imu/thigh_right",  # subject B's own keys
    f"jf/{SITE_A}/{SUBJECT_B}/imu/thigh_right",  # B's subject at A's site
    f"jf/{CLINIC_SITE}/{SUBJECT_B}/calib/knee_right",  # B's calibration
    f"jf/{CLINIC_SITE}/{SUBJECT_A}/calib/knee_right",  # A's calibration at the clinic (read only)
    f"jf/{CLINIC_SITE}/{SUBJECT_A}/imu/thigh_right",  # A's subject, another site
    "jf/other",  # outside the key scheme
]


def test_hub_a_cannot_publish_outside_its_keys(net: Net) -> None:
    clinic, owner = Inbox(), Inbox()
    subs = [net.clinic.declare_subscriber("jf/**", clinic)]
    subs.append(net.hub_b.declare_subscriber(f"{B}/**", owner))
    marker = f"{A}/diag/marker-put"
    try:
        # control: B's own publication reaches the clinic
        put_until(net.hub_b, f"{B}/imu/thigh_right", lambda: clinic.has(f"{B}/imu/thigh_right"))
        clinic.keys.clear()
        owner.keys.clear()  # B's own puts, delivered locally
        t0 = time.monotonic()
        for key in FORBIDDEN_PUTS:
            net.hub_a.put(key, b"forged")
        net.hub_a.put(marker, b"{}")
        wait_until(lambda: clinic.has(marker), DEADLINE_S, "the marker")
        print(f"marker after the forbidden puts: {1000 * (time.monotonic() - t0):.1f} ms")
        assert [k for k in clinic.keys if k != marker] == []
        assert owner.keys == []
    finally:
        for s in subs:
            drop(s)


def test_hub_a_cannot_read_subject_b(net: Net) -> None:
    a_got = Inbox()
    subs = [
        net.hub_a.declare_subscriber(f"{B}/**", a_got),
        net.hub_a.declare_subscriber("jf/**", a_got),
        net.hub_a.declare_subscriber(f"jf/*/{SUBJECT_B}/**", a_got),
        net.hub_a.declare_subscriber(f"jf/*/{SUBJECT_B}/calib/**", a_got),
        # last, the allowed one: when it works, the others were declared before it
        net.hub_a.declare_subscriber(f"jf/*/{SUBJECT_A}/calib/**", a_got),
    ]
    clinic = Inbox()
    subs.append(net.clinic.declare_subscriber("jf/**", clinic))
    try:
        marker = f"jf/{CLINIC_SITE}/{SUBJECT_A}/calib/marker"
        # A may read its calibration from any site: the route is up
        put_until(net.clinic, marker, lambda: a_got.has(marker))
        # B publishes its data, the clinic publishes B's calibration
        for key in (f"{B}/imu/thigh_right", f"{B}/angle/knee_right/fused"):
            put_until(net.hub_b, key, lambda key=key: clinic.has(key))  # type: ignore[misc]
        # what the clinic itself publishes for B (a client: the router forwards
        # client -> peer, unlike peer -> peer, so these test the rules alone)
        net.clinic.put(f"jf/{CLINIC_SITE}/{SUBJECT_B}/calib/knee_right", b"{}")
        net.clinic.put(f"{B}/angle/knee_right/fused", b"{}")
        net.clinic.put(f"{B}/calib/knee_right", b"{}")
        net.clinic.put(f"jf/{CLINIC_SITE}/{SUBJECT_A}/calib/marker2", b"{}")
        wait_until(
            lambda: a_got.has(f"jf/{CLINIC_SITE}/{SUBJECT_A}/calib/marker2"), DEADLINE_S, "marker2"
        )
        leaked = [k for k in a_got.keys if f"/{SUBJECT_B}/" in k]
        assert leaked == []
    finally:
        for s in subs:
            drop(s)


def _reply_keys(session: zenoh.Session, selector: str) -> tuple[list[str], float]:
    t0 = time.monotonic()
    keys = [str(r.ok.key_expr) for r in session.get(selector, timeout=2.0) if r.ok is not None]
    return keys, time.monotonic() - t0


def test_hub_a_cannot_query_subject_b(net: Net) -> None:
    # B serves its local recording (the catch-up queryable); the clinic serves
    # every subject's last calibration.
    qb = net.hub_b.declare_queryable(f"{B}/**", lambda q: q.reply(f"{B}/imu/thigh_right", b"{}"))

    def calib(q: zenoh.Query) -> None:
        subject = str(q.key_expr).split("/")[2]
        if subject in (SUBJECT_A, SUBJECT_B):
            q.reply(f"jf/{CLINIC_SITE}/{subject}/calib/knee_right", b"{}")

    qc = net.clinic.declare_queryable("jf/*/*/calib/**", calib)
    try:
        # controls: the clinic reaches B's queryable; each hub gets its own calibration
        wait_until(lambda: _reply_keys(net.clinic, f"{B}/**")[0], DEADLINE_S, "B's reply")
        own, own_s = _reply_keys(net.hub_a, f"jf/*/{SUBJECT_A}/calib/**")
        assert own == [f"jf/{CLINIC_SITE}/{SUBJECT_A}/calib/knee_right"]
        b_own, _ = _reply_keys(net.hub_b, f"jf/*/{SUBJECT_B}/calib/**")
        assert b_own == [f"jf/{CLINIC_SITE}/{SUBJECT_B}/calib/knee_right"]
        # refused
        for selector in (f"{B}/**", f"jf/*/{SUBJECT_B}/calib/**", "jf/**", f"jf/*/{SUBJECT_B}/**"):
            keys, took = _reply_keys(net.hub_a, selector)
            print(
                f"A asks {selector}: {keys} in {took * 1000:.0f} ms "
                f"(own calib: {own_s * 1000:.0f} ms)"
            )
            assert [k for k in keys if f"/{SUBJECT_B}/" in k] == []
    finally:
        drop(qb)
        drop(qc)


def test_hub_a_cannot_serve_subject_b(net: Net) -> None:
    """A declares a queryable on B's keys (to feed the clinic forged history):
    the clinic's query for B gets B's reply only."""
    qa = net.hub_a.declare_queryable(f"{B}/**", lambda q: q.reply(f"{B}/imu/forged", b"x"))
    qb = net.hub_b.declare_queryable(f"{B}/**", lambda q: q.reply(f"{B}/imu/thigh_right", b"{}"))
    try:
        wait_until(lambda: _reply_keys(net.clinic, f"{B}/**")[0], DEADLINE_S, "B's reply")
        # on purpose: A's declaration was sent before B's; give it the same chance
        time.sleep(0.1)
        keys, _ = _reply_keys(net.clinic, f"{B}/**")
        assert keys == [f"{B}/imu/thigh_right"]
    finally:
        drop(qa)
        drop(qb)


def test_hub_a_cannot_see_or_forge_liveliness_of_b(net: Net) -> None:
    tb = net.hub_b.liveliness().declare_token(f"{B}/alive/imu-thigh")
    a_seen = Inbox()
    la = net.hub_a.liveliness().declare_subscriber(f"{B}/**", a_seen, history=True)
    la_all = net.hub_a.liveliness().declare_subscriber("jf/**", a_seen, history=True)
    forged = net.hub_a.liveliness().declare_token(f"{B}/alive/forged")
    own = net.hub_a.liveliness().declare_token(f"{A}/alive/marker")
    clinic_seen = Inbox()
    lc = net.clinic.liveliness().declare_subscriber("jf/**", clinic_seen, history=True)
    try:
        # control: the clinic sees B's token and A's own (declared after the forged one)
        wait_until(lambda: clinic_seen.has(f"{B}/alive/imu-thigh"), DEADLINE_S, "B's token")
        wait_until(lambda: clinic_seen.has(f"{A}/alive/marker"), DEADLINE_S, "A's marker")
        assert not clinic_seen.has(f"{B}/alive/forged")
        got: list[str] = []

        def clinic_lists() -> bool:  # a get can time out on a loaded machine: ask again
            got[:] = [
                str(r.ok.key_expr)
                for r in net.clinic.liveliness().get(f"{B}/**", timeout=1.0)
                if r.ok
            ]
            return bool(got)

        wait_until(clinic_lists, DEADLINE_S, "the clinic's list of B's tokens")
        assert got == [f"{B}/alive/imu-thigh"]
        # A cannot list B's tokens
        a_list = [
            str(r.ok.key_expr) for r in net.hub_a.liveliness().get(f"{B}/**", timeout=1.0) if r.ok
        ]
        a_any = [
            str(r.ok.key_expr) for r in net.hub_a.liveliness().get("jf/**", timeout=1.0) if r.ok
        ]
        assert [k for k in a_list + a_any if k != f"{B}/alive/forged"] == [
            k for k in a_any if k.startswith(A)
        ]
        # A's liveliness subscribers saw nothing of B (its own forged token is local)
        tb2 = net.hub_b.liveliness().declare_token(f"{B}/alive/camera")
        wait_until(lambda: clinic_seen.has(f"{B}/alive/camera"), DEADLINE_S, "B's camera token")
        marker = net.clinic.liveliness().declare_token(f"jf/{CLINIC_SITE}/{SUBJECT_A}/calib/marker")
        time.sleep(0.05)  # on purpose: an absence (no condition to wait for)
        assert [k for k in a_seen.keys if k.startswith(B) and k != f"{B}/alive/forged"] == []
        drop(tb2)
        drop(marker)
    finally:
        for x in (tb, forged, own):
            drop(x)
        for s in (la, la_all, lc):
            drop(s)


def test_clinic_devices_only_publish_the_clinic_site(
    net: Net, tmp_path_factory: pytest.TempPathFactory
) -> None:
    wearable = open_shipped("wearable-hub", net.certs, net.endpoint)
    clinic = Inbox()
    sub = net.clinic.declare_subscriber("jf/**", clinic)
    try:
        wait_connected(wearable, net.router_zid)
        wearable.put(f"{A}/imu/thigh_right", b"forged")
        marker = f"jf/{CLINIC_SITE}/{SUBJECT_A}/imu/thigh_right"
        put_until(wearable, marker, lambda: clinic.has(marker))
        assert not clinic.has(f"{A}/imu/thigh_right")
    finally:
        drop(sub)
        drop(wearable)


def test_clinic_catch_up_query_must_name_the_hubs_prefix(net: Net) -> None:
    """What a broad clinic *query* hides: the router forwards a query to a hub
    only if the hub's rules include the whole selector, so the clinic's
    catch-up (docs/deployment.md) asks jf/{site}/{subject}/**, never jf/**."""
    qb = net.hub_b.declare_queryable(f"{B}/**", lambda q: q.reply(f"{B}/imu/thigh_right", b"{}"))
    try:
        wait_until(lambda: _reply_keys(net.clinic, f"{B}/**")[0], DEADLINE_S, "B's reply")
        assert _reply_keys(net.clinic, f"{B}/imu/**")[0] == [f"{B}/imu/thigh_right"]
        assert _reply_keys(net.clinic, "jf/**")[0] == []
    finally:
        drop(qb)


def test_clinic_puts_on_a_hubs_keys_do_not_reach_the_hub(net: Net) -> None:
    """The clinic's catch-up republishes what it missed on the hub's own keys
    (operators/forwarder.py): the router passes no put on its own keys to a
    hub (rule s-0412-own-out), so a hub never records its own samples twice.
    Calibrations still reach it (s-0412-calib-get), from any site, and the
    marker proves the route: sent after the refused puts, FIFO."""
    got = Inbox()
    sub = net.hub_a.declare_subscriber(f"{A}/**", got)
    sub_calib = net.hub_a.declare_subscriber(f"jf/*/{SUBJECT_A}/calib/**", got)
    try:
        first = f"jf/{CLINIC_SITE}/{SUBJECT_A}/calib/route"
        put_until(net.clinic, first, lambda: got.has(first))
        for key in (f"{A}/imu/thigh_right", f"{A}/angle/knee_right/fused", f"{A}/diag/x"):
            net.clinic.put(key, b"{}")
        own_calib = f"{A}/calib/knee_right"
        net.clinic.put(own_calib, b"{}")
        wait_until(lambda: got.has(own_calib), DEADLINE_S, "A's own calibration")
        assert [k for k in got.keys if "/calib/" not in k] == []
    finally:
        drop(sub)
        drop(sub_calib)
