"""Walking (``simulate("walk", ...)``, ``plan("walk", ...)``: WalkPlan): 3D
kinematics of the pelvis and both legs.

The subject stands 2 s, starts walking, walks 10 m, turns 180° (a yaw rate of
at most 60 °/s), walks back, turns the same way (a closed racetrack) and so on
to the end of the session. Every unit's readings come from the exact
kinematics: the specific force at its mounting point, f = a_joint + ω̇×r +
ω×(ω×r) − g, and the rate ω, both in the sensor frame (docs/simulator.md).

- Joint angles: hip flexion, adduction and rotation, knee flexion and ankle
  dorsiflexion, and the pelvis's tilt, obliquity and rotation, are the mean
  curves of typically developing subjects at their free speed in Schwartz,
  Rozumalski & Trost (2008), "The effect of walking speed on the gait of
  typically developing children", J Biomech 41(8):1639-1650 (their published
  normative data, 2 % steps of the gait cycle, ``GAIT_CURVES``), as the first
  ``HARMONICS`` terms of their Fourier series, so that the rates and angular
  accelerations are exact. The right leg's cycle starts at its heel strike; the
  left leg's is half a cycle later, mirrored.
- The phase advances with the distance walked (stride length fixed, cadence
  proportional to the speed: slower steps in the turns).
- The pelvis moves so that the stance foot's ankle stands still: its forward,
  vertical and lateral oscillations follow from the leg geometry and the
  curves (about 2, 7 and 6 cm peak to peak).
- Units: 30-70 % along their segment, 4-10 cm off the bone axis, strapped at
  any rotation about the segment (the foot's within 90° of its top) and up to 30°
  off it, all drawn per seed and none of it in the session, which names only
  each unit's segment and each joint's units.
- The camera stands beside the walkway, 2.5-3.5 m from the nearer pass; while
  the subject walks side-on (the line of sight within 45° of their left-right
  axis), the far leg's knee, ankle and foot are not tracked (CameraErrors.untracked).

World frame as in drivers/sim/model.py: X the first pass's direction, Y up, Z
to the subject's right at the start. Segment frames: x anterior, y up (along
the thigh and shank, proximal), z to the subject's right, all aligned with the
world standing at the start.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import msgspec
import numpy as np
from numpy.typing import NDArray

import drivers.sim.model as model
from drivers.sim.model import DEG, Arr, G, Options, ToCamera, UnitTruth
from pipeline.messages import ImuSample

#: Schwartz, Rozumalski & Trost 2008, free speed: the mean at 0, 2, ..., 98 % of
#: the gait cycle from heel strike (degrees; flexion, adduction, internal
#: rotation, dorsiflexion, anterior tilt, obliquity up and pelvis rotation
#: forward on the leg's own side positive, as in their data)
# fmt: off
GAIT_CURVES: dict[str, tuple[float, ...]] = {
    "hip_flexion": (
        35.8, 35.7, 35.5, 35.1, 34.2, 32.8, 31.1, 29.1, 26.9, 24.7, 22.5, 20.3, 18.1, 15.8, 13.6,
        11.4, 9.3, 7.3, 5.3, 3.4, 1.6, -0.1, -1.7, -3.2, -4.4, -5.3, -5.8, -5.7, -4.9, -3.4, -0.9,
        2.3, 6.1, 10.1, 14.1, 17.9, 21.4, 24.6, 27.4, 29.9, 32.0, 33.7, 35.1, 36.0, 36.6, 36.7,
        36.5, 36.2, 35.8, 35.6,
    ),
    "hip_adduction": (
        -1.6, -0.9, 0.1, 1.3, 2.6, 3.7, 4.5, 5.0, 5.2, 5.2, 5.0, 4.7, 4.4, 4.0, 3.6, 3.2, 2.9,
        2.7, 2.6, 2.5, 2.4, 2.4, 2.2, 1.9, 1.4, 0.8, 0.0, -1.1, -2.3, -3.8, -5.2, -6.3, -7.0,
        -7.1, -6.8, -6.3, -5.6, -4.9, -4.2, -3.6, -3.1, -2.7, -2.4, -2.2, -2.2, -2.2, -2.3, -2.4,
        -2.4, -2.1,
    ),
    "hip_rotation": (
        -2.7, -2.6, -2.2, -1.2, 0.1, 0.8, 0.7, 0.2, -0.1, -0.3, -0.5, -0.7, -1.0, -1.3, -1.4,
        -1.4, -1.4, -1.5, -1.5, -1.6, -1.7, -1.9, -2.1, -2.3, -2.6, -3.0, -3.5, -4.0, -4.5, -4.8,
        -5.1, -5.3, -5.3, -4.9, -4.2, -3.2, -2.2, -1.2, -0.2, 0.5, 1.1, 1.2, 0.9, 0.1, -1.0, -2.2,
        -3.0, -3.3, -3.2, -3.0,
    ),
    "knee_flexion": (
        5.6, 7.9, 10.9, 14.1, 16.9, 18.6, 19.3, 19.2, 18.6, 17.6, 16.5, 15.2, 13.9, 12.6, 11.3,
        10.1, 9.0, 8.0, 7.2, 6.6, 6.2, 6.3, 6.8, 7.9, 9.5, 11.6, 14.5, 18.1, 22.6, 27.9, 33.9,
        40.2, 46.3, 51.7, 55.7, 58.2, 59.1, 58.7, 56.9, 53.9, 49.8, 44.7, 38.8, 32.4, 25.5, 18.7,
        12.5, 7.6, 4.6, 4.0,
    ),
    "ankle_dorsiflexion": (
        -2.1, -3.9, -5.6, -5.6, -4.1, -2.1, -0.2, 1.5, 2.9, 4.1, 5.2, 6.1, 6.8, 7.4, 8.0, 8.6,
        9.1, 9.7, 10.2, 10.7, 11.1, 11.5, 11.8, 11.8, 11.5, 10.4, 8.4, 4.9, -0.2, -6.9, -13.8,
        -18.5, -19.8, -18.0, -14.7, -11.2, -7.9, -4.9, -2.4, -0.3, 1.1, 2.1, 2.5, 2.4, 1.8, 1.0,
        0.1, -0.6, -1.1, -1.4,
    ),
    "pelvis_tilt": (
        12.2, 12.0, 11.8, 11.6, 11.2, 10.9, 10.8, 10.7, 10.7, 10.8, 11.0, 11.2, 11.4, 11.5, 11.6,
        11.7, 11.8, 12.0, 12.1, 12.3, 12.4, 12.5, 12.5, 12.4, 12.2, 12.0, 11.9, 11.7, 11.4, 11.1,
        10.8, 10.6, 10.5, 10.6, 10.7, 10.9, 11.0, 11.2, 11.4, 11.5, 11.6, 11.7, 11.8, 12.0, 12.2,
        12.3, 12.4, 12.4, 12.3, 12.1,
    ),
    "pelvis_obliquity": (
        0.8, 1.1, 1.5, 2.1, 2.8, 3.4, 3.8, 4.1, 4.1, 3.8, 3.4, 2.8, 2.1, 1.5, 0.8, 0.3, -0.1,
        -0.3, -0.5, -0.5, -0.5, -0.4, -0.3, -0.4, -0.5, -0.7, -1.0, -1.4, -2.0, -2.7, -3.3, -3.8,
        -4.1, -4.1, -3.9, -3.4, -2.8, -2.2, -1.5, -0.9, -0.4, 0.0, 0.2, 0.4, 0.4, 0.4, 0.3, 0.2,
        0.3, 0.4,
    ),
    "pelvis_rotation": (
        4.4, 4.4, 4.3, 3.9, 3.6, 3.4, 3.4, 3.5, 3.6, 3.5, 3.3, 3.0, 2.6, 2.1, 1.6, 1.1, 0.5, 0.0,
        -0.6, -1.2, -1.9, -2.6, -3.2, -3.7, -4.1, -4.4, -4.4, -4.2, -3.9, -3.6, -3.5, -3.5, -3.6,
        -3.7, -3.6, -3.4, -3.1, -2.7, -2.2, -1.7, -1.2, -0.6, -0.1, 0.5, 1.1, 1.8, 2.4, 3.1, 3.6,
        4.0,
    ),
}
# fmt: on
HARMONICS = 10  # the curves within 0.25° of the table, smooth rates
SIDES = {"right": 1.0, "left": -1.0}
SIDE_ON_DEG = 45.0  # the line of sight this close to the left-right axis: side-on
STRAIGHT_M = 10.0


@dataclass(frozen=True)
class Mounting:
    """Where and how units sit on their segments (drawn per unit and seed)."""

    along: tuple[float, float] = (0.3, 0.7)  # fraction of the segment from the proximal joint
    lever_arm_m: tuple[float, float] = (0.04, 0.10)  # off the bone axis
    tilt_max_deg: float = 30.0  # the unit's along axis off the segment's
    foot_spin_deg: float = 90.0  # the foot's unit within this of its top


@dataclass(frozen=True)
class Gait:
    """What the subject's walking draws per seed."""

    cadence_steps_min: tuple[float, float] = (100.0, 120.0)
    turn_speed_m_s: tuple[float, float] = (0.4, 0.7)
    turn_peak_deg_s: tuple[float, float] = (40.0, 60.0)


# --- small vector helpers -----------------------------------------------------


def _minjerk(tau: Arr) -> tuple[Arr, Arr, Arr]:
    """S(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on [0, 1] (held outside) and its derivatives."""
    inside = (tau > 0.0) & (tau < 1.0)
    x = np.clip(tau, 0.0, 1.0)
    s = x**3 * (10 - 15 * x + 6 * x**2)
    s1 = np.where(inside, 30 * x**2 * (1 - x) ** 2, 0.0)
    s2 = np.where(inside, 60 * x * (1 - x) * (1 - 2 * x), 0.0)
    return s, s1, s2


def _rot(axis: int, q: Arr) -> Arr:
    """(n, 3, 3) rotations by q about body axis 0 (x), 1 (y) or 2 (z)."""
    c, s = np.cos(q), np.sin(q)
    out = np.zeros((q.size, 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[:, axis, axis] = 1.0
    out[:, i, i] = c
    out[:, j, j] = c
    out[:, i, j] = -s
    out[:, j, i] = s
    return out


def _rot1(axis: int, q: float) -> Arr:
    out: Arr = _rot(axis, np.array([q]))[0]
    return out


def _apply(r: Arr, v: Arr) -> Arr:
    """(n, 3, 3) @ (n, 3) or (3,)."""
    out: Arr = np.einsum("nij,nj->ni", r, np.broadcast_to(v, (r.shape[0], 3)))
    return out


@dataclass
class _Body:
    """A rigid body's pose and motion, world frame, (n, ...) per time."""

    r: Arr  # orientation, body -> world
    w: Arr  # angular velocity
    dw: Arr  # angular acceleration

    def turn(self, axis: int, q: tuple[Arr, Arr, Arr]) -> _Body:
        """This body rotated by q(t) about its own ``axis``: the child of a joint."""
        e = self.r[:, :, axis]
        ed = e * q[1][:, None]
        return _Body(
            self.r @ _rot(axis, q[0]),
            self.w + ed,
            self.dw + e * q[2][:, None] + np.cross(self.w, ed),
        )


@dataclass
class _Point:
    p: Arr  # position (n, 3)
    a: Arr  # acceleration (n, 3)

    def on(self, body: _Body, offset: Arr) -> _Point:
        """The point at ``offset`` (body frame) from this one, fixed in ``body``."""
        r = _apply(body.r, offset)
        a = self.a + np.cross(body.dw, r) + np.cross(body.w, np.cross(body.w, r))
        return _Point(self.p + r, a)


# --- the gait curves -----------------------------------------------------------


class _Curves:
    """Periodic curves of the gait phase p (cycles): truncated Fourier series."""

    def __init__(self, table: dict[str, tuple[float, ...]] | dict[str, Arr]) -> None:
        self.names = list(table)
        values = np.array([np.asarray(v, dtype=np.float64) for v in table.values()])
        c = np.fft.rfft(values, axis=1) / values.shape[1]
        self.mean = c[:, 0].real
        self.c = c[:, 1 : HARMONICS + 1]  # (curves, K)
        self.w = 2 * np.pi * np.arange(1, HARMONICS + 1)

    def eval(self, p: Arr) -> dict[str, tuple[Arr, Arr, Arr]]:
        """{name: (value, d/dp, d²/dp²)} at phases p: F = mean + 2 Σ Re(c_k e^{iω_k p}),
        summed harmonic by harmonic, elementwise, so that each phase's value
        does not depend on the others evaluated with it (a matrix product's
        did: a window of a session is bit for bit the whole session's)."""
        x = np.outer(p, self.w)  # (n, K)
        cos, sin = np.cos(x), np.sin(x)
        re, im = self.c.real, self.c.imag  # (curves, K)
        f = np.broadcast_to(self.mean, (p.size, self.mean.size)).copy()
        f1, f2 = np.zeros_like(f), np.zeros_like(f)
        for k, w in enumerate(self.w.tolist()):
            c, s = cos[:, k : k + 1], sin[:, k : k + 1]
            even = 2 * (re[:, k] * c - im[:, k] * s)  # 2 Re(c_k e^{iω_k p})
            odd = 2 * (re[:, k] * s + im[:, k] * c)  # 2 Im(c_k e^{iω_k p})
            f += even
            f1 -= w * odd
            f2 -= w * w * even
        return {n: (f[:, i], f1[:, i], f2[:, i]) for i, n in enumerate(self.names)}


_GAIT = _Curves(GAIT_CURVES)
_MEAN_TILT = float(np.mean(GAIT_CURVES["pelvis_tilt"]))


def _in_time(
    f: tuple[Arr, Arr, Arr], ramp: tuple[Arr, Arr, Arr], ph: tuple[Arr, Arr], scale: float
) -> tuple[Arr, Arr, Arr]:
    """q(t) = scale·r(t)·F(p(t)) and its two time derivatives (r the start's ramp)."""
    r, r1, r2 = ramp
    p1, p2 = ph
    v, d1, d2 = f[0] * scale, f[1] * scale, f[2] * scale
    q = r * v
    q1 = r1 * v + r * d1 * p1
    q2 = r2 * v + 2 * r1 * d1 * p1 + r * (d2 * p1**2 + d1 * p2)
    return q, q1, q2


# --- the walking path ----------------------------------------------------------


@dataclass(frozen=True)
class _Piece:
    """A stretch of the path: the speed goes v0 -> v1 and the heading turns by
    ``turn`` (rad), both as minimum-jerk profiles over [t0, t1]."""

    t0: float
    t1: float
    v0: float
    v1: float
    psi0: float
    turn: float
    s0: float  # distance walked at t0

    @property
    def s1(self) -> float:
        return self.s0 + 0.5 * (self.v0 + self.v1) * (self.t1 - self.t0)


class _Path:
    """The pelvis's path on the floor: speed, heading ψ (about +Y: positive turns
    left) and position, with exact derivatives. The position integrates the
    velocity (8-point Gauss-Legendre on a grid holding every piece's ends), so it
    is smooth to rounding error and its second derivative is the acceleration."""

    _GL = np.polynomial.legendre.leggauss(8)

    def __init__(self, pieces: list[_Piece]) -> None:
        self.pieces = pieces
        self.t0 = np.array([p.t0 for p in pieces])
        ends = [p.t0 for p in pieces] + [pieces[-1].t1]
        grid = np.union1d(np.arange(0.0, ends[-1], 0.05), ends)
        # 4096 intervals at a time: planning a long session holds little more
        # than its grid (each interval's integral is its own, bit for bit)
        lo, hi = grid[:-1], grid[1:]
        steps = np.concatenate(
            [self._integral(lo[k : k + 4096], hi[k : k + 4096]) for k in range(0, lo.size, 4096)]
        )
        self.grid = grid
        self.at_grid = np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])

    def _arrays(self, t: Arr) -> tuple[Arr, ...]:
        i = np.clip(np.searchsorted(self.t0, t, side="right") - 1, 0, len(self.pieces) - 1)
        cols = np.array([[p.t0, p.t1, p.v0, p.v1, p.psi0, p.turn, p.s0] for p in self.pieces])[i].T
        return tuple(cols)

    def motion(self, t: Arr) -> tuple[Arr, Arr, Arr, Arr, Arr, Arr, Arr]:
        """s, v, dv/dt, ψ, dψ/dt, d²ψ/dt², and the horizontal direction of travel
        (n, 2) as (X, Z)."""
        t0, t1, v0, v1, psi0, turn, s0 = self._arrays(t)
        d = t1 - t0
        tau = np.clip((t - t0) / d, 0.0, 1.0)
        sj, sj1, sj2 = _minjerk(tau)
        dv = v1 - v0
        v = v0 + dv * sj
        s = s0 + d * (v0 * tau + dv * tau**4 * (2.5 - 3 * tau + tau**2))
        psi = psi0 + turn * sj
        return (
            s,
            v,
            dv * sj1 / d,
            psi,
            turn * sj1 / d,
            turn * sj2 / d**2,
            np.stack([np.cos(psi), -np.sin(psi)], axis=1),
        )

    def _integral(self, a: Arr, b: Arr) -> Arr:
        x, w = self._GL
        h = (b - a) / 2
        out = np.zeros((a.size, 2))
        for xi, wi in zip(x, w, strict=True):
            _, v, _, _, _, _, u = self.motion(a + h * (1 + xi))
            out += (wi * h * v)[:, None] * u
        return out

    def position(self, t: Arr) -> Arr:
        """(n, 2) floor position (X, Z)."""
        k = np.clip(np.searchsorted(self.grid, t, side="right") - 1, 0, self.grid.size - 2)
        out: Arr = self.at_grid[k] + self._integral(self.grid[k], t)
        return out


def _path(
    rng: np.random.Generator, gait: Gait, v_walk: float, duration_s: float
) -> tuple[_Path, float]:
    """Stand 2 s; start (1.5 s); then 10 m straights and 180° turns, all turns
    the same way, until the end. Returns the path and the start's end time."""
    v_turn = min(rng.uniform(*gait.turn_speed_m_s), 0.8 * v_walk)
    peak = rng.uniform(*gait.turn_peak_deg_s) * DEG
    way = float(rng.choice([-1.0, 1.0]))  # +1: turns left
    t_turn = 1.875 * math.pi / peak  # the minimum-jerk profile's peak rate is 1.875× its mean
    t_change = 1.2  # each speed change
    pieces: list[_Piece] = []

    def add(dur: float, v0: float, v1: float, turn: float = 0.0) -> None:
        last = pieces[-1] if pieces else None
        t0 = last.t1 if last else 0.0
        psi0 = last.psi0 + last.turn if last else 0.0
        s0 = last.s1 if last else 0.0
        pieces.append(_Piece(t0, t0 + dur, v0, v1, psi0, turn, s0))

    add(2.0, 0.0, 0.0)
    start_s = 1.5
    add(start_s, 0.0, v_walk)
    first = True
    while pieces[-1].t1 < duration_s:
        run_up = 0.5 * start_s * v_walk if first else 0.5 * t_change * (v_turn + v_walk)
        slow = 0.5 * t_change * (v_turn + v_walk)
        add((STRAIGHT_M - run_up - slow) / v_walk, v_walk, v_walk)
        add(t_change, v_walk, v_turn)
        add(t_turn, v_turn, v_turn, way * math.pi)
        add(t_change, v_turn, v_walk)
        first = False
    return _Path(pieces), 2.0 + start_s


# --- the body ------------------------------------------------------------------


class WalkBody:
    """The walking subject: segment poses, the units' exact readings, the
    skeleton and the joint angles at any times (seconds from the start)."""

    def __init__(self, rng: np.random.Generator, gait: Gait, height: float, duration_s: float):
        h = height
        self.lengths = {"thigh": 0.245 * h, "shank": 0.246 * h, "foot": 0.11 * h}
        self.hip_half = 0.191 * h / 2
        self.ankle_h = 0.039 * h
        self.trunk = 0.30 * h
        self.shoulder_half = 0.259 * h / 2
        self.arm = (0.186 * h, 0.146 * h, 0.06 * h)
        self.stand_h = self.ankle_h + self.lengths["thigh"] + self.lengths["shank"]
        self.cadence = rng.uniform(*gait.cadence_steps_min)
        self._pelvis_curves()
        self.speed = self.stride_m * self.cadence / 120.0
        self.path, self.ramp_end = _path(rng, gait, self.speed, duration_s)

    # the phase, the start's ramp and the pelvis's oscillation

    def _pelvis_curves(self) -> None:
        """The stride length, and the pelvis's forward and vertical motion in the
        heading frame that keep the stance ankle still (the stance weight blends
        the two ankles over the double supports): periodic curves of the phase."""
        n = 200
        p = np.arange(n) / n
        still = (np.ones(n), np.zeros(n), np.zeros(n))
        st = self._state_at(p, still, (np.zeros(n), np.zeros(n)), _still(n), _origin(n))
        ankle = {side: st.points[side]["ankle"].p for side in SIDES}
        w = {"right": self.stance_weight(p), "left": 1.0 - self.stance_weight(p)}
        # d/dp of the stance ankle's forward and lateral position (periodic
        # central differences): what the pelvis must move per cycle of phase
        moves = {}
        for k, axis in (("x", 0), ("z", 2)):
            d = sum(
                w[side] * (np.roll(ankle[side][:, axis], -1) - np.roll(ankle[side][:, axis], 1))
                for side in SIDES
            )
            moves[k] = -np.asarray(d) * n / 2
        self.stride_m = float(np.mean(moves["x"]))
        x = np.cumsum(moves["x"] - self.stride_m) / n
        z = np.cumsum(moves["z"] - np.mean(moves["z"])) / n
        y = self.ankle_h - sum(w[side] * ankle[side][:, 1] for side in SIDES) - self.stand_h
        self.pelvis_offset = _Curves({"x": x - x.mean(), "y": np.asarray(y), "z": z - z.mean()})

    @staticmethod
    def stance_weight(p: Arr) -> Arr:
        """The right foot's share of the stance: 1 in its single support, 0 in its
        swing, minimum-jerk across the double supports."""
        q = np.mod(p, 1.0)
        up = _minjerk(q / 0.1)[0]
        down = 1.0 - _minjerk((q - 0.5) / 0.1)[0]
        return np.where(q < 0.5, up, down)

    def phase(self, t: Arr) -> tuple[Arr, tuple[Arr, Arr], tuple[Arr, Arr, Arr]]:
        """The right leg's phase (cycles) with its two time derivatives, and the
        start's ramp r(t) (0 standing, 1 walking) with its two derivatives."""
        s, v, dv, *_ = self.path.motion(t)
        d = self.ramp_end - 2.0
        r, r1, r2 = _minjerk((t - 2.0) / d)
        return s / self.stride_m, (v / self.stride_m, dv / self.stride_m), (r, r1 / d, r2 / d**2)

    # the kinematic chain

    def state(self, t: Arr) -> _State:
        """Every segment's pose and motion and every joint centre at times t (s)."""
        ph, ph_d, ramp = self.phase(t)
        _, v, dv, psi, psi1, psi2, u = self.path.motion(t)
        n = t.size
        heading = _Body(_rot(1, psi), np.zeros((n, 3)), np.zeros((n, 3)))
        heading.w[:, 1], heading.dw[:, 1] = psi1, psi2
        # the pelvis: the path, plus its oscillation o(t) = r·O(p) in the heading frame
        flat = self.path.position(t)
        across = np.stack([u[:, 1], -u[:, 0]], axis=1)  # d(direction)/dψ, (X, Z)
        acc2 = dv[:, None] * u + (v * psi1)[:, None] * across
        o = self.pelvis_offset.eval(ph)
        off = [_in_time(o[k], ramp, ph_d, 1.0) for k in ("x", "y", "z")]
        rel = np.stack([off[0][0], self.stand_h + off[1][0], off[2][0]], axis=1)
        rel1 = np.stack([c[1] for c in off], axis=1)
        rel2 = np.stack([c[2] for c in off], axis=1)
        r0, r1, r2 = (_apply(heading.r, x) for x in (rel, rel1, rel2))
        w, dw = heading.w, heading.dw
        pos = np.stack([flat[:, 0], np.zeros(n), flat[:, 1]], axis=1) + r0
        acc = (
            np.stack([acc2[:, 0], np.zeros(n), acc2[:, 1]], axis=1)
            + r2
            + 2 * np.cross(w, r1)
            + np.cross(dw, r0)
            + np.cross(w, np.cross(w, r0))
        )
        return self._state_at(ph, ramp, ph_d, heading, _Point(pos, acc))

    def _state_at(
        self,
        ph: Arr,
        ramp: tuple[Arr, Arr, Arr],
        ph_d: tuple[Arr, Arr],
        heading: _Body,
        origin: _Point,
    ) -> _State:
        g = _GAIT.eval(ph)

        def q(
            name: str, scale: float, at: dict[str, tuple[Arr, Arr, Arr]], less: float = 0.0
        ) -> tuple[Arr, Arr, Arr]:
            f = at[name]
            return _in_time((f[0] - less, f[1], f[2]), ramp, ph_d, scale * DEG)

        # pelvis: rotation (about the heading's vertical), obliquity, tilt (the
        # mean anterior tilt goes to the hips, so that standing is all zeros)
        rot = q("pelvis_rotation", 1.0, g)
        yawed = _Body(
            heading.r @ _rot(1, rot[0]),
            heading.w + heading.r[:, :, 1] * rot[1][:, None],
            heading.dw
            + heading.r[:, :, 1] * rot[2][:, None]
            + np.cross(heading.w, heading.r[:, :, 1] * rot[1][:, None]),
        )
        pelvis = yawed.turn(0, q("pelvis_obliquity", -1.0, g)).turn(
            2, q("pelvis_tilt", -1.0, g, _MEAN_TILT)
        )
        bodies: dict[str, dict[str, _Body]] = {}
        points: dict[str, dict[str, _Point]] = {}
        for side, sg in SIDES.items():
            at = g if side == "right" else _GAIT.eval(ph + 0.5)
            hip = origin.on(pelvis, np.array([0.0, 0.0, sg * self.hip_half]))
            thigh = (
                pelvis.turn(2, q("hip_flexion", 1.0, at, _MEAN_TILT))
                .turn(0, q("hip_adduction", sg, at))
                .turn(1, q("hip_rotation", sg, at))
            )
            knee = hip.on(thigh, np.array([0.0, -self.lengths["thigh"], 0.0]))
            shank = thigh.turn(2, q("knee_flexion", -1.0, at))
            ankle = knee.on(shank, np.array([0.0, -self.lengths["shank"], 0.0]))
            foot = shank.turn(2, q("ankle_dorsiflexion", 1.0, at))
            toe = ankle.on(foot, np.array([self.lengths["foot"], 0.0, 0.0]))
            bodies[side] = {"thigh": thigh, "shank": shank, "foot": foot}
            points[side] = {"hip": hip, "knee": knee, "ankle": ankle, "foot": toe}
        return _State(pelvis, heading, origin, bodies, points)

    def joint_angle(self, joint: str, t: Arr) -> Arr:
        """The true knee flexion or ankle dorsiflexion (rad) of ``{kind}_{side}``."""
        kind, side = joint.rsplit("_", 1)
        ph, _, ramp = self.phase(t)
        at = _GAIT.eval(ph + (0.0 if side == "right" else 0.5))
        name = {"knee": "knee_flexion", "ankle": "ankle_dorsiflexion"}[kind]
        return ramp[0] * at[name][0] * DEG

    def skeleton(self, st: _State) -> dict[str, Arr]:
        """World positions (3, n) of the 20 Kinect joints."""
        out: dict[str, Arr] = {}
        for side in SIDES:
            for j, pt in st.points[side].items():
                out[f"{j}_{side}"] = pt.p.T
        up = st.heading.r[:, :, 1]
        right = st.heading.r[:, :, 2]
        hc = st.origin.p
        out["hip_center"] = hc.T
        out["spine"] = (hc + 0.35 * self.trunk * up).T
        sc = hc + self.trunk * up
        out["shoulder_center"] = sc.T
        out["head"] = (sc + 0.16 / 0.30 * self.trunk * up).T
        for side, sg in SIDES.items():
            sh = sc + sg * self.shoulder_half * right
            el = sh - self.arm[0] * up
            wr = el - self.arm[1] * up
            out[f"shoulder_{side}"], out[f"elbow_{side}"] = sh.T, el.T
            out[f"wrist_{side}"], out[f"hand_{side}"] = wr.T, (wr - self.arm[2] * up).T
        return out


@dataclass
class _State:
    pelvis: _Body
    heading: _Body
    origin: _Point  # the pelvis's origin (hip centre)
    bodies: dict[str, dict[str, _Body]]  # side -> segment -> body
    points: dict[str, dict[str, _Point]]  # side -> hip, knee, ankle, foot (toe)


def _still(n: int) -> _Body:
    return _Body(np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), np.zeros((n, 3)), np.zeros((n, 3)))


def _origin(n: int) -> _Point:
    return _Point(np.zeros((n, 3)), np.zeros((n, 3)))


# --- the units ------------------------------------------------------------------

#: the joint centre each segment's frame hangs from
PROXIMAL = {"thigh": "hip", "shank": "knee", "foot": "ankle"}
#: sensor axes -> segment frame as mounted nominally: x along the segment
#: (proximal: up the thigh and shank, back along the foot), y its right, z out
_NOMINAL = {
    "thigh": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    "shank": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    "foot": np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]),
}


def _axis_angle(axis: Arr, angle: float) -> Arr:
    """Rodrigues: the rotation by ``angle`` about the unit vector ``axis``."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    out: Arr = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)
    return out


def draw_mounting(
    rng: np.random.Generator, kind: str, length: float, m: Mounting
) -> tuple[Arr, Arr]:
    """A unit's orientation (sensor -> segment) and position (segment frame)."""
    long_axis = 0 if kind == "foot" else 1
    e_long = np.eye(3)[long_axis]
    spin_max = m.foot_spin_deg * DEG if kind == "foot" else math.pi
    spin = rng.uniform(-spin_max, spin_max)
    gamma = rng.uniform(0.0, 2 * math.pi)  # the tilt's direction about the long axis
    tilt = rng.uniform(0.0, m.tilt_max_deg) * DEG
    frac = rng.uniform(*m.along)
    lever = rng.uniform(*m.lever_arm_m)
    spun = _axis_angle(e_long, spin)
    across = np.eye(3)[1 if kind == "foot" else 0]  # out of the skin at spin 0: top, front
    tilt_axis = _axis_angle(e_long, gamma) @ np.cross(e_long, across)
    orientation = spun @ _axis_angle(tilt_axis, tilt) @ _NOMINAL[kind]
    along = frac * length * (e_long if kind == "foot" else -e_long)
    return orientation, along + lever * (spun @ across)


def unit_readings(
    body: WalkBody,
    st: _State,
    unit_segment: str,
    orientation: Arr,
    lever: Arr,
) -> tuple[Arr, Arr, Arr, Arr]:
    """The exact specific force and rate (3, n) of a unit in its sensor frame,
    and its world orientation (n, 3, 3) and position (n, 3). ``orientation``
    (sensor -> segment) is (3, 3) or one per time (n, 3, 3)."""
    kind, side = unit_segment.rsplit("_", 1)
    seg = st.bodies[side][kind]
    at = st.points[side][PROXIMAL[kind]].on(seg, lever)
    r_sensor = seg.r @ orientation
    f = at.a + np.array([0.0, G, 0.0])  # specific force: a − g, g = (0, −G, 0)
    f_s = np.einsum("nji,nj->in", r_sensor, f)
    w_s = np.einsum("nji,nj->in", r_sensor, seg.w)
    return f_s, w_s, r_sensor, at.p


# --- the session ----------------------------------------------------------------


@dataclass(frozen=True)
class _Placed:
    """One unit of a walking session: its times, mounting and errors drawn."""

    segment: str
    times: model._Times
    orientation: Arr  # sensor -> segment
    lever: Arr  # position in the segment frame from the proximal joint
    errors: model._Errors


class WalkPlan(model.Planned[_Placed]):
    """A walking session drawn ahead (the subject and its path, every unit's
    rate, mounting and errors, the camera's pose and gross errors, and the
    generator's state every EVERY draws of each noise, as model.Plan), its
    messages evaluated on demand in any time window: memory grows with the
    window, not with the session; bit for bit the whole session
    (``whole()``, what ``simulate("walk", ...)`` returns)."""

    def __init__(
        self,
        seed: int,
        duration_s: float,
        options: Options,
        *,
        gait: Gait | None = None,
        mounting: Mounting | None = None,
    ) -> None:
        if duration_s <= 0:
            raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
        ie, ce = options.imu_errors, options.camera_errors
        self.task, self.seed, self.duration_s = "walk", seed, duration_s
        self.start_ns, self.camera_name = options.start_ns, options.camera_name
        self.displace = options.displace
        self.traj = {}
        rng = np.random.default_rng(seed)
        session = model.default_session("walk", site=options.site, subject=options.subject)
        # walking needs the front end robust to acceleration, and hinges found
        # from data (the mounting is not in the session): [filter] method = "vqf"
        self.session = msgspec.structs.replace(
            session, filter=msgspec.structs.replace(session.filter, method="vqf")
        )
        self.body = body = WalkBody(rng, gait or Gait(), rng.uniform(1.55, 1.90), duration_s)
        mount = mounting or Mounting()
        self._units = {}
        self.units = {}
        for uname, unit in self.session.units.items():
            kind = unit.segment.rsplit("_", 1)[0]
            times = model._Times(rng, ie, duration_s, self.start_ns)
            orientation, lever = draw_mounting(rng, kind, body.lengths[kind], mount)
            errors = model._Errors(rng, ie, times.rate, times.n, times.seconds)
            self._units[uname] = _Placed(unit.segment, times, orientation, lever, errors)
            accel_scale, gyro_scale, bias0 = model._drawn(errors)
            along = abs(lever[0]) if kind == "foot" else abs(lever[1])
            self.units[uname] = UnitTruth(
                segment=unit.segment,
                rate_hz=times.rate,
                misalignment_rad=0.0,
                gyro_bias_rad_s=bias0,
                accel_scale=accel_scale,
                gyro_scale=gyro_scale,
                mount_fraction=along / body.lengths[kind],
                skin_offset_m=float(math.sqrt(float(lever @ lever) - along**2)),
                mounting=tuple((float(r[0]), float(r[1]), float(r[2])) for r in orientation),
                lever_arm_m=(float(lever[0]), float(lever[1]), float(lever[2])),
            )
        self.net_offset_rad = {}
        self._camera = model._Camera(
            rng,
            ce,
            duration_s,
            options.camera_until_s,
            self.start_ns,
            self.camera_name,
            [f"{j}_{side}" for side in SIDES for j in ("knee", "ankle", "foot", "hip")],
            *_beside_the_walkway(rng, body, duration_s),
        )
        self.gross_errors = self._camera.gross
        self.segment_lengths_m = {
            f"{k}_{side}": length for side in SIDES for k, length in body.lengths.items()
        }

    def _readings(self, unit: str, a: int, b: int) -> list[ImuSample]:
        u = self._units[unit]
        t_ns, t = u.times.at(a, b)
        if not t.size:
            return []
        placed = u.orientation
        bias_jump = np.zeros_like(t)
        d = self.displace
        if d is not None and d.unit == unit:
            # the unit slips: it turns about the segment's left-right axis
            after = t >= d.start_s(self.duration_s)
            turned = _rot1(2, d.delta_deg * DEG) @ u.orientation
            placed = np.where(after[:, None, None], turned, u.orientation)
            bias_jump = np.where(after, d.bias_change_deg_s * DEG, 0.0)
        body = self.body
        assert isinstance(body, WalkBody)
        f_s, w_s, _, _ = unit_readings(body, body.state(t), u.segment, placed, u.lever)
        acc, gyr = u.errors.measure(a, f_s, w_s, bias_jump)
        return model._samples(unit, t_ns, acc, gyr, a)


def _beside_the_walkway(
    rng: np.random.Generator, body: WalkBody, duration_s: float
) -> tuple[
    Callable[[Arr], tuple[dict[str, Arr], dict[str, NDArray[np.bool_]]]],
    Callable[[np.random.Generator], ToCamera],
]:
    """The camera's pose (level, beside the walkway, looking across it, 2.5-3.5
    m from the nearer pass) and the skeleton it sees: the far leg's knee, ankle
    and foot untracked side-on, at the tracker's guess (the near leg's, moved
    across by the hips' distance: the legs taken for one another)."""
    z = body.path.position(np.linspace(0.0, duration_s, 400))[:, 1]
    side = float(rng.choice([-1.0, 1.0]))
    cam_z = (z.max() + rng.uniform(2.5, 3.5)) if side > 0 else (z.min() - rng.uniform(2.5, 3.5))
    cam_x = rng.uniform(3.0, 7.0)
    look = -side  # the camera's z axis, along world ±Z

    def to_camera(x: float, y: float, zz: float) -> tuple[float, float, float]:
        # Kinect axes: z away from the camera, y up, x = y × z
        return (float(look * (x - cam_x)), float(y), float(look * (zz - cam_z)))

    def world(t: Arr) -> tuple[dict[str, Arr], dict[str, NDArray[np.bool_]]]:
        st = body.state(t)
        pos = body.skeleton(st)
        sight = st.origin.p - np.array([cam_x, 0.0, cam_z])
        sight[:, 1] = 0.0
        sight /= np.linalg.norm(sight, axis=1)[:, None]
        c = np.einsum("ni,ni->n", sight, st.heading.r[:, :, 2])  # · the subject's right
        side_on = np.abs(c) >= math.cos(SIDE_ON_DEG * DEG)
        untracked: dict[str, NDArray[np.bool_]] = {}
        for far, near in (("right", "left"), ("left", "right")):
            lost = side_on & ((c > 0) if far == "right" else (c < 0))
            across = pos[f"hip_{far}"] - pos[f"hip_{near}"]
            for j in ("knee", "ankle", "foot"):
                guess = pos[f"{j}_{near}"] + across
                pos[f"{j}_{far}"] = np.where(lost[None, :], guess, pos[f"{j}_{far}"])
                untracked[f"{j}_{far}"] = lost
        return pos, untracked

    return world, lambda _rng: to_camera
