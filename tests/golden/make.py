"""Make the golden recording (tests/golden/README.md says why and how).

    .venv/bin/python -m tests.golden.make            # writes session.mcap, session.toml
    .venv/bin/jointflow process tests/golden/session.mcap \\
        --config tests/golden/session.toml -o tests/golden/output.mcap --no-progress

The session: the simulator's squat (seed 7, 20 s, every unit at 100 Hz), the
camera there for the first 12 s and then gone, every frame late (the simulator's 60-120 ms), and one
frame at 6 s whose shank and foot are turned 25° about the knee: its segment
lengths stay right, so only the filter's innovation gate can refuse it. The
shank's samples come one per message, the foot's as 50 ms ImuBatch (both IMU
paths of the estimation), the thigh's one per message. Numbers are rounded
to what a sensor resolves (0.1 mm, 1e-5 m/s², 1e-6 rad/s) so that the file
stays small; the output is the estimation's own, unrounded.
"""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import numpy as np

from drivers.imu import Batcher
from drivers.sim import ImuErrors, simulate
from pipeline import keys
from pipeline import session as session_mod
from pipeline.mcap_io import McapSink
from pipeline.messages import ImuSample, SkeletonFrame, encode

HERE = Path(__file__).resolve().parent
SEED, SECONDS, CAMERA_UNTIL_S = 7, 20.0, 12.0
#: the frame turned (the first captured at or after this) and by how much
OUTLIER_S, OUTLIER_DEG = 6.0, 25.0
#: the unit whose samples travel as ImuBatch, and the batch length
BATCHED_UNIT, BATCH_NS = "foot_right", 50_000_000


def turned(frame: SkeletonFrame, degrees: float) -> SkeletonFrame:
    """``frame`` with ankle_right and foot_right turned about knee_right, about
    the subject's right axis (hip_left -> hip_right): the lengths of the shank
    and the foot stay, the knee angle changes by ``degrees``."""
    j = {k: np.asarray(v, dtype=np.float64) for k, v in frame.joints.items()}
    axis = j["hip_right"] - j["hip_left"]
    axis /= np.linalg.norm(axis)
    a = math.radians(degrees)
    knee = j["knee_right"]
    moved = dict(frame.joints)
    for name in ("ankle_right", "foot_right"):
        v = j[name] - knee  # Rodrigues' rotation of v about axis
        r = (
            v * math.cos(a)
            + np.cross(axis, v) * math.sin(a)
            + axis * axis.dot(v) * (1 - math.cos(a))
        )
        moved[name] = (float(knee[0] + r[0]), float(knee[1] + r[1]), float(knee[2] + r[2]))
    return msgspec.structs.replace(frame, joints=moved)


def rounded_frame(frame: SkeletonFrame) -> SkeletonFrame:
    joints = {k: (round(v[0], 4), round(v[1], 4), round(v[2], 4)) for k, v in frame.joints.items()}
    return msgspec.structs.replace(frame, joints=joints)


def rounded_sample(m: ImuSample) -> ImuSample:
    a, g = m.acc_m_s2, m.gyr_rad_s
    return msgspec.structs.replace(
        m,
        acc_m_s2=(round(a[0], 5), round(a[1], 5), round(a[2], 5)),
        gyr_rad_s=(round(g[0], 6), round(g[1], 6), round(g[2], 6)),
    )


def main() -> None:
    sim = simulate(
        "squat",
        SEED,
        SECONDS,
        camera_until_s=CAMERA_UNTIL_S,
        imu_errors=ImuErrors(rate_hz=(100.0, 100.0)),
        site="golden",
        subject="g01",
    )
    # the paper's method, the reference mode (docs/contract.md §1.7): its figures pinned
    s = msgspec.structs.replace(
        sim.session, filter=msgspec.structs.replace(sim.session.filter, method="paper")
    )
    (HERE / "session.toml").write_text(session_mod.dumps(s))
    events: list[tuple[int, int, str, bytes]] = []
    for unit, raw in sim.imu.items():
        samples = [rounded_sample(m) for m in raw]
        key = keys.imu(s.site, s.subject, unit)
        if unit != BATCHED_UNIT:
            events += [(m.t_ns + 1_000_000, 0, key, encode(m)) for m in samples]
            continue
        batcher = Batcher(unit, BATCH_NS)
        batches = [b for m in samples if (b := batcher.add(m, 0)) is not None]
        last = batcher.flush()
        if last is not None:
            batches.append(last)
        bkey = keys.batch(key)
        events += [(b.ts_ns[0] + BATCH_NS + 1_000_000, 0, bkey, encode(b)) for b in batches]
    outlier_ns = sim.start_ns + int(OUTLIER_S * 1e9)
    outlier_done = False
    skel = keys.skeleton(s.site, s.subject, sim.camera_name)
    for arrival, captured in sim.camera:
        frame = rounded_frame(captured)
        if not outlier_done and frame.t_ns >= outlier_ns:
            frame = turned(frame, OUTLIER_DEG)
            outlier_done = True
        events.append((arrival, 1, skel, encode(frame)))
    events.sort(key=lambda e: (e[0], e[1]))
    with McapSink(HERE / "session.mcap") as sink:
        for arrival, _, key, payload in events:
            sink.write(key, payload, arrival)


if __name__ == "__main__":
    main()
