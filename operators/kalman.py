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


class Bank:
    """Every joint's filter (and, for the estimation, every unit) of one core
    in two arrays, method.py's bank: ``F`` (floats) and ``Z`` (ints, ℤ), with
    views of their regions. Growing (a longer history, a longer batch)
    reallocates both: hold the bank, not its arrays."""

    __slots__ = ("F", "Z", "c", "cap", "hf", "hi", "inp", "jf", "ji", "out", "out0", "q", "rows",
                 "uf", "ui", "x")  # fmt: skip

    def __init__(self, joints: int, units: int = 0, *, cap: int = _CAPACITY, rows: int = 64):
        self.F, self.Z = m.bank_arrays(joints, units, cap, rows)
        self._views()

    def _views(self) -> None:
        F, Z = self.F, self.Z
        J, U = int(Z[m.B_J]), int(Z[m.B_U])
        self.cap, self.rows = int(Z[m.B_CAP]), int(Z[m.B_ROWS])

        def region(a: Any, k: int, *shape: int) -> Any:
            o = int(Z[k])
            return a[o : o + math.prod(shape)].reshape(shape)

        self.x, self.q, self.jf = region(F, m.B_X, J, m.NX), region(F, m.B_Q, J, 4, m.NQ), \
            region(F, m.B_JF, J, m.NJF)  # fmt: skip
        self.uf = region(F, m.B_UF, U, m.NUF)
        self.hf = region(F, m.B_HF, J, self.cap, m.NHF)
        self.out = region(F, m.B_OUT, J, self.rows, m.NROW)
        #: each joint's first row of ``out`` (a sample's), a view made once
        self.out0 = [self.out[j, 0] for j in range(J)]
        self.inp = region(F, m.B_IN, U, self.rows, 3)  # the units' inputs (PHI, VAR, RATE)
        self.c, self.ji, self.ui = region(Z, m.B_C, J, m.NC), region(Z, m.B_JI, J, m.NJI), \
            region(Z, m.B_UI, U, m.NUI)  # fmt: skip
        self.hi = region(Z, m.B_HI, J, self.cap, m.NHI)

    def region(self, k: int, *shape: int) -> Any:
        """A region of F (B_RTH, B_IN …) or Z (B_RT …) as an array of ``shape``."""
        a = self.Z if k in (m.B_C, m.B_JI, m.B_UI, m.B_HI, m.B_RT, m.B_TS) else self.F
        o = int(self.Z[k])
        return a[o : o + math.prod(shape)].reshape(shape)

    def resize(self, *, cap: int | None = None, rows: int | None = None) -> None:
        """Room for ``cap`` history entries per joint, ``rows`` samples per call."""
        cap = max(cap or self.cap, self.cap)
        rows = max(rows or self.rows, self.rows)
        J, U = int(self.Z[m.B_J]), int(self.Z[m.B_U])
        old = (self.cap, self.rows)
        keep = {k: self.region(k, n) for k, n in (
            (m.B_X, J * m.NX), (m.B_Q, J * 4 * m.NQ), (m.B_JF, J * m.NJF), (m.B_UF, U * m.NUF),
            (m.B_RTH, U * m.RING), (m.B_C, J * m.NC), (m.B_JI, J * m.NJI),
            (m.B_UI, U * m.NUI), (m.B_RT, U * m.RING))}  # fmt: skip
        hf, hi, out = self.hf, self.hi, self.out
        inputs = self.region(m.B_IN, U, self.rows, 3)
        self.F, self.Z = m.bank_arrays(J, U, cap, rows)
        for k, v in keep.items():
            self.region(k, v.size)[:] = v
        self._views()
        self.hf[:, : old[0]] = hf
        self.hi[:, : old[0]] = hi
        # a call's rows (a resumption after growing goes on with them)
        self.out[:, : old[1]] = out
        self.region(m.B_IN, U, rows, 3)[:, : old[1]] = inputs

    def grow(self, j: int, n_more: int) -> None:
        """Room in joint ``j``'s history for ``n_more`` entries more than it holds."""
        need = int(self.c[j, m.N_HIST]) + n_more
        if need > self.cap:
            self.resize(cap=max(2 * self.cap, need))


class JointFilter:
    """The 3-state filter of one joint: its slot ``j`` of a bank (its own, or
    the estimation's): x and c of method.py (``vec``, ``ints``), the history
    (``h_i``, ``h_f``) and the per-mode parameters ``q``."""

    __slots__ = ("bank", "j", "ready")

    def __init__(
        self,
        *,
        q_theta: float,
        q_b: float,
        q_e: float,
        q_b_inertial: float = 0.0,
        gate_nis: float = 12.0,
        history_ns: int = 400_000_000,
        bank: Bank | None = None,
        index: int = 0,
    ) -> None:
        self.bank = Bank(1) if bank is None else bank
        self.j = j = index
        q = self.bank.q[j]
        # per mode: q_θ, q_b, q_e, b_ω held, e_θ held, the camera's gate
        q[CALIBRATING] = (q_theta, q_b, q_e, 0.0, 0.0, gate_nis)
        q[INERTIAL] = (q_theta, q_b_inertial, 0.0, float(q_b_inertial == 0.0), 1.0, gate_nis)
        q[INERTIAL_UNCALIBRATED] = (q_theta, q_b, 0.0, 0.0, 1.0, gate_nis)
        q[HELD] = (q_theta, 0.0, 0.0, 1.0, 1.0, gate_nis)
        self.bank.ji[j, m.JI_HISTORY_NS] = int(history_ns)
        self.bank.c[j, m.MODE] = INERTIAL
        #: initialised (c[READY], kept here too: the estimation asks it per sample)
        self.ready = False

    # --- the arrays (views of the bank's: valid until it grows) ----------------

    @property
    def vec(self) -> F64:
        return self.bank.x[self.j]  # type: ignore[no-any-return]

    @property
    def ints(self) -> I64:
        return self.bank.c[self.j]  # type: ignore[no-any-return]

    @property
    def h_i(self) -> I64:
        return self.bank.hi[self.j]  # type: ignore[no-any-return]

    @property
    def h_f(self) -> F64:
        return self.bank.hf[self.j]  # type: ignore[no-any-return]

    @property
    def q(self) -> F64:
        return self.bank.q[self.j]  # type: ignore[no-any-return]

    @property
    def history_ns(self) -> int:
        return int(self.bank.ji[self.j, m.JI_HISTORY_NS])

    def grow(self, n_more: int = 1) -> None:
        """Room in the history for ``n_more`` entries more than it holds (the
        scans say when they need it: they stop, full)."""
        self.bank.grow(self.j, n_more)

    # --- state ---------------------------------------------------------------

    @property
    def mode(self) -> int:
        return int(self.ints[m.MODE])

    def set_mode(self, mode: int) -> None:
        """The mode new samples and frames are stepped in."""
        self.bank.c[self.j, m.MODE] = mode

    @property
    def t_ns(self) -> int:
        return int(self.bank.c[self.j, m.T_NS])

    @property
    def th(self) -> float:
        return float(self.bank.x[self.j, m.TH])

    @property
    def b(self) -> float:
        return float(self.bank.x[self.j, m.B])

    @property
    def e(self) -> float:
        return float(self.bank.x[self.j, m.E])

    @property
    def w(self) -> float:
        return float(self.bank.x[self.j, m.W])

    @property
    def pull(self) -> float:
        return float(self.bank.x[self.j, m.PULL])

    @property
    def p00(self) -> float:
        return float(self.bank.x[self.j, m.P00])

    @property
    def p11(self) -> float:
        return float(self.bank.x[self.j, m.P11])

    @property
    def p22(self) -> float:
        return float(self.bank.x[self.j, m.P22])

    @property
    def last_y(self) -> float:
        return float(self.bank.x[self.j, m.LAST_Y])

    @property
    def last_nis(self) -> float:
        return float(self.bank.x[self.j, m.LAST_NIS])

    @property
    def last_r(self) -> float:
        return float(self.bank.x[self.j, m.LAST_R])

    @property
    def last_rejected(self) -> bool:
        return bool(self.bank.c[self.j, m.REJECTED])

    @property
    def camera_innovation(self) -> tuple[float, float]:
        """The last camera frame's own innovation y and y²/S."""
        own = self.bank.jf[self.j, m.JF_OWN : m.JF_OWN + 2]
        return float(own[0]), float(own[1])

    def state(self) -> State:
        x = self.vec
        th, b, e, p00, p01, p02, p11, p12, p22, pull = (float(x[k]) for k in _STATE_SLOTS)
        return (self.t_ns, self.w, th, b, e, p00, p01, p02, p11, p12, p22, pull)

    def set_state(self, s: Sequence[Any]) -> None:
        x = self.vec
        self.ints[m.T_NS] = int(s[0])
        x[m.W] = float(s[1])
        for k, v in zip(_STATE_SLOTS, s[2:], strict=False):
            x[k] = float(v)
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
        h_i, h_f = self.h_i, self.h_f
        hit = np.flatnonzero((h_i[:n, m.H_T] <= t_ns) & (h_i[:n, m.H_KIND] == m.K_IMU))
        if not hit.size:
            return None
        k = int(hit[-1])
        return float(h_f[k, m.H_Z]), float(h_f[k, m.H_R])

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
        bk = self.bank
        m.bank_initialise(bk.F, bk.Z, self.j, t_ns, theta, p_theta, b, p_b, e, p_e,
                          math.nan if w is None else w)  # fmt: skip
        self.ready = True

    # --- the step ------------------------------------------------------------

    def step(self, t_ns: int, w: float, z: float | None, r: float) -> None:
        """One sample of the joint's distal unit: Eq. 6 up to ``t_ns`` with the
        held rate, then the accelerometer correction (``z`` None: none), then
        ``w`` becomes the rate held until the next step. A batch of one."""
        bk = self.bank
        z = math.nan if z is None else z
        while not m.bank_step(bk.F, bk.Z, self.j, t_ns, w, z, r):  # the history was full
            self.grow(1)

    def steps(
        self, ts: Sequence[int], ws: Sequence[float], zs: Sequence[float], rs: Sequence[float]
    ) -> NDArray[np.float64]:
        """``step`` for consecutive samples (``zs`` NaN: no correction), in the
        current mode; returns θ, P_θθ, y and NIS after each (rows)."""
        t = np.asarray(ts, dtype=np.int64)
        out = np.empty((len(t), 4))
        samples = np.column_stack([ws, zs, rs]).astype(np.float64)
        bk = self.bank
        done = m.bank_steps(bk.F, bk.Z, self.j, t, samples, 0, out)
        while done < len(t):  # the history was full
            self.grow(len(t) - done)
            done = m.bank_steps(bk.F, bk.Z, self.j, t, samples, done, out)
        return out

    def camera(self, t_ns: int, z: float, r: float) -> str:
        """A camera angle captured at ``t_ns``: ``fused``, ``rejected`` (the
        innovation test), ``too_late`` (older than the history) or
        ``not_ready`` (initialise first)."""
        if not self.ready:
            return "not_ready"
        bk = self.bank
        while True:
            res = m.bank_camera(bk.F, bk.Z, self.j, t_ns, z, r)
            if res != m.FULL:
                return _CAMERA_RESULT[res]
            self.grow(1)

    # --- serialisable state ---------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        """The state; the history as its rows' bytes: under a flood it holds
        tens of thousands of rows, and as lists of numbers a checkpoint of
        them held the stepping thread for ~100 ms (docs/performance.md)."""
        n = int(self.ints[m.N_HIST])
        return {
            "x": self.vec.tolist(),
            "c": self.ints.tolist(),
            "h_i": self.h_i[:n].tobytes(),
            "h_f": self.h_f[:n].tobytes(),
            "own": list(self.camera_innovation),
        }

    def restore(self, d: dict[str, Any]) -> None:
        self.vec[:] = d["x"]
        self.ints[:] = d["c"]
        self.ready = bool(self.ints[m.READY])
        h_i = np.frombuffer(d["h_i"], dtype=np.int64).reshape(-1, m.NHI)
        h_f = np.frombuffer(d["h_f"], dtype=np.float64).reshape(-1, m.NHF)
        n = len(h_i)
        self.ints[m.N_HIST] = 0
        self.grow(n)
        self.ints[m.N_HIST] = n
        if n:
            self.h_i[:n] = h_i
            self.h_f[:n] = h_f
        self.bank.jf[self.j, m.JF_OWN : m.JF_OWN + 2] = d["own"]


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
    "Bank",
    "Filter",
    "JointFilter",
    "State",
]
