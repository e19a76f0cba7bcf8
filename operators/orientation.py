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
with (ω − b)·dt/T₀ + b, the rotation over its real interval (Eq. 6's T_s)
and VQF's bias estimate b unscaled: a bias scaled by the intervals' jitter
(15-20 °/s × 5 %) is noise that keeps VQF's rest detection off, and its
bias estimate with it (squat seed 16 of ``jointflow bench supervisor``: 7-20
°/s of the bias left after 10 s). Until VQF's first rest is over (at most
``FIRST_REST_S``; the session starts at rest) b is not known: ω is scaled by
whole lost samples only. The accelerometer's low-pass is per sample. The
first sample of a unit only starts it (no rotation: there is no interval
before it): its ``up`` is f/|f|.

The supervisor's input in inertial mode (``UnitFront.pull``): VQF's angle
turns over τ_acc when a unit slips on its segment, and the filter on top
follows it over ``r_front``'s 10 s more: a ramp, which the inertial test
takes for a drifting bias. So the test reads Eq. 3's angle of the
accelerometer itself in the unit's plane less the integral of the rate the
filter takes, low-passed over ``PULL_TAU_S``: a step when the unit slips
(docs/contract.md §1.6).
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
#: the raw pull's low-pass (s): the supervisor reads it once a publish period (0.5 s)
PULL_TAU_S = 0.5
#: ``UnitFront.pull``'s slots: ∫ rate dt, the low-passed pull, started, the rate held
P_GYRO, P_PULL, P_STARTED, P_RATE = range(4)
#: VQF is given ω unscaled until its first rest is over (``_gyro_in``), at most this
#: long (s) after a unit's first sample: twice the 1.5 s of stillness VQF's rest needs
FIRST_REST_S = 3.0
#: an accelerometer reading beyond this (m/s², 6 g) is not a segment's motion plus
#: gravity but an impact or a clipped axis: VQF steps it on the gyro alone (it skips
#: a [0 0 0] accelerometer) and the pull holds. Without it, 0.5 s clipped at 16 g
#: tilts VQF's gravity 43° and it takes over 10 s to come back (τ_acc's low-pass
#: averages the clip in). 6 g from BROAD: 5.5 g is the largest of its undisturbed
#: trials (15, fast translation), its tapping (24) reaches 16 g.
ACC_MAX = 6.0 * 9.81
#: VQF's sample time T₀ is set again from the median of a unit's first intervals
#: (this many) where it is more than ``T0_TOLERANCE`` off the first one: one interval
#: of a jittered stream (the simulator's units, 5-6.5 ms) can be a third of the rest,
#: and ω scaled by whole lost samples until the first rest (``_gyro_in``) then doubles
#: or triples a unit's bias, which keeps VQF's rest detection off until
#: ``FIRST_REST_S``: a hinge then starts mid-motion (the live demo's knee 10-12°
#: in 1 run of 3 under load, where its first message came at another sample)
T0_INTERVALS = 16
T0_TOLERANCE = 0.25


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
    #: the supervisor's input in inertial mode (``raw_pull``; slots P_*)
    pull: F64 = field(default_factory=lambda: np.zeros(4))
    #: VQF's latest bias estimate (rad/s), whether it detected a rest yet, and
    #: whether the rotation is scaled to each interval yet (``_gyro_in``), at
    #: the latest from ``scaled_from_ns``
    bias: F64 = field(default_factory=lambda: np.zeros(3))
    #: samples whose accelerometer was beyond ``ACC_MAX`` (stepped on the gyro alone)
    implausible: int = 0
    rested: bool = False
    scaled: bool = False
    scaled_from_ns: int = 0
    #: the first intervals (s) until T₀ is settled (``_settle_t0``)
    intervals: list[float] = field(default_factory=list)
    t0_settled: bool = False

    def snapshot(self) -> dict[str, Any]:
        """Everything ``restore`` needs (plain lists and numbers: JSON-able)."""
        state = None
        if self.vqf is not None:
            state = {k: np.asarray(v).tolist() for k, v in self.vqf.state.items()}
        return {
            "ts0_s": self.ts0_s,
            "t_last_ns": self.t_last_ns,
            "acc0": self.acc0.tolist(),
            "pull": self.pull.tolist(),
            "bias": self.bias.tolist(),
            "rested": self.rested,
            "scaled": self.scaled,
            "scaled_from_ns": self.scaled_from_ns,
            "intervals": list(self.intervals),
            "t0_settled": self.t0_settled,
            "vqf": state,
        }

    def restore(self, snap: dict[str, Any]) -> None:
        self.ts0_s = float(snap["ts0_s"])
        self.t_last_ns = int(snap["t_last_ns"])
        self.acc0 = np.asarray(snap["acc0"], dtype=float)
        self.pull = np.asarray(snap.get("pull", [0.0] * 4), dtype=float)
        self.bias = np.asarray(snap.get("bias", [0.0] * 3), dtype=float)
        self.rested, self.scaled = bool(snap.get("rested")), bool(snap.get("scaled", True))
        self.scaled_from_ns = int(snap.get("scaled_from_ns", 0))
        self.intervals = [float(x) for x in snap.get("intervals", [])]
        self.t0_settled = bool(snap.get("t0_settled", True))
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
        rests = front.params.rest_bias  # (VQF detects no rest without it)
        front.scaled = not rests
        front.scaled_from_ns = front.t_last_ns + int(FIRST_REST_S * 1e9 * rests)
        front.vqf.updateBatch(np.zeros((1, 3)), front.acc0.reshape(1, 3))
    quat, bias, _ = _vqf_batch(front, t_ns[k:], acc[k:], gyr[k:])
    up[k:] = up_from_quat(quat)
    unbiased[k:] -= bias
    return up, unbiased


def _vqf_batch(front: UnitFront, t_ns: I64, acc: F64, gyr: F64) -> tuple[F64, F64, F64]:
    """VQF (started) stepped over rows after the last one (``_gyro_in``): its
    quaternions, its bias estimates (rad/s) and each row's interval (s)."""
    prev = np.concatenate([[front.t_last_ns], t_ns[:-1]]).astype(np.int64)
    if not front.t0_settled:
        _settle_t0(front, (t_ns - prev) * 1e-9, acc[0])
    scale = _scale((t_ns - prev) * 1e-9, front.ts0_s)
    n = len(t_ns)
    quat, bias = np.empty((n, 4)), np.empty((n, 3))
    acc = _plausible(front, acc)
    k = 0
    while k < n and not front.scaled:  # a sample at a time until then: as a message's
        quat[k] = _vqf_one(front, int(t_ns[k]), np.ascontiguousarray(acc[k], dtype=float),
                           gyr[k], float(scale[k]))  # fmt: skip
        bias[k] = front.bias
        k += 1
    if k < n:
        g = _gyro_in(gyr[k:], scale[k:, None], front)
        out = front.vqf.updateBatch(np.ascontiguousarray(g, dtype=float),
                                    np.ascontiguousarray(acc[k:], dtype=float))  # fmt: skip
        quat[k:], bias[k:] = out["quat6D"], out["bias"]
        front.t_last_ns = int(t_ns[-1])
        front.bias = bias[-1].copy()
    return quat, bias, scale * front.ts0_s


def _vqf_one(front: UnitFront, t_ns: int, a: F64, g: F64, sc: float) -> F64:
    """VQF (started) stepped by one sample (``_gyro_in``): its quaternion."""
    v = front.vqf
    if a[0] * a[0] + a[1] * a[1] + a[2] * a[2] > ACC_MAX * ACC_MAX:
        front.implausible += 1
        a = np.zeros(3)
    v.update(_gyro_in(g, sc, front), a)
    front.bias = v.getBiasEstimate()[0]
    front.t_last_ns = t_ns
    if not front.scaled:
        rest = bool(v.getRestDetected())
        front.rested = front.rested or rest
        front.scaled = (front.rested and not rest) or t_ns >= front.scaled_from_ns
    q: F64 = v.getQuat6D()
    return q


def _settle_t0(front: UnitFront, dt: F64, acc: F64) -> None:
    """The unit's first intervals ``dt`` (s) kept; once ``T0_INTERVALS`` are in,
    VQF started afresh (at rest yet: the session starts at rest) with their
    median as T₀ where the first interval was more than ``T0_TOLERANCE`` off it."""
    front.intervals += [float(x) for x in dt if _DT_MIN_S <= x <= _DT_MAX_S]
    if len(front.intervals) < T0_INTERVALS:
        return
    front.t0_settled = True
    t0 = float(np.median(front.intervals))
    front.intervals = []
    if abs(t0 / front.ts0_s - 1.0) > T0_TOLERANCE:
        front.ts0_s = t0
        front.vqf = _new_vqf(front.params, t0)
        a = np.asarray(acc, dtype=float).reshape(1, 3)
        front.vqf.updateBatch(np.zeros((1, 3)), _plausible(front, a))


def _plausible(front: UnitFront, acc: F64) -> F64:
    """``acc`` with each row beyond ``ACC_MAX`` zeroed (VQF skips it), counted."""
    bad = np.einsum("ij,ij->i", acc, acc) > ACC_MAX * ACC_MAX
    if not bad.any():
        return acc
    front.implausible += int(bad.sum())
    out: F64 = np.where(bad[:, None], 0.0, acc)
    return out


def _gyro_in(g: F64, sc: Any, front: UnitFront) -> F64:
    """What VQF is given of a rate ``g`` whose interval is ``sc`` × T₀: the
    rotation over the real interval, (ω − b)·sc, plus VQF's bias b unscaled
    (a bias scaled by the intervals' jitter is noise that keeps VQF's rest
    detection off, and its bias estimate with it: 15-20 °/s × 5 % of jitter).
    Until VQF's first rest is over (``FIRST_REST_S`` at most) its bias is not
    known (the session starts at rest): ω scaled by whole lost samples only."""
    if not front.scaled:
        # an interval counts as k lost samples from (k − 0.25) T₀ on, not k − 0.5:
        # a jittered stream's intervals reach 1.5 T₀, and ω doubled there doubles a
        # unit's bias, which keeps VQF's rest detection off
        whole: F64 = g * np.maximum(1.0, np.floor(np.asarray(sc) + 0.25))
        return whole
    b = front.bias
    out: F64 = (g - b) * sc + b
    return out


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
    q: F64, bias: F64, gyr: F64, axes: F64, r: float
) -> tuple[float, float, float, float]:  # fmt: skip
    """``_inclination`` of one sample from VQF's quaternion ``q`` (its up:
    ``up_from_quat``) and bias."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    ux, uy, uz = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    wx, wy, wz = gyr[0] - bias[0], gyr[1] - bias[1], gyr[2] - bias[2]
    return _inclination(ux, uy, uz, wx, wy, wz, axes[0], axes[1], axes[2], r)


@numba.njit(cache=True, nogil=True)
def _inclination_one(
    q: F64, bias: F64, gyr: F64, axes: F64, r: float, out: F64
) -> None:  # fmt: skip
    """(φ, var φ, dφ/dt, ψ) of one sample into ``out`` (``_from_quat``)."""
    out[0], out[1], out[2], out[3] = _from_quat(q, bias, gyr, axes, r)


@numba.njit(cache=True, nogil=True)
def _inclination_rows(
    quat: F64, bias: F64, gyr: F64, axes: F64, r: float, out: F64
) -> None:  # fmt: skip
    """(φ, var φ, dφ/dt, ψ) of each row into ``out``'s (``_from_quat``)."""
    for i in range(quat.shape[0]):
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = _from_quat(quat[i], bias[i], gyr[i], axes, r)


@numba.njit(cache=True, nogil=True)
def _pull_one(st: F64, fx: float, fy: float, fz: float, axes: F64, rate: float, dt: float) -> None:
    """One sample into the raw pull ``st`` (``UnitFront.pull``): Eq. 3's φ of
    the accelerometer itself in the unit's plane, less the integral of the
    rate the filter takes (``dt``: the interval before it), low-passed over
    ``PULL_TAU_S``, each sample weighted by cos² of f's angle out of the plane;
    an accelerometer beyond ``ACC_MAX`` only integrates the rate."""
    a = axes[0, 0] * fx + axes[0, 1] * fy + axes[0, 2] * fz
    n = axes[1, 0] * fx + axes[1, 1] * fy + axes[1, 2] * fz
    st[P_GYRO] += st[P_RATE] * dt  # the rate held over the interval, as Eq. 6
    st[P_RATE] = rate
    f2 = fx * fx + fy * fy + fz * fz
    if f2 > ACC_MAX * ACC_MAX:
        return
    d = math.atan2(n, a) - st[P_GYRO]
    if st[P_STARTED] == 0.0:
        st[P_PULL], st[P_STARTED] = d, 1.0
        return
    e = d - st[P_PULL]
    e = (e + math.pi) % (2.0 * math.pi) - math.pi  # φ's turn
    w = (a * a + n * n) / max(f2, 1e-12)
    st[P_PULL] += min(1.0, dt / PULL_TAU_S) * w * e


@numba.njit(cache=True, nogil=True)
def _pull_rows(st: F64, acc: F64, axes: F64, rows: F64, dt: F64) -> None:
    """``_pull_one`` of each row (``rows``: φ, var φ, dφ/dt, ψ)."""
    for i in range(acc.shape[0]):
        _pull_one(st, acc[i, 0], acc[i, 1], acc[i, 2], axes, rows[i, 2], dt[i])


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

    def unbiased(self, gyr: Any) -> Any:
        """Rates (as ``inputs`` takes them) less VQF's latest bias estimate: a
        hinge's (its axes' fit, its rate and its centres' ω × (ω × o))."""
        b = self.front.bias
        if type(gyr) is tuple and len(gyr) == 1:
            g = gyr[0]
            return ((g[0] - b[0], g[1] - b[1], g[2] - b[2]),)
        return np.asarray(gyr, dtype=np.float64) - b

    def inputs(self, ts: I64, acc: Any, gyr: Any) -> F64:
        """φ, var φ, dφ/dt of each sample (a row each, the rows of ``acc`` and
        ``gyr``: arrays, or tuples of 3-tuples as a message holds them)."""
        f = self.front
        if type(acc) is tuple and len(acc) == 1 and f.vqf is not None:
            # a message's one sample: VQF's own step, no batch arrays
            t = int(ts[0])
            dt = (t - f.t_last_ns) * 1e-9
            a, g = self._acc1, self._gyr1
            a[:], g[:] = acc[0], gyr[0]
            if not f.t0_settled:
                _settle_t0(f, np.array([dt]), a)
            sc = dt / f.ts0_s if _DT_MIN_S <= dt <= _DT_MAX_S else 1.0  # as _scale
            q = _vqf_one(f, t, a, g, sc)
            _inclination_one(q, f.bias, g, self._axes, f.params.r_rad2, self._one[0])
            _pull_one(f.pull, a[0], a[1], a[2], self._axes, self._one[0, 2], sc * f.ts0_s)
            self.psi = self._one[:, 3]
            return self._one[:, :3]
        a = np.asarray(acc, dtype=np.float64)
        g = np.asarray(gyr, dtype=np.float64)
        ax = self._axes
        if f.vqf is None:  # the unit's first samples start VQF (front_update)
            phi, var, rate, self.psi = unit_inputs(f, ts, a, g, ax[0], ax[1], ax[2])
            return np.stack([phi, var, rate], axis=1)
        quat, bias, dts = _vqf_batch(f, ts, a, g)
        rows = np.empty((len(ts), 4))
        _inclination_rows(quat, bias, g, ax, f.params.r_rad2, rows)
        _pull_rows(f.pull, a, ax, rows, dts)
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
