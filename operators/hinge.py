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

ω̇ in Γ: ``angular_acceleration`` is causal (a backward difference over the
real intervals, low-passed with ``tau_s``) for the streaming measurement;
the fits take ``central=True`` (they see the whole window).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

#: a joint's angle stays within this (deg): a knee bends one way only
RANGE_DEG = {"knee": (-15.0, 150.0), "ankle": (-50.0, 40.0)}
#: with less acceleration along the axis than this (m/s² RMS) the data does not
#: tell j_d's sign from j_p's (the simulator's planar tasks: 0.02-0.66 m/s²,
#: relative cost margins 0.002-1.4, some of them for the wrong sign; walking
#: 1.15-2.9 m/s², margins 1.46-415; the first 12 s of seeds 1-4)
ALONG_AXIS_MIN = 0.8
#: a refit changes the relative sign only where the fit with j_d flipped costs
#: this much more (relative), else it keeps the previous fit's: sit-to-stand
#: seed 4's ankle (0.84 m/s² along the axis, margin 0.007) flipped it at 40 s
#: and back at 70 s. Not for a first fit: walking's can be right with 0.63
#: (seed 2's left knee), a planar one wrong with 0.44 (squat seed 7's knee).
SIGN_MARGIN_MIN = 1.0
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


def _dvec(th: float, ph: float) -> F64:
    """∂j/∂(θ, φ) of the spherical parametrisation, 2×3."""
    return np.array(
        [
            [-math.sin(th) * math.cos(ph), -math.sin(th) * math.sin(ph), math.cos(th)],
            [-math.cos(th) * math.sin(ph), math.cos(th) * math.cos(ph), 0.0],
        ]
    )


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


def _skew(v: F64) -> F64:
    """[v]× per row (N×3 → N×3×3): [v]× o = v × o."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


def _least_squares(
    resid: Callable[[F64], tuple[F64, F64]],
    x0: F64,
    iterations: int,
    *,
    mu: float,
    mu_min: float,
    tol: float,
    scaled: bool = False,
) -> tuple[F64, float, F64]:
    """Damped Gauss-Newton (Levenberg-Marquardt) on ``resid`` (x → residuals,
    Jacobian) from ``x0``: the damping μ·I, or μ·diag(JᵀJ) with ``scaled``
    (parameters of unlike sizes); a step ``tol`` short ends it. Returns x, the
    cost |r|² and r there."""
    x = x0.copy()
    r, jac = resid(x)
    cost = float(r @ r)
    eye = np.eye(len(x))
    for _ in range(iterations):
        h = jac.T @ jac
        damp = mu * (np.diag(np.diag(h)) + 1e-9 * eye) if scaled else mu * eye
        step = np.linalg.solve(h + damp, -jac.T @ r)
        xn = x + step
        rn, jn = resid(xn)
        cn = float(rn @ rn)
        if cn < cost:
            x, r, jac, cost, mu = xn, rn, jn, cn, max(mu * 0.3, mu_min)
            if float(np.linalg.norm(step)) < tol:
                break
        else:
            mu *= 10.0
            if mu > 1e8:
                break
    return x, cost, r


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
    #: how much worse (relative cost) the best fit with j_d's sign flipped is:
    #: near 0, the data cannot tell the relative sign (a planar motion: the
    #: accelerations lie in the plane, a·j = 0 either way)
    sign_margin: float = math.inf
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
    wg, wa = math.sqrt(w0), 1.0 / math.sqrt(w0)
    n = len(w1)

    def resid(x: F64) -> tuple[F64, F64]:
        j1, j2 = _vec(x[0], x[1]), _vec(x[2], x[3])
        c1, c2 = _cross(w1, j1), _cross(w2, j2)
        n1, n2 = np.linalg.norm(c1, axis=1), np.linalg.norm(c2, axis=1)
        r = np.concatenate([wg * (n1 - n2), wa * (a1 @ j1 - a2 @ j2)])
        # d|ω × j|/dj = ((ω × j) × ω)/|ω × j|
        g1 = _cross(c1, w1) / np.maximum(n1, 1e-9)[:, None]
        g2 = _cross(c2, w2) / np.maximum(n2, 1e-9)[:, None]
        d1, d2 = _dvec(x[0], x[1]), _dvec(x[2], x[3])
        jac = np.empty((2 * n, 4))
        jac[:n, :2] = wg * g1 @ d1.T
        jac[:n, 2:] = -wg * g2 @ d2.T
        jac[n:, :2] = wa * a1 @ d1.T
        jac[n:, 2:] = -wa * a2 @ d2.T
        return r, jac

    def solve(x0: F64) -> tuple[F64, float]:
        x, cost, _ = _least_squares(resid, x0, iterations, mu=1e-3, mu_min=1e-9, tol=1e-9)
        return x, cost

    if start is not None:
        starts = [np.array([*_sph(start[0]), *_sph(start[1])])]
    else:
        rel = w2 - w1
        _, vecs = np.linalg.eigh(rel.T @ rel)
        cands = [vecs[:, -1], *np.eye(3)]
        starts = [np.array([*_sph(c1), *_sph(c2)]) for c1 in cands for c2 in cands]
    best, best_cost = starts[0], math.inf
    for x0 in starts:
        # the relative sign: from each start, also with j_d flipped (Olsson's two runs)
        for flip in (False, True):
            s = x0.copy()
            if flip:
                s[2:] = _sph(-_vec(s[2], s[3]))
            x, cost = solve(s)
            if cost < best_cost:
                best, best_cost = x, cost
    j1, j2 = _vec(best[0], best[1]), _vec(best[2], best[3])
    flipped = best.copy()
    flipped[2:] = _sph(-j2)
    _, alt_cost = solve(flipped)
    gyro_res = np.linalg.norm(np.cross(w1, j1), axis=1) - np.linalg.norm(np.cross(w2, j2), axis=1)
    acc_res = a1 @ j1 - a2 @ j2
    return HingeFit(
        axis_p=j1,
        axis_d=j2,
        gyro_residual_rad_s=float(np.sqrt(np.mean(gyro_res**2))),
        accel_residual_m_s2=float(np.sqrt(np.mean(acc_res**2))),
        samples=n,
        sign_margin=(alt_cost - best_cost) / max(best_cost, 1e-12),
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

    def k_matrix(w: F64, dw: F64) -> F64:
        """Γ(o) = K o per row: K = [ω]×² + [ω̇]×, N×3×3."""
        wx = _skew(w)
        return np.asarray(wx @ wx + _skew(dw))

    k1, k2 = k_matrix(w1, dw1), k_matrix(w2, dw2)
    prior = CENTRE_PRIOR * math.sqrt(len(w1))

    def resid(x: F64) -> tuple[F64, F64]:
        e1 = a1 + np.einsum("nij,j->ni", k1, x[:3])
        e2 = a2 + np.einsum("nij,j->ni", k2, x[3:])
        n1 = np.maximum(np.linalg.norm(e1, axis=1), 1e-9)
        n2 = np.maximum(np.linalg.norm(e2, axis=1), 1e-9)
        jac = np.concatenate(
            [
                np.einsum("ni,nij->nj", e1 / n1[:, None], k1),
                -np.einsum("ni,nij->nj", e2 / n2[:, None], k2),
            ],
            axis=1,
        )
        # the prior: a centre costs CENTRE_PRIOR m/s² (RMS over the rows) per metre
        return np.concatenate([n1 - n2, prior * x]), np.concatenate([jac, prior * np.eye(6)])

    x0 = np.zeros(6) if start is None else np.concatenate([start[0], start[1]])
    x, _, r = _least_squares(resid, x0, iterations, mu=1e-6, mu_min=1e-12, tol=1e-7, scaled=True)
    o1, o2 = x[:3], x[3:]
    if axes is not None:
        j1, j2 = _unit(axes[0]), _unit(axes[1])
        s = -0.5 * (float(o1 @ j1) + float(o2 @ j2))
        o1, o2 = o1 + s * j1, o2 + s * j2
    fit_rows = r[: len(w1)]
    return CentreFit(
        centre_p=o1,
        centre_d=o2,
        residual_m_s2=float(np.sqrt(np.mean(fit_rows**2))),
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
    for i in range(acc_d.shape[0]):
        mag = np.empty(2)
        phi = np.empty(2)
        for u in range(2):
            if u == 0:
                a, w, dw, fr, o = acc_p[i], gyr_p[i], dgyr_p[i], frame_p, centre_p
            else:
                a, w, dw, fr, o = acc_d[i], gyr_d[i], dgyr_d[i], frame_d, centre_d
            # a' = a + ω × (ω × o) + ω̇ × o (the centre's acceleration in this unit's frame)
            wo0 = w[1] * o[2] - w[2] * o[1]
            wo1 = w[2] * o[0] - w[0] * o[2]
            wo2 = w[0] * o[1] - w[1] * o[0]
            m0 = a[0] + (w[1] * wo2 - w[2] * wo1) + (dw[1] * o[2] - dw[2] * o[1])
            m1 = a[1] + (w[2] * wo0 - w[0] * wo2) + (dw[2] * o[0] - dw[0] * o[2])
            m2 = a[2] + (w[0] * wo1 - w[1] * wo0) + (dw[0] * o[1] - dw[1] * o[0])
            fa = fr[0, 0] * m0 + fr[0, 1] * m1 + fr[0, 2] * m2
            fn = fr[1, 0] * m0 + fr[1, 1] * m1 + fr[1, 2] * m2
            phi[u] = math.atan2(fn, fa)
            mag[u] = math.sqrt(fa * fa + fn * fn)
        theta_out[i] = c_p * phi[0] + c_d * phi[1] + c_0
        ri = (mag[0] - mag[1]) / g
        x = beta * abs(ri)
        var = r + eb * (math.exp(min(x, 60.0)) - 1.0)
        short = 0.5 * (mag[0] + mag[1]) / g
        r_out[i] = var / max(short * short, 1e-2)
        jp = gyr_p[i, 0] * frame_p[2, 0] + gyr_p[i, 1] * frame_p[2, 1] + gyr_p[i, 2] * frame_p[2, 2]
        jd = gyr_d[i, 0] * frame_d[2, 0] + gyr_d[i, 1] * frame_d[2, 1] + gyr_d[i, 2] * frame_d[2, 2]
        w_out[i] = c_p * jp + c_d * jd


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


class _Derivative:
    """A unit's causal ω̇ across batches: the backward difference over the real
    interval, low-passed with ``tau_s`` (``angular_acceleration``, streaming)."""

    __slots__ = ("lp", "t", "tau_s", "w")

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self.t = -1
        self.w = np.zeros(3)
        self.lp = np.zeros(3)

    def columns(self, ts: I64, gyr: F64) -> F64:
        out = np.empty_like(gyr)
        for i in range(len(ts)):
            t = int(ts[i])
            if self.t >= 0:
                dt = max((t - self.t) * 1e-9, 1e-6)
                k = dt / (self.tau_s + dt) if self.tau_s > 0 else 1.0
                self.lp = self.lp + k * ((gyr[i] - self.w) / dt - self.lp)
            self.t, self.w = t, np.array(gyr[i], dtype=float)
            out[i] = self.lp
        return out


class _Window:
    """A unit's latest samples (t, acc, gyr), ``window_s`` long, for a fit: rows
    appended in place (the arrays grown by doubling), the oldest dropped by
    moving the start."""

    __slots__ = ("_t", "lo", "n", "rows", "window_ns")

    def __init__(self, window_s: float) -> None:
        self.window_ns = int(window_s * 1e9)
        self._t = np.zeros(256, dtype=np.int64)
        self.rows = np.zeros((256, 6))  # acc, gyr
        self.lo = self.n = 0

    def add(self, ts: I64, acc: F64, gyr: F64) -> None:
        k = len(ts)
        if self.n + k > len(self._t):
            live = self.n - self.lo
            size = max(256, 2 * (live + k))
            t, rows = np.zeros(size, dtype=np.int64), np.zeros((size, 6))
            t[:live], rows[:live] = self._t[self.lo : self.n], self.rows[self.lo : self.n]
            self._t, self.rows, self.n, self.lo = t, rows, live, 0
        self._t[self.n : self.n + k] = ts
        self.rows[self.n : self.n + k, :3] = acc
        self.rows[self.n : self.n + k, 3:] = gyr
        self.n += k
        oldest = int(self._t[self.n - 1]) - self.window_ns
        self.lo += int(np.searchsorted(self._t[self.lo : self.n], oldest, "right"))

    @property
    def t(self) -> I64:
        return self._t[self.lo : self.n]

    @property
    def acc(self) -> F64:
        return self.rows[self.lo : self.n, :3]

    @property
    def gyr(self) -> F64:
        return self.rows[self.lo : self.n, 3:]


class HingeJoint:
    """One knee or ankle in the estimation (the module docstring's measurement):
    the proximal unit's latest sample held, each distal sample's θ_a, variance
    and rate. The hinge is the session's when given, else found from the
    session's first ``learn_s`` seconds and refined every ``refit_s`` (at the
    start of a distal batch). Each unit's along axis ⟂ j is its first
    sample's gravity direction (the rest pose; the filter's e_θ, set at the
    initialisation, takes the zero)."""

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
        #: sign of j_p, j_d where the data cannot tell it (``ALONG_AXIS_MIN``)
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
        self._dp, self._dd = _Derivative(params.tau_s), _Derivative(params.tau_s)
        #: the proximal's latest sample: acc, gyr, ω̇ (None before its first)
        self.held: tuple[F64, F64, F64] | None = None
        self._win_p, self._win_d = _Window(params.window_s), _Window(params.window_s)
        self.next_fit_ns = -1  # the distal time at which the next fit is due (-1: not started)
        self.fits = 0
        #: (θ_a, r) of the latest distal sample measured (None before)
        self.last: tuple[float, float] | None = None

    @property
    def ready(self) -> bool:
        return self.fit is not None and self.frames is not None and self.held is not None

    def proximal(self, ts: I64, acc: Any, gyr: Any) -> None:
        """The proximal unit's samples (arrays, or tuples of 3-tuples as a
        message holds them): the latest held, ω̇ kept, the window fed."""
        acc, gyr = np.asarray(acc, dtype=np.float64), np.asarray(gyr, dtype=np.float64)
        if self.up_p is None:
            self.up_p = np.array(acc[0], dtype=float)
        dw = self._dp.columns(ts, gyr)
        n = len(ts) - 1
        self.held = (np.array(acc[n], dtype=float), np.array(gyr[n], dtype=float), dw[n].copy())
        if not self.given:
            self._win_p.add(ts, acc, gyr)

    def _refit(self, t_ns: int) -> None:
        p, d = self._win_p, self._win_d
        inside = (d.t >= p.t[0]) & (d.t <= p.t[-1]) if len(p.t) else d.t < 0
        t = d.t[inside]
        if len(t) < 50:
            return

        def at(x: F64) -> F64:
            return np.stack([np.interp(t, p.t, x[:, k]) for k in range(3)], axis=1)

        gyr_p, acc_p, gyr_d, acc_d = at(p.gyr), at(p.acc), d.gyr[inside], d.acc[inside]
        try:
            fit = fit_hinge(t, gyr_p, acc_p, gyr_d, acc_d, start=self.fit, rounds=1)
        except (ValueError, np.linalg.LinAlgError):
            return  # too little motion yet: try again at the next refit
        self.fit = self._signed(fit, t, gyr_p, acc_p, gyr_d, acc_d)
        self.fits += 1
        self._frames()

    def _signed(self, fit: Hinge, t: I64, gyr_p: F64, acc_p: F64, gyr_d: F64, acc_d: F64) -> Hinge:
        """The fit with the relative sign of its axes from the data where it tells
        it (``ALONG_AXIS_MIN``; a refit ``SIGN_MARGIN_MIN``), else the previous fit's,
        else the session's rotation axes' (``hint``); the common sign that makes flexion positive
        (docs/contract.md §1.3): as the previous fit's (unless the relative sign
        changed); an ankle's as its knee's axis in the shank; else the sign that
        keeps more of the window's angle within the joint's range (``RANGE_DEG``:
        a knee bends one way only)."""
        prev = self.fit
        ax = fit.axes
        # a first fit: the data wherever it has the acceleration along the axis; a
        # refit: only where the flipped fit also costs much more, else as before
        tells = ax.along_axis_m_s2 >= ALONG_AXIS_MIN and (
            prev is None or ax.sign_margin >= SIGN_MARGIN_MIN
        )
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
            assert self.up_p is not None and self.up_d is not None
            lo, hi = np.radians(RANGE_DEG[self.kind])
            th = np.empty(len(t))
            r, w = np.empty(len(t)), np.empty(len(t))
            hinge_columns(
                acc_p, gyr_p, angular_acceleration(t, gyr_p, central=True),
                acc_d, gyr_d, angular_acceleration(t, gyr_d, central=True),
                unit_frame(self.up_p, j_p), unit_frame(self.up_d, fit.axes.axis_d),
                fit.centres.centre_p, fit.centres.centre_d, self.c_p, self.c_d, 0.0,
                self.params.g, 1.0, 0.0, 0.0, th, r, w,
            )  # fmt: skip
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

    def distal(self, ts: I64, acc: Any, gyr: Any) -> F64 | None:
        """θ_a, its variance and the rate of each distal sample (a row each, as a
        unit's inputs: method.PHI, VAR, RATE), or None while the hinge is not
        found yet (or the proximal has given no sample)."""
        acc, gyr = np.asarray(acc, dtype=np.float64), np.asarray(gyr, dtype=np.float64)
        t0 = int(ts[0])
        if self.up_d is None:
            self.up_d = np.array(acc[0], dtype=float)
            self.next_fit_ns = t0 + int(self.params.learn_s * 1e9)
            self._frames()
        # an ankle waits for its knee (its axes' sign is the knee's)
        waiting = self.link is not None and self.link.fit is None
        if not self.given and self.held is not None and t0 >= self.next_fit_ns >= 0 and not waiting:
            self._refit(t0)
            self.next_fit_ns = t0 + int(self.params.refit_s * 1e9)
        dw = self._dd.columns(ts, gyr)
        if not self.given:
            self._win_d.add(ts, acc, gyr)
        if not self.ready:
            return None
        assert self.fit is not None and self.frames is not None and self.held is not None
        n = len(ts)
        a_p, w_p, dw_p = (x[None, :] if n == 1 else np.repeat(x[None, :], n, axis=0)
                          for x in self.held)  # fmt: skip
        th, r, w = np.empty(n), np.empty(n), np.empty(n)
        p = self.params
        hinge_columns(
            a_p, w_p, dw_p, np.ascontiguousarray(acc), np.ascontiguousarray(gyr), dw,
            self.frames[0], self.frames[1], self.fit.centres.centre_p, self.fit.centres.centre_d,
            self.c_p, self.c_d, self.c_0, p.g, p.r, p.lam, p.beta, th, r, w,
        )  # fmt: skip
        self.last = (float(th[n - 1]), float(r[n - 1]))
        return np.stack([th, r, w], axis=1)

    def snapshot(self) -> dict[str, Any]:
        """Everything ``restore`` needs, as lists and numbers (JSON-able)."""

        def vec(x: F64 | None) -> list[float] | None:
            return None if x is None else np.asarray(x).tolist()

        fit = self.fit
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
            "held": None if self.held is None else [vec(x) for x in self.held],
            "deriv": [[d.t, vec(d.w), vec(d.lp)] for d in (self._dp, self._dd)],
            "windows": [
                [w.t.tolist(), w.acc.tolist(), w.gyr.tolist()] for w in (self._win_p, self._win_d)
            ],
            "next_fit_ns": self.next_fit_ns,
            "fits": self.fits,
            "last": None if self.last is None else list(self.last),
        }

    def restore(self, d: dict[str, Any]) -> None:
        def arr(x: Any) -> F64 | None:
            return None if x is None else np.asarray(x, dtype=float)

        if d["fit"] is None:
            self.fit = None
        else:
            jp, jd, cp, cd = (np.asarray(x, dtype=float) for x in d["fit"])
            self.fit = Hinge(HingeFit(jp, jd, 0.0, 0.0, 0), CentreFit(cp, cd, 0.0, 0))
        self.up_p, self.up_d = arr(d["up"][0]), arr(d["up"][1])
        self.held = None
        if d["held"] is not None:
            a, w, dw = (np.asarray(x, dtype=float) for x in d["held"])
            self.held = (a, w, dw)
        for der, (t, w, lp) in zip((self._dp, self._dd), d["deriv"], strict=True):
            der.t, der.w, der.lp = int(t), np.asarray(w, dtype=float), np.asarray(lp, dtype=float)
        for win, (t, acc, gyr) in zip((self._win_p, self._win_d), d["windows"], strict=True):
            win.lo = win.n = 0
            if t:
                win.add(np.asarray(t, dtype=np.int64), np.asarray(acc), np.asarray(gyr))
        self.next_fit_ns, self.fits = int(d["next_fit_ns"]), int(d["fits"])
        self.last = None if d["last"] is None else (float(d["last"][0]), float(d["last"][1]))
        self.frames = None
        self._frames()
