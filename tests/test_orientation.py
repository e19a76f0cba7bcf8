"""operators/orientation.py: the per-unit front end (VQF) and the inclination
measurement it gives the paper's filter, on signals with known answers and on
BROAD (docs/datasets.md; skipped where the data is absent)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operators.orientation import (
    FrontParams,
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
    first = UnitFront(FrontParams())
    parts = [unit_inputs(first, t_ns[:1], acc[:1], gyr[:1], A, N, R)]
    parts.append(unit_inputs(first, t_ns[1:2000], acc[1:2000], gyr[1:2000], A, N, R))
    again = UnitFront(FrontParams())
    again.restore(first.snapshot())
    parts.append(unit_inputs(again, t_ns[2000:], acc[2000:], gyr[2000:], A, N, R))
    for k in range(4):
        assert np.array_equal(np.concatenate([p[k] for p in parts]), whole[k])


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
