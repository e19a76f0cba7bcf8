"""A joint combines each distal sample with its proximal unit's sample of the
same time (docs/contract.md §1.3), however late the bus brings the proximal's:
``process`` over simulated recordings whose proximal unit is logged late (as
separate hubs, a driver's batch_ms or a loaded machine deliver it) gives the
angles of the recording in lockstep; a proximal that stops does not stall its
joint, and what went on without it is counted."""

from __future__ import annotations

import random
from functools import cache
from pathlib import Path
from typing import Any, Literal

import msgspec
import pytest

from apps.process import process_file
from drivers.sim import Simulation, simulate
from operators.estimation import NEXT_FRACTION, PROXIMAL_WAIT_NS, EstimationCore
from operators.pairing import STOPPED_WAIT_NS
from pipeline import keys
from pipeline import session as session_mod
from pipeline.mcap_io import McapSink, iter_messages
from pipeline.messages import ImuBatch, ImuSample, JointAngle, OperatorDiag, encode

SECONDS = 20.0
Method = Literal["paper", "vqf"]


@cache
def _sim() -> Simulation:
    return simulate("squat", 1, SECONDS, camera_until_s=SECONDS / 2)


def _recording(
    tmp: Path,
    method: Method,
    *,
    late_unit: str = "thigh_right",
    late_ms: float = 0.0,
    batch_ms: float = 0.0,
    stop_s: float | None = None,
) -> tuple[Path, Path]:
    """The simulated squat as a recorder holds it (log time = arrival), with
    ``late_unit``'s messages logged ``late_ms`` (+ up to half of it, jittered)
    later, and none of them after ``stop_s``; its SESSION.toml."""
    sim = _sim()
    s = sim.session
    s = msgspec.structs.replace(s, filter=msgspec.structs.replace(s.filter, method=method))
    cfg = tmp / f"{method}.toml"
    cfg.write_text(session_mod.dumps(s))
    rng = random.Random(7)
    stop_ns = None if stop_s is None else sim.start_ns + int(stop_s * 1e9)
    events: list[tuple[int, int, str, Any]] = []
    last = 0
    for i, (arrival, key, msg) in enumerate(sim.messages(batch_ms, truth=True)):
        if isinstance(msg, ImuSample | ImuBatch) and msg.unit == late_unit:
            if stop_ns is not None and msg.t_ns > stop_ns:
                continue
            if late_ms:
                arrival += int((late_ms + rng.uniform(0, late_ms / 2)) * 1e6)
                arrival = last = max(arrival, last)  # the unit's own messages in order
        events.append((arrival, i, key, msg))
    events.sort(key=lambda e: e[:2])
    path = tmp / f"{method}-{late_unit}-{late_ms:g}-{batch_ms:g}-{stop_s}.mcap"
    with McapSink(path) as sink:
        for arrival, _, key, msg in events:
            sink.write(key, encode(msg), arrival)
    return path, cfg


def _process(tmp: Path, rec: Path, cfg: Path) -> tuple[dict[str, dict[str, float]], Path]:
    out = tmp / (rec.stem + "-out.mcap")
    return process_file(rec, cfg, out).accuracy, out


def _last_diag(out: Path) -> OperatorDiag:
    s = _sim().session
    key = keys.diag(s.site, s.subject, "estimation")
    diags = [m for m in iter_messages(out) if m.topic == key]
    assert diags, "no operator diagnostics in the output"
    return msgspec.json.decode(diags[-1].data, type=OperatorDiag)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("method", "batch_ms"), [("paper", 0.0), ("paper", 10.0), ("vqf", 0.0)]
)  # fmt: skip
def test_a_proximal_unit_40_ms_late_gives_the_angles_in_lockstep(
    tmp_path: Path, method: Method, batch_ms: float
) -> None:
    """Before: the knee 0.7 → 1.8° RMSE (paper; vqf 1.2°), the thigh held 40-60 ms
    stale while it turns at up to 200 °/s."""
    base, cfg = _recording(tmp_path, method, batch_ms=batch_ms)
    late, _ = _recording(tmp_path, method, late_ms=40.0, batch_ms=batch_ms)
    want, _ = _process(tmp_path, base, cfg)
    got, out = _process(tmp_path, late, cfg)
    for joint in ("knee_right", "ankle_right"):
        w, g = want[f"{joint}/fused"], got[f"{joint}/fused"]
        # answered from the start but for the wait the camera's first frames decide
        # (``supervisor.init = "auto"``: the camera present at the joint's first sample)
        assert g["n"] > 0.9 * w["n"], joint
        assert abs(g["rmse_deg"] - w["rmse_deg"]) < 0.2, (joint, w["rmse_deg"], g["rmse_deg"])
    assert _last_diag(out).bad.get("proximal_late_held", 0) == 0  # all within the wait


@pytest.mark.slow
def test_a_distal_unit_late_meets_the_proximal_of_its_time(tmp_path: Path) -> None:
    """The shank 40 ms late: the knee's distal late (its thigh ahead, taken at
    the shank's times) and the ankle's proximal late. Before: knee 0.72 → 1.32°,
    ankle 0.74 → 1.34°."""
    base, cfg = _recording(tmp_path, "paper")
    late, _ = _recording(tmp_path, "paper", late_unit="shank_right", late_ms=40.0)
    want, _ = _process(tmp_path, base, cfg)
    got, _ = _process(tmp_path, late, cfg)
    for joint in ("knee_right", "ankle_right"):
        w, g = want[f"{joint}/fused"]["rmse_deg"], got[f"{joint}/fused"]["rmse_deg"]
        assert abs(g - w) < 0.2, (joint, w, g)


@pytest.mark.parametrize("method", ["paper", "vqf"])
def test_a_proximal_unit_that_stops_does_not_stall_its_joint(
    tmp_path: Path, method: Method
) -> None:
    """The thigh's samples stop at 12 s: the knee goes on with its latest held,
    to the shank's last sample, those samples counted; the ankle never waits."""
    rec, cfg = _recording(tmp_path, method, stop_s=12.0)
    _, out = _process(tmp_path, rec, cfg)
    sim = _sim()
    shank = [m.t_ns for m in sim.imu["shank_right"]]
    knee = [m for m in iter_messages(out) if m.topic.endswith("/angle/knee_right/fused")]
    assert knee, "no fused knee angle"
    times = [msgspec.json.decode(m.data)["t_ns"] for m in knee]
    assert times[-1] == shank[-1]
    # each sample answered once it is PROXIMAL_WAIT_NS ahead of the thigh's last, not later
    lag = [m.log_ns - t for m, t in zip(knee, times, strict=True) if t > shank[-1] - 4e9]
    assert max(lag) < PROXIMAL_WAIT_NS + 20_000_000
    thigh_last = max(m.t_ns for m in sim.imu["thigh_right"] if m.t_ns <= sim.start_ns + 12e9)
    # the shank's samples after the thigh's last, each counted once, but those
    # before its next was due (its interval on: NEXT_FRACTION)
    after = sum(1 for t in shank if t > thigh_last)
    thigh = [m.t_ns for m in sim.imu["thigh_right"]]
    interval = (thigh[-1] - thigh[0]) / (len(thigh) - 1)
    due = sum(1 for t in shank if t >= thigh_last + NEXT_FRACTION * interval)
    assert after > 1000
    assert due - 1 <= _last_diag(out).bad.get("proximal_late_held", 0) <= after


def test_what_waits_at_the_end_is_stepped(tmp_path: Path) -> None:
    """The thigh's last 50 ms are missing (less than the wait): the shank's last
    samples still wait when the recording ends, and ``close`` steps them."""
    sim = _sim()
    end_s = (sim.imu["shank_right"][-1].t_ns - sim.start_ns) / 1e9 - 0.05
    rec, cfg = _recording(tmp_path, "paper", stop_s=end_s)
    _, out = _process(tmp_path, rec, cfg)
    knee = [m for m in iter_messages(out) if m.topic.endswith("/angle/knee_right/fused")]
    assert msgspec.json.decode(knee[-1].data)["t_ns"] == sim.imu["shank_right"][-1].t_ns
    assert _last_diag(out).bad.get("proximal_late_held", 0) > 0


def test_what_waits_when_every_unit_stops_goes_on_the_receive_clock() -> None:
    """Live, no sample comes after the last ones (the session stopped, its hub
    gone): what waits for the thigh goes STOPPED_WAIT_NS after it came, by the
    adapter's tick (the receive clock), not only at ``close``; a stall of a few
    hundred ms (a loaded machine) lets nothing go before its proximal's."""
    sim = _sim()
    s = sim.session
    s = msgspec.structs.replace(s, filter=msgspec.structs.replace(s.filter, method="paper"))
    core = EstimationCore("estimation", s, persist=False)
    end_ns = sim.start_ns + 2_000_000_000
    imu = [(a, m) for a, _, m in sim.events() if isinstance(m, ImuSample) and m.t_ns < end_ns]
    thigh = [m.t_ns for _, m in imu if m.unit == "thigh_right"]
    shank = [m.t_ns for _, m in imu if m.unit == "shank_right"]
    last_arrival = 0
    for arrival, msg in imu:
        if msg.unit == "thigh_right" and msg.t_ns >= thigh[-3]:
            continue  # the thigh's last three never come
        core.step("", msg, arrival)
        last_arrival = arrival
    waiting = len(core._units["shank_right"].held)
    assert waiting > 0
    assert not core.tick(last_arrival + 3 * PROXIMAL_WAIT_NS)
    out = core.tick(last_arrival + STOPPED_WAIT_NS + 1)
    knee = [m for k, m in out if k.endswith("/angle/knee_right/fused")]
    assert isinstance(knee[-1], JointAngle) and knee[-1].t_ns == shank[-1]
    assert len(knee) == waiting and core.rejected["proximal_late_held"] == waiting
