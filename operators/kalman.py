"""The adaptive Kalman filter of Bó, Hayashibe & Poignet (Eq. 4, Eq. 6), per joint.

This module is the filter itself (no keys, no messages); the estimation
operator (operators/estimation.py) feeds it and publishes
``angle/{joint}/fused`` (JointAngle, rad, ``var_rad2`` = P_θθ) and
``diag/{operator}/filter/{joint}`` (FilterDiag: innovation y rad, NIS y²/S,
r rad², mode, rejected).

State per joint x = [θ, b_ω, e_θ] (rad, rad/s, rad); the accelerometer measures
θ − e_θ, the camera measures θ (docs/contract.md §1). One step of length T (the real,
irregular interval between the joint's samples), ω̃ the joint's gyro rate of
the sample that opens the interval:

    predict  x⁻ = F x + [ω̃·T, 0, 0]ᵀ   F = [[1, −T, 0], [0, 1, 0], [0, 0, 1]]   (Eq. 6)
             P⁻ = F P Fᵀ + diag(q_θ, q_b, q_e)·T
    accel    z = θ_a (Eq. 3), H = [1, 0, −1], R = r(f) (Eq. 4)
    camera   z = θ_k (Eq. 1), H = [1, 0, 0],  R = r_k; refused when y²/S > gate

Modes: ``calibrating`` estimates b_ω and e_θ; ``inertial`` holds e_θ (and b_ω
unless ``q_b_inertial`` > 0) at their calibrated values; a joint never
calibrated (``INERTIAL_UNCALIBRATED``) holds e_θ (unobservable from the
accelerometer) but estimates b_ω, which the accelerometer does observe;
``HELD`` (a session without online calibration) holds both from the start.
The gains of held states are zeroed (a Schmidt "consider" update, P⁺ =
(I−KH)P(I−KH)ᵀ + KRKᵀ with the reduced K), so their uncertainty still widens θ's.

The filter also sums the accelerometer's pull on θ (Σ k_θ·y of the
accelerometer corrections, ``pull``, part of the state): with b_ω and e_θ held
it stays near zero unless the accelerometer disagrees persistently with the gyro
(a displaced sensor); the supervisor runs a CUSUM on it.

Several joints form one filter (``Filter``): x stacks the joints' states, Q(T)
and R are block-diagonal matrices (``q_matrix``, ``r_matrix``), and since the
blocks do not couple, each joint steps on its own distal unit's samples in
closed form: 3×3 symmetric P as six floats, no numpy in the step (measured:
closed-form ≈ 0.5 µs, numpy ≈ 8 µs, filterpy ≈ 18 µs). The closed form is
tested in lockstep against filterpy.kalman.KalmanFilter to 1e-9.

Late camera frames: every step's inputs are kept in a bounded history
(``history_ns``), with the state after it every ``SNAPSHOT_EVERY`` steps (and at
every camera entry); a frame captured before the filter's time rolls the filter
back to the last snapshot at or before its capture time, replays the stored
inputs up to it, fuses it there and replays the later ones (a tight loop, no
history rebuilt: only the snapshots are refreshed), so a late frame gives the
same estimate as an on-time one. Older than the history: refused (``too_late``).

``jointflow bench pipeline --only filter`` measures the full estimation step per
joint-sample next to a closed-form 3-state predict+update and a filterpy
KalmanFilter, lockstep-checked (apps/bench/perf.py).
"""

from __future__ import annotations

import math
from bisect import bisect_right as _bisect_right
from collections.abc import Sequence
from operator import itemgetter
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline import native

#: ``steps`` and ``_run`` compiled (operators/_kernel.c; None: the Python below)
kernel = native.load("operators._kernel")

TAU = 2.0 * math.pi  # an angle's innovation is taken modulo a turn

CALIBRATING = 0
INERTIAL = 1
#: inertial, never calibrated: e_θ held, b_ω still estimated from the accelerometer
INERTIAL_UNCALIBRATED = 2
#: no online calibration (``supervisor.calibration = "none"``): b_ω and e_θ held always
HELD = 3
MODES = ("calibrating", "inertial", "inertial", "inertial")
#: a history snapshot (the state after a step) every this many IMU steps
SNAPSHOT_EVERY = 8

#: a history entry's time (its entries are in time order)
_time = itemgetter(0)

# history entry kinds
_IMU = 0
_CAM = 1
_INIT = 2

#: (t_ns, ω held, θ, b_ω, e_θ, P00, P01, P02, P11, P12, P22, pull)
State = tuple[int, float, float, float, float, float, float, float, float, float, float, float]
#: (t_ns, kind, ω, z, r (< 0: none / rejected), mode, state after it or None)
Entry = tuple[int, int, float, float, float, int, State | None]
#: the snapshot of a new entry, until ``_run`` writes the state in
_SNAP: State = (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
#: per IMU step θ, P_θθ, y, NIS (``steps``' and ``_run``'s ``out``)
Columns = tuple[list[float], list[float], list[float], list[float]]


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
        float(s[11]) if len(s) > 11 else 0.0,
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
        "n_snap",
        "p00",
        "p01",
        "p02",
        "p11",
        "p12",
        "p22",
        "pull",
        "q",
        "qm",
        "ready",
        "t_ns",
        "t_snap",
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
            (q_theta, 0.0, 0.0, True, True),
        )
        self.gate = gate_nis
        self.hist_ns = history_ns
        self.hist: list[Entry] = []
        self.n_snap = 0
        self.t_snap = 0  # time of the last IMU snapshot step (the trim's reference)
        self.mode = INERTIAL
        self.qm = self.q[INERTIAL]
        self.ready = False
        self.t_ns = 0
        self.w = 0.0
        self.th = self.b = self.e = self.pull = 0.0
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
            self.pull,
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
            self.pull,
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

    def accel_at(self, t_ns: int) -> tuple[float, float] | None:
        """(θ_a, r) of the last accelerometer sample at or before ``t_ns`` in the
        history (None: there is none)."""
        self._settle()
        for ent in reversed(self.hist):
            if ent[0] <= t_ns and ent[1] == _IMU and ent[4] >= 0.0:
                return ent[3], ent[4]
        return None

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
        self._settle()
        wi = self.w if w is None else w
        # the rate in force at t_ns is that of the last sample at or before it
        for ent in self.hist:
            if ent[0] <= t_ns and ent[1] == _IMU:
                wi = ent[2]
        s: State = (t_ns, wi, theta, b, e, p_theta, 0.0, 0.0, p_b, 0.0, p_e, 0.0)
        later = [ent for ent in self.hist if ent[0] > t_ns]
        self.set_state(s)
        self.hist = [(t_ns, _INIT, wi, 0.0, 0.0, self.mode, s)]
        self.n_snap = 0
        self.t_snap = 0
        saved = self.mode
        for ent in later:
            self.mode = ent[5]
            self.qm = self.q[ent[5]]
            if ent[1] == _IMU:
                self.step(ent[0], ent[2], None if ent[4] < 0.0 else ent[3], ent[4])
            else:
                ok = self._camera_now(ent[0], ent[3], abs(ent[4]))
                self._record_camera(ent[0], ent[3], abs(ent[4]), ok)
        self.set_mode(saved)

    # --- the step ------------------------------------------------------------

    def _predict(self, t_ns: int) -> None:
        """Eq. 6 over the real interval up to ``t_ns`` (no-op if not later)."""
        T = (t_ns - self.t_ns) * 1e-9
        if T > 0.0:
            qth, qb, qe, _, _ = self.qm
            p01, p11 = self.p01, self.p11
            self.th += (self.w - self.b) * T
            self.p00 += T * (T * p11 - 2.0 * p01 + qth)
            self.p01 = p01 - T * p11
            self.p02 -= T * self.p12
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
        y = math.remainder(z - self.th - h2 * self.e, TAU)
        _, _, _, hold_b, hold_e = self.qm
        k0 = v0 / S
        k1 = 0.0 if hold_b else v1 / S
        k2 = 0.0 if hold_e else v2 / S
        self.th += k0 * y
        self.b += k1 * y
        self.e += k2 * y
        if not hold_b and not hold_e:
            self.p00 = p00 - k0 * v0
            self.p01 = p01 - k0 * v1
            self.p02 = p02 - k0 * v2
            self.p11 = p11 - k1 * v1
            self.p12 = p12 - k1 * v2
            self.p22 = p22 - k2 * v2
            return y, S
        self.p00 = p00 - 2.0 * k0 * v0 + S * k0 * k0
        self.p01 = p01 - k0 * v1 - v0 * k1 + S * k0 * k1
        self.p02 = p02 - k0 * v2 - v0 * k2 + S * k0 * k2
        self.p11 = p11 - 2.0 * k1 * v1 + S * k1 * k1
        self.p12 = p12 - k1 * v2 - v1 * k2 + S * k1 * k2
        self.p22 = p22 - 2.0 * k2 * v2 + S * k2 * k2
        return y, S

    def _settle(self) -> None:
        """Bring the history to what trimming at every snapshot step would have
        left (``step`` trims only every ``history_ns`` or so: trimming at the
        latest snapshot step alone drops exactly what trimming at each one would)."""
        hist = self.hist
        if hist and hist[0][0] < self.t_snap - self.hist_ns:
            self._trim(self.t_snap)

    def _trim(self, t_ns: int) -> None:
        """Drop history older than ``history_ns`` before ``t_ns``, keeping the
        last snapshot at or before the limit (the base for the oldest frame)."""
        hist = self.hist
        # the last entry after the first that is at or before the limit, back
        # to a snapshot (one in SNAPSHOT_EVERY steps, every camera entry)
        keep = _bisect_right(hist, t_ns - self.hist_ns, 1, key=_time) - 1
        while keep > 0 and hist[keep][6] is None:
            keep -= 1
        if keep:
            del hist[:keep]

    def step(self, t_ns: int, w: float, z: float | None, r: float) -> None:
        """One IMU sample of the joint's distal unit: Eq. 6 up to ``t_ns`` with
        the held rate, then the accelerometer correction (``z`` None: none),
        then ``w`` becomes the rate held until the next step."""
        if z is None:
            z, r = 0.0, -1.0
        if not self.ready:
            hist = self.hist
            hist.append((t_ns, _IMU, w, z, r, self.mode, None))
            if hist[0][0] < t_ns - self.hist_ns:
                del hist[0]
            self.w = w
            return
        self.step_accel(t_ns, w, z, r)

    def step_accel(self, t_ns: int, w: float, z: float, r: float) -> None:
        """``step`` of a ready filter with an accelerometer angle ``z`` (``r`` < 0:
        none): one sample, the arithmetic of ``_run`` written out for it (a
        call of ``_run`` costs its setup per sample, more than the update; the
        lockstep tests keep the two equal)."""
        hist = self.hist
        qth, qb, qe, hold_b, hold_e = self.qm
        p00, p01, p02 = self.p00, self.p01, self.p02
        p11, p12, p22 = self.p11, self.p12, self.p22
        th, b, e = self.th, self.b, self.e
        T = (t_ns - self.t_ns) * 1e-9
        if T > 0.0:
            # predict (Eq. 6), as in _run
            th += (self.w - b) * T
            p00 += T * (T * p11 - 2.0 * p01 + qth)
            p01 -= T * p11
            p02 -= T * p12
            p11 += qb * T
            p22 += qe * T
            self.t_ns = t_ns
        self.w = w
        if r >= 0.0:
            # accelerometer: z = θ − e_θ, H = [1, 0, −1], R = r(f) (Eq. 4), as in _run
            v0 = p00 - p02
            v1 = p01 - p12
            v2 = p02 - p22
            S = v0 - v2 + r
            y = math.remainder(z - th + e, TAU)  # angles wrap: innovation in [−π, π]
            iS = 1.0 / S
            k0 = v0 * iS
            th += k0 * y
            self.pull += k0 * y
            if not hold_b and not hold_e:
                k1, k2 = v1 * iS, v2 * iS
                b += k1 * y
                e += k2 * y
                p00 -= k0 * v0
                p01 -= k0 * v1
                p02 -= k0 * v2
                p11 -= k1 * v1
                p12 -= k1 * v2
                p22 -= k2 * v2
            elif hold_e and not hold_b:
                # the consider update with k2 = 0 (a zero gain's terms dropped:
                # x + (−0·y) and p + (S·k·0 − k·v − v·0) are x and p − k·v exactly)
                k1 = v1 * iS
                b += k1 * y
                p00 += k0 * (S * k0 - 2.0 * v0)
                p01 += S * k0 * k1 - k0 * v1 - v0 * k1
                p02 -= k0 * v2
                p11 += k1 * (S * k1 - 2.0 * v1)
                p12 -= k1 * v2
            elif hold_e:  # and hold_b: k1 = k2 = 0
                p00 += k0 * (S * k0 - 2.0 * v0)
                p01 -= k0 * v1
                p02 -= k0 * v2
            else:
                k1 = 0.0 if hold_b else v1 * iS
                k2 = 0.0 if hold_e else v2 * iS
                b += k1 * y
                e += k2 * y
                p00 += k0 * (S * k0 - 2.0 * v0)
                p01 += S * k0 * k1 - k0 * v1 - v0 * k1
                p02 += S * k0 * k2 - k0 * v2 - v0 * k2
                p11 += k1 * (S * k1 - 2.0 * v1)
                p12 += S * k1 * k2 - k1 * v2 - v1 * k2
                p22 += k2 * (S * k2 - 2.0 * v2)
            self.last_y = y
            self.last_nis = y * y * iS
            self.last_r = r
            self.last_rejected = False
        self.th, self.b, self.e = th, b, e
        self.p00, self.p01, self.p02 = p00, p01, p02
        self.p11, self.p12, self.p22 = p11, p12, p22
        n = self.n_snap + 1
        if n < SNAPSHOT_EVERY:
            self.n_snap = n
            hist.append((t_ns, _IMU, w, z, r, self.mode, None))
            return
        self.n_snap = 0
        self.t_snap = t_ns
        hist.append(
            (t_ns, _IMU, w, z, r, self.mode,
             (self.t_ns, w, th, b, e, p00, p01, p02, p11, p12, p22, self.pull))
        )  # fmt: skip
        if hist[0][0] < t_ns - 2 * self.hist_ns:  # amortised: see _settle
            self._trim(t_ns)

    def steps(
        self,
        ts: Sequence[int],
        ws: Sequence[float],
        zs: Sequence[float],
        rs: Sequence[float],
        out: Columns | None = None,
    ) -> None:
        """``step`` of a ready filter for consecutive samples (``r`` < 0: no
        correction), in the current mode: the estimation operator's hot path.
        With ``out``, θ, P_θθ, y and NIS after each sample are appended to its lists."""
        if kernel is not None:
            t_snap = kernel.steps(self, ts, ws, zs, rs, out)
        else:
            hist = self.hist
            lo = len(hist)
            mode = self.mode
            n = self.n_snap
            t_snap = -1
            for t, w, z, r in zip(ts, ws, zs, rs, strict=True):
                n += 1
                if n < SNAPSHOT_EVERY:
                    hist.append((t, _IMU, w, z, r, mode, None))
                else:  # the state after this step is written in by _run
                    n = 0
                    t_snap = t
                    hist.append((t, _IMU, w, z, r, mode, _SNAP))
            self.n_snap = n
            self._run(lo, len(hist), True, out)
        if t_snap >= 0:
            self.t_snap = t_snap
            if self.hist[0][0] < t_snap - 2 * self.hist_ns:  # amortised: see _settle
                self._trim(t_snap)

    def _run(
        self,
        lo: int,
        hi: int,
        refresh: bool,
        out: Columns | None = None,
    ) -> None:
        """Step the history entries ``lo:hi`` from the current state (each in
        its own mode; camera entries decided again); with ``refresh``, their
        snapshots (and camera decisions) are rewritten. The one place of the
        IMU step's arithmetic, for new samples (``steps``) and for a replay
        after a late frame alike, the state in locals between entries."""
        if kernel is not None:
            kernel.run(self, lo, hi, refresh, out)
            return
        if out is not None:
            o_th, o_p, o_y, o_nis = (c.append for c in out)
        hist = self.hist
        q = self.q
        mode = -1
        qth = qb = qe = 0.0
        hold_b = hold_e = False
        t_ns, w_h = self.t_ns, self.w
        th, b, e, pull = self.th, self.b, self.e, self.pull
        p00, p01, p02 = self.p00, self.p01, self.p02
        p11, p12, p22 = self.p11, self.p12, self.p22
        y = nis = r_c = 0.0
        corrected = False
        _rem = math.remainder
        for k in range(lo, hi):
            t, kind, w, z, r, m, snap = hist[k]
            if m != mode:
                mode = m
                qth, qb, qe, hold_b, hold_e = q[m]
            if kind == _IMU:
                T = (t - t_ns) * 1e-9
                if T > 0.0:
                    # predict (Eq. 6): x⁻ = F x + [ω̃T, 0, 0], P⁻ = F P Fᵀ + Q T
                    th += (w_h - b) * T
                    p00 += T * (T * p11 - 2.0 * p01 + qth)
                    p01 -= T * p11
                    p02 -= T * p12
                    p11 += qb * T
                    p22 += qe * T
                    t_ns = t
                w_h = w
                if r >= 0.0:
                    # accelerometer: z = θ − e_θ, H = [1, 0, −1], R = r(f) (Eq. 4)
                    v0 = p00 - p02
                    v1 = p01 - p12
                    v2 = p02 - p22
                    S = v0 - v2 + r
                    y = _rem(z - th + e, TAU)  # angles wrap: innovation in [−π, π]
                    iS = 1.0 / S
                    k0 = v0 * iS
                    th += k0 * y
                    pull += k0 * y
                    if not hold_b and not hold_e:
                        k1, k2 = v1 * iS, v2 * iS
                        b += k1 * y
                        e += k2 * y
                        p00 -= k0 * v0
                        p01 -= k0 * v1
                        p02 -= k0 * v2
                        p11 -= k1 * v1
                        p12 -= k1 * v2
                        p22 -= k2 * v2
                    elif hold_e and not hold_b:
                        # the consider update (P − k vᵀ − v kᵀ + S k kᵀ) with k2 = 0, its
                        # zero terms dropped: x + (−0·y) and p + (S·k·0 − k·v − v·0) are
                        # exactly x and p − k·v
                        k1 = v1 * iS
                        b += k1 * y
                        p00 += k0 * (S * k0 - 2.0 * v0)
                        p01 += S * k0 * k1 - k0 * v1 - v0 * k1
                        p02 -= k0 * v2
                        p11 += k1 * (S * k1 - 2.0 * v1)
                        p12 -= k1 * v2
                    elif hold_e:  # and hold_b: k1 = k2 = 0
                        p00 += k0 * (S * k0 - 2.0 * v0)
                        p01 -= k0 * v1
                        p02 -= k0 * v2
                    else:  # hold_b only
                        k2 = v2 * iS
                        e += k2 * y
                        p00 += k0 * (S * k0 - 2.0 * v0)
                        p01 -= k0 * v1
                        p02 += S * k0 * k2 - k0 * v2 - v0 * k2
                        p12 -= k2 * v1
                        p22 += k2 * (S * k2 - 2.0 * v2)
                    nis = y * y * iS
                    r_c = r
                    corrected = True
                if refresh and snap is not None:
                    hist[k] = (t, kind, w, z, r, m,
                               (t_ns, w, th, b, e, p00, p01, p02, p11, p12, p22, pull))  # fmt: skip
                if out is not None:
                    o_th(th)
                    o_p(p00)
                    o_y(y)
                    o_nis(nis)
            elif kind == _CAM:
                self.t_ns, self.w = t_ns, w_h
                self.th, self.b, self.e, self.pull = th, b, e, pull
                self.p00, self.p01, self.p02 = p00, p01, p02
                self.p11, self.p12, self.p22 = p11, p12, p22
                if corrected:
                    self.last_y, self.last_nis, self.last_r = y, nis, r_c
                    corrected = False
                self._camera_entry(k, refresh)
                t_ns, w_h = self.t_ns, self.w
                th, b, e, pull = self.th, self.b, self.e, self.pull
                p00, p01, p02 = self.p00, self.p01, self.p02
                p11, p12, p22 = self.p11, self.p12, self.p22
        self.t_ns, self.w = t_ns, w_h
        self.th, self.b, self.e, self.pull = th, b, e, pull
        self.p00, self.p01, self.p02 = p00, p01, p02
        self.p11, self.p12, self.p22 = p11, p12, p22
        if corrected:
            self.last_y, self.last_nis, self.last_r = y, nis, r_c
            self.last_rejected = False

    def _camera_entry(self, k: int, refresh: bool) -> None:
        """The camera entry ``hist[k]`` met by ``_run``, decided again from the
        current state (in its mode); with ``refresh``, the entry rewritten."""
        t, kind, w, z, r, m, _ = self.hist[k]
        self.set_mode(m)
        ra = r if r >= 0.0 else -r
        ok = self._camera_now(t, z, ra)
        if refresh:
            self.hist[k] = (t, kind, w, z, ra if ok else -ra, m, self.state())

    def _camera_now(self, t_ns: int, z: float, r: float) -> bool:
        if kernel is not None:
            ok: bool = kernel.camera_now(self, t_ns, z, r)
            return ok
        self._predict(t_ns)
        S = self.p00 + r
        y = math.remainder(z - self.th, TAU)
        nis = y * y / S
        self.last_y, self.last_nis, self.last_r = y, nis, r
        if nis > self.gate:
            self.last_rejected = True
            return False
        self._update(z, r, 0.0)
        self.last_rejected = False
        return True

    def _record_camera(self, t_ns: int, z: float, r: float, ok: bool) -> None:
        self.hist.append((t_ns, _CAM, 0.0, z, r if ok else -r, self.mode, self.state()))

    def camera(self, t_ns: int, z: float, r: float) -> str:
        """A camera angle captured at ``t_ns``: ``fused``, ``rejected`` (the
        innovation test), ``too_late`` (older than the history) or
        ``not_ready`` (initialise first)."""
        if not self.ready:
            return "not_ready"
        self._settle()
        if t_ns >= self.t_ns:
            ok = self._camera_now(t_ns, z, r)
            self._record_camera(t_ns, z, r, ok)
            return "fused" if ok else "rejected"
        hist = self.hist
        i = _bisect_right(hist, t_ns, key=_time) - 1  # the last entry at or before t_ns
        k = i
        while k >= 0 and hist[k][6] is None:
            k -= 1
        if k < 0:
            return "too_late"
        now_mode = self.mode
        base = hist[k][6]
        assert base is not None
        self.set_state(base)
        self._run(k + 1, i + 1, False)  # up to the capture time: as before
        self.set_mode(now_mode)
        ok = self._camera_now(t_ns, z, r)
        hist.insert(i + 1, (t_ns, _CAM, 0.0, z, r if ok else -r, self.mode, self.state()))
        self._run(i + 2, len(hist), True)
        self.set_mode(now_mode)
        return "fused" if ok else "rejected"

    def set_mode(self, mode: int) -> None:
        self.mode = mode
        self.qm = self.q[mode]

    # --- serialisable state ---------------------------------------------------

    def snapshot(self) -> dict[str, Any]:
        self._settle()
        return {
            "ready": self.ready,
            "mode": self.mode,
            "state": list(self.state()),
            "n_snap": self.n_snap,
            "hist": [[*h[:6], None if h[6] is None else list(h[6])] for h in self.hist],
            "diag": [self.last_y, self.last_nis, self.last_r, self.last_rejected],
        }

    def restore(self, d: dict[str, Any]) -> None:
        self.set_state(_state(d["state"]))
        self.ready = bool(d["ready"])
        self.set_mode(int(d["mode"]))
        self.n_snap = int(d.get("n_snap", 0))
        self.t_snap = 0  # the snapshot was settled
        self.hist = [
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
        ]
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
