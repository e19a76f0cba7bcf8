"""Eq. 1-5 (operators/method.py) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from operators.gyro_integrator import Integrator
from operators.joints import joint_specs
from operators.kinect_angle import body_plane, joint_angle
from operators.method import eq1_angle, eq3_alpha, eq3_atan2, eq4_variance, eq5_residual
from pipeline.messages import SkeletonFrame
from pipeline.session import Joint, Session, Unit

G = 9.80665
D = math.radians


def test_eq3_alpha_form_hand_values() -> None:
    # φ = 30°: f_along = g cos φ, f_normal = g sin φ; both terms give 30°
    assert eq3_alpha(G * math.cos(D(30)), G * math.sin(D(30)), G, 0.5) == pytest.approx(D(30))
    # α = 1 is arccos alone, signed by f_normal (a shank leaning back in a squat)
    assert eq3_alpha(G * math.cos(D(-25)), G * math.sin(D(-25)), G, 1.0) == pytest.approx(D(-25))
    # α = 0 is arcsin alone: 0.5 → 30°
    assert eq3_alpha(0.0, 0.5 * G, G, 0.0) == pytest.approx(D(30))


def test_eq3_clips_scale_errors_instead_of_nan() -> None:
    v = eq3_alpha(1.03 * G, 0.0, G, 0.5)  # +3 % scale at rest: arccos(1.03) would be NaN
    assert v == 0.0
    v = eq3_alpha(0.0, -1.05 * G, G, 0.5)
    assert math.isfinite(v)
    assert v == pytest.approx(-math.pi / 2)


def test_eq3_atan2_form() -> None:
    assert eq3_atan2(0.0, G) == pytest.approx(math.pi / 2)
    assert eq3_atan2(G * math.cos(D(100)), G * math.sin(D(100))) == pytest.approx(D(100))


def test_eq5_and_eq4() -> None:
    assert eq5_residual(0.0, 0.9 * G, 0.0, G) == pytest.approx(0.1)
    assert eq5_residual(0.6 * G, 0.0, 0.8 * G, G) == pytest.approx(0.0, abs=1e-15)
    # r + λ(exp(β|r_i|) − 1)/exp(β) with r=0.01, λ=2, β=3, r_i=−0.5 (hand: 0.356686...)
    assert eq4_variance(-0.5, 0.01, 2.0, 3.0) == pytest.approx(0.35668618356113174, rel=1e-12)
    assert eq4_variance(0.0, 0.01, 2.0, 3.0) == 0.01


def test_eq2_over_irregular_intervals() -> None:
    g = Integrator(D(10))
    # rate held over each interval from the sample that opens it (Eq. 2 as Eq. 6)
    seq = [(0, 0.1), (10_000_000, 0.2), (25_000_000, -0.4), (31_000_000, 0.0)]
    out = [g.step(t, w) for t, w in seq]
    assert out[-1] == pytest.approx(D(10) + 0.1 * 0.010 + 0.2 * 0.015 - 0.4 * 0.006, abs=1e-15)


def test_eq1_hand_values() -> None:
    def eq1(a: tuple[float, ...], b: tuple[float, ...]) -> float:
        return float(eq1_angle(np.array(a), np.array(b)))

    assert eq1((1.0, 0.0, 0.0), (0.0, 2.0, 0.0)) == pytest.approx(math.pi / 2)
    assert eq1((1.0, 1.0, 0.0), (1.0, 0.0, 0.0)) == pytest.approx(math.pi / 4)
    assert math.isnan(eq1((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)))


def _session() -> Session:
    return Session(
        site="t",
        subject="s",
        units={
            "a": Unit(segment="thigh_right"),
            "b": Unit(segment="shank_right"),
            "c": Unit(segment="foot_right"),
        },
        joints={
            "knee_right": Joint(kind="knee", proximal="a", distal="b"),
            "ankle_right": Joint(kind="ankle", proximal="b", distal="c"),
            "thigh_right_incl": Joint(kind="inclination", distal="a"),
        },
    )


def _frame(knee_deg: float, shank_deg: float, foot_deg: float = 90.0) -> SkeletonFrame:
    # camera frame: y up, subject's right = +x, anterior = up × right = −z
    up, ant = (0.0, 1.0, 0.0), (0.0, 0.0, -1.0)

    V3 = tuple[float, float, float]

    def seg(p: V3, phi_deg: float, length: float) -> V3:
        s, c = math.sin(D(phi_deg)), math.cos(D(phi_deg))
        x, y, z = (p[i] + length * (s * ant[i] - c * up[i]) for i in range(3))
        return (x, y, z)

    thigh = knee_deg + shank_deg  # knee = φ_thigh − φ_shank
    hip = (0.1, 1.0, 0.0)
    knee = seg(hip, thigh, 0.45)
    ankle = seg(knee, shank_deg, 0.42)
    foot = seg(ankle, foot_deg, 0.18)
    joints = {
        "hip_right": hip,
        "hip_left": (-0.1, 1.0, 0.0),
        "knee_right": knee,
        "ankle_right": ankle,
        "foot_right": foot,
    }
    return SkeletonFrame(t_ns=1, seq=1, camera="k", joints=joints)


def _camera_angles(f: SkeletonFrame) -> dict[str, float | str]:
    """Each joint's camera angle (Eq. 1, kinect_angle.joint_angle: what the
    supervisor and the kinect-angle kind compute), or the reason for none."""
    plane = body_plane(f.joints)
    out: dict[str, float | str] = {}
    for spec in joint_specs(_session()).values():
        a = joint_angle(spec, f.joints, plane)
        out[spec.name] = a if isinstance(a, str) else a.theta
    return out


def test_kinect_angles_follow_the_conventions() -> None:
    out = _camera_angles(_frame(60.0, -20.0))
    assert out["knee_right"] == pytest.approx(D(60))
    assert out["ankle_right"] == pytest.approx(D(20))  # φ_foot − φ_shank − 90° = 90 + 20 − 90
    assert out["thigh_right_incl"] == pytest.approx(D(40))
    # hyperextension is negative, not |θ| (Eq. 1 signed in the plane)
    assert _camera_angles(_frame(-5.0, 0.0))["knee_right"] == pytest.approx(D(-5))


def test_kinect_missing_joint_and_zero_length_are_told() -> None:
    f = _frame(30.0, 0.0)
    joints = dict(f.joints)
    del joints["foot_right"]
    joints["knee_right"] = joints["hip_right"]  # a zero-length thigh
    out = _camera_angles(SkeletonFrame(t_ns=2, seq=2, camera="k", joints=joints))
    assert out == {
        "knee_right": "zero_length",
        "ankle_right": "missing_joint",
        "thigh_right_incl": "zero_length",
    }
    assert set(joint_specs(_session())) == {"knee_right", "ankle_right", "thigh_right_incl"}
