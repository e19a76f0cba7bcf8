"""The paper's method, each equation written once (Bó, Hayashibe & Poignet 2011).

Every equation of docs/contract.md §1 is one function here, with its number beside it.
The cores (accel-angle, gyro-integrator, kinect-angle, the estimation) and the
calibration supervisor call these functions and hold no arithmetic of their own.

| what | function |
|---|---|
| Eq. 1, camera joint angle | ``eq1_angle`` (``signed_in_plane``: projected, signed) |
| Eq. 2, gyro angle | ``eq2_step`` (per sample ``eq2_sample``, a column ``eq2_integral``) |
| Eq. 3, accelerometer angle | ``eq3_alpha`` (the paper's form), ``eq3_atan2`` |
| Eq. 5, acceleration residual | ``eq5_residual`` |
| Eq. 4, adaptive accelerometer variance | ``eq4_variance`` |
| a unit's inputs to the fusion (Eq. 3-5, ω) | ``unit_row`` (rows: ``unit_columns``) |
| the joint combination θ = c_p·φ_p + c_d·φ_d + c_0 | ``joint_combination``, ``joint_variance`` |
| Eq. 6, process model with gyro bias | ``eq6_predict`` |
| the accelerometer and camera corrections | ``innovation``, ``correct`` |
| the camera's innovation gate | ``filter_entry`` (``K_CAMERA``) |
| the supervisor's decisions | ``present_until``, ``filter_mode``, ``reinitialise``, |
| | ``length_ok``, ``offset_moved``, ``pull_step``, ``pull_moved``, ``swap_residual`` |

Arrays in, arrays out: a single sample is a batch of one. The filter's state is
data, not objects: per joint a float vector ``x`` (the slots ``TH`` … ``W``, then
the last correction's diagnostics), an int vector ``c`` (time, readiness,
mode, history length) and the history, ``h_i`` (int columns) and ``h_f``
(the inputs and the state after each entry). The scans over them
(``filter_steps``, ``joint_steps``, ``filter_camera``, ``filter_initialise``)
are compiled by numba from this source (``cache=True``: compiled once per
machine, loaded afterwards); ``NUMBA_DISABLE_JIT=1`` runs the same source as
Python (tests/test_estimation_method.py does).

The bank: numba's dispatch costs about a microsecond per array argument, so
the filters and units of one core live in two arrays, F (floats) and Z
(ints), their regions laid out in Z's header (``bank_arrays``;
operators/kalman.py's Bank grows them). The entry points take the bank and
slice what they need: ``unit_sample`` (one sample of a unit, from the
caller's scalars: Eq. 3-5, the swap check's Eq. 2, every joint it steps),
``unit_inputs`` + ``unit_joints`` (a batch), ``bank_steps``, ``bank_step``,
``bank_camera``, ``bank_initialise`` (one filter).

The filter, per joint, x = [θ, b_ω, e_θ], one step of length T (the real,
irregular interval), ω̃ the rate held from the sample that opens it:

    predict  x⁻ = F x + [ω̃·T, 0, 0]ᵀ   F = [[1, −T, 0], [0, 1, 0], [0, 0, 1]]   (Eq. 6)
             P⁻ = F P Fᵀ + diag(q_θ, q_b, q_e)·T
    accel    z = θ_a (Eq. 3), H = [1, 0, −1], R = r(f) (Eq. 4)
    camera   z = θ_k (Eq. 1), H = [1, 0, 0],  R = r_k; refused when y²/S > gate

Held states (inertial modes) get a zero gain, P⁺ = (I−KH)P(I−KH)ᵀ + KRKᵀ with
that reduced K (a Schmidt "consider" update), so their uncertainty still
widens θ's. operators/kalman.py says what the modes hold and how late frames
are fused through the history.
"""

from __future__ import annotations

import gc
import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np
from numpy.typing import NDArray

F = TypeVar("F", bound=Callable[..., Any])
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
#: samples' 3-vectors, one row each: an n × 3 array, or a tuple of 3-tuples
Rows3 = F64 | tuple[tuple[float, float, float], ...]


def compiled(fn: F) -> F:
    """``fn`` compiled by numba in nopython mode, cached on disk (the same
    Python source runs as is with NUMBA_DISABLE_JIT=1). The GIL is kept: a
    call lasts a microsecond or two, and releasing it would hand it to the
    adapter's other threads and wait to get it back."""
    return cast(F, numba.njit(cache=True)(fn))


TAU = 2.0 * math.pi
#: Eq. 4's exponent is capped here: beyond it the accelerometer already has no
#: weight, and an absurd |f| (a spike of hundreds of g) must not overflow.
EXP_CAP = 60.0

# --- the filter's state vector x (float64) -----------------------------------------------
TH, B, E = 0, 1, 2  # θ (rad), b_ω (rad/s), e_θ (rad)
P00, P01, P02, P11, P12, P22 = 3, 4, 5, 6, 7, 8  # P, symmetric
PULL = 9  # Σ k_θ·y of the accelerometer corrections (the supervisor's inertial test)
W = 10  # ω̃ held from the last sample (Eq. 6's ω̃⁽ᵏ⁻¹⁾)
#: the slots kept after each history entry (the state a late frame rolls back to)
NS = 11
LAST_Y, LAST_NIS, LAST_R = 11, 12, 13  # the last correction: innovation, y²/S, R
NX = 14

# --- the filter's int vector c -------------------------------------------------------------
T_NS = 0  # the filter's time (ns)
READY = 1  # 1 once initialised
MODE = 2  # the mode new samples are stepped in
N_HIST = 3  # entries used in the history
REJECTED = 4  # 1: the last correction was a camera frame refused by the gate
NC = 5

# --- history: h_i (int64) columns, h_f (float64) columns ----------------------------------
H_T, H_KIND, H_MODE, H_T_AFTER = 0, 1, 2, 3
NHI = 4
H_W, H_Z, H_R = 0, 1, 2
H_AFTER = 3  # h_f[k, H_AFTER:] = x[:NS] after entry k
NHF = H_AFTER + NS

# history entry kinds
K_IMU = 0  # a sample with its accelerometer correction
K_PREDICT = 1  # a sample without a correction (Eq. 6 only)
K_CAMERA = 2  # a camera frame, fused
K_CAMERA_REFUSED = 3  # a camera frame refused by the innovation gate
K_INIT = 4  # the initialisation (θ from the camera or the resting pose)

# modes (the supervisor's decision, ``filter_mode``)
CALIBRATING = 0  # b_ω and e_θ estimated
INERTIAL = 1  # e_θ held, b_ω held unless q_b_inertial > 0
INERTIAL_UNCALIBRATED = 2  # never calibrated: e_θ held, b_ω estimated
HELD = 3  # no online calibration: both held always
# columns of the per-mode parameters q (4 × 6): process noise, held states, the gate
Q_TH, Q_B, Q_E, HOLD_B, HOLD_E, GATE = 0, 1, 2, 3, 4, 5
NQ = 6

# camera results (``filter_camera``); FULL: no room in the history, nothing done
FUSED, REFUSED, TOO_LATE, FULL = 0, 1, 2, 3

# --- a joint's rows (``joint_steps``): one per sample of its distal unit --------------------
ROW_GYRO, ROW_ACCEL, ROW_R, ROW_THETA, ROW_P, ROW_Y, ROW_NIS = 0, 1, 2, 3, 4, 5, 6
NROW = 7
# a filter's samples (``filter_steps``): the rate, the accelerometer angle, its variance
S_W, S_Z, S_R = 0, 1, 2
# a joint's coefficients (``joint_combination``)
C_P, C_D, C_0 = 0, 1, 2
# a unit's inputs to the fusion, per sample (``unit_columns``, the joints' scans)
PHI, VAR, RATE = 0, 1, 2
# a unit's parameters (``unit_row``): its axes, then those of its Eq. 3-5
UP_ALONG, UP_NORMAL, UP_ROTATION, UP_PARAMS = 0, 3, 6, 9
U_ALPHA, U_ATAN2, U_G, U_R, U_LAMBDA, U_BETA = 0, 1, 2, 3, 4, 5
NUP = UP_PARAMS + 6

# --- the bank: every joint's filter and every unit of one estimation in two arrays ----
# (numba's dispatch costs about a microsecond per array argument: one call per
# unit-sample takes the floats F and the ints Z, and slices what it needs)
# Z[:NB]: the counts, then where each region starts (in F, then in Z)
B_J, B_U, B_CAP, B_ROWS = 0, 1, 2, 3
B_X, B_Q, B_JF, B_UF, B_HF, B_RTH, B_IN, B_OUT, B_SCR = 4, 5, 6, 7, 8, 9, 10, 11, 12
B_C, B_JI, B_UI, B_HI, B_RT, B_TS = 13, 14, 15, 16, 17, 18
B_STOP_J, B_STOP_I = 19, 20  # where ``unit_joints`` stopped (not DONE)
NB = 21
NSCR = 8  # F's scratch: a sample staged (≥ 6), a row out (4)
#: samples of ∫ω dt a unit keeps for the swap check (≥ the camera's latency)
RING = 96
# per joint, floats: c_p, c_d, c_0 (C_P …), Eq. 2 of its rate [θ_g, ω̃ held], a
# camera frame's own (y, y²/S)
JF_COEF, JF_G, JF_OWN = 0, 3, 5
NJF = 7
# per joint, ints: the history's span (ns), Eq. 2's last time (−1: none), its
# unit (distal; a hinge joint: its own), its proximal unit (−1: none), the
# supervisor's next bookkeeping (ns), stepped with its unit's samples (1)
JI_HISTORY_NS, JI_G_T, JI_UNIT, JI_PROXIMAL, JI_DUE, JI_STEP = 0, 1, 2, 3, 4, 5
NJI = 6
#: a proximal unit's latest input rows kept (their times and PHI, VAR, RATE), so
#: that a joint combines each distal sample with the proximal's at or before its
#: time (``joint_steps``; docs/contract.md §1.3): the span a distal sample can
#: lag its proximal's newest (its batch, its bus; 256 ms at 1 kHz)
PAST = 256
# per unit, floats: its parameters (``unit_row``), its latest inputs (PHI …),
# Eq. 2 of its rate for the swap check [∫ω dt, ω held], its past rows (PAST × 3)
UF_UP, UF_LATEST, UF_G, UF_PAST = 0, NUP, NUP + 3, NUP + 5
NUF = UF_PAST + 3 * PAST
# per unit, ints: its inputs from Eq. 3-5 here (1) or given, the ring on (1),
# Eq. 2's last time (−1: none), entries in the ring, the ring's next slot, its
# past rows kept (1: it is a joint's proximal), how many, their times (PAST)
UI_EQ35, UI_RING, UI_G_T, UI_RING_N, UI_RING_NEXT = 0, 1, 2, 3, 4
UI_PAST, UI_PAST_N, UI_PAST_T = 5, 6, 7
NUI = UI_PAST_T + PAST
# what ``unit_joints`` answers
DONE, BOOKKEEP, HISTORY_FULL = 0, 1, 2


# --- Eq. 1 -----------------------------------------------------------------------------------


@compiled
def eq1_angle(p1: F64, p2: F64) -> float:
    """Eq. 1: θ = arccos(p1·p2 / (|p1||p2|)) of two 3-vectors (NaN when one
    has no length; the cosine clipped to [−1, 1])."""
    n = math.sqrt(p1[0] * p1[0] + p1[1] * p1[1] + p1[2] * p1[2]) * math.sqrt(
        p2[0] * p2[0] + p2[1] * p2[1] + p2[2] * p2[2]
    )
    if n <= 1e-12:
        return math.nan
    cos = (p1[0] * p2[0] + p1[1] * p2[1] + p1[2] * p2[2]) / n
    return math.acos(min(max(cos, -1.0), 1.0))


@compiled
def signed_in_plane(p1: F64, p2: F64, normal: F64, out: F64) -> None:
    """Eq. 1 on each row's p1, p2 projected onto the plane ⟂ its ``normal``
    (a unit vector), signed positive when p1 turns to p2 about the normal
    (right hand); rows of n × 3 arrays, NaN where a projection has no length."""
    a = np.empty(3)
    b = np.empty(3)
    for i in range(p1.shape[0]):
        n = normal[i]
        da = p1[i, 0] * n[0] + p1[i, 1] * n[1] + p1[i, 2] * n[2]
        db = p2[i, 0] * n[0] + p2[i, 1] * n[1] + p2[i, 2] * n[2]
        for k in range(3):
            a[k] = p1[i, k] - n[k] * da
            b[k] = p2[i, k] - n[k] * db
        th = eq1_angle(a, b)
        # the sign: (a × b)·n
        turn = (
            (a[1] * b[2] - a[2] * b[1]) * n[0]
            + (a[2] * b[0] - a[0] * b[2]) * n[1]
            + (a[0] * b[1] - a[1] * b[0]) * n[2]
        )
        out[i] = th if turn >= 0.0 else -th


# --- Eq. 2-5 and the joint combination, per element ------------------------------------------


@compiled
def eq2_step(theta: float, rate: float, T: float) -> float:
    """Eq. 2 over one interval: θ_g + ω̃·T (the rate of the sample that opens it)."""
    return theta + rate * T


@compiled
def eq3_alpha(f_along: float, f_normal: float, g: float, alpha: float) -> float:
    """Eq. 3, the paper's form: θ_a = α·arccos(f_x/|g|) + (1−α)·arcsin(f_z/|g|),
    the arguments clipped to [−1, 1] (a ±2 % scale error must not give NaN),
    the arccos signed by f_normal (arccos alone cannot tell +φ from −φ)."""
    ca = min(max(f_along / g, -1.0), 1.0)
    cn = min(max(f_normal / g, -1.0), 1.0)
    ac = math.acos(ca)
    if f_normal < 0.0:
        ac = -ac
    return alpha * ac + (1.0 - alpha) * math.asin(cn)


@compiled
def eq3_atan2(f_along: float, f_normal: float) -> float:
    """Eq. 3 in its atan2 form: φ = atan2(f_normal, f_along), exact for any φ
    when only gravity acts."""
    return math.atan2(f_normal, f_along)


@compiled
def eq5_residual(fx: float, fy: float, fz: float, g: float) -> float:
    """Eq. 5: r_i(f) = (|g| − |f|) / |g|."""
    return (g - math.sqrt(fx * fx + fy * fy + fz * fz)) / g


@compiled
def eq4_variance(ri: float, r: float, lam: float, beta: float) -> float:
    """Eq. 4: r(f) = r + λ·(exp(β·|r_i(f)|) − 1)/exp(β), the exponent capped at
    EXP_CAP."""
    return r + lam * (math.exp(min(beta * abs(ri), EXP_CAP)) - 1.0) / math.exp(beta)


@compiled
def joint_combination(c_p: float, x_p: float, c_d: float, x_d: float, c_0: float) -> float:
    """A joint from its two segments (docs/contract.md §1): θ = c_p·φ_p + c_d·φ_d + c_0;
    with c_0 = 0 the joint's rate from the units' rates. A segment without a
    unit (the upright trunk, an inclination) has x_p = 0."""
    return c_p * x_p + c_d * x_d + c_0


@compiled
def joint_variance(c_p: float, r_p: float, c_d: float, r_d: float) -> float:
    """The variance of ``joint_combination`` of two independent angles."""
    return c_p * c_p * r_p + c_d * c_d * r_d


# --- a unit's columns -----------------------------------------------------------------------


@compiled
def unit_row(up: F64, fx: float, fy: float, fz: float, wx: float, wy: float, wz: float,
             out: F64) -> None:  # fmt: skip
    """A unit's inputs to the fusion from one sample (f, ω): its segment's
    inclination φ (Eq. 3 on the projections of f on the segment's along and
    normal axes), the variance r(f) (Eq. 5, Eq. 4) and the rate ω about its
    rotation axis, into ``out`` (PHI, VAR, RATE). ``up``: the unit's
    parameters (``unit_params``: the along, normal and rotation unit vectors
    at UP_ALONG …, a signed sensor axis being a unit vector: the projection is
    the component, exactly; then α, the atan2 form (1) or the paper's (0), |g|,
    r, λ, β at UP_PARAMS + U_*)."""
    a, nm, rot, p = UP_ALONG, UP_NORMAL, UP_ROTATION, UP_PARAMS
    g = up[p + U_G]
    f_along = up[a] * fx + up[a + 1] * fy + up[a + 2] * fz
    f_normal = up[nm] * fx + up[nm + 1] * fy + up[nm + 2] * fz
    if up[p + U_ATAN2] != 0.0:
        out[PHI] = eq3_atan2(f_along, f_normal)
    else:
        out[PHI] = eq3_alpha(f_along, f_normal, g, up[p + U_ALPHA])
    out[VAR] = eq4_variance(
        eq5_residual(fx, fy, fz, g), up[p + U_R], up[p + U_LAMBDA], up[p + U_BETA]
    )
    out[RATE] = up[rot] * wx + up[rot + 1] * wy + up[rot + 2] * wz


@compiled
def unit_columns(acc: F64, gyr: F64, up: F64, out: F64) -> None:
    """``unit_row`` of each sample: rows of ``acc``, ``gyr`` (n × 3) into the
    rows of ``out`` (n × 3)."""
    for i in range(acc.shape[0]):
        unit_row(up, acc[i, 0], acc[i, 1], acc[i, 2], gyr[i, 0], gyr[i, 1], gyr[i, 2], out[i])


@compiled
def unit_one(up: F64, fx: float, fy: float, fz: float, wx: float, wy: float, wz: float,
             out: F64) -> None:  # fmt: skip
    """``unit_row`` of one sample (the caller's scalars: no arrays to build)."""
    unit_row(up, fx, fy, fz, wx, wy, wz, out)


def unit_params(along: Any, normal: Any, rotation: Any, p: Any) -> F64:
    """A unit's parameters for ``unit_row``: its three axes, then Eq. 3-5's (U_*)."""
    return np.concatenate([along, normal, rotation, p]).astype(np.float64)


@compiled
def eq2_sample(g_f: F64, g_t: I64, t: int, rate: float) -> float:
    """Eq. 2 up to a new sample at ``t``, whose ``rate`` is held from it on;
    returns θ_g at ``t``. The integral's state: ``g_f`` = [θ_g, ω̃ held],
    ``g_t`` = [time of the last sample] (−1: none yet)."""
    if g_t[0] >= 0:
        g_f[0] = eq2_step(g_f[0], g_f[1], (t - g_t[0]) * 1e-9)
    g_t[0] = t
    g_f[1] = rate
    return float(g_f[0])


@compiled
def eq2_integral(ts: I64, rates: F64, g_f: F64, g_t: I64, out: F64) -> None:
    """Eq. 2 over consecutive samples: ``out[i]`` = θ_g at ``ts[i]``."""
    for i in range(ts.shape[0]):
        out[i] = eq2_sample(g_f, g_t, ts[i], rates[i])


# --- the filter -------------------------------------------------------------------------------


@compiled
def wrap(y: float) -> float:
    """An angle's innovation taken modulo a turn, into [−π, π]."""
    if -math.pi <= y <= math.pi:
        return y
    return y - TAU * float(np.rint(y / TAU))


@compiled
def eq6_predict(x: F64, T: float, q_th: float, q_b: float, q_e: float) -> None:
    """Eq. 6: θ⁽ᵏ⁾ = θ⁽ᵏ⁻¹⁾ + (ω̃⁽ᵏ⁻¹⁾ − b_ω⁽ᵏ⁻¹⁾)·T (Eq. 2 with the bias taken
    off), b_ω and e_θ random walks: P⁻ = F P Fᵀ + diag(q_θ, q_b, q_e)·T."""
    x[TH] = eq2_step(x[TH], x[W] - x[B], T)
    p01, p11 = x[P01], x[P11]
    x[P00] += T * (T * p11 - 2.0 * p01 + q_th)
    x[P01] = p01 - T * p11
    x[P02] -= T * x[P12]
    x[P11] = p11 + q_b * T
    x[P22] += q_e * T


@compiled
def innovation(x: F64, h: float, z: float, r: float) -> tuple[float, float]:
    """A scalar measurement z of H x with H = [1, 0, h] (the accelerometer:
    h = −1, it measures θ − e_θ; the camera: h = 0) and variance R = r:
    (y, S) = (z − H x wrapped, H P Hᵀ + R)."""
    v0 = x[P00] + h * x[P02]
    v2 = x[P02] + h * x[P22]
    return wrap(z - x[TH] - h * x[E]), v0 + h * v2 + r


@compiled
def correct(x: F64, h: float, y: float, S: float, hold_b: bool, hold_e: bool) -> float:
    """The correction with H = [1, 0, h]: x += K y, P ← (I−KH)P(I−KH)ᵀ + K R Kᵀ,
    K = P Hᵀ / S with a held state's gain zeroed (the consider update; with
    nothing held it is the optimal P − K H P). Returns k_θ."""
    v0 = x[P00] + h * x[P02]
    v1 = x[P01] + h * x[P12]
    v2 = x[P02] + h * x[P22]
    k0 = v0 / S
    k1 = 0.0 if hold_b else v1 / S
    k2 = 0.0 if hold_e else v2 / S
    x[TH] += k0 * y
    x[B] += k1 * y
    x[E] += k2 * y
    # P − k vᵀ − v kᵀ + S k kᵀ, the six entries of the symmetric matrix
    x[P00] += k0 * (S * k0 - 2.0 * v0)
    x[P01] += S * k0 * k1 - k0 * v1 - v0 * k1
    x[P02] += S * k0 * k2 - k0 * v2 - v0 * k2
    x[P11] += k1 * (S * k1 - 2.0 * v1)
    x[P12] += S * k1 * k2 - k1 * v2 - v1 * k2
    x[P22] += k2 * (S * k2 - 2.0 * v2)
    return float(k0)


@compiled
def filter_entry(
    x: F64, c: I64, q: F64, t: int, kind: int, mode: int, w: float, z: float, r: float
) -> int:
    """One history entry stepped from the current state, in its ``mode``:
    Eq. 6 up to ``t``, then the entry's correction. A sample's rate ``w`` is
    held from it on; a camera frame is refused when its y²/S exceeds the
    mode's gate (the innovation gate). Returns the entry's kind (a camera
    frame's decided again)."""
    T = (t - c[T_NS]) * 1e-9
    if T > 0.0:
        eq6_predict(x, T, q[mode, Q_TH], q[mode, Q_B], q[mode, Q_E])
        c[T_NS] = t
    hold_b, hold_e = q[mode, HOLD_B] != 0.0, q[mode, HOLD_E] != 0.0
    if kind in (K_IMU, K_PREDICT):
        x[W] = w
        if kind == K_IMU:
            y, S = innovation(x, -1.0, z, r)
            x[PULL] += correct(x, -1.0, y, S, hold_b, hold_e) * y
            x[LAST_Y], x[LAST_NIS], x[LAST_R] = y, y * y / S, r
            c[REJECTED] = 0
        return kind
    if kind in (K_CAMERA, K_CAMERA_REFUSED):
        y, S = innovation(x, 0.0, z, r)
        x[LAST_Y], x[LAST_NIS], x[LAST_R] = y, y * y / S, r
        if y * y / S > q[mode, GATE]:
            c[REJECTED] = 1
            return K_CAMERA_REFUSED
        correct(x, 0.0, y, S, hold_b, hold_e)
        c[REJECTED] = 0
        return K_CAMERA
    return kind


@compiled
def _keep_state(x: F64, c: I64, h_i: I64, h_f: F64, k: int) -> None:
    h_i[k, H_T_AFTER] = c[T_NS]
    h_f[k, H_AFTER:] = x[:NS]


@compiled
def _restore_state(x: F64, c: I64, h_i: I64, h_f: F64, k: int) -> None:
    c[T_NS] = h_i[k, H_T_AFTER]
    x[:NS] = h_f[k, H_AFTER:]


@compiled
def _put(
    h_i: I64, h_f: F64, k: int, t: int, kind: int, mode: int, w: float, z: float, r: float
) -> None:
    h_i[k, H_T], h_i[k, H_KIND], h_i[k, H_MODE] = t, kind, mode
    h_f[k, H_W], h_f[k, H_Z], h_f[k, H_R] = w, z, r


@compiled
def filter_scan(x: F64, c: I64, h_i: I64, h_f: F64, q: F64, lo: int) -> None:
    """Step the history entries from ``lo`` on from the current state, each in
    its own mode (a camera frame decided again), keeping the state after each:
    the replay after a late frame or an initialisation."""
    for k in range(lo, c[N_HIST]):
        kind = filter_entry(x, c, q, h_i[k, H_T], h_i[k, H_KIND], h_i[k, H_MODE],
                            h_f[k, H_W], h_f[k, H_Z], h_f[k, H_R])  # fmt: skip
        h_i[k, H_KIND] = kind
        _keep_state(x, c, h_i, h_f, k)


@compiled
def trim(c: I64, h_i: I64, h_f: F64, limit: int, keep_base: bool) -> None:
    """Drop history entries before ``limit``. ``keep_base``: keep the last entry
    at or before it, the state a frame captured at ``limit`` rolls back to."""
    n = c[N_HIST]
    k = 0
    while k < n and h_i[k, H_T] < limit:
        k += 1
    if keep_base and k > 0 and (k == n or h_i[k, H_T] > limit):
        k -= 1
    if k == 0:
        return
    for j in range(n - k):
        h_i[j] = h_i[j + k]
        h_f[j] = h_f[j + k]
    c[N_HIST] = n - k


@compiled
def _room(c: I64, h_i: I64, h_f: F64, history_ns: int) -> bool:
    """Room for one more entry: what no frame can reach any more goes first."""
    if c[N_HIST] < h_i.shape[0]:
        return True
    if c[READY]:
        trim(c, h_i, h_f, c[T_NS] - history_ns, True)
    return bool(c[N_HIST] < h_i.shape[0])


@compiled
def _append_sample(
    x: F64, c: I64, h_i: I64, h_f: F64, q: F64, history_ns: int, t: int, kind: int, w: float,
    z: float, r: float,
) -> bool:  # fmt: skip
    """A new sample: into the history, stepped when the filter is ready (else
    only its rate held, and history older than ``history_ns`` dropped). False:
    the history is full (nothing done; kalman.JointFilter.grow)."""
    if not _room(c, h_i, h_f, history_ns):
        return False
    n = c[N_HIST]
    mode = c[MODE]
    _put(h_i, h_f, n, t, kind, mode, w, z, r)
    c[N_HIST] = n + 1
    if c[READY]:
        filter_entry(x, c, q, t, kind, mode, w, z, r)
        _keep_state(x, c, h_i, h_f, n)
    else:
        x[W] = w
        if h_i[0, H_T] < t - history_ns:
            trim(c, h_i, h_f, t - history_ns, False)
    return True


@compiled
def _trim_due(c: I64, h_i: I64, h_f: F64, history_ns: int) -> None:
    """Trim amortised: only once the history spans twice ``history_ns``
    (``filter_camera`` decides what is too late as if trimmed at every step)."""
    if c[READY] and c[N_HIST] > 0 and h_i[0, H_T] < c[T_NS] - 2 * history_ns:
        trim(c, h_i, h_f, c[T_NS] - history_ns, True)


@compiled
def filter_steps(
    x: F64, c: I64, h_i: I64, h_f: F64, q: F64, history_ns: int, ts: I64 | tuple[int, ...],
    samples: Rows3, lo: int, out: F64,
) -> int:  # fmt: skip
    """New samples ``lo:`` of one joint's filter, in its current mode (arrays,
    or for one sample tuples as the caller has them): ``samples[i]`` = the rate
    ω̃, the accelerometer angle z (NaN: no correction) and its variance r
    (S_W, S_Z, S_R); ``out[i]`` = θ, P_θθ, y, NIS after sample i. Returns
    where it stopped: ``len(ts)``, or earlier when the history is full."""
    for i in range(lo, len(ts)):
        sample = samples[i]
        w, z, r = sample[S_W], sample[S_Z], sample[S_R]
        kind = K_PREDICT if math.isnan(z) else K_IMU
        if not _append_sample(x, c, h_i, h_f, q, history_ns, ts[i], kind, w, z, r):
            return i
        out[i, 0], out[i, 1], out[i, 2], out[i, 3] = x[TH], x[P00], x[LAST_Y], x[LAST_NIS]
    _trim_due(c, h_i, h_f, history_ns)
    return len(ts)


@compiled
def past_row(past_t: I64, n: int, t: int, k: int) -> int:
    """The index of the last of a unit's ``n`` past rows (times ``past_t``,
    ascending) at or before ``t``, searched from ``k`` on (a cursor: the
    times a scan asks for ascend; −1: from a search); the oldest when ``t``
    is before them all."""
    if k < 0:  # from the newest back: it is the one, or a few before it
        k = n - 1
        while k > 0 and past_t[k] > t:
            k -= 1
        return max(k, 0)
    while k + 1 < n and past_t[k + 1] <= t:
        k += 1
    return k


@compiled
def joint_steps(
    x: F64, c: I64, h_i: I64, h_f: F64, q: F64, history_ns: int, ts: I64, inputs: F64,
    lo: int, hi: int, past_t: I64, past: F64, n_past: int, coef: F64, g_f: F64, g_t: I64,
    rows: F64,
) -> int:  # fmt: skip
    """One joint over samples ``lo:hi`` of its distal unit's ``inputs`` (rows
    of φ, r, ω: ``unit_columns``), each with the proximal unit's row at or
    before its time (its ``n_past`` past rows ``past`` at times ``past_t``:
    the same instant, or its latest held while it has none later; one row
    of zeros without a proximal unit): the joint combination (``coef``:
    c_p, c_d, c_0) of the angles, rates and variances, Eq. 2 of the joint's
    rate, the filter (Eq. 6 and the accelerometer correction, when ready).
    ``rows[i]``: θ_g, θ_a, r, θ (NaN: not ready), P_θθ, y, NIS (see ROW_*).
    Returns where it stopped: ``hi``, or earlier when the history is full."""
    c_p, c_d, c_0 = coef[C_P], coef[C_D], coef[C_0]
    k = -1
    for i in range(lo, hi):
        k = past_row(past_t, n_past, ts[i], k)
        proximal = past[k]
        theta_a = joint_combination(c_p, proximal[PHI], c_d, inputs[i, PHI], c_0)
        rate = joint_combination(c_p, proximal[RATE], c_d, inputs[i, RATE], 0.0)
        r_j = joint_variance(c_p, proximal[VAR], c_d, inputs[i, VAR])
        if not _append_sample(x, c, h_i, h_f, q, history_ns, ts[i], K_IMU, rate, theta_a, r_j):
            return i
        rows[i, ROW_GYRO] = eq2_sample(g_f, g_t, ts[i], rate)
        rows[i, ROW_ACCEL], rows[i, ROW_R] = theta_a, r_j
        rows[i, ROW_THETA] = x[TH] if c[READY] else np.nan
        rows[i, ROW_P], rows[i, ROW_Y], rows[i, ROW_NIS] = x[P00], x[LAST_Y], x[LAST_NIS]
    _trim_due(c, h_i, h_f, history_ns)
    return hi


@compiled
def filter_camera(
    x: F64, c: I64, h_i: I64, h_f: F64, q: F64, history_ns: int, t: int, z: float, r: float,
    own: F64,
) -> int:  # fmt: skip
    """A camera angle captured at ``t`` (a ready filter; the history must have
    room for one more entry). On time (not before the filter's time): fused or
    refused there. Late: the state rolls back to the entry at or before ``t``,
    the frame is decided there and the later entries are stepped again, so a
    late frame gives what an on-time one would have. Older than
    ``history_ns`` before the filter's time: TOO_LATE. No room in the history:
    FULL, nothing done. ``own`` = the frame's (y, y²/S)."""
    if not _room(c, h_i, h_f, history_ns):
        return FULL
    n = c[N_HIST]
    k = n  # where the entry goes
    if t < c[T_NS]:
        times = h_i[:n, H_T]
        base = int(np.searchsorted(times, c[T_NS] - history_ns, side="right")) - 1
        first = times[base] if base >= 0 else times[0]
        k = int(np.searchsorted(times, t, side="right"))
        if n == 0 or t < first or k == 0:
            return TOO_LATE
        _restore_state(x, c, h_i, h_f, k - 1)
        for j in range(n, k, -1):  # room at k
            h_i[j] = h_i[j - 1]
            h_f[j] = h_f[j - 1]
    mode = c[MODE]
    _put(h_i, h_f, k, t, K_CAMERA, mode, 0.0, z, r)
    c[N_HIST] = n + 1
    kind = filter_entry(x, c, q, t, K_CAMERA, mode, 0.0, z, r)
    own[0], own[1] = x[LAST_Y], x[LAST_NIS]
    h_i[k, H_KIND] = kind
    _keep_state(x, c, h_i, h_f, k)
    filter_scan(x, c, h_i, h_f, q, k + 1)
    return FUSED if kind == K_CAMERA else REFUSED


@compiled
def filter_initialise(
    x: F64, c: I64, h_i: I64, h_f: F64, q: F64,
    t: int, theta: float, p_theta: float, b: float, p_b: float, e: float, p_e: float, w: float,
) -> None:  # fmt: skip
    """θ and its variance from the camera or the resting pose at ``t``; b_ω,
    e_θ and theirs from the last calibration. The rate in force at ``t`` is
    the last sample's at or before it (else ``w``, NaN: the one held). Entries
    after ``t`` are stepped again from this state; the history before it goes
    (the history must have room for one more entry)."""
    n = c[N_HIST]
    w0 = x[W] if math.isnan(w) else w
    later = n
    for k in range(n):
        if h_i[k, H_T] > t:
            later = k
            break
        if h_i[k, H_KIND] == K_IMU or h_i[k, H_KIND] == K_PREDICT:
            w0 = h_f[k, H_W]
    x[:] = 0.0
    x[TH], x[B], x[E], x[W] = theta, b, e, w0
    x[P00], x[P11], x[P22] = p_theta, p_b, p_e
    c[T_NS], c[READY], c[REJECTED] = t, 1, 0
    for j in range(n - later):  # the later entries to 1..
        h_i[1 + j] = h_i[later + j]
        h_f[1 + j] = h_f[later + j]
    _put(h_i, h_f, 0, t, K_INIT, c[MODE], w0, 0.0, 0.0)
    _keep_state(x, c, h_i, h_f, 0)
    c[N_HIST] = 1 + n - later
    filter_scan(x, c, h_i, h_f, q, 1)


# --- the bank's entry points: one call per unit-sample, per batch, per frame --------------


@compiled
def bank_filter(F: F64, Z: I64, j: int) -> tuple[F64, I64, I64, F64, F64]:
    """Joint ``j``'s filter in the bank: its x, c, h_i, h_f and q (views)."""
    cap = Z[B_CAP]
    x0, c0, q0 = Z[B_X] + j * NX, Z[B_C] + j * NC, Z[B_Q] + j * 4 * NQ
    hi0, hf0 = Z[B_HI] + j * cap * NHI, Z[B_HF] + j * cap * NHF
    h_i = Z[hi0 : hi0 + cap * NHI].reshape(cap, NHI)
    h_f = F[hf0 : hf0 + cap * NHF].reshape(cap, NHF)
    return F[x0 : x0 + NX], Z[c0 : c0 + NC], h_i, h_f, F[q0 : q0 + 4 * NQ].reshape(4, NQ)


@compiled
def _joint_rows(F: F64, Z: I64, j: int) -> F64:
    """Joint ``j``'s rows out (B_ROWS × NROW)."""
    rows = Z[B_ROWS]
    o = Z[B_OUT] + j * rows * NROW
    return F[o : o + rows * NROW].reshape(rows, NROW)


@compiled
def _unit_inputs_rows(F: F64, Z: I64, u: int) -> F64:
    """Unit ``u``'s inputs to the fusion (B_ROWS × 3: PHI, VAR, RATE)."""
    rows = Z[B_ROWS]
    o = Z[B_IN] + u * rows * 3
    return F[o : o + rows * 3].reshape(rows, 3)


@compiled
def past_append(past: F64, past_t: I64, count: I64, ts: I64, rows: F64, n: int) -> None:
    """A unit's new rows ``rows[:n]`` (times ``ts``) after its past ones
    (``count[0]`` of them, oldest first); when full, the newest half kept."""
    size = past_t.shape[0]
    keep = min(n, size)
    end = count[0]
    if end + keep > size:
        live = min(end, size // 2, size - keep)
        for k in range(live):
            past_t[k] = past_t[end - live + k]
            past[k] = past[end - live + k]
        end = live
    for k in range(keep):
        past_t[end + k] = ts[n - keep + k]
        past[end + k] = rows[n - keep + k]
    count[0] = end + keep


@compiled
def unit_inputs(F: F64, Z: I64, u: int, ts: I64, acc: F64, gyr: F64) -> None:
    """Unit ``u``'s new samples (``ts``; ``acc``, ``gyr`` n × 3): its inputs to
    the fusion (``unit_row``; a unit whose inputs come from elsewhere has them
    in place already), its latest row, and Eq. 2 of its rate into the swap
    check's ring."""
    n = ts.shape[0]
    uf, ui = Z[B_UF] + u * NUF, Z[B_UI] + u * NUI
    up = F[uf + UF_UP : uf + UF_UP + NUP]
    inputs = _unit_inputs_rows(F, Z, u)
    if Z[ui + UI_EQ35]:
        for i in range(n):
            unit_row(up, acc[i, 0], acc[i, 1], acc[i, 2], gyr[i, 0], gyr[i, 1], gyr[i, 2],
                     inputs[i])  # fmt: skip
    F[uf + UF_LATEST : uf + UF_LATEST + 3] = inputs[n - 1]
    if Z[ui + UI_PAST]:
        past_append(F[uf + UF_PAST : uf + NUF].reshape(PAST, 3),
                    Z[ui + UI_PAST_T : ui + NUI], Z[ui + UI_PAST_N : ui + UI_PAST_N + 1], ts,
                    inputs, n)  # fmt: skip
    if Z[ui + UI_RING]:
        g_f, g_t = F[uf + UF_G : uf + UF_G + 2], Z[ui + UI_G_T : ui + UI_G_T + 1]
        r0 = Z[B_RT] + u * RING
        rf0 = Z[B_RTH] + u * RING
        for i in range(n):
            th = eq2_sample(g_f, g_t, ts[i], inputs[i, RATE])
            k = Z[ui + UI_RING_NEXT]
            Z[r0 + k], F[rf0 + k] = ts[i], th
            Z[ui + UI_RING_NEXT] = (k + 1) % RING
            if Z[ui + UI_RING_N] < RING:
                Z[ui + UI_RING_N] += 1


@compiled
def unit_joints(F: F64, Z: I64, u: int, ts: I64, lo: int, hi: int, k0: int, i0: int) -> int:
    """The joints stepped with unit ``u``'s samples ``lo:hi`` (JI_UNIT = u,
    JI_STEP on), each in its filter's current mode, from joint ``k0``'s
    sample ``i0`` on (a resumption; fresh: 0, lo): ``joint_steps`` with the
    proximal unit's past inputs (at or before each sample's time), in runs
    that end at the sample at or after the joint's next bookkeeping (JI_DUE)
    when its filter is ready.
    Returns DONE, or BOOKKEEP (the joint's bookkeeping is due after sample
    Z[B_STOP_I] − 1) or HISTORY_FULL (grow, then resume at Z[B_STOP_I]), the
    joint Z[B_STOP_J]."""
    inputs = _unit_inputs_rows(F, Z, u)
    none_t, none = np.zeros(1, dtype=np.int64), np.zeros((1, 3))
    for j in range(k0, Z[B_J]):
        ji, jf = Z[B_JI] + j * NJI, Z[B_JF] + j * NJF
        if Z[ji + JI_UNIT] != u or not Z[ji + JI_STEP]:
            continue
        x, c, h_i, h_f, q = bank_filter(F, Z, j)
        p = Z[ji + JI_PROXIMAL]
        past_t, past, n_past = none_t, none, 1
        if p >= 0:  # the proximal's past rows (``unit_inputs``)
            uf, ui = Z[B_UF] + p * NUF, Z[B_UI] + p * NUI
            past = F[uf + UF_PAST : uf + NUF].reshape(PAST, 3)
            past_t, n_past = Z[ui + UI_PAST_T : ui + NUI], Z[ui + UI_PAST_N]
        coef, g_f = F[jf + JF_COEF : jf + JF_COEF + 3], F[jf + JF_G : jf + JF_G + 2]
        g_t = Z[ji + JI_G_T : ji + JI_G_T + 1]
        rows, history_ns, due = _joint_rows(F, Z, j), Z[ji + JI_HISTORY_NS], Z[ji + JI_DUE]
        a = i0 if j == k0 else lo
        while a < hi:
            e = hi
            if c[READY] and hi - a > 1:  # up to the first sample at or after the bookkeeping
                e = int(np.searchsorted(ts[a : hi - 1], due, side="left")) + a + 1
            done = joint_steps(x, c, h_i, h_f, q, history_ns, ts, inputs, a, e, past_t, past,
                               n_past, coef, g_f, g_t, rows)  # fmt: skip
            if done < e:
                Z[B_STOP_J], Z[B_STOP_I] = j, done
                return HISTORY_FULL
            if c[READY] and ts[e - 1] >= due:
                Z[B_STOP_J], Z[B_STOP_I] = j, e
                return BOOKKEEP
            a = e
    return DONE


@compiled
def unit_sample(F: F64, Z: I64, u: int, t: int, fx: float, fy: float, fz: float, wx: float,
                wy: float, wz: float) -> int:  # fmt: skip
    """One sample of unit ``u`` (a batch of one, from the caller's scalars):
    ``unit_inputs`` then ``unit_joints``, in one call. Its time stays at
    Z[B_TS], for a resumption."""
    s, t0 = Z[B_SCR], Z[B_TS]
    F[s], F[s + 1], F[s + 2], F[s + 3], F[s + 4], F[s + 5] = fx, fy, fz, wx, wy, wz
    Z[t0] = t
    ts = Z[t0 : t0 + 1]
    unit_inputs(F, Z, u, ts, F[s : s + 3].reshape(1, 3), F[s + 3 : s + 6].reshape(1, 3))
    return unit_joints(F, Z, u, ts, 0, 1, 0, 0)


@compiled
def bank_steps(F: F64, Z: I64, j: int, ts: I64, samples: F64, lo: int, out: F64) -> int:
    """``filter_steps`` of joint ``j``'s filter."""
    x, c, h_i, h_f, q = bank_filter(F, Z, j)
    history_ns = Z[Z[B_JI] + j * NJI + JI_HISTORY_NS]
    return filter_steps(x, c, h_i, h_f, q, history_ns, ts, samples, lo, out)


@compiled
def bank_step(F: F64, Z: I64, j: int, t: int, w: float, z: float, r: float) -> int:
    """``filter_steps`` of one sample (the caller's scalars), its row out at
    F[B_SCR + 3:]; 0: the history was full, nothing done."""
    s, t0 = Z[B_SCR], Z[B_TS]
    F[s], F[s + 1], F[s + 2] = w, z, r
    Z[t0] = t
    out = F[s + 3 : s + 7].reshape(1, 4)
    return bank_steps(F, Z, j, Z[t0 : t0 + 1], F[s : s + 3].reshape(1, 3), 0, out)


@compiled
def bank_camera(F: F64, Z: I64, j: int, t: int, z: float, r: float) -> int:
    """``filter_camera`` of joint ``j``'s filter, its own (y, y²/S) at JF_OWN."""
    x, c, h_i, h_f, q = bank_filter(F, Z, j)
    history_ns = Z[Z[B_JI] + j * NJI + JI_HISTORY_NS]
    o = Z[B_JF] + j * NJF + JF_OWN
    return filter_camera(x, c, h_i, h_f, q, history_ns, t, z, r, F[o : o + 2])


@compiled
def bank_initialise(
    F: F64, Z: I64, j: int, t: int, theta: float, p_theta: float, b: float, p_b: float,
    e: float, p_e: float, w: float,
) -> None:  # fmt: skip
    """``filter_initialise`` of joint ``j``'s filter."""
    x, c, h_i, h_f, q = bank_filter(F, Z, j)
    filter_initialise(x, c, h_i, h_f, q, t, theta, p_theta, b, p_b, e, p_e, w)


def bank_arrays(joints: int, units: int, cap: int, rows: int) -> tuple[F64, I64]:
    """A bank's F and Z for ``joints`` filters with room for ``cap`` history
    entries each, ``units`` units, and ``rows`` samples per call: zeros, the
    regions laid out in Z's header (B_*), every time −1 (none yet)."""
    f_sizes = ((B_X, joints * NX), (B_Q, joints * 4 * NQ), (B_JF, joints * NJF),
               (B_UF, units * NUF), (B_HF, joints * cap * NHF), (B_RTH, units * RING),
               (B_IN, units * rows * 3), (B_OUT, joints * rows * NROW), (B_SCR, NSCR))  # fmt: skip
    i_sizes = ((B_C, joints * NC), (B_JI, joints * NJI), (B_UI, units * NUI),
               (B_HI, joints * cap * NHI), (B_RT, units * RING), (B_TS, 1))  # fmt: skip
    head = np.zeros(NB, dtype=np.int64)
    head[B_J], head[B_U], head[B_CAP], head[B_ROWS] = joints, units, cap, rows
    nf = 0
    for k, size in f_sizes:
        head[k], nf = nf, nf + size
    ni = NB
    for k, size in i_sizes:
        head[k], ni = ni, ni + size
    F, Z = np.zeros(nf), np.zeros(ni, dtype=np.int64)
    Z[:NB] = head
    for j in range(joints):
        ji = head[B_JI] + j * NJI
        Z[ji + JI_G_T], Z[ji + JI_PROXIMAL], Z[ji + JI_DUE] = -1, -1, -1
    for u in range(units):
        Z[head[B_UI] + u * NUI + UI_G_T] = -1
    return F, Z


# --- the supervisor's decisions (the paper's experimental flow) ------------------------------


def present_until(last_frame_ns: int | None, alive: bool | None, timeout_ns: int) -> int:
    """The camera is present while the message time is at or before this (−1:
    absent): its liveliness not known gone and a frame captured within the
    timeout."""
    if alive is False or last_frame_ns is None:
        return -1
    return last_frame_ns + timeout_ns


def filter_mode(*, held: bool, calibrate: bool, calibrated: bool) -> int:
    """A joint's filter mode: HELD without online calibration; CALIBRATING
    while the camera is present and trusted for it (``calibrate``); else
    INERTIAL, or INERTIAL_UNCALIBRATED for a joint never calibrated (e_θ is
    unobservable from the accelerometer, b_ω is not)."""
    if held:
        return HELD
    if calibrate:
        return CALIBRATING
    return INERTIAL if calibrated else INERTIAL_UNCALIBRATED


def reinitialise(consecutive_rejects: int, max_rejects: int, lengths_ok: bool) -> bool:
    """Re-initialise θ from the camera after ``max_rejects`` refusals in a row
    by the innovation gate, the segment lengths consistent (the filter, not
    the camera, is then the one astray)."""
    return consecutive_rejects >= max_rejects and lengths_ok


def length_ok(length_m: float, learned_m: float, tolerance_m: float) -> bool:
    """A segment's length within the tolerance of the subject's learned length
    (a chair taken for a leg changes it: the paper's Fig. 1)."""
    return abs(length_m - learned_m) <= tolerance_m


def offset_moved(
    e: float, e_ref: float, *, var: float, ref_var: float, q_e: float, dt_s: float,
    n_sigma: float, min_rad: float,
) -> tuple[bool, float]:  # fmt: skip
    """Recalibration: e_θ beyond ``n_sigma`` of its random walk since the
    reference (and at least ``min_rad``) from it; (moved, the limit)."""
    lim = max(n_sigma * math.sqrt(q_e * dt_s + var + ref_var), min_rad)
    return abs(e - e_ref) > lim, lim


def pull_step(
    t_s: F64, pull: F64, theta: F64, split_s: float, scale_max: float
) -> tuple[float, float, float]:
    """In inertial mode (b_ω and e_θ held at a calibration) the accelerometer's
    pull on θ (Σ k_θ·y) is z − e_θ − ∫(ω − b_ω)dt: a ramp where the gyro's bias
    has moved since the calibration, a step where e_θ has (a displaced sensor).
    Before ``split_s`` it is fitted as a + b·t + s·θ: b is the residual bias,
    estimated against the accelerometer with e_θ held; s the gyro's scale
    error (|s| ≤ ``scale_max``), which makes the pull follow a repetition's
    excursions of θ. Returns (the mean departure of the pull after
    ``split_s`` from the fit, b, the time from the fit's centre to the later
    samples' centre): a drifting bias departs little, an offset step whole."""
    old, new = t_s <= split_s, t_s > split_s
    t0, th0 = float(t_s[old].mean()), float(theta[old].mean())
    dt, dth = t_s - t0, theta - th0
    cols = np.stack((np.ones(len(t_s)), dt, dth), axis=1)
    (a, b, s), *_ = np.linalg.lstsq(cols[old], pull[old], rcond=None)
    if abs(s) > scale_max:  # too little motion to tell it: bounded, a and b refitted
        s = math.copysign(scale_max, s)
        (a, b), *_ = np.linalg.lstsq(cols[old, :2], pull[old] - s * dth[old], rcond=None)
    step = float(np.mean(pull[new] - a - b * dt[new] - s * dth[new]))
    return step, float(b), float(dt[new].mean())


def along_step(t_s: F64, along: F64, split_s: float) -> tuple[float, float]:
    """In inertial mode, a hinge's accelerometer residual a'_p·j_p − a'_d·j_d
    (Olsson 2020; about 0 where the units sit as fitted, whatever the motion):
    (its mean after ``split_s`` less its mean before, its standard deviation
    before). A unit turned on its segment by δ out of the fitted plane ⟂ j
    steps it by up to |g|·sin δ: where θ_a sees little of the turn (a foot
    that stood still while its axis was fitted: j_d is then anywhere ⟂ its
    gravity), this sees the rest."""
    old = t_s <= split_s
    return float(along[~old].mean() - along[old].mean()), float(along[old].std())


def pull_moved(step: float, *, allowance: float, limit: float) -> bool:
    """In inertial mode: the accelerometer's pull on θ stepped (``step``, from
    ``pull_step``) by more than ``limit`` plus what a bias that changed since
    it was estimated gives (``allowance``): a displaced sensor while the camera
    is away."""
    return abs(step) - allowance > limit


def swap_residual(
    d_unit: F64, d_seg: F64, dt_s: F64, moving: NDArray[np.bool_], min_pairs: int
) -> float | None:
    """The unit-swap check: how well a camera segment's rotation ``d_seg``
    (Δφ over pairs of frames ``dt_s`` apart, NaN: not seen) explains a unit's
    gyro rotation ``d_unit`` (Δ∫ω): the median |Δ∫ω − Δφ − b·Δt| on the
    ``moving`` pairs, b the median (Δ∫ω − Δφ)/Δt of all pairs (the unit's
    own bias were it on that segment: a large bias must not make the right
    segment look wrong). None: fewer than ``min_pairs`` pairs to tell."""
    e = d_unit - d_seg
    seen = ~np.isnan(e)
    use = seen & moving
    if np.count_nonzero(use) < min_pairs:
        return None
    bias = float(np.median(e[seen] / dt_s[seen]))
    return float(np.median(np.abs(e[use] - bias * dt_s[use])))


def _warm_up() -> None:
    """Call every compiled entry point once on a batch of one, with the types
    the cores pass: numba loads each from its cache (or compiles it) and sets
    itself up now, at import, not on the first sample of a live stream (a
    stall there queues the bus's inputs and lets the adapter reorder them)."""
    t, f = np.zeros(1, dtype=np.int64), np.zeros(1)
    v3, axis = np.zeros((1, 3)), np.array([1.0, 0.0, 0.0])
    up = unit_params(axis, axis, axis, np.array([0.5, 1.0, 9.8, 0.1, 1.0, 1.0]))
    unit_columns(v3, v3, up, np.zeros((1, 3)))
    unit_one(up, 0.0, 0.0, 9.8, 0.0, 0.0, 0.0, np.zeros(3))
    eq2_integral(t, f, np.zeros(2), np.full(1, -1, dtype=np.int64), f)
    F, Z = bank_arrays(1, 1, 4, 1)
    F[Z[B_UF] : Z[B_UF] + NUP] = up
    Z[Z[B_UI] + UI_EQ35], Z[Z[B_UI] + UI_RING], Z[Z[B_JI] + JI_STEP] = 1, 1, 1
    Z[Z[B_UI] + UI_PAST] = 1
    F[Z[B_JF] + JF_COEF : Z[B_JF] + JF_COEF + 2] = 1.0  # r > 0: no S = 0
    bank_initialise(F, Z, 0, 0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, math.nan)
    bank_steps(F, Z, 0, t + 1, np.ones((1, 3)), 0, np.zeros((1, 4)))
    bank_step(F, Z, 0, 2, 0.0, 0.0, 1.0)
    unit_sample(F, Z, 0, 3, 0.0, 0.0, 9.8, 0.0, 0.0, 0.0)
    unit_inputs(F, Z, 0, t + 4, v3, v3)
    unit_joints(F, Z, 0, t + 4, 0, 1, 0, 0)
    bank_camera(F, Z, 0, 1, 0.0, 1.0)
    signed_in_plane(v3, v3, v3 + axis, f)
    eq1_angle(axis, axis)
    eq2_step(0.0, 0.0, 0.0)
    joint_combination(1.0, 0.0, 1.0, 0.0, 0.0)
    joint_variance(1.0, 0.0, 1.0, 0.0)
    eq4_variance(0.0, 1.0, 1.0, 1.0)
    eq5_residual(1.0, 0.0, 0.0, 1.0)


if not getattr(numba.config, "DISABLE_JIT", False):
    _warm_up()
# numba leaves about 10^5 Python objects behind, which every full collection
# of the garbage collector walks (50-100 ms: a stall of a live stream, the
# latency's p99): they are frozen, and the collector walks what comes later
gc.collect()
gc.freeze()
