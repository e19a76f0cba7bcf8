"""operators/orientation.py: the per-unit front end (VQF) and the inclination
measurement it gives the paper's filter, on signals with known answers and on
BROAD (docs/datasets.md; skipped where the data is absent)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operators.orientation import (
    P_PULL,
    FrontParams,
    FrontSource,
    UnitFront,
    front_update,
    inclination_columns,
    unit_inputs,
)
from tests.support import SHARED_DATA

G = 9.80665
A = np.array([0.0, 1.0, 0.0])  # along
N = np.array([1.0, 0.0, 0.0])  # normal
R = np.cross(N, A)  # rotation (N = A × R)


def planar_motion(
    t: np.ndarray, *, push_m_s2: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A segment swinging in its plane (φ = 40° sin) while carried back and
    forth horizontally (``push_m_s2`` at 1.3 Hz): φ, f and ω, noisy."""
    rng = np.random.default_rng(seed)
    phi = math.radians(40.0) * np.sin(2 * math.pi * 0.4 * t)
    dphi = math.radians(40.0) * 2 * math.pi * 0.4 * np.cos(2 * math.pi * 0.4 * t)
    push = push_m_s2 * np.sin(2 * math.pi * 1.3 * t)
    up = np.cos(phi)[:, None] * A + np.sin(phi)[:, None] * N
    forward = -np.sin(phi)[:, None] * A + np.cos(phi)[:, None] * N
    acc = G * up + push[:, None] * forward + rng.normal(0.0, 0.05, (len(t), 3))
    gyr = dphi[:, None] * R + rng.normal(0.0, 0.003, (len(t), 3))
    return phi, acc, gyr


def _rms_deg(x: np.ndarray) -> float:
    return float(np.degrees(np.sqrt(np.mean(np.square(x)))))


def test_translation_does_not_pull_the_inclination() -> None:
    t = np.arange(0.0, 60.0, 0.005)
    t_ns = (t * 1e9).astype(np.int64)
    phi, acc, gyr = planar_motion(t, push_m_s2=4.0)
    got, var, rate, psi = unit_inputs(UnitFront(FrontParams()), t_ns, acc, gyr, A, N, R)
    eq3 = np.arctan2(acc @ N, acc @ A)  # the paper's Eq. 3 (atan2 form) on the same samples
    late = t > 10.0  # after VQF's start-up
    assert _rms_deg((got - phi)[late]) < 1.5
    assert _rms_deg((eq3 - phi)[late]) > 10.0
    assert np.all(np.abs(psi[late]) < math.radians(1.0))  # in its plane
    assert np.allclose(var, FrontParams().r_rad2, rtol=1e-2)  # in plane: r itself
    assert _rms_deg((rate - np.gradient(phi, t))[late]) < 1.0  # deg/s


def test_rate_is_the_derivative_of_phi_out_of_plane() -> None:
    """dφ/dt = ω·k(u) for any motion, out of the plane too (u from the truth)."""
    t = np.arange(0.0, 10.0, 0.001)
    # a tumbling unit: rotation vector of three sines
    w = np.stack(
        [1.2 * np.sin(0.7 * t), 0.8 * np.cos(1.1 * t), 0.5 * np.sin(1.9 * t + 1.0)], axis=1
    )
    up = np.empty((len(t), 3))
    u = np.array([0.3, 0.9, 0.2])
    u /= np.linalg.norm(u)
    for i in range(len(t)):  # du/dt = u × ω, integrated finely (midpoint)
        up[i] = u
        if i + 1 < len(t):
            mid = u + 0.5 * 1e-3 * np.cross(u, w[i])
            u = u + 1e-3 * np.cross(mid, 0.5 * (w[i] + w[i + 1]))
            u /= np.linalg.norm(u)
    n = len(t)
    phi, var, rate, psi = (np.empty(n) for _ in range(4))
    inclination_columns(up, w, A, N, R, 1e-4, phi, var, rate, psi)
    assert float(np.ptp(psi)) > math.radians(30.0)  # it does leave the plane
    numeric = np.gradient(np.unwrap(phi), t)
    inner = slice(5, n - 5)
    assert np.max(np.abs(rate[inner] - numeric[inner])) < 1e-2
    assert np.all(var >= 1e-4)


def test_resume_equals_uninterrupted() -> None:
    t = np.arange(0.0, 20.0, 0.004)
    t_ns = (t * 1e9).astype(np.int64)
    _, acc, gyr = planar_motion(t, push_m_s2=2.0, seed=3)
    whole = unit_inputs(UnitFront(FrontParams()), t_ns, acc, gyr, A, N, R)
    runs = (slice(0, 1), slice(1, 2000), slice(2000, None))
    same = UnitFront(FrontParams())
    kept = [unit_inputs(same, t_ns[r], acc[r], gyr[r], A, N, R) for r in runs]
    first = UnitFront(FrontParams())
    parts = [unit_inputs(first, t_ns[r], acc[r], gyr[r], A, N, R) for r in runs[:2]]
    again = UnitFront(FrontParams())
    again.restore(first.snapshot())
    parts.append(unit_inputs(again, t_ns[2000:], acc[2000:], gyr[2000:], A, N, R))
    for k in range(4):
        resumed = np.concatenate([p[k] for p in parts])
        assert np.array_equal(resumed, np.concatenate([p[k] for p in kept]))
        # VQF is given its bias as it was at a batch's start (_gyro_in): the
        # same to far below any figure however the samples are batched
        assert np.allclose(resumed, whole[k], rtol=0.0, atol=1e-9)


def test_irregular_samples_are_stepped_over_their_real_interval() -> None:
    """Dropped samples and jitter: each sample turns VQF by ω over its own
    interval, so the inclination stays where the regular stream has it."""
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 40.0, 0.005)
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = rng.random(len(t) - 1) > 0.2  # a fifth lost
    t = t[keep] + rng.normal(0.0, 3e-4, int(keep.sum())) * (np.arange(int(keep.sum())) > 0)
    t = np.sort(t)
    t_ns = (t * 1e9).astype(np.int64)
    phi, acc, gyr = planar_motion(t, push_m_s2=0.0)
    got = unit_inputs(UnitFront(FrontParams()), t_ns, acc, gyr, A, N, R)[0]
    # gyro only (the accelerometer never trusted): the integral alone must hold
    slow = UnitFront(FrontParams(tau_acc_s=1e6, rest_bias=False, motion_bias=False))
    gyro_only = unit_inputs(slow, t_ns, acc, gyr, A, N, R)[0]
    assert _rms_deg(got[t > 5] - phi[t > 5]) < 1.0
    assert _rms_deg(gyro_only - phi) < 1.0


def _jittered(duration_s: float, seed: int) -> np.ndarray:
    """Sample times (s) 5 ms apart with an interval jitter of σ 0.3 ms (the
    simulator's): each sample taken at its own time."""
    rng = np.random.default_rng(seed)
    return np.cumsum(np.r_[0.0, 0.005 + rng.normal(0.0, 3e-4, int(duration_s / 0.005))])


def test_a_large_bias_is_estimated_over_jittered_intervals() -> None:
    """A MEMS bias of 18 °/s per axis, 3 s at rest then swinging, the intervals
    jittered: VQF must be given the bias unscaled, or the jitter makes it
    noise that keeps its rest detection off (measured before: 8-17 °/s of the
    bias left after 10 s, rest never detected)."""
    t = _jittered(20.0, 7)
    t_ns = (t * 1e9).astype(np.int64)
    _, acc, gyr = planar_motion(np.maximum(t - 3.0, 0.0), push_m_s2=0.0, seed=7)
    still = t < 3.0
    gyr[still] = np.random.default_rng(8).normal(0.0, 0.003, (int(still.sum()), 3))
    bias = np.radians([18.0, -18.0, 18.0])
    front = UnitFront(FrontParams())
    unit_inputs(front, t_ns[:2000], acc[:2000], gyr[:2000] + bias, A, N, R)  # to 10 s
    assert front.rested and front.scaled
    assert np.degrees(np.abs(front.bias - bias)).max() < 1.0


def test_the_raw_pull_steps_when_the_unit_is_turned() -> None:
    """A unit turned by 6° about its rotation axis (a strap that slips): Eq. 3's
    angle less the rate's integral (the inertial test's input) steps within
    a second; VQF's own φ turns over its τ_acc (3 s)."""
    t = np.arange(0.0, 20.0, 0.005)
    t_ns = (t * 1e9).astype(np.int64)
    truth, acc, gyr = planar_motion(t, push_m_s2=0.0, seed=2)
    slip = t >= 15.0
    c, s = math.cos(math.radians(6.0)), math.sin(math.radians(6.0))
    turn = np.stack([c * A + s * N, -s * A + c * N, R])  # rows: the sensor's axes turned
    acc[slip] = (acc[slip] @ np.stack([A, N, R]).T) @ turn
    src = FrontSource(tuple(A), tuple(N), tuple(R), FrontParams())
    before = None
    phi = np.empty(len(t))
    for k in range(0, len(t), 20):  # batches of 0.1 s
        phi[k : k + 20] = src.inputs(t_ns[k : k + 20], acc[k : k + 20], gyr[k : k + 20])[:, 0]
        if t[min(k + 19, len(t) - 1)] < 15.0:
            before = float(src.front.pull[P_PULL])
        if abs(t[k] - 16.0) < 1e-9:
            after = float(src.front.pull[P_PULL])
    assert before is not None
    assert abs(math.degrees(after - before) - 6.0) < 1.0
    err = np.degrees(phi - truth)
    step_phi = np.mean(err[(t > 15.9) & (t < 16.0)]) - np.mean(err[(t > 14.9) & (t < 15.0)])
    assert abs(step_phi) < 3.0  # VQF's φ: less than half of it yet


@pytest.mark.parametrize("batch", [1, 20])
def test_a_clipped_accelerometer_is_stepped_on_the_gyro_alone(batch: int) -> None:
    """0.5 s of an accelerometer clipped at ±16 g on every axis (an impact, a
    fall): neither VQF's gravity nor the supervisor's pull follows it (VQF alone
    tilts 43° and takes over 10 s to come back); the samples are counted."""
    t = np.arange(0.0, 12.0, 0.01)
    t_ns = (t * 1e9).astype(np.int64)
    truth, acc, gyr = planar_motion(t, push_m_s2=0.0, seed=3)
    clip = (t >= 4.0) & (t < 4.5)
    acc[clip] = [16 * G, -16 * G, 16 * G]
    src = FrontSource(tuple(A), tuple(N), tuple(R), FrontParams())
    phi = np.empty(len(t))
    pull = np.empty(len(t))
    for k in range(0, len(t), batch):
        s = slice(k, k + batch)
        if batch == 1 and k > 1:  # a message's one sample, as the estimation passes it
            phi[s] = src.inputs(t_ns[s], (tuple(acc[k]),), (tuple(gyr[k]),))[:, 0]
        else:
            phi[s] = src.inputs(t_ns[s], acc[s], gyr[s])[:, 0]
        pull[s] = src.front.pull[P_PULL]
    assert src.front.implausible == int(clip.sum())
    late = t > 3.0
    assert _rms_deg((phi - truth)[late]) < 1.0
    assert np.degrees(np.abs(phi - truth)[late]).max() < 2.0
    assert np.degrees(np.abs(np.diff(pull[late]))).max() < 1.0


@pytest.mark.parametrize("batch", [1, 10])
def test_a_short_first_interval_does_not_keep_rest_from_being_detected(batch: int) -> None:
    """A unit at 175 Hz with ±10 % jitter whose first interval (the first two
    samples a session sees) is 2.1 ms, its gyro biased 3 °/s: T₀ comes from the
    median of its first intervals, so VQF finds its rest (1.5 s still) and its
    bias; with T₀ the first interval, ω tripled by 'lost samples' kept it off."""
    rng = np.random.default_rng(5)
    dt = rng.uniform(0.0051, 0.0063, 700)
    dt[0] = 0.0021
    t_ns = (np.concatenate([[0.0], np.cumsum(dt)]) * 1e9).astype(np.int64)
    n = len(t_ns)
    acc = np.array([0.0, G, 0.0]) + rng.normal(0.0, 0.02, (n, 3))
    bias = np.radians([3.0, -2.0, 1.0])
    gyr = bias + rng.normal(0.0, 0.002, (n, 3))
    src = FrontSource(tuple(A), tuple(N), tuple(R), FrontParams())
    rested_at = None
    for k in range(0, n, batch):
        s = slice(k, k + batch)
        if batch == 1 and k > 1:
            src.inputs(t_ns[s], (tuple(acc[k]),), (tuple(gyr[k]),))
        else:
            src.inputs(t_ns[s], acc[s], gyr[s])
        if src.front.rested and rested_at is None:
            rested_at = t_ns[k] * 1e-9
    assert rested_at is not None and rested_at < 2.5
    assert abs(src.front.ts0_s - float(np.median(dt))) < 0.0005
    assert np.degrees(np.abs(src.front.bias - bias)).max() < 0.5


def test_first_sample_only_starts_the_filter() -> None:
    f = UnitFront(FrontParams())
    acc = np.array([[0.0, 9.0, 3.0]])
    up, w = front_update(f, np.array([5], dtype=np.int64), acc, np.array([[0.1, 0.2, 0.3]]))
    assert f.vqf is None
    assert np.allclose(up[0], acc[0] / np.linalg.norm(acc[0]))
    assert np.array_equal(w, [[0.1, 0.2, 0.3]])


BROAD = SHARED_DATA / "broad" / "15_undisturbed_fast_translation_A.mat"


@pytest.mark.skipif(not BROAD.is_file(), reason=f"BROAD trial 15 not under {SHARED_DATA}")
def test_broad_fast_translation_matches_causal_vqf() -> None:
    """Trial 15 (fast translation): the front end is VQF's causal 6D filter;
    its inclination (BROAD's metric) against the optical reference."""
    import scipy.io
    from vqf import VQF

    from operators.orientation import up_from_quat

    m = scipy.io.loadmat(BROAD)
    gyr = np.ascontiguousarray(m["imu_gyr"], dtype=float)
    acc = np.ascontiguousarray(m["imu_acc"], dtype=float)
    fs = float(m["sampling_rate"].ravel()[0])
    moving = m["movement"].ravel().astype(bool)
    ref = up_from_quat(m["opt_quat"])
    t_ns = np.round(np.arange(len(gyr)) / fs * 1e9).astype(np.int64)
    up, _ = front_update(UnitFront(FrontParams()), t_ns, acc, gyr)
    vqf_up = up_from_quat(VQF(1.0 / fs).updateBatch(gyr, acc)["quat6D"])

    def rmse(u: np.ndarray) -> float:
        c = np.clip(np.sum(u * ref, axis=1), -1.0, 1.0)
        e = np.arccos(c)[moving]
        return float(np.degrees(np.sqrt(np.nanmean(e**2))))

    ours, theirs = rmse(up), rmse(vqf_up)
    assert ours < 1.0  # BROAD's authors' 9D Madgwick/Mahony: 1.6-2.7° on such trials
    assert ours <= 1.02 * theirs
    eq3 = rmse(acc / np.linalg.norm(acc, axis=1, keepdims=True))
    assert eq3 > 3.0 * ours
