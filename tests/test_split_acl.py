"""deploy/split.toml and its router: skeletons never leave the Kinect PC (issue 17 item 3).

A real router process runs the shipped router file on 127.0.0.1 (only the
certificates' directory and the port changed); the machines' sessions use
their shipped zenoh files (clinic-server.json5, kinect-pc.json5,
wearable-hub.json5) and certificates. The Kinect PC runs its operators of
deploy/split.toml (the simulated camera and kinect-angle) on its session, as
``jointflow up split.toml --machine kinect-pc`` does.

With deploy/zenoh/split-router.json5 the clinic receives the camera angles and
no skeleton, whatever it subscribes to; the Kinect PC is never told of a
subscription to its skeletons, so zenoh there never sends one. zenoh's
denial is silent, so the angles are the marker: each is computed from a
frame published before it on the same session, and the links are reliable
and FIFO, so a skeleton that passed would have arrived first. The control:
with deploy/zenoh/router.json5 (the composed clinic's, which lets clinic
devices publish every key of the clinic's site) the same subscriptions get
the skeletons.
"""

from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from pipeline import dataflow, keys
from pipeline.adapter import Node
from tests.support import wait_until
from tests.support.zenoh_deploy import (
    DEPLOY,
    ZENOH_DIR,
    Certs,
    Inbox,
    drop,
    make_certs,
    matching,
    shipped_network,
)

SITE, SUBJECT = "clinic-a", "s-0977"  # deploy/split.toml's
P = f"jf/{SITE}/{SUBJECT}"
SKELETONS = "jf/*/*/skeleton/**"
#: camera angles to see at the clinic: a second of frames, both joints
ANGLES = 60


@dataclass
class Net:
    certs: Certs
    endpoint: str
    clinic: zenoh.Session
    kinect: zenoh.Session
    wearable: zenoh.Session


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Certs:
    return make_certs(tmp_path_factory.mktemp("split-certs"))


@contextlib.contextmanager
def network(tmp: Path, certs: Certs, router_file: str) -> Iterator[Net]:
    """The router of ``deploy/zenoh/{router_file}.json5`` and the three machines' sessions."""
    machines = [("clinic-server", None), ("kinect-pc", None), ("wearable-hub", None)]
    with shipped_network(tmp, certs, router_file, machines) as n:
        yield Net(certs, n.endpoint, *n.sessions)


def install_split(dest: Path) -> dataflow.Loaded:
    """deploy/split.toml and its sessions, installed in ``dest``."""
    shutil.copytree(DEPLOY / "sessions", dest / "sessions")
    shutil.copy(DEPLOY / "split.toml", dest / "split.toml")
    return dataflow.load(dest / "split.toml")


def test_only_the_kinect_pc_takes_skeletons() -> None:
    """The dataflow is valid, and no operator of another machine has an input
    on a skeleton key: the fusion takes the camera's angles."""
    cores = dataflow.validate(dataflow.load(DEPLOY / "split.toml"))
    takers = {
        (machine, core.name)
        for machine, built in cores.items()
        for core in built
        for inp in core.inputs()
        if keys.intersects(inp.keyexpr, SKELETONS)
    }
    assert takers == {("kinect-pc", "kinect-angle")}
    fusion = next(c for c in cores["clinic-server"] if c.name == "fusion")
    assert any(keys.intersects(i.keyexpr, f"{P}/angle/knee_right/camera") for i in fusion.inputs())


def test_no_rule_of_the_split_router_lets_a_skeleton_through() -> None:
    """Read from the file: TLS only, deny by default, every rule an allow that
    is used, subjects by certificate; and no rule that passes data, a
    subscription or a query names a key a skeleton could be on. The one rule
    over jf/** tells the devices of the subscriptions the router holds, and
    those exclude skeletons by the others."""
    c = json.loads(str(zenoh.Config.from_file(str(ZENOH_DIR / "split-router.json5"))))
    assert c["mode"] == "router"
    assert all(e.startswith("tls/") for e in c["listen"]["endpoints"])
    assert c["transport"]["link"]["tls"]["enable_mtls"] is True
    acl = c["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert {r for p in acl["policies"] for r in p["rules"]} == set(rules)
    assert {s["id"] for s in acl["subjects"]} == {s for p in acl["policies"] for s in p["subjects"]}
    for subject in acl["subjects"]:  # by certificate only: anything else may match anyone
        named = {k for k, v in subject.items() if v is not None}
        assert named == {"id", "cert_common_names"} and subject["cert_common_names"]
    for r in rules.values():
        assert r["permission"] == "allow" and "**" not in r["key_exprs"]
        if r["flows"] == ["egress"] and r["messages"] == ["declare_subscriber"]:
            continue
        assert not [k for k in r["key_exprs"] if keys.intersects(k, SKELETONS)], r["id"]


@dataclass
class Run:
    """What the clinic received while the Kinect PC ran its operators."""

    skeletons: Inbox  # the clinic's subscriber to skeleton keys
    everything: Inbox  # ... to jf/**
    angles: Inbox  # ... to angle/**
    alive: Inbox  # ... to liveliness tokens
    local: Inbox  # the Kinect PC's own subscriber to its skeletons
    told: bool  # the Kinect PC knew of a subscriber to its skeletons beyond itself


def _camera_run(net: Net, flow: dataflow.Loaded) -> Run:
    """The clinic subscribes to skeletons, to everything, to the angles and to
    the operators' liveliness; the Kinect PC runs its operators until the
    clinic has ANGLES camera angles."""
    skeletons, everything, angles, alive, local = Inbox(), Inbox(), Inbox(), Inbox(), Inbox()
    subs = [
        net.clinic.liveliness().declare_subscriber(f"{P}/alive/*", alive),
        net.clinic.declare_subscriber(f"{P}/skeleton/**", skeletons),
        net.clinic.declare_subscriber("jf/**", everything),
        # last, an allowed one: once it is known, the others were declared before it
        net.clinic.declare_subscriber(f"{P}/angle/**", angles),
    ]
    try:
        # what the Kinect PC is told of the clinic's subscriptions (before a
        # subscriber of its own matches its skeleton key)
        probe_angle = net.kinect.declare_publisher(f"{P}/angle/knee_right/camera")
        wait_until(lambda: matching(probe_angle), 10.0, "the clinic's angle subscription")
        probe = net.kinect.declare_publisher(f"{P}/skeleton/kinect0")
        told = matching(probe)
        drop(probe_angle, probe)
        subs.append(net.kinect.declare_subscriber(f"{P}/skeleton/**", local))
        node = Node(net.kinect)
        for op in flow.machine("kinect-pc").operators:
            node.add(flow.build("kinect-pc", op), site=SITE, subject=SUBJECT)
        node.start()
        try:
            took = wait_until(lambda: len(angles.matching(f"{P}/angle/*/camera")) >= ANGLES,
                              30.0, "camera angles at the clinic")  # fmt: skip
        finally:
            node.stop()
        print(
            f"{len(angles.keys)} camera angles at the clinic in {took:.1f} s; skeletons: "
            f"{len(local.keys)} on the Kinect PC, {len(skeletons.keys)} at the clinic "
            f"(jf/**: {len(everything.keys)} samples)"
        )
        return Run(skeletons, everything, angles, alive, local, told)
    finally:
        for s in subs:
            drop(s)


def test_the_clinic_gets_angles_and_no_skeleton(certs: Certs, tmp_path: Path) -> None:
    flow = install_split(tmp_path / "etc")
    with network(tmp_path, certs, "split-router") as net:
        run = _camera_run(net, flow)
    assert len(run.local.keys) >= ANGLES // 2  # the camera did publish them, on its machine
    assert run.skeletons.keys == []
    assert run.everything.matching(SKELETONS) == []
    assert not run.told  # nobody beyond the Kinect PC is known to listen to skeletons
    assert len(run.angles.matching(f"{P}/angle/knee_right/camera")) >= ANGLES // 2 - 1
    # the camera's token, by which the fusion's supervisor knows it is there
    assert f"{P}/alive/camera" in run.alive.keys


def test_control_the_composed_clinics_router_passes_skeletons(certs: Certs, tmp_path: Path) -> None:
    """The same run under deploy/zenoh/router.json5: the clinic's skeleton
    subscription receives the frames, so the test above would see a leak."""
    flow = install_split(tmp_path / "etc")
    with network(tmp_path, certs, "router") as net:
        run = _camera_run(net, flow)
    assert run.skeletons.keys and run.told
    assert len(run.skeletons.keys) <= len(run.local.keys)


def test_the_wearable_hub_publishes_its_angles_only(certs: Certs, tmp_path: Path) -> None:
    """The wearable hub cannot forge a camera angle, a fused one or a
    calibration; its accelerometer angles pass (the marker)."""
    forged = [
        f"{P}/angle/knee_right/camera",
        f"{P}/angle/knee_right/fused",
        f"{P}/calib/knee_right",
    ]
    marker = f"{P}/angle/knee_right/accel"
    clinic = Inbox()
    with network(tmp_path, certs, "split-router") as net:
        subs = [net.clinic.declare_subscriber(f"{P}/{kind}/**", clinic)
                for kind in ("angle", "calib")]  # fmt: skip

        def forged_then_marker() -> bool:  # again until the route is up
            if clinic.matching(marker):
                return True
            for key in forged:
                net.wearable.put(key, b"{}")
            net.wearable.put(marker, b"{}")
            return False

        try:
            wait_until(forged_then_marker, 10.0, "the accel angle (the marker)")
        finally:
            for s in subs:
                drop(s)
    assert [k for k in clinic.keys if k != marker] == []
