"""The tilt filter (operators/tilt.py) and jointflow bench real."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from apps import importers
from apps.bench import real
from operators.tilt import TiltCore, TiltFilter, TiltParams, TiltState, accel_variance, run_tilt
from pipeline import keys
from pipeline.messages import ImuSample, JointAngle


def _slice(shared_data: Path, n: int) -> tuple[np.ndarray, ...]:
    d = scipy.io.loadmat(str(shared_data / "broad" / "02_undisturbed_slow_rotation_B.mat"))
    t = (np.arange(n) * 1e9 / 285.714).astype(np.int64)
    return t, d["imu_acc"][:n], d["imu_gyr"][:n], importers.up_from_quat(d["opt_quat"][:n])


def test_eq4_variance() -> None:
    p = TiltParams(accel_var_rad2=0.01, lambda_rad2=2.0, beta=30.0)
    assert accel_variance(9.80665, p) == pytest.approx(0.01)
    ri = 0.5
    assert accel_variance(9.80665 * (1 - ri), p) == pytest.approx(
        0.01 + 2.0 * (math.exp(30 * ri) - 1) / math.exp(30)
    )
    assert accel_variance(1.0, TiltParams(adaptive=False, accel_var_rad2=0.01)) == 0.01


def test_vector_residual_sees_acceleration_across_gravity() -> None:
    """A 3 m/s² push across gravity barely changes |f| (Eq. 5 sees 4 %) but tilts f
    by 17°: the vector residual sees 0.31, and Eq. 4 on it doubles r there."""
    g = 9.80665
    mag = TiltFilter(TiltParams(accel_var_rad2=0.03, lambda_rad2=10.0, beta=8.0))
    vec = TiltFilter(TiltParams(accel_var_rad2=0.03, lambda_rad2=10.0, beta=8.0, residual="vector"))
    for f in (mag, vec):
        f.initialise(0, (0.0, 0.0, 1.0))
        f.update(1_000_000, (3.0, 0.0, g), (0.0, 0.0, 0.0))
    assert mag.residual == pytest.approx(math.hypot(3.0, g) / g - 1.0)
    assert vec.residual == pytest.approx(3.0 / g)
    assert vec.r_last > 2 * mag.r_last
    assert math.acos(vec.u[2]) < 0.6 * math.acos(mag.u[2])  # the push tilts it less


def test_residual_average_follows_real_intervals() -> None:
    """residual_tau_s: |r_i| averaged exponentially over the real sample intervals."""
    f = TiltFilter(TiltParams(residual="vector", residual_tau_s=0.5))
    f.initialise(0, (0.0, 0.0, 1.0))
    f.update(500_000_000, (0.0, 0.0, 2 * 9.80665), (0.0, 0.0, 0.0))  # |r_i| = 1 for 0.5 s
    assert f.residual == pytest.approx(1.0 - math.exp(-1.0), rel=1e-9)


def test_params_refuse_bad_values() -> None:
    with pytest.raises(ValueError, match="accel_var_rad2"):
        TiltParams(accel_var_rad2=-1.0)
    with pytest.raises(ValueError, match="axis"):
        TiltParams(axis=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="residual"):
        TiltParams(residual="direction")
    with pytest.raises(ValueError, match="residual_tau_s"):
        TiltParams(residual_tau_s=-1.0)


def test_gyro_turns_up_vector_backwards() -> None:
    """Turning the sensor +90° about x makes a world-fixed up vector read −y... (3-D Eq. 6)."""
    f = TiltFilter(TiltParams(accel_var_rad2=1e9, adaptive=False, init_bias_var=1e-12))
    f.initialise(0, (0.0, 0.0, 1.0))
    n = 1000
    for k in range(1, n + 1):
        f.update(k * 1_000_000, (0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0))  # 1 s at 90°/s
    np.testing.assert_allclose(f.u, (0.0, 1.0, 0.0), atol=1e-6)


def test_tilt_beats_gyro_only_and_resumes(shared_data: Path) -> None:
    t, acc, gyr, up_ref = _slice(shared_data, 6000)
    params = real.TILT_ADAPTIVE
    up = run_tilt(t, acc, gyr, params)
    gyro = run_tilt(
        t, acc, gyr, TiltParams(accel_var_rad2=1e12, adaptive=False, init_bias_var=1e-12)
    )
    err = np.degrees(real.angle_between(up, up_ref))
    err_g = np.degrees(real.angle_between(gyro, up_ref))
    assert np.nanmean(err[3000:]) < 1.5
    assert np.nanmean(err[3000:]) < 0.5 * np.nanmean(err_g[3000:])
    # resume equals uninterrupted: N samples, snapshot/restore at k
    k = 2500
    a = TiltFilter(params)
    for i in range(k):
        a.update(int(t[i]), acc[i], gyr[i])
    state = a.snapshot()
    b = TiltFilter(params, TiltState(**{f: getattr(state, f) for f in state.__struct_fields__}))
    for i in range(k, 4000):
        a.update(int(t[i]), acc[i], gyr[i])
        b.update(int(t[i]), acc[i], gyr[i])
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-15)


def test_tilt_core_publishes_inclination() -> None:
    core = TiltCore("tilt", site="s", subject="p1", unit="u1", params=TiltParams(axis=(0, 0, -1)))
    out = list(core.step("", ImuSample(1, 0, "u1", (0.0, 0.0, 9.81), (0.0, 0.0, 0.0)), 1))
    (key, msg) = out[0]
    assert key == keys.angle("s", "p1", "u1_incl", "fused")
    assert isinstance(msg, JointAngle)
    assert msg.angle_rad == pytest.approx(0.0, abs=1e-9)  # −z points down: φ = 0
    snap = core.snapshot()
    core2 = TiltCore("tilt", site="s", subject="p1", unit="u1", params=TiltParams(axis=(0, 0, -1)))
    core2.restore(snap)
    assert core2.filter.u == core.filter.u


def test_bench_real_json_shape_on_utd(shared_data: Path, tmp_path: Path) -> None:
    pytest.importorskip("vqf")
    out = tmp_path / "r.json"
    ns = argparse.Namespace(json=out, data=shared_data, only="a25_s1")
    assert real.main(ns) == 0
    d = json.loads(out.read_text())
    assert set(d) == {"utd_mhad", "broad"} and d["broad"] == {}
    assert set(d["utd_mhad"]["a25_s1_t1"]) == {
        "calibrated_second_half_deg",
        "uncalibrated_second_half_deg",
    }
    r = d["utd_mhad"]["a25_s1_t1"]
    assert r["calibrated_second_half_deg"] < r["uncalibrated_second_half_deg"]


def test_bench_real_says_when_vqf_is_missing(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    from pipeline.cli import UserError

    real_import = builtins.__import__

    def no_vqf(name: str, *a: object, **k: object) -> object:
        if name == "vqf":
            raise ImportError("no vqf")
        return real_import(name, *a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(builtins, "__import__", no_vqf)
    with pytest.raises(UserError, match="vqf"):
        real._import_vqf()


def test_tilt_core_on_batches_gives_the_per_sample_values() -> None:
    """An ImuBatch on imu/{unit}/batch is stepped sample by sample: one
    JointAngleBatch on angle/{joint}/fused/batch with the per-sample values
    (to the bit, through JSON too); a time already stepped is refused."""
    from drivers.imu import Batcher
    from drivers.sim.device import swinging_leg
    from pipeline.messages import ImuBatch, JointAngleBatch, decode, encode

    samples = list(swinging_leg(unit="u1", rate_hz=500.0, duration_s=2.0, seed=7))
    params = TiltParams(axis=(0, 0, -1), residual="vector", residual_tau_s=0.05)
    one = TiltCore("tilt", site="s", subject="p1", unit="u1", params=params)
    want = [m for s in samples for _, m in one.step("", s, 0)]
    batcher = Batcher("u1", 10_000_000)
    batches = [b for s in samples if (b := batcher.add(s, 0)) is not None]
    batches.append(batcher.flush())  # type: ignore[arg-type]
    core = TiltCore("tilt", site="s", subject="p1", unit="u1", params=params)
    imu_b = keys.batch(keys.imu("s", "p1", "u1"))
    assert [i.keyexpr for i in core.inputs()] == [keys.imu("s", "p1", "u1"), imu_b]
    got: list[JointAngle] = []
    for b in batches:
        wire = decode(ImuBatch, encode(b))
        ((key, msg),) = core.step(imu_b, wire, 0)
        assert key == keys.batch(keys.angle("s", "p1", "u1_incl", "fused"))
        assert isinstance(msg, JointAngleBatch) and msg.ts_ns_le == b.ts_ns_le
        got += decode(JointAngleBatch, encode(msg)).items()
    assert len(batches) == 200 and got == want
    # the same samples again, as a batch or one by one: refused, counted, no output
    assert list(core.step(imu_b, batches[-1], 0)) == []
    assert list(core.step("", samples[-1], 0)) == []
    assert core.rejected == {"duplicate time": 2, "time went backwards": 4}
    # a batch overlapping what was stepped: its new samples only
    core2 = TiltCore("tilt", site="s", subject="p1", unit="u1", params=params)
    for s in samples[:7]:
        core2.step("", s, 0)
    ((_, part),) = core2.step(imu_b, batches[1], 0)  # samples 5..9
    assert part.ts_ns.tolist() == [s.t_ns for s in samples[7:10]]
    assert part.items() == want[7:10]
