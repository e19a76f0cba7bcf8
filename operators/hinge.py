"""hinge: a knee's or an ankle's axis and centre found from its two units'
data, and the joint-angle measurement the paper's Kalman filter fuses
(issue 18 item 2). No keys, no bus: arrays in, arrays out.

A hinge turns its distal segment about one axis j fixed in both segments, so
j has constant coordinates j_p in the proximal unit's frame and j_d in the
distal unit's. Everything that moves the two segments together (the body
turning, a step's translation) cancels in the two measurements below, and no
sensor axis need be written down:

- **the axes** (``hinge_axes``): Olsson, Kok, Seel, Halvorsen, "Robust
  plug-and-play joint axis estimation using inertial sensors", Sensors 20(12)
  3534, 2020: least squares over j_p, j_d (spherical coordinates, damped
  Gauss-Newton) of the gyro residual of Seel, Raisch & Schauer 2012,
  |ω_p × j_p| − |ω_d × j_d| (the rates differ by a rate about j only), and
  the accelerometer residual a_p·j_p − a_d·j_d (both units see one world
  vector along the axis), weighted w_g/w_a = ``W0`` (Olsson's 50). The
  accelerometer residual is what fixes the pair's relative sign; with
  ``centres`` given, it uses the accelerations moved to the joint centre,
  for which it holds exactly. The common sign of (j_p, j_d) is left to the
  caller (a flexion's sign comes from the camera or the joint's range);
- **the centres** (``joint_centres``): Seel, Raisch, Schauer, "IMU-based
  joint angle measurement for gait analysis", Sensors 14(4) 6891, 2014
  (Section 3.2; the method of their 2012 EMBC paper): o_p, o_d, the joint
  centre from each unit in its frame, by least squares on
  |a_p + Γ_p(o_p)| − |a_d + Γ_d(o_d)|, Γ(o) = ω × (ω × o) + ω̇ × o (the
  acceleration of the centre seen from a unit: a_c = a + Γ(o)); any point
  of the axis fits alike, so the pair is moved along it to the point nearest
  both units;
- **the measurement** (``hinge_columns``), per sample: each unit's
  acceleration moved to the joint centre, a' = a + Γ(o), is one world vector
  seen from two frames that differ by the joint's rotation about j. In each
  unit's plane ⟂ j, φ' = atan2(a'·N, a'·A) with A the segment's along axis
  ⟂ j and N = A × j (the atan2 form of Eq. 3 on a'), and the joint angle is
  θ_a = c_p·φ'_p + c_d·φ'_d + c_0 (docs/contract.md §1.3): the translation
  cancels, gravity need not be the only acceleration. Its variance is Eq. 4's
  r(f) with the residual of Eq. 5 taken between the two units,
  r_i = (|a'_p⊥| − |a'_d⊥|)/|g| (0 for a perfect hinge), divided by
  (|a'⊥|/|g|)² (the angle of a short vector is poorly defined). The rate is
  c_d·ω_d·j_d + c_p·ω_p·j_p (= ω_d·j_d − ω_p·j_p for knee and ankle, up to
  the sign of flexion): a rotation both segments share cancels.

ω̇ in Γ: Γ takes both units' samples and ω̇ at one instant (Seel 2012). The
stream measures θ_a at the proximal's sample before the one it holds, its ω̇
the central difference of its neighbours, the distal interpolated there from
its latest samples, and carries it to the distal sample's time by the rate
(``_central``: causal, no wait); where it cannot, and for the variance and the
residual, ω̇ is causal (``angular_acceleration``: a backward difference over
the real intervals, low-passed with ``tau_s``) and the proximal's sample the
one at or before. A causal ω̇ lags a step's ω̈, and the sample held lags the
distal's: θ_a's error then followed the walking speed (docs/contract.md §1.7).
The fits take ``central=True`` (they see the whole window).
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
import numpy.typing as npt

from operators.method import PAST, past_append, past_row

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

#: a joint's angle stays within this (deg): a knee bends one way only
RANGE_DEG = {"knee": (-15.0, 150.0), "ankle": (-50.0, 40.0)}
#: the data tells j_d's sign from j_p's (a first fit's and a refit's alike) where
#: the best fit with j_d flipped leaves this many times the accelerometer residual
#: (``HingeFit.sign_ratio``), else the previous fit's or the session's axes decide.
#: A planar motion gives about 1 however the fitted axes tilt (j_d mirrored through
#: the plane fits as well), where the acceleration along a tilted axis could pass
#: a floor (1.0 m/s² before: squat seed 7's knee once had 0.9 and the wrong sign)
#: and walking at 70-85 steps/min stays under it (knees 0.64-0.94 m/s²). Chosen on
#: the first fits and refits of bench accuracy's 120 s sessions, seeds 1-10: squat
#: and sit-to-stand 0.95-1.20, walking 9.0-65 (docs/contract.md §1.7: held-out seeds)
SIGN_RATIO_MIN = 3.0
#: where the camera saw the joint move in a fit's window (this many angles, their
#: spread at least CAMERA_SPREAD_DEG RMS), both signs of the axes are the ones
#: whose θ_a follows the camera's angle best, if that is at most
#: CAMERA_SIGN_RATIO of the next best's RMS (up to a constant, e_θ's): the
#: data cannot tell the relative sign of a planar motion, and can seem to (squat
#: seed 7's knee: 0.9 m/s² along a fitted axis tilted toward gravity, margin 0.44)
CAMERA_MIN_ANGLES, CAMERA_SPREAD_DEG, CAMERA_SIGN_RATIO = 30, 5.0, 0.5
#: a foot's inclination standing (its distal direction, heel → toe, is horizontal)
STANDING_RAD = math.pi / 2
#: the centres' prior (m/s² per m): a slow motion, whose Γ(o) is small, does not
#: tell a far centre from a near one; a centre a metre off costs this much RMS
#: residual, nothing next to a walk's (several m/s² at 0.2 m)
CENTRE_PRIOR = 0.5
#: w_g / w_a, Olsson et al. 2020's default weighting of the two residuals
W0 = 50.0
#: samples a fit uses at most (the most moving ones, spread over the window)
MAX_FIT_SAMPLES = 3000
#: a fit's step that lowers the cost by less than this (relative) ends it
COST_RTOL = 1e-10
#: samples a first fit's search over its starts uses (evenly among those)
SEARCH_SAMPLES = 500
#: s of samples before a first fit that found nothing (the joint kept still) is tried again
FIRST_RETRY_S = 1.0
#: s of samples before a first, provisional fit where the camera sees the joint: kept
#: only if the camera says its angle moves the joint's way (``HingeJoint._provisional``),
#: tried again every FIRST_RETRY_S, and refitted afresh once ``learn_s`` of samples are
#: in; until then the joint's angle is the camera's
PROVISIONAL_S = 3.0
#: ... and its angle holds: its RMS against the camera's, up to a constant, at most
#: this many times the camera angles' own noise (about 1 for a right fit). Chosen on
#: squat and sit-to-stand seeds 1-10 (their first fits from 3 s, with the camera):
#: kept fits 0.89-1.10; squat seed 2's knee, 65° off the fit learned at 10 s and
#: 14° RMSE until then, 1.24
PROVISIONAL_HOLDS = 1.15
#: an adopted hinge (a stored calibration's) is refused where its gyro residual over
#: this session's first fit's samples is more than CHECK_RATIO times the fit's own and
#: CHECK_FLOOR (rad/s) more. On squat seeds 1-6 the right axes on another session's
#: motion (seed s's on s + 1: the planar simulator's axes are every seed's) were 1.01-
#: 2.85 times and at most 0.003 more; a unit turned 10° about its segment 23-84 times
#: and 0.044-0.147 more (docs/contract.md §1.7)
CHECK_RATIO, CHECK_FLOOR = 2.0, 0.02
#: a unit's sample at rest (rad/s, m/s²): the adopted zero is checked at the first
#: samples only where both units are so (the check assumes the rest pose)
STILL = (0.2, 0.5)
G_STANDARD = 9.80665


def _unit(v: F64) -> F64:
    n = float(np.linalg.norm(v))
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError("hinge: a zero or non-finite vector")
    return np.asarray(v / n)


def _sph(v: F64) -> tuple[float, float]:
    v = _unit(v)
    return math.asin(float(np.clip(v[2], -1.0, 1.0))), math.atan2(float(v[1]), float(v[0]))


def _vec(th: float, ph: float) -> F64:
    return np.array([math.cos(th) * math.cos(ph), math.cos(th) * math.sin(ph), math.sin(th)])


def angular_acceleration(t_ns: I64, gyr: F64, *, central: bool = False, tau_s: float = 0.0) -> F64:
    """ω̇ per sample (N×3, rad/s²): a central difference over the real
    intervals (``central``: for a fit over a window), else the causal
    backward difference, low-passed with time constant ``tau_s`` (0: none)."""
    t = (np.asarray(t_ns, dtype=np.int64) - int(t_ns[0])) * 1e-9 if len(t_ns) else np.zeros(0)
    w = np.asarray(gyr, dtype=float)
    out = np.zeros_like(w)
    if len(w) < 2:
        return out
    if central:
        out[1:-1] = (w[2:] - w[:-2]) / (t[2:] - t[:-2])[:, None]
        out[0] = (w[1] - w[0]) / (t[1] - t[0])
        out[-1] = (w[-1] - w[-2]) / (t[-1] - t[-2])
        return out
    dt = np.diff(t)
    out[1:] = np.diff(w, axis=0) / np.maximum(dt, 1e-6)[:, None]
    if tau_s > 0.0:
        acc = out[1].copy()
        for i in range(1, len(w)):
            k = dt[i - 1] / (tau_s + dt[i - 1])
            acc += k * (out[i] - acc)
            out[i] = acc
    return out


def gamma(gyr: F64, dgyr: F64, o: F64) -> F64:
    """Γ(o) = ω × (ω × o) + ω̇ × o per row: the centre's acceleration less the unit's."""
    return _cross(gyr, _cross(gyr, o)) + _cross(dgyr, o)


def _cross(a: F64, b: F64) -> F64:
    """a × b per row (either may be one vector): np.cross's arithmetic, without
    its axis handling (most of a fit's time went there)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _least_squares(
    normal: Callable[[F64], tuple[F64, F64, float]],
    x0: F64,
    iterations: int,
    *,
    mu: float,
    mu_min: float,
    tol: float,
    scaled: bool = False,
) -> tuple[F64, float]:
    """Damped Gauss-Newton (Levenberg-Marquardt) from ``x0`` on the normal
    equations ``normal`` gives (x → JᵀJ, Jᵀr, |r|² of the residuals r and
    their Jacobian J): the damping μ·I, or μ·diag(JᵀJ) with ``scaled``
    (parameters of unlike sizes); a step ``tol`` short ends it, or one that
    gains less than ``COST_RTOL``. Returns x and
    the cost |r|² there."""
    x = x0.copy()
    h, g, cost = normal(x)
    eye = np.eye(len(x))
    for _ in range(iterations):
        damp = mu * (np.diag(np.diag(h)) + 1e-9 * eye) if scaled else mu * eye
        step = np.linalg.solve(h + damp, -g)
        xn = x + step
        hn, gn, cn = normal(xn)
        if cn < cost:
            # converged: a short step, or one that gains nothing the rows can tell
            done = float(np.linalg.norm(step)) < tol or cost - cn < COST_RTOL * cost
            x, h, g, cost, mu = xn, hn, gn, cn, max(mu * 0.3, mu_min)
            if done:
                break
        else:
            mu *= 10.0
            if mu > 1e8:
                break
    return x, cost


@numba.njit(cache=True, nogil=True)
def _axes_normal(
    w1: F64, w2: F64, a1: F64, a2: F64, x: F64, wg: float, wa: float, h: F64, g: F64
) -> float:
    """``hinge_axes``' normal equations at x = (θ_p, φ_p, θ_d, φ_d): into h
    (JᵀJ, 4×4) and g (Jᵀr) of the residuals wg·(|ω_p × j_p| − |ω_d × j_d|)
    and wa·(a_p·j_p − a_d·j_d), a row of each per sample; returns |r|².
    d|ω × j|/dj = ((ω × j) × ω)/|ω × j|, j = (cos θ cos φ, cos θ sin φ, sin θ)."""
    j = np.empty((2, 3))
    dj = np.empty((2, 2, 3))
    for u in range(2):
        th, ph = x[2 * u], x[2 * u + 1]
        ct, st, cp, sp = math.cos(th), math.sin(th), math.cos(ph), math.sin(ph)
        j[u, 0], j[u, 1], j[u, 2] = ct * cp, ct * sp, st
        dj[u, 0, 0], dj[u, 0, 1], dj[u, 0, 2] = -st * cp, -st * sp, ct
        dj[u, 1, 0], dj[u, 1, 1], dj[u, 1, 2] = -ct * sp, ct * cp, 0.0
    h[:, :] = 0.0
    g[:] = 0.0
    cost = 0.0
    jr = np.empty(4)
    ja = np.empty(4)
    for i in range(w1.shape[0]):
        rg = 0.0
        ra = 0.0
        for u in range(2):
            w = w1[i] if u == 0 else w2[i]
            a = a1[i] if u == 0 else a2[i]
            sign = 1.0 if u == 0 else -1.0
            c0 = w[1] * j[u, 2] - w[2] * j[u, 1]
            c1 = w[2] * j[u, 0] - w[0] * j[u, 2]
            c2 = w[0] * j[u, 1] - w[1] * j[u, 0]
            nc = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
            rg += sign * nc
            ra += sign * (a[0] * j[u, 0] + a[1] * j[u, 1] + a[2] * j[u, 2])
            inv = 1.0 / max(nc, 1e-9)
            d0 = (c1 * w[2] - c2 * w[1]) * inv
            d1 = (c2 * w[0] - c0 * w[2]) * inv
            d2 = (c0 * w[1] - c1 * w[0]) * inv
            for k in range(2):
                jr[2 * u + k] = sign * wg * (d0 * dj[u, k, 0] + d1 * dj[u, k, 1] + d2 * dj[u, k, 2])
                ja[2 * u + k] = (
                    sign * wa * (a[0] * dj[u, k, 0] + a[1] * dj[u, k, 1] + a[2] * dj[u, k, 2])
                )
        rg *= wg
        ra *= wa
        cost += rg * rg + ra * ra
        for p in range(4):
            g[p] += jr[p] * rg + ja[p] * ra
            for q in range(p, 4):
                h[p, q] += jr[p] * jr[q] + ja[p] * ja[q]
    for p in range(4):
        for q in range(p):
            h[p, q] = h[q, p]
    return cost


@numba.njit(cache=True, nogil=True)
def _centres_normal(
    w1: F64, dw1: F64, a1: F64, w2: F64, dw2: F64, a2: F64, x: F64, prior: float, h: F64, g: F64
) -> tuple[float, float]:
    """``joint_centres``' normal equations at x = (o_p, o_d): into h (6×6) and
    g of the residuals |e_p| − |e_d|, e = a + Γ(o) = a + (ω·o)ω − |ω|²o + ω̇ × o
    (a row per sample; d|e|/do = (ê·ω)ω − |ω|²ê + ê × ω̇), and prior·o;
    returns (|r|², the samples' part of it)."""
    h[:, :] = 0.0
    g[:] = 0.0
    fit = 0.0
    jr = np.empty(6)
    for i in range(w1.shape[0]):
        r = 0.0
        for u in range(2):
            w = w1[i] if u == 0 else w2[i]
            dw = dw1[i] if u == 0 else dw2[i]
            a = a1[i] if u == 0 else a2[i]
            o0, o1, o2 = x[3 * u], x[3 * u + 1], x[3 * u + 2]
            sign = 1.0 if u == 0 else -1.0
            wo = w[0] * o0 + w[1] * o1 + w[2] * o2
            ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
            e0 = a[0] + wo * w[0] - ww * o0 + (dw[1] * o2 - dw[2] * o1)
            e1 = a[1] + wo * w[1] - ww * o1 + (dw[2] * o0 - dw[0] * o2)
            e2 = a[2] + wo * w[2] - ww * o2 + (dw[0] * o1 - dw[1] * o0)
            ne = max(math.sqrt(e0 * e0 + e1 * e1 + e2 * e2), 1e-9)
            r += sign * ne
            e0, e1, e2 = e0 / ne, e1 / ne, e2 / ne
            ew = e0 * w[0] + e1 * w[1] + e2 * w[2]
            jr[3 * u] = sign * (ew * w[0] - ww * e0 + (e1 * dw[2] - e2 * dw[1]))
            jr[3 * u + 1] = sign * (ew * w[1] - ww * e1 + (e2 * dw[0] - e0 * dw[2]))
            jr[3 * u + 2] = sign * (ew * w[2] - ww * e2 + (e0 * dw[1] - e1 * dw[0]))
        fit += r * r
        for p in range(6):
            g[p] += jr[p] * r
            for q in range(p, 6):
                h[p, q] += jr[p] * jr[q]
    cost = fit
    for p in range(6):
        for q in range(p):
            h[p, q] = h[q, p]
        h[p, p] += prior * prior
        g[p] += prior * prior * x[p]
        cost += prior * prior * x[p] * x[p]
    return cost, fit


@dataclass(frozen=True)
class HingeFit:
    """A hinge found from data (unit vectors / metres in each unit's frame)."""

    axis_p: F64
    axis_d: F64
    #: RMS of |ω_p × j_p| − |ω_d × j_d| (rad/s): 0 for a perfect hinge
    gyro_residual_rad_s: float
    #: RMS of a_p·j_p − a_d·j_d (m/s²), at the centres when they were given
    accel_residual_m_s2: float
    samples: int
    #: the accelerometer residual (RMS) of the best fit with j_d's sign flipped
    #: over this fit's: about 1 where the data cannot tell the relative sign (a
    #: planar motion: a·j = 0 either way, and j_d mirrored through the plane fits
    #: as well), about 2·along/residual where it can (``SIGN_RATIO_MIN``)
    sign_ratio: float = math.inf
    #: RMS of the accelerations along the axis (both units, m/s²): what tells
    #: the relative sign; a planar motion has none
    along_axis_m_s2: float = math.inf


def select_samples(gyr_p: F64, gyr_d: F64, limit: int = MAX_FIT_SAMPLES) -> npt.NDArray[np.intp]:
    """Row indices a fit uses: the rows where the joint moves (|ω_d − ω_p|
    above a fifth of its 90th percentile), thinned evenly to ``limit``
    (Olsson et al. 2020 select samples by angular-rate energy for the same
    reason: still samples carry no information on the axis)."""
    rel = np.linalg.norm(np.asarray(gyr_d) - np.asarray(gyr_p), axis=1)
    keep = np.flatnonzero(rel > 0.2 * float(np.percentile(rel, 90))) if len(rel) else rel
    if len(keep) > limit:
        keep = keep[np.linspace(0, len(keep) - 1, limit).astype(np.intp)]
    return np.asarray(keep, dtype=np.intp)


def hinge_axes(
    gyr_p: F64,
    gyr_d: F64,
    acc_p: F64,
    acc_d: F64,
    *,
    w0: float = W0,
    start: tuple[F64, F64] | None = None,
    iterations: int = 60,
) -> HingeFit:
    """j_p, j_d (module docstring: Olsson et al. 2020) from time-aligned rows
    of both units: rates (rad/s) and accelerations (m/s², raw or moved to
    the joint centre). ``start``: a previous fit to refine (else the
    principal axes of the relative rate, and the coordinate axes)."""
    w1, w2 = np.asarray(gyr_p, dtype=float), np.asarray(gyr_d, dtype=float)
    a1, a2 = np.asarray(acc_p, dtype=float), np.asarray(acc_d, dtype=float)
    if not (w1.shape == w2.shape == a1.shape == a2.shape) or w1.ndim != 2 or len(w1) < 20:
        raise ValueError(f"hinge_axes: need four N×3 arrays, N >= 20; got {w1.shape}")
    w1, w2, a1, a2 = (np.ascontiguousarray(v) for v in (w1, w2, a1, a2))
    wg, wa = math.sqrt(w0), 1.0 / math.sqrt(w0)
    n = len(w1)

    def normal(x: F64) -> tuple[F64, F64, float]:
        h, g = np.empty((4, 4)), np.empty(4)
        return h, g, _axes_normal(w1, w2, a1, a2, x, wg, wa, h, g)

    def solve(x0: F64) -> tuple[F64, float]:
        return _least_squares(normal, x0, iterations, mu=1e-3, mu_min=1e-9, tol=1e-9)

    if start is not None:
        starts = [np.array([*_sph(start[0]), *_sph(start[1])])]
    else:
        rel = w2 - w1
        _, vecs = np.linalg.eigh(rel.T @ rel)
        cands = [vecs[:, -1], *np.eye(3)]
        starts = [np.array([*_sph(c1), *_sph(c2)]) for c1 in cands for c2 in cands]
    # the starts are searched on every few rows (a 1/k subsample has the same
    # minima; SEARCH_SAMPLES of them cost a sixth), the best one refined on all
    k = max(1, n // SEARCH_SAMPLES) if len(starts) > 1 else 1
    c1, c2, c3, c4 = (np.ascontiguousarray(v[::k]) for v in (w1, w2, a1, a2))
    best, best_cost = starts[0], math.inf
    for x0 in starts:
        # the relative sign: from each start, also with j_d flipped (Olsson's two runs)
        for flip in (False, True):
            s = x0.copy()
            if flip:
                s[2:] = _sph(-_vec(s[2], s[3]))

            def coarse(x: F64) -> tuple[F64, F64, float]:
                h, g = np.empty((4, 4)), np.empty(4)
                return h, g, _axes_normal(c1, c2, c3, c4, x, wg, wa, h, g)

            x, cost = _least_squares(coarse, s, iterations, mu=1e-3, mu_min=1e-9, tol=1e-9)
            if cost < best_cost:
                best, best_cost = x, cost
    if k > 1:
        best, best_cost = solve(best)
    j1, j2 = _vec(best[0], best[1]), _vec(best[2], best[3])
    flipped = best.copy()
    flipped[2:] = _sph(-j2)
    alt, _ = solve(flipped)
    gyro_res = np.linalg.norm(np.cross(w1, j1), axis=1) - np.linalg.norm(np.cross(w2, j2), axis=1)
    acc_res = a1 @ j1 - a2 @ j2
    alt_res = a1 @ _vec(alt[0], alt[1]) - a2 @ _vec(alt[2], alt[3])
    acc_rms = float(np.sqrt(np.mean(acc_res**2)))
    return HingeFit(
        axis_p=j1,
        axis_d=j2,
        gyro_residual_rad_s=float(np.sqrt(np.mean(gyro_res**2))),
        accel_residual_m_s2=acc_rms,
        samples=n,
        sign_ratio=float(np.sqrt(np.mean(alt_res**2))) / max(acc_rms, 1e-12),
        along_axis_m_s2=float(np.sqrt(0.5 * np.mean((a1 @ j1) ** 2 + (a2 @ j2) ** 2))),
    )


@dataclass(frozen=True)
class CentreFit:
    """The joint centre seen from each unit (m, unit frames)."""

    centre_p: F64
    centre_d: F64
    #: RMS of |a_p + Γ_p(o_p)| − |a_d + Γ_d(o_d)| (m/s²)
    residual_m_s2: float
    samples: int


def joint_centres(
    gyr_p: F64,
    dgyr_p: F64,
    acc_p: F64,
    gyr_d: F64,
    dgyr_d: F64,
    acc_d: F64,
    *,
    axes: tuple[F64, F64] | None = None,
    start: tuple[F64, F64] | None = None,
    iterations: int = 40,
) -> CentreFit:
    """o_p, o_d (module docstring: Seel et al.) from time-aligned rows of rates,
    angular accelerations and accelerations of both units. With the hinge's
    ``axes``, the pair is moved along the axis to the point nearest both
    units (the fit cannot tell the points of the axis apart)."""
    w1, dw1, a1 = (np.asarray(x, dtype=float) for x in (gyr_p, dgyr_p, acc_p))
    w2, dw2, a2 = (np.asarray(x, dtype=float) for x in (gyr_d, dgyr_d, acc_d))
    if len(w1) < 20:
        raise ValueError(f"joint_centres: {len(w1)} rows, need at least 20")

    w1, dw1, a1, w2, dw2, a2 = (np.ascontiguousarray(v) for v in (w1, dw1, a1, w2, dw2, a2))
    # the prior: a centre costs CENTRE_PRIOR m/s² (RMS over the rows) per metre
    prior = CENTRE_PRIOR * math.sqrt(len(w1))
    fit = [0.0]

    def normal(x: F64) -> tuple[F64, F64, float]:
        h, g = np.empty((6, 6)), np.empty(6)
        cost, fit[0] = _centres_normal(w1, dw1, a1, w2, dw2, a2, x, prior, h, g)
        return h, g, cost

    x0 = np.zeros(6) if start is None else np.concatenate([start[0], start[1]])
    x, _ = _least_squares(normal, x0, iterations, mu=1e-6, mu_min=1e-12, tol=1e-7, scaled=True)
    normal(x)  # the samples' residual at x
    o1, o2 = x[:3], x[3:]
    if axes is not None:
        j1, j2 = _unit(axes[0]), _unit(axes[1])
        s = -0.5 * (float(o1 @ j1) + float(o2 @ j2))
        o1, o2 = o1 + s * j1, o2 + s * j2
    return CentreFit(
        centre_p=o1,
        centre_d=o2,
        residual_m_s2=math.sqrt(fit[0] / len(w1)),
        samples=len(w1),
    )


@dataclass(frozen=True)
class Hinge:
    """A hinge found from data: its axis and its centre in each unit's frame."""

    axes: HingeFit
    centres: CentreFit


def fit_hinge(
    t_ns: I64,
    gyr_p: F64,
    acc_p: F64,
    gyr_d: F64,
    acc_d: F64,
    *,
    start: Hinge | None = None,
    rounds: int = 2,
) -> Hinge:
    """Axes and centres from time-aligned rows of both units (the proximal's
    sample held at each distal sample's time): axes from the raw
    accelerations, then ``rounds`` of centres and axes again on the
    accelerations moved to the centres. ``start``: a previous fit to refine."""
    dw_p = angular_acceleration(t_ns, gyr_p, central=True)
    dw_d = angular_acceleration(t_ns, gyr_d, central=True)
    idx = select_samples(gyr_p, gyr_d)
    if len(idx) < 20:
        raise ValueError(
            f"fit_hinge: {len(idx)} samples with the joint moving, need at least 20 "
            "(the joint must flex while the units record)"
        )
    w1, dw1, a1 = gyr_p[idx], dw_p[idx], acc_p[idx]
    w2, dw2, a2 = gyr_d[idx], dw_d[idx], acc_d[idx]
    c_start = None
    if start is None:
        ax = hinge_axes(w1, w2, a1, a2)
    else:
        c_start = (start.centres.centre_p, start.centres.centre_d)
        m1, m2 = a1 + gamma(w1, dw1, c_start[0]), a2 + gamma(w2, dw2, c_start[1])
        ax = hinge_axes(w1, w2, m1, m2, start=(start.axes.axis_p, start.axes.axis_d))
    cen = joint_centres(w1, dw1, a1, w2, dw2, a2, axes=(ax.axis_p, ax.axis_d), start=c_start)
    for _ in range(rounds):
        m1 = a1 + gamma(w1, dw1, cen.centre_p)
        m2 = a2 + gamma(w2, dw2, cen.centre_d)
        ax = hinge_axes(w1, w2, m1, m2, start=(ax.axis_p, ax.axis_d))
        cen = joint_centres(
            w1, dw1, a1, w2, dw2, a2, axes=(ax.axis_p, ax.axis_d),
            start=(cen.centre_p, cen.centre_d),
        )  # fmt: skip
    return Hinge(axes=ax, centres=cen)


def along_perpendicular(up: F64, axis: F64) -> F64:
    """A segment's along axis ⟂ its hinge axis: the rest pose's up direction
    (f/|f| at rest, or a mean) with its component along the axis removed."""
    j = _unit(axis)
    return _unit(up - float(up @ j) * j)


@numba.njit(cache=True, nogil=True)
def _in_plane(a: F64, w: F64, dw: F64, fr: F64, o: F64) -> tuple[float, float, float]:
    """A unit's acceleration moved to the centre, a' = a + ω × (ω × o) + ω̇ × o,
    in its plane ⟂ j and along j: (a'·A, a'·N, a'·j) with ``fr`` = [A; N; j]."""
    wo0 = w[1] * o[2] - w[2] * o[1]
    wo1 = w[2] * o[0] - w[0] * o[2]
    wo2 = w[0] * o[1] - w[1] * o[0]
    m0 = a[0] + (w[1] * wo2 - w[2] * wo1) + (dw[1] * o[2] - dw[2] * o[1])
    m1 = a[1] + (w[2] * wo0 - w[0] * wo2) + (dw[2] * o[0] - dw[0] * o[2])
    m2 = a[2] + (w[0] * wo1 - w[1] * wo0) + (dw[0] * o[1] - dw[1] * o[0])
    fa = fr[0, 0] * m0 + fr[0, 1] * m1 + fr[0, 2] * m2
    fn = fr[1, 0] * m0 + fr[1, 1] * m1 + fr[1, 2] * m2
    fj = fr[2, 0] * m0 + fr[2, 1] * m1 + fr[2, 2] * m2
    return fa, fn, fj


@numba.njit(cache=True, nogil=True)
def _hinge_row(
    a_p: F64, w_p: F64, dw_p: F64, a_d: F64, w_d: F64, dw_d: F64, frames: F64, centres: F64,
    coef: F64, g: float, r: float, eb: float, beta: float, out: F64,
) -> float:  # fmt: skip
    """One row of ``hinge_columns``: θ_a, its variance, the rate into ``out``
    (``frames``: 2×3×3, ``centres``: 2×3, ``coef``: c_p, c_d, c_0). Returns
    the hinge's accelerometer residual a'_p·j_p − a'_d·j_d (Olsson 2020: 0 for
    a hinge whose units sit where they were fitted)."""
    pa, pn, pj = _in_plane(a_p, w_p, dw_p, frames[0], centres[0])
    da, dn, dj = _in_plane(a_d, w_d, dw_d, frames[1], centres[1])
    c_p, c_d = coef[0], coef[1]
    out[0] = c_p * math.atan2(pn, pa) + c_d * math.atan2(dn, da) + coef[2]
    mp, md = math.sqrt(pa * pa + pn * pn), math.sqrt(da * da + dn * dn)
    x = beta * abs((mp - md) / g)
    var = r + eb * (math.exp(min(x, 60.0)) - 1.0)
    short = 0.5 * (mp + md) / g
    out[1] = var / max(short * short, 1e-2)
    jp, jd = frames[0, 2], frames[1, 2]
    out[2] = c_p * (w_p[0] * jp[0] + w_p[1] * jp[1] + w_p[2] * jp[2]) + c_d * (
        w_d[0] * jd[0] + w_d[1] * jd[1] + w_d[2] * jd[2]
    )
    return pj - dj


@numba.njit(cache=True, nogil=True)
def _central(
    p_t: I64, p_rows: F64, kp: int, d_t: I64, d_rows: F64, lo: int, i: int, frames: F64,
    centres: F64, coef: F64, par: F64, rate: float, tmp: F64,
) -> float:  # fmt: skip
    """θ_a of the distal sample ``i`` (of its rows ``lo:i + 1``: t; acc, gyr)
    with both units' samples and ω̇ at one instant, as Seel 2012's Γ takes them:
    at the proximal's sample before its row ``kp`` (the one at or before the
    distal's time), its ω̇ the central difference of its neighbours, the
    distal interpolated there between its two samples about it (ω̇ their
    difference); carried to sample ``i``'s time by the rate (trapezoid of that
    instant's and ``rate``, the sample's own). NaN where the proximal has no
    two rows before ``kp`` or the distal's rows do not reach back to it."""
    t_d = d_t[i]
    if kp < 2 or p_t[kp] > t_d:
        return math.nan
    t_e = p_t[kp - 1]
    j = i
    while j > lo and d_t[j - 1] > t_e:
        j -= 1
    if j == lo or d_t[j] <= t_e:
        return math.nan
    t0, t1 = d_t[j - 1], d_t[j]
    f = (t_e - t0) / (t1 - t0)
    a0, a1 = d_rows[j - 1], d_rows[j]
    dw_p = (p_rows[kp, 3:6] - p_rows[kp - 2, 3:6]) / ((p_t[kp] - p_t[kp - 2]) * 1e-9)
    dw_d = (a1[3:6] - a0[3:6]) / ((t1 - t0) * 1e-9)
    at = a0 + f * (a1 - a0)
    e = p_rows[kp - 1]
    _hinge_row(e[:3], e[3:6], dw_p, at[:3], at[3:6], dw_d, frames, centres, coef, par[P_G],
               par[P_R], par[P_EB], par[P_BETA], tmp)  # fmt: skip
    return float(tmp[0] + 0.5 * (tmp[2] + rate) * ((t_d - t_e) * 1e-9))


@numba.njit(cache=True, nogil=True)
def central_columns(
    p_t: I64, p_rows: F64, kp: I64, d_t: I64, d_rows: F64, idx: I64, frames: F64,
    centres: F64, coef: F64, par: F64, theta: F64, rate: F64,
) -> None:  # fmt: skip
    """``_central`` over a window (the proximal's rows ``p_*``, the distal's
    ``d_*``: t; acc, gyr) at the distal rows ``idx`` (``kp``: each one's
    proximal row at or before it), into ``theta`` where it measures (the
    rows' ``rate``: the held measurement's), as the stream does with its ring."""
    tmp = np.empty(3)
    for m in range(idx.shape[0]):
        i = idx[m]
        th = _central(p_t, p_rows, kp[m], d_t, d_rows, max(i - RING + 1, 0), i, frames, centres,
                      coef, par, rate[m], tmp)  # fmt: skip
        if not math.isnan(th):
            theta[m] = th


@numba.njit(cache=True, nogil=True)
def hinge_columns(
    acc_p: F64,
    gyr_p: F64,
    dgyr_p: F64,
    acc_d: F64,
    gyr_d: F64,
    dgyr_d: F64,
    frame_p: F64,
    frame_d: F64,
    centre_p: F64,
    centre_d: F64,
    c_p: float,
    c_d: float,
    c_0: float,
    g: float,
    r: float,
    lam: float,
    beta: float,
    theta_out: F64,
    r_out: F64,
    w_out: F64,
) -> None:
    """Per row (the distal unit's samples, the proximal's held): the hinge's
    θ_a, its variance and its rate (module docstring). ``frame_*`` is a unit's
    3×3 [A; N; j] (rows: its along axis ⟂ j, N = A × j, the hinge axis)."""
    eb = lam / math.exp(beta)
    frames = np.empty((2, 3, 3))
    frames[0], frames[1] = frame_p, frame_d
    centres = np.empty((2, 3))
    centres[0], centres[1] = centre_p, centre_d
    coef = np.array([c_p, c_d, c_0])
    out = np.empty(3)
    for i in range(acc_d.shape[0]):
        _hinge_row(acc_p[i], gyr_p[i], dgyr_p[i], acc_d[i], gyr_d[i], dgyr_d[i], frames,
                   centres, coef, g, r, eb, beta, out)  # fmt: skip
        theta_out[i], r_out[i], w_out[i] = out[0], out[1], out[2]


def unit_frame(along: F64, axis: F64) -> F64:
    """[A; N; j] for ``hinge_columns``: A ⟂ j, N = A × j (docs/contract.md's
    normal = along × rotation)."""
    j = _unit(axis)
    a = along_perpendicular(along, j)
    return np.stack([a, np.cross(a, j), j])


@dataclass(frozen=True)
class HingeParams:
    """How the estimation learns and measures a hinge. ``learn_s``: seconds of
    the distal unit's samples before the first fit; ``refit_s``: refined
    after every so many more; ``window_s``: the fit's window (the latest);
    ``tau_s``: the causal ω̇'s low-pass; ``g``, ``r``, ``lam``, ``beta``:
    |g| and Eq. 4's r, λ, β for the variance."""

    learn_s: float = 10.0
    refit_s: float = 30.0
    window_s: float = 60.0
    tau_s: float = 0.005
    g: float = G_STANDARD
    r: float = 4e-3
    lam: float = 1e6
    beta: float = 20.0


# a hinge's streaming state (HingeJoint.sf, floats): each unit's last ω and its
# causal ω̇ (S_W, S_DW; + 6 for the distal unit), the proximal's latest sample
# held (acc, gyr, ω̇), the measurement's frames ([A; N; j] of each unit) and
# centres, c_p, c_d, c_0, then |g|, r, λ/e^β, β and the ω̇'s low-pass τ
S_W, S_DW, S_HELD, S_FRAMES, S_CENTRES, S_COEF, S_PAR = 0, 3, 12, 21, 39, 45, 48
P_G, P_R, P_EB, P_BETA, P_TAU = 0, 1, 2, 3, 4
S_LAST = S_PAR + 5  # θ_a and its variance of the latest distal sample measured
#: the accelerometer residual (``_hinge_row``) low-passed over ``ALONG_TAU_S``, and
#: the time (s) of its latest sample (negative: none): the supervisor's input
S_ALONG = S_LAST + 2
#: the distal's latest samples (acc, gyr; oldest first, their times ``I_RING_T``),
#: RING of them: θ_a is measured between two of them (``_central``)
S_RING = S_ALONG + 2
RING = 8
NSF = S_RING + 6 * RING
#: its low-pass (s): the publish period, at which the supervisor reads it
ALONG_TAU_S = 0.5
# ints (HingeJoint.si): each unit's last time (−1: none; + 1 for the distal),
# its window's first row and its rows end (+ 1 likewise), the windows' span (ns),
# the windows fed (1: the hinge is learned), the proximal's sample held (1),
# the frames set (1: a hinge known), a distal sample measured (1)
I_T, I_LO, I_END, I_SPAN, I_FEED, I_HELD, I_FRAMED, I_LAST = 0, 2, 4, 6, 7, 8, 9, 10
#: the proximal's past samples kept (``HingeJoint.past``: method.PAST of them, each
#: acc, gyr and ω̇), so that each distal sample meets the proximal's at or before
#: its time (docs/contract.md §1.3)
I_PAST_N = 11
#: the distal's samples in its ring (up to RING) and their times (oldest first)
I_RING_N, I_RING_T = 12, 13
NSI = I_RING_T + RING
#: what the stepping functions answer: a window has no room (grow it, again)
NO_ROOM = -1


@numba.njit(cache=True, nogil=True)
def _feed(
    sf: F64, si: I64, side: int, t: int, f: F64, w: F64, win_t: I64, win: F64
) -> None:  # fmt: skip
    """One sample of a unit (``side`` 0: proximal, 1: distal): its ω̇, the
    backward difference over the real interval low-passed with τ (as
    ``angular_acceleration``), and the window fed (its rows older than the
    span dropped by moving its start)."""
    o = 6 * side
    if si[I_T + side] >= 0:
        dt = max((t - si[I_T + side]) * 1e-9, 1e-6)
        tau = sf[S_PAR + P_TAU]
        k = dt / (tau + dt) if tau > 0 else 1.0
        for c in range(3):
            lp = sf[o + S_DW + c]
            sf[o + S_DW + c] = lp + k * ((w[c] - sf[o + S_W + c]) / dt - lp)
    si[I_T + side] = t
    sf[o + S_W : o + S_W + 3] = w
    if si[I_FEED]:
        n = si[I_END + side]
        win_t[n] = t
        win[n, :3], win[n, 3:] = f, w
        si[I_END + side] = n + 1
        lo, oldest = si[I_LO + side], t - si[I_SPAN]
        while win_t[lo] <= oldest:
            lo += 1
        si[I_LO + side] = lo


@numba.njit(cache=True, nogil=True)
def _room(si: I64, side: int, k: int, win_t: I64, win: F64) -> bool:
    """Room in a window for ``k`` more rows, its live rows moved to the start
    where needed; False: not even so (the caller grows it)."""
    if not si[I_FEED] or si[I_END + side] + k <= win_t.shape[0]:
        return True
    lo, end = si[I_LO + side], si[I_END + side]
    if end - lo + k > win_t.shape[0]:
        return False
    win_t[: end - lo] = win_t[lo:end].copy()
    win[: end - lo] = win[lo:end].copy()
    si[I_LO + side], si[I_END + side] = 0, end - lo
    return True


@numba.njit(cache=True, nogil=True)
def hinge_proximal(
    sf: F64, si: I64, ts: I64, acc: F64, gyr: F64, win_t: I64, win: F64, past_t: I64,
    past: F64,
) -> int:  # fmt: skip
    """The proximal unit's samples: ω̇ kept, the window fed, each kept in the
    past rows (acc, gyr, ω̇) and the latest held (0; NO_ROOM: nothing done)."""
    if not _room(si, 0, ts.shape[0], win_t, win):
        return NO_ROOM
    rows = np.empty((ts.shape[0], 9))
    for i in range(ts.shape[0]):
        _feed(sf, si, 0, ts[i], acc[i], gyr[i], win_t, win)
        rows[i, :3], rows[i, 3:6], rows[i, 6:] = acc[i], gyr[i], sf[S_DW : S_DW + 3]
    past_append(past, past_t, si[I_PAST_N : I_PAST_N + 1], ts, rows, ts.shape[0])
    n = ts.shape[0] - 1
    sf[S_HELD : S_HELD + 3], sf[S_HELD + 3 : S_HELD + 6] = acc[n], gyr[n]
    sf[S_HELD + 6 : S_HELD + 9] = sf[S_DW : S_DW + 3]
    si[I_HELD] = 1
    return 0


@numba.njit(cache=True, nogil=True)
def hinge_distal(
    sf: F64, si: I64, ts: I64, acc: F64, gyr: F64, win_t: I64, win: F64, past_t: I64,
    past: F64, out: F64,
) -> int:  # fmt: skip
    """The distal unit's samples: ω̇ kept, the window fed and, once the hinge
    is known and the proximal has a sample, each one's θ_a, variance and rate
    into ``out``'s rows (with the proximal's sample at or before its time, of
    the past rows: ``_hinge_row``; θ_a where both units' samples and ω̇ are at
    one instant, of the distal's ring: ``_central``, where it reaches). Returns
    1 (measured), 0 (not yet) or NO_ROOM (nothing done)."""
    n = ts.shape[0]
    if not _room(si, 1, n, win_t, win):
        return NO_ROOM
    measure = si[I_FRAMED] and si[I_HELD]
    frames = sf[S_FRAMES : S_FRAMES + 18].reshape(2, 3, 3)
    centres = sf[S_CENTRES : S_CENTRES + 6].reshape(2, 3)
    coef, p = sf[S_COEF : S_COEF + 3], S_PAR
    kp, n_past = -1, si[I_PAST_N]  # the proximal's row (``past_row``'s cursor)
    ring_t, ring = si[I_RING_T : I_RING_T + RING], sf[S_RING : S_RING + 6 * RING].reshape(RING, 6)
    tmp = np.empty(3)
    for i in range(ts.shape[0]):
        _feed(sf, si, 1, ts[i], acc[i], gyr[i], win_t, win)
        for q in range(RING - 1):  # the ring shifted by one, this sample the newest
            ring_t[q], ring[q] = ring_t[q + 1], ring[q + 1]
        ring_t[RING - 1], ring[RING - 1, :3], ring[RING - 1, 3:] = ts[i], acc[i], gyr[i]
        si[I_RING_N] = min(si[I_RING_N] + 1, RING)
        if measure:
            kp = past_row(past_t, n_past, ts[i], kp)
            h = past[kp]
            res = _hinge_row(h[:3], h[3:6], h[6:], acc[i], gyr[i],
                             sf[6 + S_DW : 6 + S_DW + 3], frames, centres, coef, sf[p + P_G],
                             sf[p + P_R], sf[p + P_EB], sf[p + P_BETA], out[i])  # fmt: skip
            th = _central(past_t, past, kp, ring_t, ring, RING - si[I_RING_N], RING - 1, frames,
                          centres, coef, sf[p : p + 4], out[i, 2], tmp)  # fmt: skip
            if not math.isnan(th):
                out[i, 0] = th
            t, t_last = ts[i] * 1e-9, sf[S_ALONG + 1]
            k = 1.0 if t_last < 0.0 else min(1.0, max(0.0, t - t_last) / ALONG_TAU_S)
            sf[S_ALONG] += k * (res - sf[S_ALONG])
            sf[S_ALONG + 1] = t
    if not measure:
        return 0
    sf[S_LAST], sf[S_LAST + 1] = out[n - 1, 0], out[n - 1, 1]
    si[I_LAST] = 1
    return 1


class _Window:
    """A unit's latest samples (t, acc, gyr), the span of ``HingeJoint.si``
    long, for a fit: rows appended in place by ``_feed``, the oldest dropped by
    moving the start (the live rows moved back to it by ``_room``; the arrays
    grown by doubling here)."""

    __slots__ = ("rows", "si", "side", "t_ns")

    def __init__(self, si: I64, side: int) -> None:
        self.si, self.side = si, side
        self.t_ns = np.zeros(256, dtype=np.int64)
        self.rows = np.zeros((256, 6))  # acc, gyr

    def grow(self, k: int) -> None:
        """Room for ``k`` more rows: the live rows moved to the start of
        arrays twice their size."""
        si, side = self.si, self.side
        lo, end = int(si[I_LO + side]), int(si[I_END + side])
        live = end - lo
        size = max(len(self.t_ns), 2 * (live + k))
        t, rows = np.zeros(size, dtype=np.int64), np.zeros((size, 6))
        t[:live], rows[:live] = self.t_ns[lo:end], self.rows[lo:end]
        self.t_ns, self.rows = t, rows
        si[I_LO + side], si[I_END + side] = 0, live

    def _span(self) -> slice:
        side = self.side
        return slice(int(self.si[I_LO + side]), int(self.si[I_END + side]))

    @property
    def t(self) -> I64:
        return self.t_ns[self._span()]

    @property
    def acc(self) -> F64:
        return self.rows[self._span(), :3]

    @property
    def gyr(self) -> F64:
        return self.rows[self._span(), 3:]

    def load(self, t: Any, acc: Any, gyr: Any) -> None:
        """Its rows from a snapshot."""
        k = len(t)
        self.si[I_LO + self.side] = self.si[I_END + self.side] = 0
        if k > len(self.t_ns):
            self.grow(k)
        if k:
            self.t_ns[:k], self.rows[:k, :3], self.rows[:k, 3:] = t, acc, gyr
        self.si[I_END + self.side] = k


def _rows3(x: Any) -> F64:
    return np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)


class HingeJoint:
    """One knee or ankle in the estimation (the module docstring's measurement):
    each distal sample's θ_a, variance and rate, with the proximal unit's
    sample at or before its time (its past ones kept). The hinge is the
    session's when given, else found from the session's first ``learn_s``
    seconds and refined every ``refit_s`` (at the
    start of a distal batch). Each unit's along axis ⟂ j is its first
    sample's gravity direction (the rest pose; the filter's e_θ, set at the
    initialisation, takes the zero). The streaming state is two arrays (``sf``,
    ``si``: S_*, I_*) stepped by compiled functions, a call per message."""

    def __init__(
        self,
        kind: str,
        c_p: float,
        c_d: float,
        c_0: float,
        params: HingeParams,
        fit: Hinge | None,
        *,
        link: HingeJoint | None = None,
        hint: tuple[F64, F64] | None = None,
    ) -> None:
        self.kind = kind
        #: the two units' rotation axes as the session gives them: the relative
        #: sign of j_p, j_d where the data cannot tell it (``SIGN_RATIO_MIN``)
        self.hint = hint
        self.rest_rad = 0.0  # the joint's angle at rest (the first samples)
        self.c_p, self.c_d, self.c_0 = c_p, c_d, c_0
        self.params = params
        self.fit = fit
        self.given = fit is not None
        #: an ankle's knee (the shank is its proximal unit and the knee's distal)
        self.link = link
        self.up_p: F64 | None = None
        self.up_d: F64 | None = None
        self.frames: tuple[F64, F64] | None = None
        self.sf, self.si = np.zeros(NSF), np.zeros(NSI, dtype=np.int64)
        self.sf[S_ALONG + 1] = -1.0
        self.sf[S_COEF : S_COEF + 3] = c_p, c_d, c_0
        p = params
        self.sf[S_PAR : S_PAR + 5] = p.g, p.r, p.lam / math.exp(p.beta), p.beta, p.tau_s
        self.si[I_T], self.si[I_T + 1] = -1, -1
        self.si[I_SPAN], self.si[I_FEED] = int(p.window_s * 1e9), int(not self.given)
        self._win_p, self._win_d = _Window(self.si, 0), _Window(self.si, 1)
        #: the proximal's past samples (``hinge_proximal``: t; acc, gyr, ω̇)
        self._past_t, self._past = np.zeros(PAST, dtype=np.int64), np.zeros((PAST, 9))
        one = np.zeros((1, 6))  # a message's sample: acc, gyr
        self._one = one, one[:, :3], one[:, 3:]
        self._rows = np.zeros((1, 3))  # the distal samples' θ_a, variance, rate
        self.next_fit_ns = -1  # the distal time at which the next fit is due (-1: not started)
        self.fits = 0
        self.tries = 0  # fits tried (a first one finds nothing while the joint is still)
        #: the distal time from which the fit is the learned one (learn_s after its
        #: first sample; -1: not started), and whether the fit is a provisional one
        self.learned_ns = -1
        self.provisional = False
        #: the last provisional fit's RMS against the camera over the camera's noise
        self.holds = math.nan
        #: no refit while set (the estimation's: the camera calibrated e_θ against
        #: this fit and is gone, so a refit's new zero could not be learned again)
        self.hold = False
        _warm_up()
        #: the camera's trusted angles of the joint (t, θ_k) in the latest window
        self.seen: collections.deque[tuple[int, float]] = collections.deque()
        #: each unit's first sample (f, its gravity at rest): this session's zero,
        #: and whether the unit was still there (``_still``)
        self.first_p: F64 | None = None
        self.first_d: F64 | None = None
        self.still_p = self.still_d = False
        #: a stored calibration's hinge adopted (``adopt``); its zero kept (the
        #: stored along directions: e_θ means what it meant there); the θ_a the
        #: stored calibration expects at rest, checked at the first samples (None:
        #: done), within ``zero_tol``; its axes checked against this session's
        #: motion at the first fit (``_check``) while ``check_due``
        self.adopted = self.zero_kept = self.check_due = False
        self.expect: float | None = None
        self.zero_tol = math.inf
        #: why the stored hinge was refused (empty: it was not, or none adopted), and
        #: the check's gyro residuals (rad/s RMS: the stored axes', the fit's)
        self.refused = ""
        self.check: tuple[float, float] | None = None

    def camera(self, t_ns: int, theta: float) -> None:
        """A trusted camera angle of the joint: the signs of the next fit's axes."""
        if self.given:
            return
        seen = self.seen
        seen.append((t_ns, theta))
        while seen[0][0] < t_ns - self.si[I_SPAN]:
            seen.popleft()

    @property
    def along(self) -> float:
        """The accelerometer residual a'_p·j_p − a'_d·j_d, low-passed (m/s²; NaN
        before a sample is measured): a unit turned on its segment out of the
        plane ⟂ j steps it, where θ_a may see little (a still foot's j_d)."""
        sf = self.sf
        return float(sf[S_ALONG]) if sf[S_ALONG + 1] >= 0.0 else math.nan

    @property
    def last(self) -> tuple[float, float] | None:
        """(θ_a, r) of the latest distal sample measured (None before)."""
        if not self.si[I_LAST]:
            return None
        return float(self.sf[S_LAST]), float(self.sf[S_LAST + 1])

    @property
    def ready(self) -> bool:
        return self.fit is not None and self.frames is not None and bool(self.si[I_HELD])

    def learning(self) -> str | None:
        """Why the joint has no angle of its own yet (None: it has one): its
        hinge, not in SESSION.toml, is being found from the motion."""
        if self.ready:
            return None
        if self.given:
            return "its hinge waits for a sample of both units"
        why = "its hinge (not in SESSION.toml) is being found from the session's motion"
        if self.up_d is None or not self.si[I_HELD]:
            return f"{why}: no sample of both units yet"
        left = (self.learned_ns - int(self.si[I_T + 1])) * 1e-9
        when = (
            f"{left:.1f} s of samples to go"
            if left > 0
            else f"too little motion so far (tried again every {FIRST_RETRY_S:g} s)"
        )
        return (
            f"{why}: {when} (jointflow axes writes it into SESSION.toml); the camera's "
            "angle meanwhile where it sees the joint, none without it"
        )

    def backlog(self, until_ns: int) -> tuple[I64, F64] | None:
        """The distal samples in the window before ``until_ns`` (those with a
        proximal sample before them) and their θ_a, variance and rate (rows), as
        the stream would have measured them with the hinge as now (``hinge_distal``:
        the proximal's latest sample held, ω̇ causal, θ_a from ``_central``): what
        the filter runs over when the hinge is found, from the rest pose on. None:
        no hinge yet, or no such sample."""
        if self.frames is None or self.fit is None:
            return None
        p, d = self._win_p, self._win_d
        t_d = d.t
        keep = (t_d < until_ns) & (t_d >= (p.t[0] if len(p.t) else until_ns))
        if not keep.any():
            return None
        tau = self.params.tau_s
        k = np.searchsorted(p.t, t_d[keep], side="right") - 1  # the proximal held
        dw_p = angular_acceleration(p.t, p.gyr, tau_s=tau)[k]
        dw_d = angular_acceleration(t_d, d.gyr, tau_s=tau)[keep]
        n = int(keep.sum())
        rows = np.empty((n, 3))
        th, r, w = np.empty(n), np.empty(n), np.empty(n)
        c, pr = self.fit.centres, self.params
        hinge_columns(
            p.acc[k], p.gyr[k], dw_p, d.acc[keep], d.gyr[keep], dw_d,
            self.frames[0], self.frames[1], c.centre_p, c.centre_d, self.c_p, self.c_d,
            self.c_0, pr.g, pr.r, pr.lam, pr.beta, th, r, w,
        )  # fmt: skip
        par = np.array([pr.g, pr.r, pr.lam / math.exp(pr.beta), pr.beta])
        coef = np.array([self.c_p, self.c_d, self.c_0])
        centres = np.stack([c.centre_p, c.centre_d])
        central_columns(
            p.t, p.rows[p._span()], k, t_d, d.rows[d._span()], np.flatnonzero(keep),
            np.stack(self.frames), centres, coef, par, th, w,
        )  # fmt: skip
        rows[:, 0], rows[:, 1], rows[:, 2] = th, r, w
        return t_d[keep], rows

    def _arrays(self, acc: Any, gyr: Any) -> tuple[F64, F64]:
        if type(acc) is tuple and len(acc) == 1:  # a message's one sample: no arrays built
            one, a, g = self._one
            one[0, :3], one[0, 3:] = acc[0], gyr[0]
            return a, g
        return _rows3(acc), _rows3(gyr)

    def proximal(self, ts: I64, acc: Any, gyr: Any) -> None:
        """The proximal unit's samples (arrays, or tuples of 3-tuples as a
        message holds them): kept (the past ones, the latest held), ω̇ kept,
        the window fed."""
        a, g = self._arrays(acc, gyr)
        if self.first_p is None:
            self.first_p = a[0].copy()
            self.still_p = self._still(a[0], g[0])
        if self.up_p is None:
            self.up_p = self.first_p
        w = self._win_p
        while (
            hinge_proximal(self.sf, self.si, ts, a, g, w.t_ns, w.rows, self._past_t, self._past)
            == NO_ROOM
        ):
            w.grow(len(ts))

    def _refit(self, t_ns: int, *, provisional: bool = False) -> None:
        """A fit over the windows: a first one, a refit from the previous, or
        (``provisional``, before ``learn_s``) one kept only if the camera tells
        its axes' signs; the first fit after a provisional one starts afresh."""
        if self.check_due:
            self._check()
            return
        self.tries += 1
        window = self._window()
        if window is None:
            return
        t, gyr_p, acc_p, gyr_d, acc_d = window
        start = None if self.provisional else self.fit
        try:
            fit = fit_hinge(
                t, gyr_p, acc_p, gyr_d, acc_d, start=start, rounds=0 if start is not None else 1
            )
        except (ValueError, np.linalg.LinAlgError):
            return  # too little motion yet: try again at the next refit
        if provisional:
            kept = self._provisional(fit, t, gyr_p, acc_p, gyr_d, acc_d)
            if kept is None:
                return  # the camera does not tell its way (yet): not kept
            self.fit = kept
        else:
            self.fit = self._signed(fit, t, gyr_p, acc_p, gyr_d, acc_d)
        self.provisional = provisional
        self.fits += 1
        self._frames()

    def _window(self) -> tuple[I64, F64, F64, F64, F64] | None:
        """The windows' rows for a fit: the distal samples within the proximal's,
        the proximal's interpolated at their times (t, gyr_p, acc_p, gyr_d,
        acc_d); None with fewer than 50."""
        p, d = self._win_p, self._win_d
        inside = (d.t >= p.t[0]) & (d.t <= p.t[-1]) if len(p.t) else d.t < 0
        t = d.t[inside]
        if len(t) < 50:
            return None

        def at(x: F64) -> F64:
            return np.stack([np.interp(t, p.t, x[:, k]) for k in range(3)], axis=1)

        return t, at(p.gyr), at(p.acc), d.gyr[inside], d.acc[inside]

    def adopt(self, fit: Hinge, along_p: F64, along_d: F64, *, expect: float, tol: float) -> None:
        """A stored calibration's hinge (docs/contract.md §1.7), before the first
        sample: known at once, θ_a's zero the stored one (each unit's ``along``),
        so that the stored e_θ holds. ``expect``: the θ_a the stored calibration
        gives the rest pose (rest − e_θ); more than ``tol`` off at the first
        samples, the zero is this session's (``_check_zero``). The axes are
        checked against the session's motion when a first fit would be made
        (``_check``). A session's own hinge (SESSION.toml) takes only the zero,
        and only where the stored axes and centres are its own."""
        if self.given:
            assert self.fit is not None
            mine = (self.fit.axes.axis_p, self.fit.axes.axis_d,
                    self.fit.centres.centre_p, self.fit.centres.centre_d)  # fmt: skip
            theirs = (fit.axes.axis_p, fit.axes.axis_d, fit.centres.centre_p, fit.centres.centre_d)
            if not all(np.allclose(a, b, atol=1e-9) for a, b in zip(mine, theirs, strict=True)):
                return
        else:
            self.fit = fit
            self.check_due = True
        self.up_p, self.up_d = np.array(along_p, dtype=float), np.array(along_d, dtype=float)
        self.adopted = self.zero_kept = True
        self.expect, self.zero_tol = expect, tol
        self._frames()

    def mounting(self) -> tuple[Hinge, F64, F64] | None:
        """The hinge as θ_a is measured now: the fit and each unit's along
        direction ⟂ its axis (what sets the zero); None before it is known."""
        if self.frames is None or self.fit is None:
            return None
        return self.fit, self.frames[0][0], self.frames[1][0]

    def _still(self, f: F64, w: F64) -> bool:
        """A sample of a unit at rest: |ω| and | |f| − |g| | within ``STILL``."""
        return bool(
            float(np.linalg.norm(w)) < STILL[0]
            and abs(float(np.linalg.norm(f)) - self.params.g) < STILL[1]
        )

    def _check_zero(self) -> None:
        """The adopted zero at the first samples of both units, where both were
        still (the rest pose): θ_a there against the stored calibration's rest
        θ_a (``expect``); not checked where either moved. Beyond
        ``zero_tol`` a unit sits otherwise about its axis than when e_θ was
        learned (re-strapped, or another rest pose): the zero is this session's,
        as without a stored hinge, and ``refused`` says why."""
        expect, self.expect = self.expect, None
        if not (self.still_p and self.still_d):
            return  # not started at rest (a hub started mid-motion): nothing to check it by
        frames, f_p, f_d = self.frames, self.first_p, self.first_d
        assert expect is not None and frames is not None and f_p is not None and f_d is not None
        phi = [math.atan2(float(f @ fr[1]), float(f @ fr[0]))
               for f, fr in ((f_p, frames[0]), (f_d, frames[1]))]  # fmt: skip
        theta_a = self.c_p * phi[0] + self.c_d * phi[1] + self.c_0
        off = math.remainder(theta_a - expect, 2 * math.pi)
        if abs(off) <= self.zero_tol:
            return
        self.zero_kept = False
        self.up_p, self.up_d = self.first_p, self.first_d
        self.refused = (
            f"the stored calibration puts this session's rest pose {math.degrees(off):+.1f} deg "
            f"off (limit {math.degrees(self.zero_tol):.1f}): a unit turned on its segment "
            "since (re-strapped), or another rest pose; its e_θ not taken"
        )
        self._frames()

    def _check(self) -> None:
        """An adopted hinge against this session's motion, once ``learn_s`` of
        samples are in: a first fit from them (as without a stored hinge), and
        the gyro residual |ω_p × j_p| − |ω_d × j_d| of the stored axes over the
        samples it used against the fit's own. More than ``CHECK_RATIO`` times it
        (and ``CHECK_FLOOR`` more), the units do not sit as stored (re-strapped):
        the fit and this session's zero replace them, and ``refused`` says why.
        Too little motion to fit: checked at the next fit."""
        assert self.fit is not None
        window = self._window()
        if window is None:
            return
        t, gyr_p, acc_p, gyr_d, acc_d = window
        try:
            fit = fit_hinge(t, gyr_p, acc_p, gyr_d, acc_d, rounds=1)
        except (ValueError, np.linalg.LinAlgError):
            return
        self.check_due = False
        idx = select_samples(gyr_p, gyr_d)
        w1, w2 = gyr_p[idx], gyr_d[idx]

        def residual(h: Hinge) -> float:
            r = np.linalg.norm(_cross(w1, h.axes.axis_p), axis=1) - np.linalg.norm(
                _cross(w2, h.axes.axis_d), axis=1
            )
            return float(np.sqrt(np.mean(r**2)))

        stored, own = residual(self.fit), residual(fit)
        self.check = (stored, own)
        if stored <= CHECK_RATIO * own + CHECK_FLOOR:
            if not self.hold and not self.zero_kept:
                # the stored zero not taken (nor its e_θ): the session's own fit, as
                # without a stored hinge (its centres too), signed as the stored one
                self.fit = self._signed(fit, t, gyr_p, acc_p, gyr_d, acc_d)
                self.fits += 1
                self._frames()
            return
        self.fit = None  # signed as a first fit: nothing stored to follow
        self.fit = self._signed(fit, t, gyr_p, acc_p, gyr_d, acc_d)
        self.up_p, self.up_d = self.first_p, self.first_d
        self.zero_kept = False
        self.refused = (
            f"the stored hinge does not fit this session's motion: its gyro residual "
            f"{stored:.3f} rad/s against {own:.3f} of a fit from it (limit {CHECK_RATIO:g}× "
            f"+ {CHECK_FLOOR:g}): the units re-strapped since? Found from the data again"
        )
        self.fits += 1
        self._frames()

    def _signed(self, fit: Hinge, t: I64, gyr_p: F64, acc_p: F64, gyr_d: F64, acc_d: F64) -> Hinge:
        """The fit with the relative sign of its axes from the data where it tells
        it (``SIGN_RATIO_MIN``), else the previous fit's,
        else the session's rotation axes' (``hint``); the common sign that makes flexion positive
        (docs/contract.md §1.3): as the previous fit's (unless the relative sign
        changed); an ankle's as its knee's axis in the shank; else the sign that
        keeps more of the window's angle within the joint's range (``RANGE_DEG``:
        a knee bends one way only)."""
        seen = self._camera_signs(fit, t, gyr_p, acc_p, gyr_d, acc_d)
        if seen is not None:
            return seen
        prev = self.fit
        ax = fit.axes
        tells = ax.sign_ratio >= SIGN_RATIO_MIN
        ref = (prev.axes.axis_p, prev.axes.axis_d) if prev is not None else self.hint
        if not tells and ref is not None:
            hp, hd = ref
            if (float(ax.axis_p @ hp) >= 0) != (float(ax.axis_d @ hd) >= 0):
                fit = Hinge(dataclasses.replace(ax, axis_d=-ax.axis_d), fit.centres)
        j_p = fit.axes.axis_p
        same = prev is not None and (float(j_p @ prev.axes.axis_p) >= 0) == (
            float(fit.axes.axis_d @ prev.axes.axis_d) >= 0
        )  # the relative sign as before: keep the common one too
        if prev is not None and same:
            s = float(j_p @ prev.axes.axis_p)
        elif self.link is not None and self.link.fit is not None:
            s = float(j_p @ self.link.fit.axes.axis_d)
        else:
            lo, hi = np.radians(RANGE_DEG[self.kind])
            th = self._angle(fit, t, gyr_p, acc_p, gyr_d, acc_d)
            # at rest θ_a − c_0 = 0 and θ = the joint's rest angle; flipping the
            # axes flips θ − rest
            d = np.remainder(th + math.pi, 2 * math.pi) - math.pi
            rest = self.rest_rad

            def inside(sign: float) -> float:
                return float(np.mean((rest + sign * d >= lo) & (rest + sign * d <= hi)))

            s = inside(1.0) - inside(-1.0)
        if s >= 0:
            return fit
        ax = fit.axes
        return Hinge(dataclasses.replace(ax, axis_p=-ax.axis_p, axis_d=-ax.axis_d), fit.centres)

    def _angle(
        self, fit: Hinge, t: I64, gyr_p: F64, acc_p: F64, gyr_d: F64, acc_d: F64
    ) -> F64:  # fmt: skip
        """θ_a − c_0 over a fit's window (``hinge_columns``, ω̇ central)."""
        assert self.up_p is not None and self.up_d is not None
        th, r, w = np.empty(len(t)), np.empty(len(t)), np.empty(len(t))
        hinge_columns(
            acc_p, gyr_p, angular_acceleration(t, gyr_p, central=True),
            acc_d, gyr_d, angular_acceleration(t, gyr_d, central=True),
            unit_frame(self.up_p, fit.axes.axis_p), unit_frame(self.up_d, fit.axes.axis_d),
            fit.centres.centre_p, fit.centres.centre_d, self.c_p, self.c_d, 0.0,
            self.params.g, 1.0, 0.0, 0.0, th, r, w,
        )  # fmt: skip
        return th

    def _camera_signs(
        self, fit: Hinge, t: I64, gyr_p: F64, acc_p: F64, gyr_d: F64, acc_d: F64
    ) -> Hinge | None:
        """The fit with the signs of its axes (of the four) whose θ_a follows
        the camera's angles in the window best, up to a constant, where the
        camera saw the joint move (``CAMERA_MIN_ANGLES`` …); else None."""
        signed = self._camera_costs(fit, t, gyr_p, acc_p, gyr_d, acc_d)
        if signed is None:
            return None
        costs = sorted(signed[0], key=lambda c: c[1])
        if costs[0][1] > CAMERA_SIGN_RATIO * costs[1][1]:
            return None
        return costs[0][0]

    def _camera_costs(
        self, fit: Hinge, t: I64, gyr_p: F64, acc_p: F64, gyr_d: F64, acc_d: F64
    ) -> tuple[list[tuple[Hinge, float]], float] | None:
        """The fit with each of the four signs of its axes, (+, +), (+, −), (−, +),
        (−, −), and the RMS of the camera's angles less its θ_a, up to a constant
        (rad), where the camera saw the joint move in the window, and the camera
        angles' own noise (the RMS of one frame's change over √2: white noise's;
        the motion adds a little); else None."""
        cam = [(tc, th) for tc, th in self.seen if t[0] <= tc <= t[-1]]
        if len(cam) < CAMERA_MIN_ANGLES:
            return None
        tc = np.array([c[0] for c in cam], dtype=np.int64)
        theta_k = np.array([c[1] for c in cam])
        if float(np.std(theta_k)) < math.radians(CAMERA_SPREAD_DEG):
            return None
        ax = fit.axes
        out = []
        for sp, sd in ((1.0, 1.0), (1.0, -1.0), (-1.0, 1.0), (-1.0, -1.0)):
            f = Hinge(dataclasses.replace(ax, axis_p=sp * ax.axis_p, axis_d=sd * ax.axis_d),
                      fit.centres)  # fmt: skip
            th = np.unwrap(self._angle(f, t, gyr_p, acc_p, gyr_d, acc_d))
            d = theta_k - np.interp(tc, t, th)
            d = np.remainder(d - d[0] + math.pi, 2 * math.pi) - math.pi  # one turn
            out.append((f, float(np.std(d))))
        return out, float(np.std(np.diff(theta_k))) / math.sqrt(2.0)

    def _provisional(
        self, fit: Hinge, t: I64, gyr_p: F64, acc_p: F64, gyr_d: F64, acc_d: F64
    ) -> Hinge | None:
        """A first fit signed as any first fit (``_signed``), kept as provisional
        where the camera says its θ_a moves the joint's way: its RMS against the
        camera at most ``CAMERA_SIGN_RATIO`` of the fit with both signs flipped
        (the relative sign, which a segment that keeps still cannot tell, need
        not be the camera's); else None."""
        seen = self._camera_costs(fit, t, gyr_p, acc_p, gyr_d, acc_d)
        if seen is None:
            return None
        costs, noise = seen
        signed = self._signed(fit, t, gyr_p, acc_p, gyr_d, acc_d)
        ax, s = fit.axes, signed.axes
        k = 2 * int(float(s.axis_p @ ax.axis_p) < 0) + int(float(s.axis_d @ ax.axis_d) < 0)
        self.holds = costs[k][1] / max(noise, 1e-9)
        if costs[k][1] > CAMERA_SIGN_RATIO * costs[3 - k][1] or self.holds > PROVISIONAL_HOLDS:
            return None
        return signed

    def unit_axes(self, role: str) -> tuple[F64, F64, F64] | None:
        """(along, normal, rotation) of the proximal or distal unit from the
        hinge: rotation = its axis, along = the unit's first gravity direction
        ⟂ it, turned to the segment's standing inclination (``STANDING_RAD``;
        0 but for a foot), normal = along × rotation."""
        if self.fit is None:
            return None
        up, axis = (
            (self.up_p, self.fit.axes.axis_p) if role == "proximal" else
            (self.up_d, self.fit.axes.axis_d)
        )  # fmt: skip
        if up is None:
            return None
        standing = STANDING_RAD if (role == "distal" and self.kind == "ankle") else 0.0
        b = along_perpendicular(up, axis)
        c = np.cross(b, axis)
        along = math.cos(standing) * b - math.sin(standing) * c
        return along, np.cross(along, axis), axis

    def _frames(self) -> None:
        if self.fit is not None and self.up_p is not None and self.up_d is not None:
            self.frames = (
                unit_frame(self.up_p, self.fit.axes.axis_p),
                unit_frame(self.up_d, self.fit.axes.axis_d),
            )
            sf = self.sf
            sf[S_FRAMES : S_FRAMES + 18] = np.concatenate(self.frames).ravel()
            c = self.fit.centres
            sf[S_CENTRES : S_CENTRES + 6] = np.concatenate([c.centre_p, c.centre_d])
            self.si[I_FRAMED] = 1

    def due(self, t_ns: int) -> bool:
        """A fit (or the check of an adopted hinge) is made at a distal sample at
        ``t_ns``: its time has come, the proximal has a sample, an ankle's knee
        has its fit (its axes' sign is the knee's), and the hinge is not held."""
        return bool(
            not self.given
            and self.si[I_HELD]
            and t_ns >= self.next_fit_ns >= 0
            and (self.link is None or self.link.fit is not None)
            and (self.check_due or not (self.hold and self.fit is not None))
        )

    def distal(self, ts: I64, acc: Any, gyr: Any, out: F64 | None = None) -> F64 | None:
        """θ_a, its variance and the rate of each distal sample (a row each, as a
        unit's inputs: method.PHI, VAR, RATE; into ``out`` if given), or None
        while the hinge is not found yet (or the proximal has given no sample)."""
        a, g = self._arrays(acc, gyr)
        t0 = int(ts[0])
        if self.first_d is None:
            self.first_d = a[0].copy()
            self.still_d = self._still(a[0], g[0])
            if self.up_d is None:
                self.up_d = self.first_d
            self.learned_ns = t0 + int(self.params.learn_s * 1e9)
            self.next_fit_ns = t0 + int(min(PROVISIONAL_S, self.params.learn_s) * 1e9)
            if self.adopted:  # known: checked against the data when a first fit would be
                self.next_fit_ns = self.learned_ns
            self._frames()
        if self.expect is not None and self.first_p is not None:
            self._check_zero()
        if self.due(t0):
            early = t0 < self.learned_ns
            if not early or len(self.seen) >= CAMERA_MIN_ANGLES:
                self._refit(t0, provisional=early)
            # a first fit that found nothing (too little motion) is tried again soon;
            # a provisional one refitted afresh once learn_s of samples are in
            wait = self.params.refit_s if self.fit is not None else FIRST_RETRY_S
            self.next_fit_ns = t0 + int(wait * 1e9)
            if early:
                self.next_fit_ns = min(self.next_fit_ns, self.learned_ns)
        n = len(ts)
        if out is None and len(self._rows) < n:
            self._rows = np.zeros((max(n, 2 * len(self._rows)), 3))
        rows = out if out is not None else self._rows[:n]
        w = self._win_d
        past_t, past = self._past_t, self._past
        while (
            done := hinge_distal(self.sf, self.si, ts, a, g, w.t_ns, w.rows, past_t, past, rows)
        ) == NO_ROOM:
            w.grow(n)
        return rows if done else None

    def snapshot(self) -> dict[str, Any]:
        """Everything ``restore`` needs, as lists and numbers (JSON-able)."""

        def vec(x: F64 | None) -> list[float] | None:
            return None if x is None else np.asarray(x).tolist()

        fit, sf, si = self.fit, self.sf, self.si
        n, m = int(si[I_PAST_N]), int(si[I_RING_N])
        last = slice(max(n - 3, 0), n)
        return {
            "fit": None
            if fit is None
            else [
                vec(fit.axes.axis_p),
                vec(fit.axes.axis_d),
                vec(fit.centres.centre_p),
                vec(fit.centres.centre_d),
            ],
            "up": [vec(self.up_p), vec(self.up_d)],
            "held": None if not si[I_HELD] else vec(sf[S_HELD : S_HELD + 9].reshape(3, 3)),
            # the proximal's last past rows and the distal's ring: ``_central``'s
            "past": [self._past_t[last].tolist(), self._past[last].tolist()],
            "ring": [si[I_RING_T + RING - m : I_RING_T + RING].tolist(),
                     sf[S_RING : S_RING + 6 * RING].reshape(RING, 6)[RING - m :].tolist()],
            "deriv": [
                [
                    int(si[I_T + k]),
                    vec(sf[S_W + 6 * k : S_W + 6 * k + 3]),
                    vec(sf[S_DW + 6 * k : S_DW + 6 * k + 3]),
                ]
                for k in (0, 1)
            ],
            "windows": [
                [w.t.tolist(), w.acc.tolist(), w.gyr.tolist()] for w in (self._win_p, self._win_d)
            ],
            "next_fit_ns": self.next_fit_ns,
            "learned_ns": self.learned_ns,
            "provisional": self.provisional,
            "fits": self.fits,
            "tries": self.tries,
            "seen": [list(c) for c in self.seen],
            "last": None if self.last is None else list(self.last),
            "along": [float(sf[S_ALONG]), float(sf[S_ALONG + 1])],
            "first": [vec(self.first_p), vec(self.first_d)],
            "still": [self.still_p, self.still_d],
            "adopted": [
                self.adopted, self.zero_kept, self.check_due, self.expect,
                None if math.isinf(self.zero_tol) else self.zero_tol, self.refused,
            ],
        }  # fmt: skip

    def restore(self, d: dict[str, Any]) -> None:
        def arr(x: Any) -> F64 | None:
            return None if x is None else np.asarray(x, dtype=float)

        if d["fit"] is None:
            self.fit = None
        else:
            jp, jd, cp, cd = (np.asarray(x, dtype=float) for x in d["fit"])
            self.fit = Hinge(HingeFit(jp, jd, 0.0, 0.0, 0), CentreFit(cp, cd, 0.0, 0))
        self.up_p, self.up_d = arr(d["up"][0]), arr(d["up"][1])
        sf, si = self.sf, self.si
        si[I_HELD] = d["held"] is not None
        if d["held"] is not None:
            sf[S_HELD : S_HELD + 9] = np.asarray(d["held"], dtype=float).ravel()
        # the past rows start again from the last ones (from before them: the held one)
        past_t, past = d.get("past", [[int(d["deriv"][0][0])], [sf[S_HELD : S_HELD + 9]]])
        si[I_PAST_N] = len(past_t) if si[I_HELD] else 0
        if si[I_HELD]:
            self._past_t[: len(past_t)], self._past[: len(past_t)] = past_t, past
        ring_t, ring = d.get("ring", [[], []])
        m = si[I_RING_N] = len(ring_t)
        if m:
            si[I_RING_T + RING - m : I_RING_T + RING] = ring_t
            sf[S_RING : S_RING + 6 * RING].reshape(RING, 6)[RING - m :] = ring
        for k, (t, w, lp) in enumerate(d["deriv"]):
            si[I_T + k] = int(t)
            sf[6 * k + S_W : 6 * k + S_W + 3] = w
            sf[6 * k + S_DW : 6 * k + S_DW + 3] = lp
        for win, (t, acc, gyr) in zip((self._win_p, self._win_d), d["windows"], strict=True):
            win.load(t, acc, gyr)
        self.next_fit_ns, self.fits = int(d["next_fit_ns"]), int(d["fits"])
        self.tries = int(d.get("tries", self.fits))
        self.learned_ns = int(d.get("learned_ns", self.next_fit_ns if not self.fits else -1))
        self.provisional = bool(d.get("provisional", False))
        self.seen = collections.deque((int(tc), float(th)) for tc, th in d["seen"])
        si[I_LAST] = d["last"] is not None
        if d["last"] is not None:
            sf[S_LAST : S_LAST + 2] = d["last"]
        sf[S_ALONG : S_ALONG + 2] = d.get("along", [0.0, -1.0])
        self.first_p, self.first_d = (arr(x) for x in d.get("first", d["up"]))
        self.still_p, self.still_d = (bool(x) for x in d.get("still", [False, False]))
        none = [False, False, False, None, None, ""]  # a snapshot from before adoption
        adopted, kept, due, expect, tol, why = d.get("adopted", none)
        self.adopted, self.zero_kept, self.check_due = bool(adopted), bool(kept), bool(due)
        self.expect = None if expect is None else float(expect)
        self.zero_tol, self.refused = math.inf if tol is None else float(tol), str(why)
        self.frames = None
        si[I_FRAMED] = 0
        self._frames()


_WARM: list[bool] = []


def _warm_up() -> None:
    """Every compiled function of the streaming path and of a fit called once,
    with the types the estimation passes, when the first hinge is made: numba
    loads each from its cache (or compiles it) now, not on a live stream's
    first samples (a stall there queues the bus's inputs: the latency's p99)."""
    if _WARM or getattr(numba.config, "DISABLE_JIT", False):
        return
    _WARM.append(True)
    rng = np.random.default_rng(0)
    w1, w2 = rng.normal(size=(30, 3)), rng.normal(size=(30, 3))
    g = np.array([0.0, 0.0, 9.8])
    a1, a2 = rng.normal(size=(30, 3)) + g, rng.normal(size=(30, 3)) + g
    t = np.arange(30, dtype=np.int64) * 10_000_000
    fit = fit_hinge(t, w1, a1, w2, a2, rounds=0)
    for given in (fit, None):
        h = HingeJoint("knee", -1.0, 1.0, 0.0, HingeParams(learn_s=0.0), given)
        out = np.zeros((2, 4, 3))
        for k in range(2):
            h.proximal(t[k : k + 1], (tuple(a1[k]),), (tuple(w1[k]),))
            h.distal(t[k : k + 1], (tuple(a2[k]),), (tuple(w2[k]),), out[0, :1])
        h.proximal(t[2:4], a1[2:4], w1[2:4])
        h.distal(t[2:4], a2[2:4], w2[2:4], out[0, :2])
        h.distal(t[4:6], a2[4:6], w2[4:6])
    one_row, rows = np.zeros(1, dtype=np.int64), np.zeros((30, 6))  # the backlog's, at a fit
    central_columns(
        t, rows, one_row, t, rows, one_row, np.zeros((2, 3, 3)), np.zeros((2, 3)), np.zeros(3),
        np.ones(4), np.zeros(1), np.zeros(1),
    )  # fmt: skip
    # what numba left behind frozen, as method.py does at import: a full
    # collection walking it would stall the stream 50-100 ms
    gc.collect()
    gc.freeze()
