"""The viewer shows batched streams (docs/deviations.md item 9) as it shows the
per-sample messages: a recording of batches becomes the same .rrd rows as the
same session recorded sample by sample, and a live batched stream reaches the
viewer whole through a view relay, and by whole batches when subscribed
directly (newest-wins: a superseded batch is all its samples missing)."""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
import zenoh
from rerun.chunk import RrdReader

from operators.viewer import ViewerCore, ViewerParams, _type_of, recording_to_rrd, stream_factory
from operators.viewrelay import VIEWED, ViewRelayCore, ViewRelayParams
from pipeline import keys
from pipeline.adapter import Node
from pipeline.core import Core
from pipeline.messages import (
    FilterDiag,
    FilterDiagBatch,
    JointAngle,
    JointAngleBatch,
    SkeletonFrame,
)
from tests.support import wait_for
from tests.support.mcap import batched
from tests.support.squat import Squat, squat_messages, write_mcap

SITE, SUBJECT = "clinic-a", "s01"
ROOT = f"jf/{SITE}/{SUBJECT}"
SQ = Squat(rate_hz=100.0, depths_knee_deg=(70.0, 90.0), camera_gap=(4.0, 6.0))
N = 10  # samples a batch


def _rows(rrd: Path, column: str = "Scalars:scalars") -> dict[str, list[Any]]:
    rows: dict[str, list[Any]] = defaultdict(list)
    for c in RrdReader(rrd).store().stream():
        if c.is_static:
            continue
        rb = c.to_record_batch()
        if column in rb.schema.names:
            rows[c.entity_path] += rb.column(rb.schema.names.index(column)).to_pylist()
    return rows


def test_batch_keys_have_their_batch_types() -> None:
    assert _type_of(f"{ROOT}/angle/knee_left/fused/batch") is JointAngleBatch
    assert _type_of(f"{ROOT}/truth/knee_left/batch") is JointAngleBatch
    assert _type_of(f"{ROOT}/diag/est/filter/knee_left/batch") is FilterDiagBatch
    assert _type_of(f"{ROOT}/angle/knee_left/fused") is JointAngle
    assert _type_of(f"{ROOT}/diag/est/filter/knee_left") is FilterDiag
    assert _type_of(f"{ROOT}/skeleton/kinect0") is SkeletonFrame
    for other in ("skeleton/kinect0/batch", "calib/knee_left/batch", "imu/thigh/batch"):
        assert _type_of(f"{ROOT}/{other}") is None, other
    # the relay rings the batch keys too
    assert {"angle/*/*/batch", "truth/*/batch", "diag/*/filter/*/batch"} <= set(VIEWED)


@pytest.mark.slow
def test_a_recording_of_batches_gives_the_rows_of_its_samples(tmp_path: Path) -> None:
    records = squat_messages(SQ, seed=2, with_imu=False)
    kinds = {keys.parse(k).kind for _, k, _ in records}
    grouped = batched(records, N)
    assert sum(keys.parse(k).batch for _, k, _ in grouped) > 1000
    assert len(grouped) < len(records) / 3
    a = write_mcap(tmp_path / "samples.mcap", records)
    b = write_mcap(tmp_path / "batches.mcap", grouped)
    recording_to_rrd(a, tmp_path / "a.rrd")
    started = time.perf_counter()
    assert recording_to_rrd(b, tmp_path / "b.rrd") == len(grouped)
    elapsed = time.perf_counter() - started
    ra, rb = _rows(tmp_path / "a.rrd"), _rows(tmp_path / "b.rrd")
    fused = f"/{ROOT}/angle/knee_left/fused"
    samples = sum(1 for _, k, _ in records if "/" + k == fused)
    assert len(rb[fused]) == samples > 1000
    assert len(rb[f"{fused}/plus_2sigma"]) == len(rb[f"{fused}/minus_2sigma"]) == samples
    for kind in ("angle", "truth", "calib"):
        assert kind in kinds and any(f"/{kind}/" in e for e in rb), kind
    # every curve (sources, band, truth, calibration, mode, presence): the same rows
    assert {e: sorted(v) for e, v in ra.items()} == {e: sorted(v) for e, v in rb.items()}
    ta, tb = _rows(tmp_path / "a.rrd", "TextLog:text"), _rows(tmp_path / "b.rrd", "TextLog:text")
    events = tb[f"/{ROOT}/calib/knee_left/events"]
    assert any("rejected" in str(e) for e in events)  # from the FilterDiagBatch's column
    assert {e: sorted(map(str, v)) for e, v in ta.items()} == {
        e: sorted(map(str, v)) for e, v in tb.items()
    }
    assert elapsed < 5.0


class _Estimation(Core):
    """Stands for the estimation: publishes a subject's angles."""

    def outputs(self) -> Sequence[str]:
        return [f"{ROOT}/angle/*/*", f"{ROOT}/angle/*/*/batch", f"{ROOT}/truth/*/batch"]


def _publish_batches(host: Any, n_batches: int, *, period_s: float) -> int:
    """``n_batches`` batches of N samples on fused, truth and filter diag; returns
    the samples published."""
    t0 = time.time_ns()
    fused = keys.batch(keys.angle(SITE, SUBJECT, "knee_left", "fused"))
    truth = keys.batch(keys.truth(SITE, SUBJECT, "knee_left"))
    diag = keys.batch(keys.diag(SITE, SUBJECT, "estimation", "filter", "knee_left"))
    for b in range(n_batches):
        ts = [t0 + (b * N + i) * 1_000_000 for i in range(N)]
        a = [0.001 * (b * N + i) for i in range(N)]
        host.publish(fused, JointAngleBatch.of("knee_left", "fused", ts, a, [1e-4] * N))
        host.publish(truth, JointAngleBatch.of("knee_left", "truth", ts, a))
        rejected = [i == 3 for i in range(N)] if b % 10 == 0 else []
        y = [0.01] * N
        host.publish(
            diag,
            FilterDiagBatch.of("knee_left", "accel", "inertial", ts, y, y, y, rejected),
        )
        time.sleep(period_s)  # on purpose: the rate
    return 3 * n_batches * N


def _viewer(tmp_path: Path, relay: str | None) -> ViewerCore:
    params = ViewerParams(site=SITE, subject=SUBJECT, relay=relay)
    rrd = str(tmp_path / f"{relay}.rrd")
    return ViewerCore("viewer", params, stream_factory(save=rrd, connect=None, spawn=False))


def _finish(core: ViewerCore, viewers: Node, estimation: Node) -> None:
    viewers.stop()
    estimation.stop()
    core._rec.flush()
    core._rec.disconnect()  # the footer: the file is complete


@pytest.mark.parametrize("relayed", [True, False], ids=["relay", "direct"])
def test_a_live_batched_stream_shows_its_samples(
    session: zenoh.Session, tmp_path: Path, relayed: bool
) -> None:
    estimation = Node(session)
    host = estimation.add(_Estimation("estimation"), site=SITE, subject=SUBJECT)
    view = ViewRelayCore("view-relay", SITE, SUBJECT, ViewRelayParams())
    if relayed:
        estimation.add(view, site=SITE, subject=SUBJECT)
    viewers = Node(session)
    core = _viewer(tmp_path, "view-relay" if relayed else None)
    core.open()
    viewer = viewers.add(core, site=SITE, subject=SUBJECT)
    n_batches = 60

    def superseded() -> int:
        return sum(viewer.diagnostics().dropped.values())

    estimation.start()
    viewers.start()
    try:
        if relayed:
            assert wait_for(lambda: view.relay is not None and view.relay.active)
            relay = view.relay
        total = _publish_batches(host, n_batches, period_s=0.003)
        assert wait_for(lambda: core.received + N * superseded() >= total)
        time.sleep(0.1)  # on purpose: nothing more may come (an absence)
        lost = superseded()
    finally:
        _finish(core, viewers, estimation)
    # a message on the viewer is a batch of N samples: received counts samples
    assert core.received + N * lost == total
    assert core.batches == 3 * n_batches - lost
    rows = _rows(tmp_path / f"{core.params.relay}.rrd")
    fused = f"/{ROOT}/angle/knee_left/fused"
    if relayed:
        assert relay is not None and relay.samples == 3 * n_batches
        assert lost == 0 and core.frames_missed == 0
        assert len(rows[fused]) == n_batches * N  # every sample
        degrees = [math.degrees(0.001 * i) for i in range(n_batches * N)]
        assert [v[0] for v in rows[fused]] == pytest.approx(degrees, abs=1e-12)
    else:
        assert len(rows[fused]) % N == 0 and len(rows[fused]) >= n_batches * N // 2
    assert len(rows[f"{fused}/plus_2sigma"]) == len(rows[fused])
    assert len(rows[f"/{ROOT}/truth/knee_left"]) % N == 0 and rows[f"/{ROOT}/truth/knee_left"]
    events = _rows(tmp_path / f"{core.params.relay}.rrd", "TextLog:text")
    rejected = events[f"/{ROOT}/calib/knee_left/events"]
    assert rejected and all("accel correction rejected" in str(e) for e in rejected)
    if relayed:
        assert len(rejected) == n_batches // 10
