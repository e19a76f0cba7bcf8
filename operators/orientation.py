"""orientation: each unit's gravity direction, robust to translation and
vibration, and the inclination measurement the paper's Kalman filter fuses
(issue 18 item 1). No keys, no bus: arrays in, arrays out, a small state
record per unit.

Why. The paper's Eq. 3 reads φ from one accelerometer sample: any
acceleration that is not gravity tilts it, and Eq. 4 can only widen its
variance, which a long burst of motion (walking, a squat, a tapped strap)
defeats. A segment that does not stay in one plane breaks Eq. 2's integral
about one axis too. Here each unit keeps its full 3D tilt from gyro and
accelerometer together, and the paper's 1-DOF filter runs on top of it:

- per unit, VQF (D. Laidig, T. Seel, "VQF: Highly accurate IMU orientation
  estimation with bias estimation and magnetic disturbance rejection",
  Information Fusion 91, 2023; the ``vqf`` package, its C++ class ``VQF``),
  6D, causal: the accelerometer is low-passed in an almost-inertial frame
  (``tau_acc_s``) before it corrects the inclination, so accelerations that
  average out (walking, tapping, vibration) do not pull it; the gyro bias is
  estimated at rest and in motion. ``front_update`` steps it per batch, and
  ``up`` is the earth's up direction in the sensor frame after each sample;
- ``inclination_columns`` turns that into what the filter fuses, per sample:
  φ = atan2(u·N, u·A) (the segment's inclination in its plane of motion, the
  atan2 form of Eq. 3 with the gravity direction u in place of f), its
  variance r/cos²ψ (ψ = asin(u·R), how far the segment is out of its plane:
  φ is undefined when u lies along R), the rate dφ/dt = ω·k(u) with
  k = (a·(N × u) − n·(A × u))/(a² + n²), a = u·A, n = u·N (from
  du/dt = u × ω: exact for any motion, k = R when u stays in the plane), and ψ.

The Kalman filter on top (Eq. 6 and its corrections) is unchanged: θ predicted
with the rate, corrected by φ, b_ω and e_θ calibrated by the camera. Its b_ω
is the bias left after VQF's own (the rate is ω − b_VQF), its e_θ the
in-plane mounting offset, as for Eq. 3.

Irregular sampling. VQF's coefficients are set for one sample time T₀ (the
first interval). A sample that comes dt after the previous one steps VQF
with ω·dt/T₀, the rotation over its real interval (Eq. 6's T_s); the
accelerometer's low-pass is per sample. The first sample of a unit only
starts it (no rotation: there is no interval before it): its ``up`` is
f/|f|.
"""

from __future__ import annotations

import gc
import math
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

#: intervals outside this (s) are taken as the first one: a clock jump, not a rate
_DT_MIN_S, _DT_MAX_S = 1e-5, 1.0


@dataclass(frozen=True)
class FrontParams:
    """The front end's parameters. ``tau_acc_s``: VQF's accelerometer time
    constant (its default, 3 s; longer trusts the gyro longer);
    ``rest_bias`` / ``motion_bias``: VQF's bias estimation at rest and in
    motion; ``bias_clip_deg_s``: the largest gyro bias VQF estimates, per
    axis (VQF's ``biasClip``; its default, 2 °/s, is for calibrated units:
    a bias beyond it is never estimated and, as VQF's rest detection also
    asks the low-passed rate to be within it, rest is never detected, and the
    bias left tilts the estimate by about bias × ``tau_acc_s``; MEMS units
    such as the MPU-6050 have a zero-rate offset of up to ±20 °/s, the
    simulator 0.5-3 °/s: shoulder abduction 0.83° → 0.62° on seeds 6-10 of
    ``jointflow bench accuracy``, the same with 5 or 20); ``r_rad2``: the
    variance of φ from the front end when the segment is in its plane (the
    filter's r for this method)."""

    tau_acc_s: float = 3.0
    rest_bias: bool = True
    motion_bias: bool = True
    bias_clip_deg_s: float = 20.0
    r_rad2: float = 1e-4


@dataclass
class UnitFront:
    """One unit's front end: VQF (None until the second sample gives the
    sample time), that time T₀, the last sample's time and, before VQF
    exists, the first sample's accelerometer."""

    params: FrontParams
    vqf: Any = None
    ts0_s: float = 0.0
    t_last_ns: int = -1
    acc0: F64 = field(default_factory=lambda: np.zeros(3))

    def snapshot(self) -> dict[str, Any]:
        """Everything ``restore`` needs (plain lists and numbers: JSON-able)."""
        state = None
        if self.vqf is not None:
            state = {k: np.asarray(v).tolist() for k, v in self.vqf.state.items()}
        return {
            "ts0_s": self.ts0_s,
            "t_last_ns": self.t_last_ns,
            "acc0": self.acc0.tolist(),
            "vqf": state,
        }

    def restore(self, snap: dict[str, Any]) -> None:
        self.ts0_s = float(snap["ts0_s"])
        self.t_last_ns = int(snap["t_last_ns"])
        self.acc0 = np.asarray(snap["acc0"], dtype=float)
        self.vqf = None
        if snap["vqf"] is not None:
            self.vqf = _new_vqf(self.params, self.ts0_s)
            state = self.vqf.state
            for k, v in snap["vqf"].items():
                old = state[k]
                state[k] = np.asarray(v, dtype=np.asarray(old).dtype).reshape(np.shape(old))
            self.vqf.state = state


def _new_vqf(p: FrontParams, ts_s: float) -> Any:
    from vqf import VQF

    v = VQF(ts_s, tauAcc=p.tau_acc_s, biasClip=p.bias_clip_deg_s)
    v.setRestBiasEstEnabled(p.rest_bias)
    v.setMotionBiasEstEnabled(p.motion_bias)
    return v


def up_from_quat(q: F64) -> F64:
    """Earth up (z of VQF's earth frame) in the sensor frame, R(q)ᵀ·e_z, for
    sensor-to-earth [w x y z] rows."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)


def front_update(front: UnitFront, t_ns: I64, acc: F64, gyr: F64) -> tuple[F64, F64]:
    """Step one unit's front end over a batch (rows in time order, after the
    last one stepped); returns (up N×3, the gyro rates less VQF's bias N×3)."""
    n = len(t_ns)
    up = np.empty((n, 3))
    unbiased = np.array(gyr, dtype=float, copy=True)
    if n == 0:
        return up, unbiased
    k = 0
    if front.vqf is None:
        if front.t_last_ns < 0:  # the unit's first sample: it only starts the filter
            front.acc0 = np.array(acc[0], dtype=float)
            front.t_last_ns = int(t_ns[0])
            up[0] = _direction(front.acc0)
            k = 1
            if n == 1:
                return up, unbiased
        first_dt = (int(t_ns[k]) - front.t_last_ns) * 1e-9
        front.ts0_s = first_dt if _DT_MIN_S <= first_dt <= _DT_MAX_S else 0.01
        front.vqf = _new_vqf(front.params, front.ts0_s)
        front.vqf.updateBatch(np.zeros((1, 3)), front.acc0.reshape(1, 3))
    quat, bias, scale = _vqf_batch(front, t_ns[k:], acc[k:], gyr[k:])
    up[k:] = up_from_quat(quat)
    unbiased[k:] -= bias / scale[:, None]
    return up, unbiased


def _vqf_batch(front: UnitFront, t_ns: I64, acc: F64, gyr: F64) -> tuple[F64, F64, F64]:
    """VQF (started) stepped over rows after the last one: its quaternions,
    its bias estimates (of ω·scale) and each row's ω scale (``_scale``)."""
    prev = np.concatenate([[front.t_last_ns], t_ns[:-1]]).astype(np.int64)
    scale = _scale((t_ns - prev) * 1e-9, front.ts0_s)
    g = np.ascontiguousarray(gyr * scale[:, None])
    out = front.vqf.updateBatch(g, np.ascontiguousarray(acc, dtype=float))
    front.t_last_ns = int(t_ns[-1])
    return out["quat6D"], out["bias"], scale


def _scale(dt: F64, ts0_s: float) -> F64:
    """ω's factor for VQF over intervals ``dt`` (s): dt/T₀, an interval outside
    [_DT_MIN_S, _DT_MAX_S] taken as T₀ (a clock jump, not a rate)."""
    return np.where((dt < _DT_MIN_S) | (dt > _DT_MAX_S), ts0_s, dt) / ts0_s


def _direction(a: F64) -> F64:
    norm = float(np.linalg.norm(a))
    return a / norm if norm > 0 and math.isfinite(norm) else np.array([0.0, 0.0, 1.0])


@numba.njit(cache=True, nogil=True)
def _inclination(
    ux: float, uy: float, uz: float, wx: float, wy: float, wz: float, along: F64, normal: F64,
    rotation: F64, r: float,
) -> tuple[float, float, float, float]:  # fmt: skip
    """One sample's (φ, var φ, dφ/dt, ψ) from its gravity direction u and rate ω
    (``inclination_columns``)."""
    a = along[0] * ux + along[1] * uy + along[2] * uz
    n = normal[0] * ux + normal[1] * uy + normal[2] * uz
    s = rotation[0] * ux + rotation[1] * uy + rotation[2] * uz
    s = min(1.0, max(-1.0, s))
    c2 = a * a + n * n
    # k = (a·(N × u) − n·(A × u)) / (a² + n²); dφ/dt = ω·k
    kx = a * (normal[1] * uz - normal[2] * uy) - n * (along[1] * uz - along[2] * uy)
    ky = a * (normal[2] * ux - normal[0] * uz) - n * (along[2] * ux - along[0] * uz)
    kz = a * (normal[0] * uy - normal[1] * ux) - n * (along[0] * uy - along[1] * ux)
    rate = (wx * kx + wy * ky + wz * kz) / max(c2, 1e-6)
    return math.atan2(n, a), r / max(c2, 1e-6), rate, math.asin(s)


@numba.njit(cache=True, nogil=True)
def inclination_columns(
    up: F64,
    gyr: F64,
    along: F64,
    normal: F64,
    rotation: F64,
    r: float,
    phi_out: F64,
    r_out: F64,
    w_out: F64,
    psi_out: F64,
) -> None:
    """Per sample (rows of ``up`` and ``gyr``), a unit's inputs to the fusion
    from its gravity direction u: φ = atan2(u·N, u·A), its variance r/cos²ψ,
    the rate dφ/dt = ω·k(u) (module docstring) and ψ = asin(u·R), the angle out
    of the plane of motion."""
    for i in range(up.shape[0]):
        phi_out[i], r_out[i], w_out[i], psi_out[i] = _inclination(
            up[i, 0], up[i, 1], up[i, 2], gyr[i, 0], gyr[i, 1], gyr[i, 2], along, normal,
            rotation, r,
        )  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _from_quat(
    q: F64, bias: F64, gyr: F64, scale: float, axes: F64, r: float
) -> tuple[float, float, float, float]:  # fmt: skip
    """``_inclination`` of one sample from VQF's quaternion ``q`` (its up:
    ``up_from_quat``) and bias (ω·scale was stepped)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    ux, uy, uz = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    wx, wy, wz = gyr[0] - bias[0] / scale, gyr[1] - bias[1] / scale, gyr[2] - bias[2] / scale
    return _inclination(ux, uy, uz, wx, wy, wz, axes[0], axes[1], axes[2], r)


@numba.njit(cache=True, nogil=True)
def _inclination_one(
    q: F64, bias: F64, gyr: F64, scale: float, axes: F64, r: float, out: F64
) -> None:  # fmt: skip
    """(φ, var φ, dφ/dt, ψ) of one sample into ``out`` (``_from_quat``)."""
    out[0], out[1], out[2], out[3] = _from_quat(q, bias, gyr, scale, axes, r)


@numba.njit(cache=True, nogil=True)
def _inclination_rows(
    quat: F64, bias: F64, gyr: F64, scale: F64, axes: F64, r: float, out: F64
) -> None:  # fmt: skip
    """(φ, var φ, dφ/dt, ψ) of each row into ``out``'s (``_from_quat``)."""
    for i in range(quat.shape[0]):
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = _from_quat(
            quat[i], bias[i], gyr[i], scale[i], axes, r
        )


def unit_inputs(
    front: UnitFront,
    t_ns: I64,
    acc: F64,
    gyr: F64,
    along: F64,
    normal: F64,
    rotation: F64,
) -> tuple[F64, F64, F64, F64]:
    """A unit's batch through its front end: (φ, var φ, dφ/dt, ψ) per sample,
    what the fusion takes for this unit (the interface of the paper's
    Eq. 3-5 columns: inclination, its variance, the rate)."""
    up, w = front_update(front, t_ns, acc, gyr)
    n = len(t_ns)
    phi, var, rate, psi = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    inclination_columns(
        up,
        w,
        np.asarray(along, dtype=float),
        np.asarray(normal, dtype=float),
        np.asarray(rotation, dtype=float),
        front.params.r_rad2,
        phi,
        var,
        rate,
        psi,
    )
    return phi, var, rate, psi


class FrontSource:
    """A unit's inputs to the fusion through its front end: the columns the
    estimation takes from a unit (φ, its variance, the rate; as
    accel_angle.SegmentAngle gives them for Eq. 3-5), and ψ of the last batch."""

    __slots__ = ("_acc1", "_axes", "_gyr1", "_one", "front", "psi")

    def __init__(
        self,
        along: tuple[float, float, float],
        normal: tuple[float, float, float],
        rotation: tuple[float, float, float],
        params: FrontParams,
    ) -> None:
        self._axes = np.array([along, normal, rotation], dtype=np.float64)
        self.front = UnitFront(params)
        #: a message's one sample: its acc and gyr, its φ, var φ, dφ/dt, ψ
        self._acc1, self._gyr1, self._one = np.zeros(3), np.zeros(3), np.zeros((1, 4))
        self.psi = np.zeros(0)
        _warm_up()

    def set_axes(self, along: F64, normal: F64, rotation: F64) -> None:
        """New axes (found from data): the front end's state is the unit's own, kept."""
        self._axes = np.array([along, normal, rotation], dtype=np.float64)

    def inputs(self, ts: I64, acc: Any, gyr: Any) -> F64:
        """φ, var φ, dφ/dt of each sample (a row each, the rows of ``acc`` and
        ``gyr``: arrays, or tuples of 3-tuples as a message holds them)."""
        f = self.front
        if type(acc) is tuple and len(acc) == 1 and f.vqf is not None:
            # a message's one sample: VQF's own step, no batch arrays
            t = int(ts[0])
            dt = (t - f.t_last_ns) * 1e-9
            sc = dt / f.ts0_s if _DT_MIN_S <= dt <= _DT_MAX_S else 1.0  # as _scale
            a, g = self._acc1, self._gyr1
            a[:], g[:] = acc[0], gyr[0]
            v = f.vqf
            v.update(g * sc, a)
            _inclination_one(v.getQuat6D(), v.getBiasEstimate()[0], g, sc, self._axes,
                             f.params.r_rad2, self._one[0])  # fmt: skip
            f.t_last_ns = t
            self.psi = self._one[:, 3]
            return self._one[:, :3]
        a = np.asarray(acc, dtype=np.float64)
        g = np.asarray(gyr, dtype=np.float64)
        ax = self._axes
        if f.vqf is None:  # the unit's first samples start VQF (front_update)
            phi, var, rate, self.psi = unit_inputs(f, ts, a, g, ax[0], ax[1], ax[2])
            return np.stack([phi, var, rate], axis=1)
        quat, bias, scale = _vqf_batch(f, ts, a, g)
        rows = np.empty((len(ts), 4))
        _inclination_rows(quat, bias, g, scale, ax, f.params.r_rad2, rows)
        self.psi = rows[:, 3]
        return rows[:, :3]


_WARM: list[bool] = []


def _warm_up() -> None:
    """The compiled functions called once, with the types the estimation
    passes, when the first front end is made (as hinge._warm_up): not on a
    live stream's first samples."""
    if _WARM or getattr(numba.config, "DISABLE_JIT", False):
        return
    _WARM.append(True)
    f = FrontSource((1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), FrontParams())
    t = np.arange(4, dtype=np.int64) * 10_000_000
    acc, gyr = np.array([[0.0, 0.0, 9.8]] * 4), np.zeros((4, 3))
    f.inputs(t[:2], acc[:2], gyr[:2])
    f.inputs(t[2:3], ((0.0, 0.0, 9.8),), ((0.0, 0.0, 0.0),))
    f.inputs(t[3:], acc[3:], gyr[3:])
    gc.collect()  # what numba and vqf's import left behind frozen (hinge._warm_up)
    gc.freeze()
