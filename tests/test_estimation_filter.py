"""The closed-form filter: lockstep with filterpy, held modes, late frames, gating."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from operators.kalman import CALIBRATING, INERTIAL, Filter, JointFilter

Q = {"q_theta": 1e-4, "q_b": 1e-6, "q_e": 1e-6}


def _init(f: JointFilter, t: int = 0) -> None:
    f.initialise(t, theta=0.3, p_theta=0.01, b=0.02, p_b=1e-3, e=-0.1, p_e=3e-2, w=0.0)


def test_lockstep_with_filterpy_irregular_intervals() -> None:
    rng = np.random.default_rng(7)
    f = JointFilter(**Q, gate_nis=1e12)
    f.set_mode(CALIBRATING)
    _init(f)
    kf = KalmanFilter(dim_x=3, dim_z=1, dim_u=1)
    kf.x = np.array([[0.3], [0.02], [-0.1]])
    kf.P = np.diag([0.01, 1e-3, 3e-2])
    t, w = 0, 0.0
    for k in range(3000):
        dt_ns = int(rng.uniform(3e6, 12e6))  # 3-12 ms, irregular
        T = dt_ns * 1e-9
        t += dt_ns
        kf.F = np.array([[1.0, -T, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        kf.B = np.array([[T], [0.0], [0.0]])
        kf.Q = np.diag([Q["q_theta"], Q["q_b"], Q["q_e"]]) * T
        kf.predict(u=np.array([[w]]))
        w = float(rng.normal(0.0, 1.0))
        z = float(rng.normal(0.3, 0.2))
        r = float(rng.uniform(1e-3, 1e-2))
        kf.update(np.array([[z]]), R=np.array([[r]]), H=np.array([[1.0, 0.0, -1.0]]))
        f.step(t, w, z, r)
        if k % 7 == 0:  # a camera frame between samples
            tc = t + 1_000_000
            Tc = 1e-3
            kf.F = np.array([[1.0, -Tc, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
            kf.B = np.array([[Tc], [0.0], [0.0]])
            kf.Q = np.diag([Q["q_theta"], Q["q_b"], Q["q_e"]]) * Tc
            kf.predict(u=np.array([[w]]))
            zc = float(rng.normal(0.3, 0.1))
            kf.update(np.array([[zc]]), R=np.array([[0.005]]), H=np.array([[1.0, 0.0, 0.0]]))
            assert f.camera(tc, zc, 0.005) == "fused"
            # the next IMU interval starts at the camera time
            t = tc
        np.testing.assert_allclose(np.array(f.x), kf.x[:, 0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(f.P, kf.P, rtol=0, atol=1e-9)


def test_two_joints_in_one_filter_match_a_6_state_filterpy_filter() -> None:
    rng = np.random.default_rng(3)
    mf = Filter(["knee", "ankle"], **Q, gate_nis=1e12)
    for jf in mf.joints.values():
        jf.set_mode(CALIBRATING)
        _init(jf)
    kf = KalmanFilter(dim_x=6, dim_z=2, dim_u=2)
    kf.x = mf.x.reshape(6, 1).copy()
    kf.P = mf.P.copy()
    B = np.zeros((6, 2))
    t, w = 0, np.zeros(2)
    for _ in range(500):
        dt_ns = int(rng.uniform(4e6, 9e6))
        T = dt_ns * 1e-9
        t += dt_ns
        kf.F, kf.Q = mf.f_matrix(T), mf.q_matrix(T)
        B[0, 0] = B[3, 1] = T
        kf.B = B
        kf.predict(u=w.reshape(2, 1))
        w = rng.normal(0.0, 1.0, 2)
        z = rng.normal(0.0, 0.3, 2)
        rs = rng.uniform(1e-3, 1e-2, 2)
        kf.update(z.reshape(2, 1), R=mf.r_matrix(rs), H=mf.h_matrix("accel"))
        mf.step_all(t, list(w), list(z), list(rs))
        np.testing.assert_allclose(mf.x, kf.x[:, 0], atol=1e-9)
        np.testing.assert_allclose(mf.P, kf.P, atol=1e-9)


def test_inertial_mode_holds_bias_and_offset_with_a_consider_update() -> None:
    f = JointFilter(**Q)
    _init(f)
    f.set_mode(INERTIAL)
    P0 = f.P.copy()
    f.step(5_000_000, 0.1, 0.5, 4e-3)
    assert f.b == 0.02 and f.e == -0.1  # held
    # reference: predict, then Joseph form with the reduced gain [k0, 0, 0]
    T = 5e-3
    F = np.array([[1, -T, 0], [0, 1, 0], [0, 0, 1.0]])
    P = F @ P0 @ F.T + np.diag([1e-4 * T, 0.0, 0.0])
    H = np.array([[1.0, 0.0, -1.0]])
    S = float((H @ P @ H.T)[0, 0]) + 4e-3
    K = np.array([[(P @ H.T)[0, 0] / S], [0.0], [0.0]])
    Pj = (np.eye(3) - K @ H) @ P @ (np.eye(3) - K @ H).T + K @ K.T * 4e-3
    np.testing.assert_allclose(f.P, Pj, atol=1e-15)


def _imu_run(late_ms: float | None) -> JointFilter:
    """200 Hz samples with a camera frame captured at 1.0023 s; delivered on
    time (before the next sample) or ``late_ms`` later."""
    rng = np.random.default_rng(11)
    f = JointFilter(**Q, history_ns=400_000_000)
    f.set_mode(CALIBRATING)
    _init(f)
    tc, zc = 1_002_300_000, 0.35
    pending = True
    for k in range(1, 400):
        t = k * 5_000_000 + int(rng.integers(-500_000, 500_000))
        if pending and late_ms is None and t > tc:
            assert f.camera(tc, zc, 2e-3) == "fused"
            pending = False
        if pending and late_ms is not None and t > tc + late_ms * 1e6:
            assert f.camera(tc, zc, 2e-3) == "fused"
            pending = False
        f.step(t, float(rng.normal(0.0, 0.5)), float(rng.normal(0.3, 0.05)), 4e-3)
    return f


@pytest.mark.parametrize("late_ms", [60.0, 120.0, 250.0])
def test_a_late_camera_frame_gives_the_same_estimate_as_an_on_time_one(late_ms: float) -> None:
    on_time, late = _imu_run(None), _imu_run(late_ms)
    assert late.state() == pytest.approx(on_time.state(), abs=1e-12)
    assert late.state() != _no_camera().state()


def _no_camera() -> JointFilter:
    rng = np.random.default_rng(11)
    f = JointFilter(**Q)
    f.set_mode(CALIBRATING)
    _init(f)
    for k in range(1, 400):
        t = k * 5_000_000 + int(rng.integers(-500_000, 500_000))
        f.step(t, float(rng.normal(0.0, 0.5)), float(rng.normal(0.3, 0.05)), 4e-3)
    return f


def test_a_frame_older_than_the_history_is_refused() -> None:
    f = JointFilter(**Q, history_ns=250_000_000)
    f.set_mode(CALIBRATING)
    _init(f)
    for k in range(1, 200):
        f.step(k * 5_000_000, 0.0, 0.3, 4e-3)
    assert f.camera(995_000_000 - 400_000_000, 0.3, 2e-3) == "too_late"
    assert f.camera(995_000_000 - 240_000_000, 0.3, 2e-3) == "fused"


def test_a_gross_camera_error_is_rejected_and_moves_the_estimate_less_than_1_deg() -> None:
    f = JointFilter(**Q, gate_nis=12.0)
    f.set_mode(CALIBRATING)
    _init(f)
    t = 0
    for k in range(1, 600):  # converge on θ ≈ 0.2 with the camera
        t = k * 5_000_000
        f.step(t, 0.02, 0.2 + 0.1 - 0.0, 4e-3)  # accel: θ − e with e = −0.1
        if k % 6 == 0:
            f.camera(t + 1, 0.2, 5e-3)
    before = f.th
    gross = 0.2 + math.radians(30)  # a chair taken for a leg: 30° off
    assert f.camera(t + 2, gross, 5e-3) == "rejected"
    assert f.last_rejected
    f.step(t + 5_000_000, 0.02, 0.3, 4e-3)
    assert abs(math.degrees(f.th - before)) < 1.0


def test_filter_snapshot_restore_resumes_exactly() -> None:
    def run(split: int | None) -> JointFilter:
        f = JointFilter(**Q)
        f.set_mode(CALIBRATING)
        _init(f)
        rng = np.random.default_rng(5)
        for k in range(1, 300):
            if split is not None and k == split:
                g = JointFilter(**Q)
                g.restore(f.snapshot())
                f = g
            t = k * 6_000_000
            f.step(t, float(rng.normal()), float(rng.normal(0.3, 0.1)), 4e-3)
            if k % 5 == 0:
                f.camera(t - 30_000_000, float(rng.normal(0.3, 0.1)), 3e-3)
        return f

    assert run(150).state() == run(None).state()
