"""The simulator: deterministic, faithful to the issue's error model."""

from __future__ import annotations

import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import drivers.sim.model as model
from drivers.sim import PLANAR_TASKS, Displacement, Options, plan, simulate, windows
from pipeline.session import dumps, loads


@pytest.mark.parametrize("task", PLANAR_TASKS)
def test_deterministic_rest_pose_and_error_ranges(task: str) -> None:
    a = simulate(task, 3, 12.0)  # type: ignore[arg-type]
    b = simulate(task, 3, 12.0)  # type: ignore[arg-type]
    assert a.imu == b.imu and a.camera == b.camera
    assert simulate(task, 4, 12.0).imu != a.imu  # type: ignore[arg-type]
    for joint, tr in a.truth.items():
        rest = a.session.joints[joint].rest_deg
        first = [x for x in tr if x.t_ns < a.start_ns + 2 * 10**9]
        assert all(abs(math.degrees(x.angle_rad) - rest) < 1e-9 for x in first)
        assert 3.0 <= abs(math.degrees(a.net_offset_rad[joint])) <= 10.0
    for u, samples in a.imu.items():
        t = np.array([s.t_ns for s in samples])
        rate = 1e9 / np.mean(np.diff(t))
        assert 99.0 <= rate <= 201.0
        assert np.std(np.diff(t)) > 0  # jitter
        acc = np.array([s.acc_m_s2 for s in samples[:100]])  # at rest: |f| ≈ g (±2 % scale)
        assert np.all(np.abs(np.linalg.norm(acc, axis=1) / 9.80665 - 1) < 0.04)
        bias = np.degrees(np.abs(a.units[u].gyro_bias_rad_s))
        assert np.all((bias >= 0.5) & (bias <= 3.0))
    lat = np.array([arr - f.t_ns for arr, f in a.camera]) * 1e-6
    assert lat.min() >= 60.0 and lat.max() <= 125.0
    assert 0.85 * 30 * 12 < len(a.camera) < 30 * 12
    arrivals = [arr for arr, _ in a.camera]
    assert arrivals == sorted(arrivals)


def test_camera_until_and_same_imu() -> None:
    a = simulate("squat", 1, 10.0)
    b = simulate("squat", 1, 10.0, camera_until_s=5.0)
    assert a.imu == b.imu
    assert all(f.t_ns < b.start_ns + 5 * 10**9 for _, f in b.camera)
    assert [f for _, f in b.camera] == [f for _, f in a.camera if f.t_ns < b.start_ns + 5 * 10**9]


def test_session_round_trips_through_toml() -> None:
    s = simulate("sit_to_stand", 1, 3.0).session
    assert loads(dumps(s)) == s


def test_messages_per_sample_and_in_batches() -> None:
    from pipeline import keys
    from pipeline.messages import ImuBatch, ImuSample, JointAngle, JointAngleBatch

    sim = simulate("squat", 2, 6.0)
    per = sim.messages()
    assert [(a, m) for a, _, m in per] == [(a, m) for a, _, m in sim.events()]
    assert {keys.parse(k).kind for _, k, _ in per} == {"imu", "skeleton"}
    with_truth = sim.messages(truth=True)
    assert sum(isinstance(m, JointAngle) for _, _, m in with_truth) == sum(
        len(v) for v in sim.truth.values()
    )
    batched = sim.messages(10.0, truth=True)
    arrivals = [a for a, _, _ in batched]
    assert arrivals == sorted(arrivals)
    imu: dict[str, list[ImuSample]] = {}
    truth: dict[str, list[JointAngle]] = {}
    for arrival, key, msg in batched:
        parsed = keys.parse(key)
        if parsed.kind == "skeleton":
            assert not parsed.batch
            continue
        assert parsed.batch
        assert isinstance(msg, (ImuBatch, JointAngleBatch))
        assert msg.ts_ns[-1] - msg.ts_ns[0] < 10_000_000
        assert arrival == msg.ts_ns[0] + 11_000_000 > msg.t_ns
        if isinstance(msg, ImuBatch):
            assert key == keys.batch(keys.imu("sim", "s01", msg.unit))
            imu.setdefault(msg.unit, []).extend(msg.items())
        else:
            assert key == keys.batch(keys.truth("sim", "s01", msg.joint))
            truth.setdefault(msg.joint, []).extend(msg.items())
    assert imu == sim.imu and truth == sim.truth
    # 100-200 Hz (interval jitter 0.3 ms) in less than 10 ms: 1 to 3 samples a batch
    sizes = {len(m.ts_ns) for _, _, m in batched if isinstance(m, ImuBatch)}
    assert sizes <= {1, 2, 3} and 2 in sizes
    with pytest.raises(ValueError, match="batch_ms"):
        sim.messages(-1.0)


def test_bench_recording_in_batches_holds_the_same_samples(tmp_path: Path) -> None:
    """apps.bench.mcap.sim_recording with batch_ms: IMU and truth on /batch
    keys only, the same samples as the per-sample recording."""
    from apps.bench.mcap import count_samples, sim_recording
    from pipeline import keys
    from pipeline.mcap_io import read_info

    d = tmp_path
    sim_recording(d / "per.mcap", seconds=2.0)
    sim_recording(d / "batch.mcap", seconds=2.0, batch_ms=10.0)
    per_msgs, per = count_samples(d / "per.mcap", "imu")
    b_msgs, batched = count_samples(d / "batch.mcap", "imu")
    assert per == batched == per_msgs and b_msgs < per_msgs / 8  # 4 units x 1 kHz, 10 ms
    assert count_samples(d / "per.mcap", "truth")[1] == count_samples(d / "batch.mcap", "truth")[1]
    topics = {c.topic for c in read_info(d / "batch.mcap").channels.values()}
    kinds = {(keys.parse(t).kind, keys.parse(t).batch) for t in topics}
    assert kinds == {("imu", True), ("truth", True), ("skeleton", False)}


@pytest.mark.parametrize(
    "task, seed, duration_s, options, steps",
    [
        ("sit_to_stand", 4, 20.0, Options(30.0, Displacement("thigh_right", at_fraction=0.5)),
         (6.7, 0.93)),
        ("walk", 2, 8.0, Options(5.0, Displacement("shank_left", at_fraction=0.5)), (2.3, 0.37)),
    ],
)  # fmt: skip
def test_windows_of_any_size_are_the_whole_session_bit_for_bit(
    monkeypatch: pytest.MonkeyPatch,
    task: str,
    seed: int,
    duration_s: float,
    options: Options,
    steps: tuple[float, float],
) -> None:
    """Issue 21, item 7: a plan evaluates any window of a session alone. Its
    generator states kept every 97 draws here (so that windows start and end
    inside the runs of draws, and carry random walks across them), windows
    of odd sizes in sequence are the whole session drawn in one go (no state
    kept inside a run: as the simulator drew it before plans), bit for bit:
    the same draws from the same states, the same elementwise arithmetic,
    running sums added in the same order; a unit displaced and the camera
    leaving mid-session. Walking too, which was evaluated ahead for the whole
    session (the demo's memory grew with --duration); its gait curves were a
    matrix product, whose rows changed in their last bits with their number."""
    monkeypatch.setattr(model, "EVERY", 10**9)
    whole = simulate(task, seed, duration_s, **vars(options))  # type: ignore[arg-type]
    monkeypatch.setattr(model, "EVERY", 97)
    session = plan(task, seed, duration_s, options)  # type: ignore[arg-type]
    for step in steps:
        spans = list(windows(session.duration_s, step))
        imu = {u: [s for a, b in spans for s in session.imu_window(u, a, b)] for u in whole.imu}
        assert imu == whole.imu
        assert [f for a, b in spans for f in session.camera_window(a, b)] == whole.camera
        truth = {
            j: [x for a, b in spans for x in session.truth_window(j, a, b)] for j in whole.truth
        }
        assert truth == whole.truth
    t0_s = 0.6 * duration_s + 0.05
    alone = session.imu_window("shank_right", t0_s, t0_s + 0.35)
    t0, t1 = whole.start_ns + round(t0_s * 1e9), whole.start_ns + round((t0_s + 0.35) * 1e9)
    assert alone and alone == [s for s in whole.imu["shank_right"] if t0 <= s.t_ns < t1]
    again = session.whole()
    assert (again.imu, again.camera, again.truth) == (whole.imu, whole.camera, whole.truth)
    assert (session.units, session.gross_errors) == (whole.units, whole.gross_errors)


# walking's case (4 s) in the slow tier: the fast tier stays under a minute
@pytest.mark.parametrize(
    "task, more", [("squat", 1_000_000), pytest.param("walk", 1_500_000, marks=pytest.mark.slow)]
)
def test_a_window_of_a_long_session_costs_what_it_costs_in_a_short_one(
    task: str, more: int
) -> None:
    """Issue 21, item 7: the simulator built every sample of every unit and
    frame of the session ahead (the demo: 661 MiB at start-up for 1200 s, 206
    MiB for 60 s; walking, 995 MiB 30 s into 1200 s). A plan keeps what must
    be fixed up front and evaluates a window on demand: planning 1200 s and
    evaluating 10 s of it takes about the memory of doing so for 150 s (here
    1.7 and 1.1 MB for the squat, whose whole session took 332 and 42 MB;
    4.9 and 3.9 MB walking, whose plan keeps its path's 50 ms grid and the
    generator's states of six units, 1.3 MB for 1200 s)."""

    def peak(duration_s: float) -> int:
        tracemalloc.start()
        try:
            opts = Options(camera_until_s=duration_s / 2)
            session = plan(task, 1, duration_s, opts)  # type: ignore[arg-type]
            t0 = duration_s / 2 - 5.0
            got = (
                session.imu_window("thigh_right", t0, t0 + 10.0),
                session.camera_window(t0, t0 + 10.0),
                session.truth_window("knee_right", t0, t0 + 10.0),
            )
            assert all(got)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    peak(20.0)  # what a first plan allocates once (caches), apart
    short, long = peak(150.0), peak(1200.0)
    assert long < short + more and long < 8_000_000, (short, long)
