"""Axis set-up from data: which sensor axes of a unit lie in the plane of motion.

A unit strapped on in an unknown orientation still measures its segment's
rotation; these functions find, from recorded samples, what SESSION.toml's
``[units.NAME]`` entry says by hand (pipeline/session.py): ``rotation`` (the
gyro axis whose positive rate is dφ/dt), ``along`` (the axis pointing
proximally along the segment, reading +|g| at φ = 0) and ``normal`` (the axis
in the plane of motion reading |g|·sin φ). Inputs are arrays (ImuSample
``acc_m_s2`` m/s², ``gyr_rad_s`` rad/s, times ``t_ns``) and, where a camera
saw the segment, its inclination φ (rad, docs/contract.md §1); no keys, no bus.
``imu_arrays`` makes those arrays from a unit's messages, ImuSample or ImuBatch
(``imu/{unit}/batch``, stepped through its ``items()``) alike.

- ``dominant_axis``: the principal axis of the gyro rates (the axis a 1-DOF
  motion turns about; no camera needed, the sign is left open).
- ``fit_from_camera``: while the camera is present, the gravity direction in
  the sensor frame turns in the plane of motion with φ: f ≈ |g|·(cos φ·A +
  sin φ·N) + c, linear in the unknown vectors A (``along``) and N
  (``normal``); then the rotation axis is N × A. The gyro's principal axis
  gives the same axis independently; its sign comes from the regression of
  the camera's φ on the integrated rate (Eq. 2), whose slope should be ≈ 1,
  unless the camera's φ turns less than ``MIN_CAMERA_GAIN`` of the rate (it
  does not follow the unit): then from ``excursion_sign``.
  ``along`` and ``normal`` are then turned about the rotation axis
  (``zero_in_plane``) so that the accelerometer angle atan2(f·N, f·A) matches
  the camera's φ on average, which is what SESSION.toml's ``along`` means
  (+|g| at φ = 0): with little motion the regression fixes the plane well but
  its zero poorly (UTD-MHAD a27_s2: 154° off), and an accelerometer angle that
  far from φ crosses ±180° during the motion.
- ``excursion_sign``: the sign of a rotation axis from the segment's own
  excursions from its rest pose (mostly positive φ: flexion), no camera.
- ``joint_axes_from_gyros``: the hinge axis of a joint in each of its two
  units' frames from their gyros alone (Seel, Raisch, Schauer, Sensors 2012:
  |ω₁ × j₁| = |ω₂ × j₂| for a hinge), by Gauss-Newton over spherical angles.
- ``nearest_signed_axes``: the vectors rounded to the signed sensor axes that
  SESSION.toml takes, with the angle each rounding costs (the mounting offset
  left in the plane is what the filter's e_θ absorbs).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from operators.orientation import FrontParams, UnitFront, front_update
from pipeline.messages import ImuBatch, ImuSample, items

FloatArray = npt.NDArray[np.float64]
AXIS_NAMES = ("x", "y", "z")
#: ``fit_from_camera`` takes the rotation's sign from the camera only where
#: the camera's φ turns at least this far per unit of integrated rate. Chosen
#: on UTD-MHAD subjects 1-2, where the first halves give 0.59-1.06 (a24, a25,
#: a27: 0.63-0.99; the Kinect's thigh turns 0.63-1.03× as far as the unit
#: over the whole trial): half of the rate, below all of them. Held for
#: subjects 3-6 (there a25_s4 gives −0.17; the others 0.58-1.30).
MIN_CAMERA_GAIN = 0.5


def imu_arrays(
    messages: Iterable[ImuSample | ImuBatch],
) -> tuple[npt.NDArray[np.int64], FloatArray, FloatArray]:
    """``t_ns`` (N), ``acc`` (N×3, m/s²) and ``gyr`` (N×3, rad/s) of one unit's
    messages in the order given, per-sample or batches (a batch's samples in
    its order): what the fits below take."""
    t: list[int] = []
    acc: list[tuple[float, float, float]] = []
    gyr: list[tuple[float, float, float]] = []
    for m in messages:
        for s in items(m):
            t.append(s.t_ns)
            acc.append(s.acc_m_s2)
            gyr.append(s.gyr_rad_s)
    return (
        np.asarray(t, dtype=np.int64),
        np.asarray(acc, dtype=float).reshape(-1, 3),
        np.asarray(gyr, dtype=float).reshape(-1, 3),
    )


def _unit(v: FloatArray) -> FloatArray:
    n = float(np.linalg.norm(v))
    if n == 0.0 or not math.isfinite(n):
        raise ValueError("axis fit: a zero or non-finite vector (no motion to learn from?)")
    return np.asarray(v / n)


def dominant_axis(gyr: FloatArray) -> tuple[FloatArray, float]:
    """The unit axis the rates turn about most, and the ratio of the two largest
    eigenvalues of Σ ω ωᵀ (large: a clean 1-DOF motion; near 1: no single axis).

    The sign is chosen so that the largest component is positive."""
    w = np.asarray(gyr, dtype=float)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) < 3:
        raise ValueError(f"dominant_axis: gyro rates must be N×3 with N >= 3, got {w.shape}")
    vals, vecs = np.linalg.eigh(w.T @ w)
    axis = vecs[:, -1]
    if axis[np.argmax(np.abs(axis))] < 0:
        axis = -axis
    ratio = float(vals[-1] / max(vals[-2], 1e-30))
    return axis, ratio


@dataclass(frozen=True)
class AxisFit:
    """A unit's axes found from data (sensor-frame unit vectors)."""

    rotation: FloatArray  # positive rate about it is dφ/dt
    along: FloatArray  # reads +|g| at φ = 0
    normal: FloatArray  # reads |g|·sin φ
    #: slope of the camera's φ against the integrated gyro rate, with an offset
    #: (≈ 1 when consistent; the Kinect's thigh 0.6-1.0)
    gyro_scale: float
    #: RMS (rad) of the camera's φ about the integrated gyro rate (Eq. 2 + offset + drift)
    gyro_residual_rad: float
    #: RMS (rad) of the accelerometer angle atan2(f·N, f·A) about the camera's φ
    accel_residual_rad: float
    #: angle (rad) between the gyro's principal axis and N × A from the accelerometer
    axis_disagreement_rad: float
    #: eigenvalue ratio of the gyro's principal axis
    eigen_ratio: float
    samples: int
    #: the in-plane turn (rad) ``zero_in_plane`` gave ``along``/``normal``
    zero_offset_rad: float = 0.0
    #: where the rotation's sign came from: ``camera`` (its φ follows the
    #: integrated rate, ``gyro_scale`` >= ``MIN_CAMERA_GAIN``) or ``excursions``
    #: (``excursion_sign``: the camera did not follow the unit)
    sign_from: str = "camera"

    def signed_axes(self) -> SignedAxes:
        return nearest_signed_axes(self.rotation, self.along, self.normal)

    def toml(self, name: str, segment: str) -> str:
        """The ``[units.NAME]`` entry with the fitted vectors themselves (a
        SESSION.toml axis may be a 3-vector: no rounding cost)."""

        def v(x: FloatArray) -> str:
            return "[" + ", ".join(f"{c:.4f}" for c in x.tolist()) + "]"

        return (
            f"[units.{name}]  # found from data (vectors)\n"
            f'segment = "{segment}"\n'
            f"rotation = {v(self.rotation)}\n"
            f"along = {v(self.along)}\n"
            f"normal = {v(self.normal)}\n"
        )


@dataclass(frozen=True)
class SignedAxes:
    """SESSION.toml's ``rotation``/``along``/``normal`` (``+x`` .. ``-z``) and
    the angle (rad) between each rounded axis and the fitted vector."""

    rotation: str
    along: str
    normal: str
    errors_rad: tuple[float, float, float]

    def toml(self, name: str, segment: str) -> str:
        errs = ", ".join(f"{math.degrees(e):.0f}°" for e in self.errors_rad)
        return (
            f"[units.{name}]  # found from data; rounding costs {errs} "
            "(rotation, along, normal)\n"
            f'segment = "{segment}"\n'
            f'rotation = "{self.rotation}"\n'
            f'along = "{self.along}"\n'
            f'normal = "{self.normal}"\n'
        )


def _signed(i: int, s: float) -> str:
    return ("+" if s > 0 else "-") + AXIS_NAMES[i]


def nearest_signed_axes(rotation: FloatArray, along: FloatArray, normal: FloatArray) -> SignedAxes:
    """The assignment of three different signed sensor axes closest to the
    three vectors (largest summed cosine), with the angle each one is off."""
    vecs = [np.asarray(rotation), np.asarray(along), np.asarray(normal)]
    best: tuple[float, tuple[int, ...], tuple[float, ...]] | None = None
    for perm in itertools.permutations(range(3)):
        signs = tuple(1.0 if vecs[k][perm[k]] >= 0 else -1.0 for k in range(3))
        score = sum(abs(float(vecs[k][perm[k]])) for k in range(3))
        if best is None or score > best[0]:
            best = (score, perm, signs)
    assert best is not None
    _, perm, signs = best
    names = [_signed(perm[k], signs[k]) for k in range(3)]
    errors = tuple(
        math.acos(min(1.0, abs(float(vecs[k][perm[k]])) / float(np.linalg.norm(vecs[k]))))
        for k in range(3)
    )
    return SignedAxes(names[0], names[1], names[2], (errors[0], errors[1], errors[2]))


def fit_from_camera(
    t_ns: Sequence[int] | npt.NDArray[np.int64],
    acc: FloatArray,
    gyr: FloatArray,
    cam_t_ns: Sequence[int] | npt.NDArray[np.int64],
    cam_phi: Sequence[float] | FloatArray,
    *,
    gravity: float = 9.80665,
) -> AxisFit:
    """Find a unit's axes from its samples and the camera's inclination φ of
    its segment over the same time (only where both exist).

    The camera's φ is interpolated at the sample times inside the camera's
    span. Raises ValueError when the segment barely moved (under 10° of φ):
    then no plane of motion can be told apart.
    """
    t = np.asarray(t_ns, dtype=np.int64)
    a = np.asarray(acc, dtype=float)
    w = np.asarray(gyr, dtype=float)
    ct = np.asarray(cam_t_ns, dtype=np.int64)
    cphi = np.unwrap(np.asarray(cam_phi, dtype=float))
    if len(ct) < 3:
        raise ValueError(f"fit_from_camera: {len(ct)} camera frames, need at least 3")
    inside = (t >= ct[0]) & (t <= ct[-1])
    if int(inside.sum()) < 6:
        raise ValueError("fit_from_camera: fewer than 6 samples inside the camera's span")
    t, a, w = t[inside], a[inside], w[inside]
    phi = np.interp((t - ct[0]).astype(float), (ct - ct[0]).astype(float), cphi)
    if float(np.ptp(phi)) < math.radians(10.0):
        raise ValueError(
            f"fit_from_camera: the segment moved {math.degrees(float(np.ptp(phi))):.1f}° "
            "while the camera saw it; at least 10° is needed to find its plane of motion"
        )
    # Accelerometer: f ≈ |g|(cos φ A + sin φ N) + c, least squares in A, N, c.
    basis = np.column_stack([np.cos(phi), np.sin(phi), np.ones_like(phi)])
    coef, *_ = np.linalg.lstsq(basis, a / gravity, rcond=None)
    along_raw, normal_raw = coef[0], coef[1]
    axis_acc = _unit(np.cross(normal_raw, along_raw))
    # Gyroscope: principal axis, sign from the camera's φ against the integrated
    # rate (Eq. 2) with an offset. No drift term there: over a short motion from
    # rest (UTD-MHAD's first halves, about 1.3 s) a drift in time is the motion
    # itself and takes its slope, up to its sign.
    axis_gyr, ratio = dominant_axis(w)
    dt = np.diff(t).astype(float) * 1e-9
    rate = w @ axis_gyr
    angle = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)])
    (scale, _), *_ = np.linalg.lstsq(np.column_stack([angle, np.ones_like(angle)]), phi, rcond=None)
    sign_from, sign = "camera", math.copysign(1.0, scale)
    if abs(scale) < MIN_CAMERA_GAIN:
        # the camera does not follow the unit (UTD-MHAD a25_s4's first half: the
        # Kinect's thigh tilts back 12° while the unit turns 57° forward): its
        # sign is no evidence; the segment's own excursions from rest are
        sign_from = "excursions"
        up, _ = front_update(UnitFront(FrontParams()), t, a, w)
        sign = excursion_sign(up, axis_gyr)
    axis_gyr, scale, angle = sign * axis_gyr, sign * scale, sign * angle
    secs = (t - t[0]).astype(float) * 1e-9
    design = np.column_stack([angle, np.ones_like(angle), secs])
    sol, *_ = np.linalg.lstsq(design, phi, rcond=None)
    gyro_res = float(np.sqrt(np.mean((design @ sol - phi) ** 2)))
    disagreement = math.acos(min(1.0, abs(float(axis_gyr @ axis_acc))))
    # The rotation axis: the gyro's when it is a clean 1-DOF motion, else the
    # accelerometer's (it sees the plane even when the rates are small).
    rotation = axis_gyr if ratio >= 4.0 else axis_acc * math.copysign(1.0, axis_gyr @ axis_acc)
    along = _unit(along_raw - (along_raw @ rotation) * rotation)
    normal = _unit(np.cross(along, rotation))  # N = A × rotation (module docstring)
    along, normal, zero = zero_in_plane(a, phi, along, normal)
    theta_a = phi + _wrap(np.arctan2(a @ normal, a @ along) - phi)
    offset = float(np.mean(theta_a - phi))
    accel_res = float(np.sqrt(np.mean((theta_a - offset - phi) ** 2)))
    return AxisFit(
        rotation=rotation,
        along=along,
        normal=normal,
        gyro_scale=float(scale),
        gyro_residual_rad=gyro_res,
        accel_residual_rad=accel_res,
        axis_disagreement_rad=disagreement,
        eigen_ratio=ratio,
        samples=len(t),
        zero_offset_rad=zero,
        sign_from=sign_from,
    )


def excursion_sign(up: FloatArray, rotation: FloatArray) -> float:
    """+1 when the segment's angle about ``rotation`` (φ = atan2(u·N, u·A), A =
    the first ``up`` ⟂ rotation, N = A × rotation, unwrapped) lies mostly above
    its start (the median of its first 2 % of samples), else −1: a segment's
    excursions from its rest pose are mostly the positive φ of
    docs/contract.md §1 (flexion: anterior, lateral), so ``excursion_sign ·
    rotation`` is the signed axis when no camera tells it. ``up``: the
    gravity direction per sample in the sensor frame, the front end's
    (operators/orientation.py): a fast forearm curl accelerates f by up to
    1.2 g (UTD-MHAD a16_s2), which turns f's own angle the wrong way.
    A segment that starts flexed (UTD-MHAD a24 starts seated) gets the wrong
    sign: it is the fallback of ``fit_from_camera``, not its rule."""
    r = _unit(np.asarray(rotation, dtype=float))
    along = _unit(up[0] - float(up[0] @ r) * r)
    normal = np.cross(along, r)
    phi = np.unwrap(np.arctan2(up @ normal, up @ along))  # a forearm curls past ±180°
    return 1.0 if float(np.mean(phi - np.median(phi[: max(1, len(phi) // 50)]))) >= 0 else -1.0


def _wrap(x: FloatArray) -> FloatArray:
    """Angles into [−π, π)."""
    return np.asarray(np.remainder(x + math.pi, 2.0 * math.pi) - math.pi)


def zero_in_plane(
    acc: FloatArray, phi: FloatArray, along: FloatArray, normal: FloatArray
) -> tuple[FloatArray, FloatArray, float]:
    """``along`` and ``normal`` turned together in their plane (about the
    rotation axis, so N = A × rotation still holds) by the circular mean c of
    atan2(f·N, f·A) − φ over matching rows of ``acc`` and the camera's ``phi``:
    afterwards the accelerometer angle is φ on average (``along`` reads +|g| at
    φ = 0, the SESSION.toml contract). Returns (along, normal, c)."""
    d = np.arctan2(acc @ normal, acc @ along) - np.asarray(phi, dtype=float)
    c = math.atan2(float(np.mean(np.sin(d))), float(np.mean(np.cos(d))))
    cc, sc = math.cos(c), math.sin(c)
    return _unit(cc * along + sc * normal), _unit(cc * normal - sc * along), c


def joint_axes_from_gyros(
    gyr1: FloatArray, gyr2: FloatArray, *, iterations: int = 50
) -> tuple[FloatArray, FloatArray, float]:
    """The hinge axis in unit 1's and unit 2's frames from their gyro rates
    (time-aligned N×3 arrays), and the RMS residual (rad/s) of
    |ω₁ × j₁| − |ω₂ × j₂| (Seel et al. 2012). The common sign of the pair is
    left open (j₁, j₂ and −j₁, −j₂ fit alike); the signs are chosen so that
    j₁'s largest component is positive and ω₁·j₁ and ω₂·j₂ correlate
    positively (both measure the same hinge rate plus the segments' common
    rotation)."""
    w1 = np.asarray(gyr1, dtype=float)
    w2 = np.asarray(gyr2, dtype=float)
    if w1.shape != w2.shape or w1.ndim != 2 or w1.shape[1] != 3 or len(w1) < 10:
        raise ValueError(
            f"joint_axes_from_gyros: need two N×3 arrays, N >= 10; got {w1.shape}, {w2.shape}"
        )

    def vec(th: float, ph: float) -> FloatArray:
        return np.array([math.cos(th) * math.cos(ph), math.cos(th) * math.sin(ph), math.sin(th)])

    def residual(x: FloatArray) -> FloatArray:
        j1, j2 = vec(x[0], x[1]), vec(x[2], x[3])
        return np.asarray(
            np.linalg.norm(np.cross(w1, j1), axis=1) - np.linalg.norm(np.cross(w2, j2), axis=1)
        )

    # Start from the principal axes, and from a few others (the cost has
    # local minima); Gauss-Newton with a numeric Jacobian and damping.
    a1, _ = dominant_axis(w1)
    a2, _ = dominant_axis(w2)
    cands = [a1, *np.eye(3)]
    cands2 = [a2, *np.eye(3)]

    def sph(v: FloatArray) -> tuple[float, float]:
        return math.asin(float(np.clip(v[2], -1.0, 1.0))), math.atan2(float(v[1]), float(v[0]))

    starts = [np.array([*sph(v1), *sph(v2)]) for v1 in cands for v2 in cands2]
    best_x, best_cost = starts[0], math.inf
    for x0 in starts:
        x = x0.copy()
        mu = 1e-3
        r = residual(x)
        cost = float(r @ r)
        for _ in range(iterations):
            J = np.empty((len(r), 4))
            for k in range(4):
                dx = np.zeros(4)
                dx[k] = 1e-6
                J[:, k] = (residual(x + dx) - r) / 1e-6
            step = np.linalg.solve(J.T @ J + mu * np.eye(4), -J.T @ r)
            xn = x + step
            rn = residual(xn)
            cn = float(rn @ rn)
            if cn < cost:
                x, r, cost, mu = xn, rn, cn, mu * 0.3
                if float(np.linalg.norm(step)) < 1e-10:
                    break
            else:
                mu *= 10.0
                if mu > 1e8:
                    break
        if cost < best_cost:
            best_x, best_cost = x, cost
    j1, j2 = vec(best_x[0], best_x[1]), vec(best_x[2], best_x[3])
    if float(np.corrcoef(w1 @ j1, w2 @ j2)[0, 1]) < 0:
        j2 = -j2
    if j1[np.argmax(np.abs(j1))] < 0:
        j1, j2 = -j1, -j2
    return j1, j2, math.sqrt(best_cost / len(w1))


# -- the camera's segment inclination -------------------------------------------------


def anterior_direction(
    frames: Sequence[Mapping[str, Sequence[float]]], *, up: Sequence[float] = (0.0, 1.0, 0.0)
) -> FloatArray:
    """The subject's forward direction in the camera frame, up × (hip_right − hip_left),
    averaged over the frames and made horizontal."""
    u = _unit(np.asarray(up, dtype=float))
    lateral = np.mean([np.subtract(f["hip_right"], f["hip_left"]) for f in frames], axis=0)
    fwd = np.cross(u, lateral)
    return _unit(fwd - (fwd @ u) * u)


def segment_inclination(
    frames: Sequence[Mapping[str, Sequence[float]]],
    proximal: str,
    distal: str,
    *,
    plane: str = "sagittal",
    side: str = "right",
    up: Sequence[float] = (0.0, 1.0, 0.0),
) -> FloatArray:
    """φ (rad, unwrapped) of the segment proximal→distal from the downward
    vertical in its plane of motion, per frame (docs/contract.md §1): positive when
    the distal end moves anterior (``sagittal``) or lateral (``frontal``)."""
    u = _unit(np.asarray(up, dtype=float))
    if plane == "sagittal":
        ref = anterior_direction(frames, up=up)
    elif plane == "frontal":
        lateral = np.mean([np.subtract(f["hip_right"], f["hip_left"]) for f in frames], axis=0)
        lateral = lateral - (lateral @ u) * u
        ref = _unit(lateral if side == "right" else -lateral)
    else:
        raise ValueError(f"segment_inclination: plane {plane!r} is not sagittal or frontal")
    d = np.array([np.subtract(f[distal], f[proximal]) for f in frames], dtype=float)
    incl: npt.NDArray[np.float64] = np.unwrap(np.arctan2(d @ ref, -(d @ u)))
    return incl


#: the segments a UTD-MHAD unit sits on, proximal → distal joints
PLACEMENT_SEGMENTS: dict[str, tuple[str, str, str]] = {
    "thigh_right": ("thigh_right", "hip_right", "knee_right"),
    "wrist_right": ("forearm_right", "elbow_right", "wrist_right"),
}
