"""jointflow import broad: IMU and the optical reference as truth/ topics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from apps import importers
from apps.bench import real


@pytest.fixture
def small_trial(shared_data: Path, tmp_path: Path) -> Path:
    """3000 rows of trial 14 (the reference tracks there; 10 NaN rows added), as .mat."""
    name = "14_undisturbed_slow_translation_with_breaks_B.mat"
    src = scipy.io.loadmat(str(shared_data / "broad" / name))
    rows = slice(4000, 7000)
    out = tmp_path / "14_small.mat"
    q = src["opt_quat"][rows].copy()
    q[100:110] = np.nan  # the optical system lost track
    scipy.io.savemat(
        str(out),
        {
            "imu_acc": src["imu_acc"][rows],
            "imu_gyr": src["imu_gyr"][rows],
            "opt_quat": q,
            "movement": src["movement"][rows],
            "sampling_rate": src["sampling_rate"],
        },
    )
    return out


def test_import_broad_truth_carries_gravity_exactly(small_trial: Path, tmp_path: Path) -> None:
    out = tmp_path / "b.mcap"
    meta = importers.import_broad(small_trial, out)
    rec = importers.load_recording(out)
    src = scipy.io.loadmat(str(small_trial))
    imu = rec.imu["imu"]
    np.testing.assert_array_equal(imu.acc, src["imu_acc"])
    np.testing.assert_array_equal(imu.gyr, src["imu_gyr"])
    assert meta["subject"] == "trial14"
    up_ref, moving = real.broad_truth(rec)
    q = src["opt_quat"]
    valid = np.isfinite(q).all(axis=1)
    assert np.isnan(up_ref[~valid]).all() and (~valid).sum() == 10
    expected = importers.up_from_quat(q[valid] / np.linalg.norm(q[valid], axis=1, keepdims=True))
    np.testing.assert_allclose(up_ref[valid], expected, atol=1e-12)
    np.testing.assert_array_equal(moving, src["movement"].ravel().astype(bool))
    assert isinstance(json.loads(meta["movement_t_ns"]), list)  # the movement phase is stated


def test_broad_metric_equals_vector_angle(small_trial: Path) -> None:
    """BROAD's 2·acos√(w²+z²) of q_est ⊗ q_opt⁻¹ is the angle between the up vectors."""
    vqf = pytest.importorskip("vqf")
    src = scipy.io.loadmat(str(small_trial))
    gyr = np.ascontiguousarray(src["imu_gyr"])
    acc = np.ascontiguousarray(src["imu_acc"])
    q_est = vqf.VQF(1 / 285.714).updateBatch(gyr, acc)["quat6D"]
    q_opt = src["opt_quat"]
    ok = np.isfinite(q_opt).all(axis=1)
    a = real.broad_inclination(q_est[ok], q_opt[ok])
    b = real.angle_between(importers.up_from_quat(q_est[ok]), importers.up_from_quat(q_opt[ok]))
    np.testing.assert_allclose(a, b, atol=1e-6)
