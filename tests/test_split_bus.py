"""The split operators on the bus give the composed estimation's angles (issue 17 item 3).

One isolated in-memory zenoh session, as one machine's process: accel-angle,
gyro-integrator, kinect-angle and the fusion, built by their registered kinds,
each on its adapter. tests/golden/session.mcap is published on its keys in
log-time order, as ``jointflow process`` feeds the composed estimation. Across
an operator's inputs the adapter keeps arrival order only within a batch
(docs/contract.md §4), and the camera angles make one hop more than the IMU
samples, so before each message the test waits until every operator that
takes the previous one has received it, and the fusion the camera angles of
the previous frame. With that order the comparison is exact: every angle,
filter diagnostic and calibration of the split equals ``process``'s.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import pytest
import zenoh

from apps.process import process_file
from pipeline import keys
from pipeline.adapter import Host, Node
from pipeline.core import Context
from pipeline.mcap_io import iter_messages
from pipeline.messages import SkeletonFrame, decode
from pipeline.registry import factory
from pipeline.session import load
from tests.golden.compare import GOLDEN, by_topic, plain
from tests.support import wait_until

SESSION = GOLDEN / "session.toml"
RECORDING = GOLDEN / "session.mcap"
#: operator name -> kind and params (the fusion: no calibration store, as ``process``)
OPERATORS = {
    "accel-angle": ("accel-angle", {}),
    "gyro-integrator": ("gyro-integrator", {}),
    "kinect-angle": ("kinect-angle", {}),
    "fusion": ("fusion", {"persist": False}),
}
#: which operators take a message of each key kind
TAKERS = {"imu": ("accel-angle", "gyro-integrator", "fusion"), "skeleton": ("kinect-angle",)}


class Outputs:
    """The estimation's output keys (angle/, calib/, diag/*/filter/) as they arrive."""

    def __init__(self) -> None:
        self.by_key: dict[str, list[Any]] = defaultdict(list)
        self.lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        p = keys.parse(key)
        if p.kind in ("angle", "calib") or (p.kind == "diag" and len(p.rest) == 3):
            with self.lock:
                self.by_key[key].append(plain(key, sample.payload.to_bytes()))

    def count(self, key: str) -> int:
        with self.lock:
            return len(self.by_key.get(key, ()))


def _replay(hosts: dict[str, Host], session: zenoh.Session, twin: Any) -> int:
    """Publish the recording, each message once the previous one is in."""
    pubs: dict[str, zenoh.Publisher] = {}
    want: Counter[str] = Counter()
    n = 0
    for m in iter_messages(RECORDING):
        pub = pubs.get(m.topic)
        if pub is None:
            pub = pubs[m.topic] = session.declare_publisher(
                m.topic,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
        pub.put(m.data)
        n += 1
        kind = keys.parse(m.topic).kind
        for name in TAKERS[kind]:
            want[name] += 1
        if kind == "skeleton":  # the camera angles kinect-angle gives the fusion
            frame = decode(SkeletonFrame, m.data)
            want["fusion"] += len(list(twin.step(m.topic, frame, m.log_ns)))
        wait_until(
            lambda: all(hosts[h].received >= c for h, c in want.items()),
            10,
            f"message {n}",
            period=0.0001,
        )
    for pub in pubs.values():
        pub.undeclare()  # type: ignore[no-untyped-call]
    return n


@pytest.mark.slow
def test_split_operators_give_the_composed_estimation_exactly(
    session: zenoh.Session, tmp_path: Path
) -> None:
    composed = tmp_path / "composed.mcap"
    s = load(SESSION)
    estimation = factory("estimation")  # answering each ImuBatch, as live (not BATCH_OUT_S)
    t0 = time.monotonic()
    process_file(RECORDING, SESSION, composed, site=s.site, subject=s.subject,
                 factory=lambda ctx: estimation("estimation", {"persist": False}, ctx))  # fmt: skip
    t_process = time.monotonic() - t0
    topics = by_topic(composed)
    counters = [m for k, v in topics.items() if k.endswith("/diag/estimation") for _, m in v]
    want = {
        k.replace("/diag/estimation/filter/", "/diag/fusion/filter/"): [m for _, m in v]
        for k, v in topics.items()
        if not k.endswith("/diag/estimation")  # the operator's counters: compared below
    }

    ctx = Context(s.site, s.subject, str(SESSION), str(GOLDEN), str(tmp_path / "state"))
    cores = {n: factory(kind)(n, dict(params), ctx) for n, (kind, params) in OPERATORS.items()}
    twin = factory("kinect-angle")("twin", {}, ctx)
    outputs = Outputs()
    sub = session.declare_subscriber(keys.subject_all(s.site, s.subject), outputs)
    node = Node(session)
    hosts = {n: node.add(c, site=s.site, subject=s.subject) for n, c in cores.items()}
    node.start()
    t0 = time.monotonic()
    try:
        n = _replay(hosts, session, twin)
    finally:
        node.stop()
    t_bus = time.monotonic() - t0
    # the fusion's last calibrations (at close) are in too
    total = sum(len(v) for v in want.values())
    wait_until(lambda: sum(outputs.count(k) for k in want) >= total, 5, "the outputs")
    sub.undeclare()  # type: ignore[no-untyped-call]

    got = dict(outputs.by_key)
    assert sorted(got) == sorted(want)
    for key, msgs in want.items():
        assert got[key] == msgs, key  # exact: the same floats, not only within 1e-9
    fused = sum(len(v) for k, v in want.items() if "/fused" in k)
    print(
        f"{n} messages: process {t_process:.1f} s, split on the bus {t_bus:.1f} s; "
        f"{len(want)} topics, {fused} fused messages equal"
    )
    # nothing was refused or dropped on the way, and the camera PC refused the
    # frames the composed estimation refused, for the same reasons
    for name, h in hosts.items():
        assert not h.bad and not h.dropped, (name, h.bad, h.dropped)
    composed_bad = counters[-1]["bad"]
    checks = {k: v for k, v in composed_bad.items() if k.startswith("camera_")
              and k not in ("camera_too_late", "camera_reinit")}  # fmt: skip
    assert checks and cores["kinect-angle"].rejected == checks
    assert cores["fusion"].rejected["camera_refused"] == sum(checks.values())
