"""The adaptive Kalman filter of Bó, Hayashibe & Poignet (Eq. 4, Eq. 6), per joint.

This module holds the filter's state and history as arrays and gives them a
small interface. The arithmetic is in operators/method.py, once per equation
(``eq6_predict``, ``innovation``, ``correct``, the scans). It has no keys and no
messages: the estimation operator (operators/estimation.py) feeds it and
publishes ``angle/{joint}/fused`` (JointAngle, rad, ``var_rad2`` = P_θθ) and
``diag/{operator}/filter/{joint}`` (FilterDiag: innovation y rad, NIS y²/S,
r rad², mode, rejected).

State per joint: x = [θ, b_ω, e_θ] (rad, rad/s, rad). The accelerometer measures
θ − e_θ and the camera measures θ (docs/contract.md §1). Each step covers T, the real,
irregular interval between the joint's samples, with the rate of the sample
that opens the interval held over it (method.py gives the matrices).

Modes: ``calibrating`` estimates b_ω and e_θ. ``inertial`` holds e_θ at its
calibrated value, and holds b_ω too unless ``q_b_inertial`` > 0. A joint that
was never calibrated (``INERTIAL_UNCALIBRATED``) holds e_θ, which the
accelerometer cannot observe, but estimates b_ω, which it can. ``HELD`` (a
session without online calibration) holds both from the start. A held state
gets a zero gain (a Schmidt "consider" update), so its uncertainty still widens
θ's.

The filter also sums the accelerometer's pull on θ (Σ k_θ·y of the
accelerometer corrections, ``pull``, part of the state). With b_ω and e_θ held
it stays near zero, unless the accelerometer disagrees persistently with the
gyro (a displaced sensor). The supervisor tests it.

Several joints form one filter (``Filter``): x stacks the joints' states, and
Q(T) and R are block-diagonal matrices (``q_matrix``, ``r_matrix``). Since the
blocks do not couple, each joint steps on its own distal unit's samples, 3×3
symmetric P as six floats. The closed form is tested in lockstep against
filterpy.kalman.KalmanFilter to 1e-9.

Late camera frames: every entry (a sample, a frame, the initialisation) is kept
in a bounded history with the state after it. A frame captured before the
filter's time rolls the filter back to the state of the last entry at or
before its capture time, fuses the frame there and steps the later entries
again, so a late frame gives the same estimate as an on-time one. A frame older
than ``history_ns`` before the filter's time is refused (``too_late``).

``jointflow bench pipeline --only filter`` measures the full estimation step per
joint-sample next to a closed-form 3-state predict+update and a filterpy
KalmanFilter, lockstep-checked (apps/bench/perf.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from operators import method as m
from operators.method import CALIBRATING, F64, HELD, I64, INERTIAL, INERTIAL_UNCALIBRATED
from pipeline.messages import Mode

#: what each mode is called on the wire
MODES: tuple[Mode, Mode, Mode, Mode] = ("calibrating", "inertial", "inertial", "inertial")
#: what ``JointFilter.camera`` answers, per method.filter_camera's result
_CAMERA_RESULT = {m.FUSED: "fused", m.REFUSED: "rejected", m.TOO_LATE: "too_late"}

#: (t_ns, ω held, θ, b_ω, e_θ, P00, P01, P02, P11, P12, P22, pull)
State = tuple[int, float, float, float, float, float, float, float, float, float, float, float]
#: the slots of ``State`` after t_ns and ω, in method's x
_STATE_SLOTS = (m.TH, m.B, m.E, m.P00, m.P01, m.P02, m.P11, m.P12, m.P22, m.PULL)
#: entries a new filter's history has room for (it grows as needed)
_CAPACITY = 1024


class JointFilter:
    """The 3-state filter of one joint: its arrays (``vec`` and ``ints``, method.py's
    x and c; the history ``h_i``, ``h_f``) and the per-mode parameters ``q``."""

    __slots__ = ("_one", "_own", "h_f", "h_i", "history_ns", "ints", "q", "ready", "vec")

    def __init__(
        self,
        *,
        q_theta: float,
        q_b: float,
        q_e: float,
        q_b_inertial: float = 0.0,
        gate_nis: float = 12.0,
        history_ns: int = 400_000_000,
    ) -> None:
        q = np.zeros((4, m.NQ))
        # per mode: q_θ, q_b, q_e, b_ω held, e_θ held, the camera's gate
        q[CALIBRATING] = (q_theta, q_b, q_e, 0.0, 0.0, gate_nis)
        q[INERTIAL] = (q_theta, q_b_inertial, 0.0, float(q_b_inertial == 0.0), 1.0, gate_nis)
        q[INERTIAL_UNCALIBRATED] = (q_theta, q_b, 0.0, 0.0, 1.0, gate_nis)
        q[HELD] = (q_theta, 0.0, 0.0, 1.0, 1.0, gate_nis)
        self.q = q
        self.history_ns = int(history_ns)
        self.vec = np.zeros(m.NX)
        self.ints = np.zeros(m.NC, dtype=np.int64)
        self.ints[m.MODE] = INERTIAL
        #: initialised (ints[READY], kept here too: the operator asks it per sample)
        self.ready = False
        self.h_i = np.zeros((_CAPACITY, m.NHI), dtype=np.int64)
        self.h_f = np.zeros((_CAPACITY, m.NHF))
        #: a batch of one's row out (``step``)
        self._one = np.zeros((1, 4))
        self._own = np.zeros(2)  # the last camera frame's (y, y²/S)

    # --- the arrays' room ------------------------------------------------------

    def grow(self, n_more: int = 1) -> None:
        """Room in the history for ``n_more`` entries more than it holds (the
        scans say when they need it: they stop, full)."""
        need = int(self.ints[m.N_HIST]) + n_more
        if need > len(self.h_i):
            size = max(2 * len(self.h_i), need)
            self.h_i = np.concatenate([self.h_i, np.zeros((size - len(self.h_i), m.NHI), np.int64)])
            self.h_f = np.concatenate([self.h_f, np.zeros((size - len(self.h_f), m.NHF))])

    # --- state ---------------------------------------------------------------

    @property
    def mode(self) -> int:
        return int(self.ints[m.MODE])

    def set_mode(self, mode: int) -> None:
        """The mode new samples and frames are stepped in."""
        self.ints[m.MODE] = mode

    @property
    def t_ns(self) -> int:
        return int(self.ints[m.T_NS])

    @property
    def th(self) -> float:
        return float(self.vec[m.TH])

    @property
    def b(self) -> float:
        return float(self.vec[m.B])

    @property
    def e(self) -> float:
        return float(self.vec[m.E])

    @property
    def w(self) -> float:
        return float(self.vec[m.W])

    @property
    def pull(self) -> float:
        return float(self.vec[m.PULL])

    @property
    def p00(self) -> float:
        return float(self.vec[m.P00])

    @property
    def p11(self) -> float:
        return float(self.vec[m.P11])

    @property
    def p22(self) -> float:
        return float(self.vec[m.P22])

    @property
    def last_y(self) -> float:
        return float(self.vec[m.LAST_Y])

    @property
    def last_nis(self) -> float:
        return float(self.vec[m.LAST_NIS])

    @property
    def last_r(self) -> float:
        return float(self.vec[m.LAST_R])

    @property
    def last_rejected(self) -> bool:
        return bool(self.ints[m.REJECTED])

    @property
    def camera_innovation(self) -> tuple[float, float]:
        """The last camera frame's own innovation y and y²/S."""
        return float(self._own[0]), float(self._own[1])

    def state(self) -> State:
        x = self.vec
        th, b, e, p00, p01, p02, p11, p12, p22, pull = (float(x[k]) for k in _STATE_SLOTS)
        return (self.t_ns, self.w, th, b, e, p00, p01, p02, p11, p12, p22, pull)

    def set_state(self, s: Sequence[Any]) -> None:
        self.ints[m.T_NS] = int(s[0])
        self.vec[m.W] = float(s[1])
        for k, v in zip(_STATE_SLOTS, s[2:], strict=False):
            self.vec[k] = float(v)
        self.ints[m.READY] = 1
        self.ready = True

    @property
    def x(self) -> tuple[float, float, float]:
        return (self.th, self.b, self.e)

    @property
    def P(self) -> NDArray[np.float64]:
        x = self.vec
        return np.array(
            [
                [x[m.P00], x[m.P01], x[m.P02]],
                [x[m.P01], x[m.P11], x[m.P12]],
                [x[m.P02], x[m.P12], x[m.P22]],
            ]
        )

    def accel_at(self, t_ns: int) -> tuple[float, float] | None:
        """(θ_a, r) of the last accelerometer sample at or before ``t_ns`` in the
        history (None: there is none)."""
        n = int(self.ints[m.N_HIST])
        hit = np.flatnonzero((self.h_i[:n, m.H_T] <= t_ns) & (self.h_i[:n, m.H_KIND] == m.K_IMU))
        if not hit.size:
            return None
        k = int(hit[-1])
        return float(self.h_f[k, m.H_Z]), float(self.h_f[k, m.H_R])

    def initialise(
        self,
        t_ns: int,
        *,
        theta: float,
        p_theta: float,
        b: float,
        p_b: float,
        e: float,
        p_e: float,
        w: float | None = None,
    ) -> None:
        """θ and its variance from the camera or the resting pose; b_ω, e_θ
        from the last calibration (or 0 with their priors). Steps already in
        the history after ``t_ns`` are re-run from this state."""
        self.grow(1)
        m.filter_initialise(
            self.vec, self.ints, self.h_i, self.h_f, self.q, t_ns,
            theta, p_theta, b, p_b, e, p_e, math.nan if w is None else w,
        )  # fmt: skip
        self.ready = True

    # --- the step ------------------------------------------------------------

    def step(self, t_ns: int, w: float, z: float | None, r: float) -> None:
        """One sample of the joint's distal unit: Eq. 6 up to ``t_ns`` with the
        held rate, then the accelerometer correction (``z`` None: none), then
        ``w`` becomes the rate held until the next step. A batch of one."""
        ts, sample = (t_ns,), ((w, math.nan if z is None else z, r),)  # as tuples: no copies
        done = m.filter_steps(self.vec, self.ints, self.h_i, self.h_f, self.q, self.history_ns,
                              ts, sample, 0, self._one)  # fmt: skip
        if done == 0:  # the history was full
            self._steps(np.array(ts), np.array(sample), self._one)

    def steps(
        self, ts: Sequence[int], ws: Sequence[float], zs: Sequence[float], rs: Sequence[float]
    ) -> NDArray[np.float64]:
        """``step`` for consecutive samples (``zs`` NaN: no correction), in the
        current mode; returns θ, P_θθ, y and NIS after each (rows)."""
        t = np.asarray(ts, dtype=np.int64)
        out = np.empty((len(t), 4))
        self._steps(t, np.column_stack([ws, zs, rs]).astype(np.float64), out)
        return out

    def _steps(self, ts: I64, samples: F64, out: F64) -> None:
        done = m.filter_steps(self.vec, self.ints, self.h_i, self.h_f, self.q, self.history_ns,
                              ts, samples, 0, out)  # fmt: skip
        while done < len(ts):  # the history was full
            self.grow(len(ts) - done)
            done = m.filter_steps(self.vec, self.ints, self.h_i, self.h_f, self.q,
                                  self.history_ns, ts, samples, done, out)  # fmt: skip

    def camera(self, t_ns: int, z: float, r: float) -> str:
        """A camera angle captured at ``t_ns``: ``fused``, ``rejected`` (the
        innovation test), ``too_late`` (older than the history) or
        ``not_ready`` (initialise first)."""
        if not self.ready:
            return "not_ready"
        while True:
            res = m.filter_camera(self.vec, self.ints, self.h_i, self.h_f, self.q,
                                  self.history_ns, t_ns, z, r, self._own)  # fmt: skip
            if res != m.FULL:
                return _CAMERA_RESULT[res]
            self.grow(1)

    # --- serialisable state ---------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        n = int(self.ints[m.N_HIST])
        return {
            "x": self.vec.tolist(),
            "c": self.ints.tolist(),
            "h_i": self.h_i[:n].tolist(),
            "h_f": self.h_f[:n].tolist(),
            "own": self._own.tolist(),
        }

    def restore(self, d: dict[str, Any]) -> None:
        self.vec[:] = d["x"]
        self.ints[:] = d["c"]
        self.ready = bool(self.ints[m.READY])
        n = len(d["h_i"])
        self.ints[m.N_HIST] = 0
        self.grow(n)
        self.ints[m.N_HIST] = n
        if n:
            self.h_i[:n] = d["h_i"]
            self.h_f[:n] = d["h_f"]
        self._own[:] = d["own"]


class Filter:
    """Several joints in one filter: x = [θ₁, b₁, e₁, θ₂, b₂, e₂, …], Q(T) and R
    block-diagonal. ``step_all`` steps every joint on one common sample (the
    matrix form); the estimation operator steps each joint on its own samples."""

    def __init__(self, joints: Sequence[str], **kw: Any) -> None:
        self.names = list(joints)
        self.joints = {n: JointFilter(**kw) for n in self.names}

    def q_matrix(self, T: float, mode: int = CALIBRATING) -> NDArray[np.float64]:
        q = []
        for n in self.names:
            qth, qb, qe = self.joints[n].q[mode, : m.HOLD_B]
            q += [qth * T, qb * T, qe * T]
        return np.diag(q)

    def r_matrix(self, rs: Sequence[float]) -> NDArray[np.float64]:
        return np.diag(np.asarray(rs, dtype=np.float64))

    def f_matrix(self, T: float) -> NDArray[np.float64]:
        n = len(self.names)
        F = np.eye(3 * n)
        for i in range(n):
            F[3 * i, 3 * i + 1] = -T
        return F

    def h_matrix(self, source: str) -> NDArray[np.float64]:
        n = len(self.names)
        H = np.zeros((n, 3 * n))
        for i in range(n):
            H[i, 3 * i] = 1.0
            if source == "accel":
                H[i, 3 * i + 2] = -1.0
        return H

    @property
    def x(self) -> NDArray[np.float64]:
        return np.concatenate([np.array(self.joints[n].x) for n in self.names])

    @property
    def P(self) -> NDArray[np.float64]:
        n = len(self.names)
        P = np.zeros((3 * n, 3 * n))
        for i, name in enumerate(self.names):
            P[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = self.joints[name].P
        return P

    def step_all(
        self, t_ns: int, ws: Sequence[float], zs: Sequence[float | None], rs: Sequence[float]
    ) -> None:
        for n, w, z, r in zip(self.names, ws, zs, rs, strict=True):
            self.joints[n].step(t_ns, w, z, r)


__all__ = [
    "CALIBRATING",
    "HELD",
    "INERTIAL",
    "INERTIAL_UNCALIBRATED",
    "MODES",
    "Filter",
    "JointFilter",
    "State",
]
