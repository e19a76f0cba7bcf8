"""The adaptive Kalman filter of Bó, Hayashibe & Poignet (Eq. 4, Eq. 6), per joint.

This module is the filter itself (no keys, no messages); the estimation
operator (operators/estimation.py) feeds it and publishes
``angle/{joint}/fused`` (JointAngle, rad, ``var_rad2`` = P_θθ) and
``diag/{operator}/filter/{joint}`` (FilterDiag: innovation y rad, NIS y²/S,
r rad², mode, rejected).

State per joint x = [θ, b_ω, e_θ] (rad, rad/s, rad); the accelerometer measures
θ − e_θ, the camera measures θ (DESIGN.md §1). One step of length T (the real,
irregular interval between the joint's samples), ω̃ the joint's gyro rate of
the sample that opens the interval:

    predict  x⁻ = F x + [ω̃·T, 0, 0]ᵀ   F = [[1, −T, 0], [0, 1, 0], [0, 0, 1]]   (Eq. 6)
             P⁻ = F P Fᵀ + diag(q_θ, q_b, q_e)·T
    accel    z = θ_a (Eq. 3), H = [1, 0, −1], R = r(f) (Eq. 4)
    camera   z = θ_k (Eq. 1), H = [1, 0, 0],  R = r_k; refused when y²/S > gate

Modes: ``calibrating`` estimates b_ω and e_θ; ``inertial`` holds e_θ (and b_ω
unless ``q_b_inertial`` > 0) at their calibrated values; a joint never
calibrated (``INERTIAL_UNCALIBRATED``) holds e_θ (unobservable from the
accelerometer) but estimates b_ω, which the accelerometer does observe: the gains of held states are
zeroed (a Schmidt "consider" update, P⁺ = (I−KH)P(I−KH)ᵀ + KRKᵀ with the
reduced K), so their uncertainty still widens θ's.

Several joints form one filter (``Filter``): x stacks the joints' states, Q(T)
and R are block-diagonal matrices (``q_matrix``, ``r_matrix``), and since the
blocks do not couple, each joint steps on its own distal unit's samples in
closed form: 3×3 symmetric P as six floats, no numpy in the step (STYLE.md:
closed-form ≈ 0.5 µs, numpy ≈ 8 µs, filterpy ≈ 18 µs). The closed form is
tested in lockstep against filterpy.kalman.KalmanFilter to 1e-9.

Late camera frames: every step is kept in a bounded history (``history_ns``)
with the state after it; a frame captured before the filter's time rolls the
filter back to the last step at or before its capture time, fuses it there and
re-runs the later steps, so a late frame gives the same estimate as an on-time
one. Older than the history: refused (``too_late``).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

CALIBRATING = 0
INERTIAL = 1
#: inertial, never calibrated: e_θ held, b_ω still estimated from the accelerometer
INERTIAL_UNCALIBRATED = 2
MODES = ("calibrating", "inertial", "inertial")

# history entry kinds
_IMU = 0
_CAM = 1

State = tuple[int, float, float, float, float, float, float, float, float, float, float]


def _state(s: Sequence[Any]) -> State:
    return (
        int(s[0]),
        float(s[1]),
        float(s[2]),
        float(s[3]),
        float(s[4]),
        float(s[5]),
        float(s[6]),
        float(s[7]),
        float(s[8]),
        float(s[9]),
        float(s[10]),
    )


class JointFilter:
    """The 3-state filter of one joint, closed form."""

    __slots__ = (
        "b",
        "e",
        "gate",
        "hist",
        "hist_ns",
        "last_nis",
        "last_r",
        "last_rejected",
        "last_y",
        "mode",
        "p00",
        "p01",
        "p02",
        "p11",
        "p12",
        "p22",
        "q",
        "ready",
        "t_ns",
        "th",
        "w",
    )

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
        # per mode: (q_θ, q_b, q_e, hold_b, hold_e)
        self.q: tuple[tuple[float, float, float, bool, bool], ...] = (
            (q_theta, q_b, q_e, False, False),
            (q_theta, q_b_inertial, 0.0, q_b_inertial == 0.0, True),
            (q_theta, q_b, 0.0, False, True),
        )
        self.gate = gate_nis
        self.hist_ns = history_ns
        self.hist: deque[tuple[int, int, float, float, float, int, State | None]] = deque()
        self.mode = INERTIAL
        self.ready = False
        self.t_ns = 0
        self.w = 0.0
        self.th = self.b = self.e = 0.0
        self.p00 = self.p01 = self.p02 = self.p11 = self.p12 = self.p22 = 0.0
        self.last_y = self.last_nis = self.last_r = 0.0
        self.last_rejected = False

    # --- state ---------------------------------------------------------------

    def state(self) -> State:
        return (
            self.t_ns,
            self.w,
            self.th,
            self.b,
            self.e,
            self.p00,
            self.p01,
            self.p02,
            self.p11,
            self.p12,
            self.p22,
        )

    def set_state(self, s: State) -> None:
        (
            self.t_ns,
            self.w,
            self.th,
            self.b,
            self.e,
            self.p00,
            self.p01,
            self.p02,
            self.p11,
            self.p12,
            self.p22,
        ) = s
        self.ready = True

    @property
    def x(self) -> tuple[float, float, float]:
        return (self.th, self.b, self.e)

    @property
    def P(self) -> NDArray[np.float64]:
        return np.array(
            [
                [self.p00, self.p01, self.p02],
                [self.p01, self.p11, self.p12],
                [self.p02, self.p12, self.p22],
            ]
        )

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
        wi = self.w if w is None else w
        # the rate in force at t_ns is that of the last sample at or before it
        for ent in self.hist:
            if ent[0] <= t_ns and ent[1] == _IMU:
                wi = ent[2]
        s: State = (t_ns, wi, theta, b, e, p_theta, 0.0, 0.0, p_b, 0.0, p_e)
        later = [ent for ent in self.hist if ent[0] > t_ns]
        self.hist.clear()
        self.set_state(s)
        self.hist.append((t_ns, -1, wi, 0.0, 0.0, self.mode, s))
        for ent in later:
            self._apply(ent)

    # --- the step ------------------------------------------------------------

    def _predict(self, t_ns: int) -> None:
        """Eq. 6 over the real interval up to ``t_ns`` (no-op if not later)."""
        T = (t_ns - self.t_ns) * 1e-9
        if T <= 0.0:
            return
        qth, qb, qe, _, _ = self.q[self.mode]
        p01, p11, p12 = self.p01, self.p11, self.p12
        self.th += (self.w - self.b) * T
        self.p00 += T * (T * p11 - 2.0 * p01 + qth)
        self.p01 = p01 - T * p11
        self.p02 -= T * p12
        self.p11 = p11 + qb * T
        self.p22 += qe * T
        self.t_ns = t_ns

    def _update(self, z: float, r: float, h2: float) -> tuple[float, float]:
        """One scalar correction, H = [1, 0, h2]; returns (y, S)."""
        p00, p01, p02, p11, p12, p22 = self.p00, self.p01, self.p02, self.p11, self.p12, self.p22
        v0 = p00 + h2 * p02
        v1 = p01 + h2 * p12
        v2 = p02 + h2 * p22
        S = v0 + h2 * v2 + r
        y = z - self.th - h2 * self.e
        _, _, _, hold_b, hold_e = self.q[self.mode]
        if not hold_b and not hold_e:
            k0, k1, k2 = v0 / S, v1 / S, v2 / S
            self.th += k0 * y
            self.b += k1 * y
            self.e += k2 * y
            self.p00 = p00 - k0 * v0
            self.p01 = p01 - k0 * v1
            self.p02 = p02 - k0 * v2
            self.p11 = p11 - k1 * v1
            self.p12 = p12 - k1 * v2
            self.p22 = p22 - k2 * v2
            return y, S
        k0 = v0 / S
        k1 = 0.0 if hold_b else v1 / S
        k2 = 0.0 if hold_e else v2 / S
        self.th += k0 * y
        self.b += k1 * y
        self.e += k2 * y
        # P − k vᵀ − v kᵀ + S k kᵀ
        self.p00 = p00 - 2.0 * k0 * v0 + S * k0 * k0
        self.p01 = p01 - k0 * v1 - v0 * k1 + S * k0 * k1
        self.p02 = p02 - k0 * v2 - v0 * k2 + S * k0 * k2
        self.p11 = p11 - 2.0 * k1 * v1 + S * k1 * k1
        self.p12 = p12 - k1 * v2 - v1 * k2 + S * k1 * k2
        self.p22 = p22 - 2.0 * k2 * v2 + S * k2 * k2
        return y, S

    def _trim(self, t_ns: int) -> None:
        hist = self.hist
        lim = t_ns - self.hist_ns
        while len(hist) > 1 and hist[1][0] < lim:
            hist.popleft()

    def step(self, t_ns: int, w: float, z: float | None, r: float) -> None:
        """One IMU sample of the joint's distal unit: Eq. 6 up to ``t_ns`` with
        the held rate, then the accelerometer correction (``z`` None: none),
        then ``w`` becomes the rate held until the next step."""
        if not self.ready:
            self.hist.append(
                (t_ns, _IMU, w, 0.0 if z is None else z, -1.0 if z is None else r, self.mode, None)
            )
            self._trim(t_ns)
            self.w = w
            return
        self._predict(t_ns)
        self.w = w
        if z is not None:
            y, S = self._update(z, r, -1.0)
            self.last_y, self.last_nis, self.last_r, self.last_rejected = y, y * y / S, r, False
        self.hist.append(
            (
                t_ns,
                _IMU,
                w,
                0.0 if z is None else z,
                -1.0 if z is None else r,
                self.mode,
                self.state(),
            )
        )
        if self.hist[0][0] < t_ns - self.hist_ns:
            self._trim(t_ns)

    def _camera_now(self, t_ns: int, z: float, r: float) -> bool:
        self._predict(t_ns)
        p = self.p00
        S = p + r
        y = z - self.th
        nis = y * y / S
        self.last_y, self.last_nis, self.last_r = y, nis, r
        if nis > self.gate:
            self.last_rejected = True
            return False
        self._update(z, r, 0.0)
        self.last_rejected = False
        return True

    def _apply(self, ent: tuple[int, int, float, float, float, int, State | None]) -> None:
        """Re-run one history entry from the current state (records it again)."""
        t_ns, kind, w, z, r, mode, _ = ent
        saved = self.mode
        self.mode = mode
        if kind == _IMU:
            self.step(t_ns, w, None if r < 0.0 else z, r)
        elif kind == _CAM:
            ok = self._camera_now(t_ns, z, abs(r))
            self.hist.append((t_ns, _CAM, 0.0, z, abs(r) if ok else -abs(r), mode, self.state()))
        self.mode = saved

    def camera(self, t_ns: int, z: float, r: float) -> str:
        """A camera angle captured at ``t_ns``: ``fused``, ``rejected`` (the
        innovation test), ``too_late`` (older than the history) or
        ``not_ready`` (initialise first)."""
        if not self.ready:
            return "not_ready"
        if t_ns >= self.t_ns:
            ok = self._camera_now(t_ns, z, r)
            self.hist.append((t_ns, _CAM, 0.0, z, r if ok else -r, self.mode, self.state()))
            return "fused" if ok else "rejected"
        hist = self.hist
        i = len(hist) - 1
        while i >= 0 and hist[i][0] > t_ns:
            i -= 1
        if i < 0 or hist[i][6] is None:
            return "too_late"
        base = hist[i][6]
        assert base is not None
        later = [hist[k] for k in range(i + 1, len(hist))]
        for _ in range(len(later)):
            hist.pop()
        now_rate, now_mode = self.w, self.mode
        self.set_state(base)
        ok = self._camera_now(t_ns, z, r)
        hist.append((t_ns, _CAM, 0.0, z, r if ok else -r, self.mode, self.state()))
        for ent in later:
            self._apply(ent)
        self.w, self.mode = now_rate, now_mode
        return "fused" if ok else "rejected"

    def set_mode(self, mode: int) -> None:
        self.mode = mode

    # --- serialisable state ---------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        return {
            "ready": self.ready,
            "mode": self.mode,
            "state": list(self.state()),
            "hist": [[*h[:6], None if h[6] is None else list(h[6])] for h in self.hist],
            "diag": [self.last_y, self.last_nis, self.last_r, self.last_rejected],
        }

    def restore(self, d: dict[str, Any]) -> None:
        self.set_state(_state(d["state"]))
        self.ready = bool(d["ready"])
        self.mode = int(d["mode"])
        self.hist = deque(
            (
                int(h[0]),
                int(h[1]),
                float(h[2]),
                float(h[3]),
                float(h[4]),
                int(h[5]),
                None if h[6] is None else _state(h[6]),
            )
            for h in d["hist"]
        )
        y, nis, r, rej = d["diag"]
        self.last_y, self.last_nis, self.last_r, self.last_rejected = (
            float(y),
            float(nis),
            float(r),
            bool(rej),
        )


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
            qth, qb, qe, _, _ = self.joints[n].q[mode]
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
