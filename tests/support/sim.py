"""The simulator (drivers/sim) through the estimation, as a recorder would hold
it: records for the report tests, the default demo's recording, and a clinic
session file for the clinic's index and web tests."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import msgspec

from drivers.sim import Simulation, simulate
from operators.estimation import EstimationCore
from pipeline import keys
from pipeline import session as session_file
from pipeline.mcap_io import McapSink
from pipeline.messages import CalibState, encode
from tests.support.squat import Record, write_mcap


def sim_records(sim: Simulation) -> list[Record]:
    """What a recorder would hold: the sensors as they arrived, every output of
    the estimation logged at the arrival of the input that produced it, the truth."""
    s = sim.session
    s = msgspec.structs.replace(
        s, supervisor=msgspec.structs.replace(s.supervisor, camera_operator="")
    )
    core = EstimationCore("estimation", s, persist=False)
    imu_key = {u: keys.imu(s.site, s.subject, u) for u in s.units}
    skel_key = keys.skeleton(s.site, s.subject, sim.camera_name)
    records: list[Record] = []
    for arrival, kind, msg in sim.events():
        key = imu_key[msg.unit] if kind == "imu" else skel_key  # type: ignore[union-attr]
        records.append((arrival, key, msg))
        records += [(arrival, k, m) for k, m in core.step(key, msg, arrival)]  # type: ignore[misc]
    records += [(arrival, k, m) for k, m in core.close()]  # type: ignore[misc]
    for joint, truth in sim.truth.items():
        records += [(m.t_ns + 1_000_000, keys.truth(s.site, s.subject, joint), m) for m in truth]
    records.sort(key=lambda r: r[0])
    return records


def demo_recording(task: str, path: Path, *, duration_s: float = 60.0) -> tuple[Simulation, Path]:
    """The default demo's session for ``task``, with its session recorded."""
    sim = simulate(task, 1, duration_s, camera_until_s=duration_s / 2)  # type: ignore[arg-type]
    meta = {
        "jointflow": {"writer": "jointflow demo"},
        "jointflow.session": {"path": "session.toml", "text": session_file.dumps(sim.session)},
    }
    return sim, write_mcap(path, sim_records(sim), meta)


DAY_NS = 86_400 * 10**9


Calibration = list[tuple[str, CalibState]]


def write_session(
    path: Path,
    *,
    start_ns: int,
    site: str,
    subject: str,
    seed: int = 0,
    duration_s: float = 20.0,
    camera: bool = False,
    calibration: Sequence[tuple[str, CalibState]] = (),
    metadata: dict[str, dict[str, str]] | None = None,
    task: str = "squat",
) -> Calibration:
    """A simulated session recorded at ``path``; returns the last CalibState
    of each ``calib/`` key (what a later session's startup query gets)."""
    sim = simulate(
        task,  # type: ignore[arg-type]
        seed,
        duration_s,
        camera_until_s=None if camera else 0.0,
        start_ns=start_ns,
        site=site,
        subject=subject,
    )
    s = sim.session
    s = msgspec.structs.replace(
        s, supervisor=msgspec.structs.replace(s.supervisor, camera_operator="")
    )
    core = EstimationCore("estimation", s, persist=False)
    meta = metadata or {
        "jointflow.session": {"path": "session.toml", "text": session_file.dumps(s)}
    }
    last: dict[str, CalibState] = {}
    with McapSink(path, metadata=meta) as sink:
        for key, c in calibration:  # the startup query's replies, as a hub records them
            sink.write(key, encode(c), start_ns - 10**6)
            core.step(key, c, start_ns - 10**6)
        imu_key = {u: keys.imu(s.site, s.subject, u) for u in s.units}
        skel_key = keys.skeleton(s.site, s.subject, sim.camera_name)
        arrival = start_ns
        for arrival, kind, msg in sim.events():
            key = imu_key[msg.unit] if kind == "imu" else skel_key  # type: ignore[union-attr]
            sink.write(key, encode(msg), arrival)
            for k, m in core.step(key, msg, arrival):
                sink.write(k, m if isinstance(m, bytes) else encode(m), arrival)
                if isinstance(m, CalibState):
                    last[k] = m
        for k, m in core.close():
            sink.write(k, m if isinstance(m, bytes) else encode(m), arrival)
            if isinstance(m, CalibState):
                last[k] = m
    return sorted(last.items())
