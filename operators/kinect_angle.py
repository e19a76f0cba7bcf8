"""kinect-angle: joint angles from the skeleton camera (Eq. 1).

Inputs:  ``jf/{site}/{subject}/skeleton/{camera}`` — SkeletonFrame (metres, camera
         frame; ``t_ns`` is the capture time), fifo.
Outputs: ``jf/{site}/{subject}/angle/{joint}/camera`` — JointAngle (rad) at the
         frame's capture time, ``var_rad2`` from the camera's noise per
         coordinate and the segment lengths (see ``camera_variance``).

Eq. 1 (method.eq1_angle), θ = arccos(p1·p2 / (|p1||p2|)), on the two segment vectors projected
into the joint's plane of motion, signed by the rotation from p1 to p2 about
the plane's normal, so that the result follows docs/contract.md §1: knee =
φ_thigh − φ_shank (0 extended), ankle = φ_foot − φ_shank − 90° (segments
knee→ankle and ankle→foot), shoulder abduction = φ_upper_arm − φ_trunk (trunk =
shoulder_center→hip_center), an inclination = φ against the downward vertical.
The plane comes from the skeleton itself: "up" is the camera's +y (a level
camera), the subject's right is hip_left→hip_right (else
shoulder_left→shoulder_right) made horizontal, anterior = up × right; the
sagittal plane's normal is "right", the frontal plane's is "anterior".
Unsigned arccos near 0 would turn the camera's noise into a bias (|noise|);
the sign keeps it unbiased.

A missing skeleton joint or a zero-length segment gives no angle: counted in
``rejected`` (``missing_joint``, ``zero_length``), never a crash.

These are functions, not a core: the builtin kind ``kinect-angle``
(operators/split.py) is what a camera PC runs, these functions with the
supervisor's frame checks (operators/supervisor.py), the camera angles the
estimation fuses.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from operators import method
from operators.joints import JointSpec
from pipeline.session import SEGMENT_JOINTS

V = tuple[float, float, float]
UP: V = (0.0, 1.0, 0.0)


def _sub(a: V, b: V) -> V:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a: V, b: V) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: V, b: V) -> V:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _scale(a: V, k: float) -> V:
    return (a[0] * k, a[1] * k, a[2] * k)


def _norm(a: V) -> float:
    return math.sqrt(_dot(a, a))


def inclinations(
    vectors: NDArray[np.float64], normals: NDArray[np.float64], up: V = UP
) -> NDArray[np.float64]:
    """φ of segment vectors (n × 3): Eq. 1 from "down" (−``up``) to each, in the
    plane ⟂ its normal, signed about it (NaN: no length)."""
    down = np.empty_like(vectors)
    down[:] = (-up[0], -up[1], -up[2])
    out = np.empty(len(vectors))
    method.signed_in_plane(down, vectors, normals, out)
    return out


def _combined(spec: JointSpec, relative: float) -> float:
    """The joint from the camera's angle φ_d − φ_p (or φ_d against the
    vertical): method.joint_combination with c_p = −c_d, so φ_p counts as 0."""
    return float(method.joint_combination(spec.c_p, 0.0, spec.c_d, relative, spec.c_0))


def _signed(p1: V, p2: V, normal: V) -> float | None:
    """method.signed_in_plane of one pair (None: a vector without length)."""
    out = np.empty(1)
    method.signed_in_plane(np.array((p1,)), np.array((p2,)), np.array((normal,)), out)
    th = float(out[0])
    return None if th != th else th


class Plane:
    """The subject's axes seen by the camera: up, right, anterior (unit vectors)."""

    __slots__ = ("anterior", "right", "up")

    def __init__(self, up: V, right: V, anterior: V) -> None:
        self.up, self.right, self.anterior = up, right, anterior

    def normal(self, plane: str, side: str) -> V:
        """Normal about which a positive rotation increases φ (see module doc)."""
        if plane == "sagittal":
            lateral = self.anterior
        else:
            lateral = self.right if side != "left" else _scale(self.right, -1.0)
        return _cross(_scale(self.up, -1.0), lateral)


def body_plane(joints: dict[str, V], up: V = UP) -> Plane | None:
    for a, b in (("hip_left", "hip_right"), ("shoulder_left", "shoulder_right")):
        if a in joints and b in joints:
            r = _sub(joints[b], joints[a])
            r = _sub(r, _scale(up, _dot(r, up)))
            n = _norm(r)
            if n > 1e-6:
                right = _scale(r, 1.0 / n)
                return Plane(up, right, _cross(up, right))
    return None


def segment_vector(joints: dict[str, V], segment: str) -> V | None:
    a, b = SEGMENT_JOINTS[segment]
    if a not in joints or b not in joints:
        return None
    return _sub(joints[b], joints[a])


def camera_variance(sigma_m: float, l_p: float, l_d: float, shared: bool) -> float:
    """Variance (rad²) of a camera joint angle from per-coordinate noise σ:
    each point's in-plane perpendicular error over the segment length; a joint
    point shared by both segments counts in both (1/L_p + 1/L_d)."""
    s2 = sigma_m * sigma_m
    if l_p <= 0.0:  # an inclination: one segment against the vertical
        return 2.0 * s2 / (l_d * l_d)
    if shared:
        return s2 * (1.0 / l_p**2 + (1.0 / l_p + 1.0 / l_d) ** 2 + 1.0 / l_d**2)
    return 2.0 * s2 * (1.0 / l_p**2 + 1.0 / l_d**2)


class CameraAngle:
    """One joint's camera angle, its segment lengths and the vectors used."""

    __slots__ = ("lengths", "theta")

    def __init__(self, theta: float, lengths: dict[str, float]) -> None:
        self.theta = theta
        self.lengths = lengths


def joint_angle(spec: JointSpec, joints: dict[str, V], plane: Plane | None) -> CameraAngle | str:
    """The camera angle of one joint, or the reason there is none."""
    if plane is None:
        return "missing_joint"
    pd = segment_vector(joints, spec.distal_segment)
    if pd is None:
        return "missing_joint"
    ld = _norm(pd)
    if ld <= 1e-9:
        return "zero_length"
    normal = plane.normal(spec.plane, spec.side)
    lengths = {spec.distal_segment: ld}
    if spec.c_p == 0.0 or not spec.proximal_segment:
        th = _signed(_scale(plane.up, -1.0), pd, normal)
        if th is None:
            return "zero_length"
        return CameraAngle(_combined(spec, th), lengths)
    pp = segment_vector(joints, spec.proximal_segment)
    if pp is None:
        return "missing_joint"
    lp = _norm(pp)
    if lp <= 1e-9:
        return "zero_length"
    lengths[spec.proximal_segment] = lp
    th = _signed(pp, pd, normal)  # φ_d − φ_p
    if th is None:
        return "zero_length"
    return CameraAngle(_combined(spec, th), lengths)


def shares_point(spec: JointSpec) -> bool:
    if not spec.proximal_segment:
        return False
    a = SEGMENT_JOINTS[spec.proximal_segment]
    b = SEGMENT_JOINTS[spec.distal_segment]
    return bool(set(a) & set(b))
