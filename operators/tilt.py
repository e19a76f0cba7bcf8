"""Tilt filter: the paper's filter generalised to a unit that does not rotate
about one axis.

Input key ``jf/{site}/{subject}/imu/{unit}`` (ImuSample: ``acc_m_s2`` m/s²,
``gyr_rad_s`` rad/s, sensor frame), or ``imu/{unit}/batch`` (ImuBatch: the
same samples several per message, stepped one by one, docs/deviations.md 9); a
sample whose time is not after the last one stepped is refused and counted,
whichever key brings it. Output key
``jf/{site}/{subject}/angle/{joint}/fused`` (JointAngle, ``angle_rad``: the
inclination of the configured segment axis from the downward vertical,
``var_rad2`` its variance), where ``joint`` is ``{unit}_incl`` unless set; to
an ImuBatch the core answers one JointAngleBatch on ``angle/{joint}/fused/batch``
with the very values its samples give one by one.

Bó et al. (EMBC 2011) fuse, per joint and about one axis, the gyro angle
(Eq. 2, with the bias of Eq. 6 in the state) with the accelerometer angle
(Eq. 3), whose variance grows with the acceleration residual (Eq. 4, 5). Here
the angle becomes the direction of gravity in the sensor frame, so the unit
may turn about any axis:

- state x = [u, b]: u the unit "up" vector in the sensor frame (what the
  accelerometer reads at rest, divided by |g|), b the 3-axis gyro bias
  (random walk, as b_ω of Eq. 6);
- predict: u⁽ᵏ⁾ = exp(−[(ω̃ − b)·T]×) u⁽ᵏ⁻¹⁾, the 3-D form of Eq. 6 (a vector
  fixed in the world turns backwards in a turning sensor frame), T the real
  sample interval;
- correct: z = f/|f| with H = [I, 0] and R = r(f)·I, r(f) of Eq. 4 from an
  acceleration residual (``adaptive = false``: R = r·I).

The residual. The paper's Eq. 5, r_i(f) = (|g| − |f|)/|g| (``residual =
"magnitude"``), suits its Eq. 3, which divides f by |g|: there an acceleration
along gravity corrupts θ_a and changes |f|. Here z = f/|f| is normalised, so an
acceleration along gravity is harmless and the harmful one, across gravity,
barely changes |f| (|f| = √(g² + a²) ≈ g + a²/2g). On BROAD trial 02 the
per-sample direction error of f correlates with Eq. 5's |r_i| at 0.16 only.
``residual = "vector"`` takes the 3-D form of the same quantity, the
acceleration that is not gravity relative to gravity, against the predicted
gravity direction: r_i(f) = |f − |g|·u⁻|/|g| (it equals Eq. 5's |r_i| when f
is parallel to u⁻; correlation 0.73 on trial 02). ``residual_tau_s`` > 0
averages |r_i| over that time (exponentially, the real sample intervals)
before Eq. 4, so that the filter keeps distrusting the accelerometer through
a burst of motion rather than on its peaks only.

The accelerometer angle offset e_θ of the paper has no counterpart: the
gravity direction is measured without an axis set-up, so there is no
mounting offset to learn. An extended Kalman filter with renormalisation of u
after each correction; the process noise of u is tangential (gyro noise turns
u, it does not stretch it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import msgspec
import numpy as np
import numpy.typing as npt

from operators import method as m
from pipeline import keys
from pipeline.core import Core, Input, Outputs
from pipeline.messages import ImuBatch, ImuSample, JointAngle, JointAngleBatch

FloatArray = npt.NDArray[np.float64]
G_STANDARD = 9.80665


class TiltParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Parameters of the tilt filter (SI units; variances in rad²).

    ``gyro_noise_rad2_s``: gyro white-noise density squared (q of the paper,
    rad²/s); ``bias_rw_rad2_s3``: random walk of each bias axis ((rad/s)²/s);
    ``accel_var_rad2``: r of Eq. 4, the variance of the gravity direction the
    accelerometer gives at rest; ``lambda_rad2`` and ``beta``: λ and β of
    Eq. 4; ``adaptive``: use Eq. 4 (False: R = r). ``init_bias_var``: the
    initial variance of each bias axis ((rad/s)²). ``gravity_m_s2``: |g|.
    ``gyro_scale_var_s``: a rate-proportional part of the gyro noise (scale
    factor and axis misalignment: the process noise of u grows by
    ``gyro_scale_var_s``·|ω̃ − b|²·T, rad²), which matters only in fast turns.
    ``residual``: the acceleration residual fed to Eq. 4, ``"magnitude"``
    (Eq. 5, the paper's) or ``"vector"`` (|f − |g|·u⁻|/|g|, module
    docstring); ``residual_tau_s``: time constant (s) of the average of
    |r_i| taken before Eq. 4 (0: the sample's own). ``axis``: the segment's
    distal direction in the sensor frame, whose inclination from the
    downward vertical is published.
    """

    gyro_noise_rad2_s: float = 1e-4
    gyro_scale_var_s: float = 0.0
    bias_rw_rad2_s3: float = 1e-9
    accel_var_rad2: float = 1e-2
    lambda_rad2: float = 1e4
    beta: float = 20.0
    adaptive: bool = True
    init_bias_var: float = 1e-4
    init_tilt_var_rad2: float = 1e-2
    gravity_m_s2: float = G_STANDARD
    residual: str = "magnitude"
    residual_tau_s: float = 0.0
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        positive = (
            "gyro_noise_rad2_s",
            "accel_var_rad2",
            "init_bias_var",
            "init_tilt_var_rad2",
            "gravity_m_s2",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"tilt: {name} must be > 0, got {value!r}")
        if self.residual not in ("magnitude", "vector"):
            raise ValueError(
                f'tilt: residual must be "magnitude" or "vector", got {self.residual!r}'
            )
        for name in (
            "bias_rw_rad2_s3",
            "lambda_rad2",
            "beta",
            "gyro_scale_var_s",
            "residual_tau_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"tilt: {name} must be >= 0, got {value!r}")
        if not math.isfinite(sum(self.axis)) or math.hypot(*self.axis) < 1e-6:
            raise ValueError(f"tilt: axis must be a non-zero vector, got {list(self.axis)!r}")


class TiltState(msgspec.Struct):
    """Serialisable filter state: up vector, bias, covariance (row-major 6×6),
    and the averaged residual |r_i| of Eq. 4's input."""

    t_ns: int = 0
    initialised: bool = False
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    cov: list[float] = msgspec.field(default_factory=list)
    residual: float = 0.0


def eq4(abs_residual: float, params: TiltParams) -> float:
    """r(f) of Eq. 4 (method.eq4_variance) for a residual |r_i| (or r when not adaptive)."""
    if not params.adaptive:
        return params.accel_var_rad2
    return float(
        m.eq4_variance(abs_residual, params.accel_var_rad2, params.lambda_rad2, params.beta)
    )


def accel_variance(f_norm: float, params: TiltParams) -> float:
    """r(f) of Eq. 4 with r_i(f) of Eq. 5 (method.eq5_residual; or r when not adaptive)."""
    return eq4(abs(m.eq5_residual(f_norm, 0.0, 0.0, params.gravity_m_s2)), params)


Mat3 = tuple[float, float, float, float, float, float, float, float, float]
Vec = tuple[float, float, float]
_I3: Mat3 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_Z3: Mat3 = (0.0,) * 9

# 3×3 blocks in plain floats, row-major: one numpy call costs about a
# microsecond, so a filter step of numpy 6×6 products costs 200 µs; these
# closed forms keep a step near 30 µs.


def _mm(a: Mat3, b: Mat3) -> Mat3:
    return (
        a[0] * b[0] + a[1] * b[3] + a[2] * b[6],
        a[0] * b[1] + a[1] * b[4] + a[2] * b[7],
        a[0] * b[2] + a[1] * b[5] + a[2] * b[8],
        a[3] * b[0] + a[4] * b[3] + a[5] * b[6],
        a[3] * b[1] + a[4] * b[4] + a[5] * b[7],
        a[3] * b[2] + a[4] * b[5] + a[5] * b[8],
        a[6] * b[0] + a[7] * b[3] + a[8] * b[6],
        a[6] * b[1] + a[7] * b[4] + a[8] * b[7],
        a[6] * b[2] + a[7] * b[5] + a[8] * b[8],
    )


def _tr(a: Mat3) -> Mat3:
    return (a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8])


def _add(*ms: Mat3) -> Mat3:
    s = [sum(v, 0.0) for v in zip(*ms, strict=True)]
    return (s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8])


def _sub(a: Mat3, b: Mat3) -> Mat3:
    return tuple(x - y for x, y in zip(a, b, strict=True))  # type: ignore[return-value]


def _sym(a: Mat3) -> Mat3:
    return tuple(0.5 * (x + y) for x, y in zip(a, _tr(a), strict=True))  # type: ignore[return-value]


def _mv(a: Mat3, v: Vec) -> Vec:
    return (
        a[0] * v[0] + a[1] * v[1] + a[2] * v[2],
        a[3] * v[0] + a[4] * v[1] + a[5] * v[2],
        a[6] * v[0] + a[7] * v[1] + a[8] * v[2],
    )


def _inv(a: Mat3) -> Mat3:
    c0 = a[4] * a[8] - a[5] * a[7]
    c1 = a[5] * a[6] - a[3] * a[8]
    c2 = a[3] * a[7] - a[4] * a[6]
    d = 1.0 / (a[0] * c0 + a[1] * c1 + a[2] * c2)
    return (
        c0 * d,
        (a[2] * a[7] - a[1] * a[8]) * d,
        (a[1] * a[5] - a[2] * a[4]) * d,
        c1 * d,
        (a[0] * a[8] - a[2] * a[6]) * d,
        (a[2] * a[3] - a[0] * a[5]) * d,
        c2 * d,
        (a[1] * a[6] - a[0] * a[7]) * d,
        (a[0] * a[4] - a[1] * a[3]) * d,
    )


def _skew(v: Vec, s: float = 1.0) -> Mat3:
    return (0.0, -v[2] * s, v[1] * s, v[2] * s, 0.0, -v[0] * s, -v[1] * s, v[0] * s, 0.0)


def _rotation_back(phi: Vec) -> Mat3:
    """exp(−[φ]×) (Rodrigues): maps a world-fixed vector into a frame turned by φ."""
    angle = math.sqrt(phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2])
    if angle < 1e-12:
        return _sub(_I3, _skew(phi))
    kx, ky, kz = phi[0] / angle, phi[1] / angle, phi[2] / angle
    c, s = math.cos(angle), -math.sin(angle)
    v = 1.0 - c
    return (
        c + kx * kx * v,
        kx * ky * v - kz * s,
        kx * kz * v + ky * s,
        ky * kx * v + kz * s,
        c + ky * ky * v,
        ky * kz * v - kx * s,
        kz * kx * v - ky * s,
        kz * ky * v + kx * s,
        c + kz * kz * v,
    )


def _outer_tangent(u: Vec, s: float) -> Mat3:
    """s·(I − u uᵀ): a variance that turns u without stretching it."""
    x, y, z = u
    return (
        s * (1 - x * x),
        -s * x * y,
        -s * x * z,
        -s * y * x,
        s * (1 - y * y),
        -s * y * z,
        -s * z * x,
        -s * z * y,
        s * (1 - z * z),
    )


class TiltFilter:
    """The tilt filter over one unit; ``update`` per sample in ``t_ns`` order.

    The 6×6 covariance is kept as three 3×3 blocks: ``Puu`` (up vector),
    ``Pub`` (up × bias) and ``Pbb`` (bias).
    """

    def __init__(self, params: TiltParams, state: TiltState | None = None) -> None:
        self.params = params
        self.t_ns = 0
        self.initialised = False
        self.u: Vec = (0.0, 0.0, 1.0)
        self.b: Vec = (0.0, 0.0, 0.0)
        self.Puu: Mat3 = _Z3
        self.Pub: Mat3 = _Z3
        self.Pbb: Mat3 = _Z3
        self.r_last = params.accel_var_rad2
        self.residual = 0.0  # |r_i| averaged over residual_tau_s
        n = math.hypot(*params.axis)
        self._axis: Vec = (params.axis[0] / n, params.axis[1] / n, params.axis[2] / n)
        if state is not None:
            self.restore(state)

    @property
    def P(self) -> FloatArray:
        """The full 6×6 covariance of [u, b]."""
        out = np.zeros((6, 6))
        out[:3, :3] = np.reshape(self.Puu, (3, 3))
        out[:3, 3:] = np.reshape(self.Pub, (3, 3))
        out[3:, :3] = out[:3, 3:].T
        out[3:, 3:] = np.reshape(self.Pbb, (3, 3))
        return out

    def initialise(
        self, t_ns: int, up: Sequence[float], bias: Sequence[float] = (0.0, 0.0, 0.0)
    ) -> None:
        """Start from a known up vector (a reference) and bias."""
        n = math.hypot(*up)
        self.u = (up[0] / n, up[1] / n, up[2] / n)
        self.b = (float(bias[0]), float(bias[1]), float(bias[2]))
        self.Puu = _outer_tangent(self.u, self.params.init_tilt_var_rad2)
        self.Pub = _Z3
        v = self.params.init_bias_var
        self.Pbb = (v, 0.0, 0.0, 0.0, v, 0.0, 0.0, 0.0, v)
        self.t_ns = t_ns
        self.residual = 0.0
        self.initialised = True

    def update(self, t_ns: int, acc: Sequence[float], gyr: Sequence[float]) -> Vec:
        """One sample; returns the up vector after it. The first sample
        initialises from the accelerometer (units start at rest)."""
        fx, fy, fz = float(acc[0]), float(acc[1]), float(acc[2])
        f_norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        if not self.initialised:
            self.initialise(t_ns, (fx, fy, fz) if f_norm > 0 else (0.0, 0.0, 1.0))
            return self.u
        p = self.params
        T = (t_ns - self.t_ns) * 1e-9
        self.t_ns = t_ns
        if T > 0.0:
            # Predict: 3-D Eq. 6, u⁽ᵏ⁾ = exp(−[(ω̃ − b)T]×) u⁽ᵏ⁻¹⁾, b a random walk.
            b = self.b
            w = (float(gyr[0]) - b[0], float(gyr[1]) - b[1], float(gyr[2]) - b[2])
            R = _rotation_back((w[0] * T, w[1] * T, w[2] * T))
            u = _mv(R, self.u)
            B = _skew(u, -T)  # ∂u/∂b = −[u]× T
            RPub = _mm(R, self.Pub)
            BPbb = _mm(B, self.Pbb)
            self.Puu = _sym(
                _add(
                    _mm(_mm(R, self.Puu), _tr(R)),
                    _mm(RPub, _tr(B)),
                    _mm(B, _tr(RPub)),
                    _mm(BPbb, _tr(B)),
                    _outer_tangent(
                        u,
                        (
                            p.gyro_noise_rad2_s
                            + p.gyro_scale_var_s * (w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
                        )
                        * T,
                    ),
                )
            )
            self.Pub = _add(RPub, BPbb)
            qb = p.bias_rw_rad2_s3 * T
            pb = self.Pbb
            self.Pbb = (pb[0] + qb, *pb[1:4], pb[4] + qb, *pb[5:8], pb[8] + qb)
            self.u = u
        if f_norm > 0.0:
            # Correct with z = f/|f|, H = [I, 0], R = r(f)·I of Eq. 4.
            u = self.u
            g = p.gravity_m_s2
            if p.residual == "vector":
                dx, dy, dz = fx - g * u[0], fy - g * u[1], fz - g * u[2]
                r_i = math.sqrt(dx * dx + dy * dy + dz * dz) / g
            else:
                r_i = abs(m.eq5_residual(fx, fy, fz, g))  # Eq. 5
            if p.residual_tau_s > 0.0:
                if T > 0.0:
                    self.residual += -math.expm1(-T / p.residual_tau_s) * (r_i - self.residual)
            else:
                self.residual = r_i
            r = eq4(self.residual, p)
            self.r_last = r
            y = (fx / f_norm - u[0], fy / f_norm - u[1], fz / f_norm - u[2])
            Puu, Pub = self.Puu, self.Pub
            Si = _inv((Puu[0] + r, *Puu[1:4], Puu[4] + r, *Puu[5:8], Puu[8] + r))
            Ku = _mm(Puu, Si)
            Kb = _mm(_tr(Pub), Si)
            du = _mv(Ku, y)
            db = _mv(Kb, y)
            ux, uy, uz = u[0] + du[0], u[1] + du[1], u[2] + du[2]
            n = math.sqrt(ux * ux + uy * uy + uz * uz)
            self.u = (ux / n, uy / n, uz / n)
            self.b = (self.b[0] + db[0], self.b[1] + db[1], self.b[2] + db[2])
            self.Puu = _sym(_sub(Puu, _mm(Ku, Puu)))
            self.Pub = _sub(Pub, _mm(Ku, Pub))
            self.Pbb = _sym(_sub(self.Pbb, _mm(Kb, Pub)))
        return self.u

    def inclination(self) -> tuple[float, float]:
        """Inclination (rad) of the configured axis from the downward vertical, and its variance."""
        a, u = self._axis, self.u
        au = a[0] * u[0] + a[1] * u[1] + a[2] * u[2]
        phi = math.acos(max(-1.0, min(1.0, -au)))
        # The angle moves with the part of δu orthogonal to u in the axis' plane.
        g = (a[0] - au * u[0], a[1] - au * u[1], a[2] - au * u[2])
        n2 = g[0] * g[0] + g[1] * g[1] + g[2] * g[2]
        Pg = _mv(self.Puu, g)
        if n2 < 1e-12:
            return phi, max(self.Puu[0] + self.Puu[4] + self.Puu[8], 0.0)
        return phi, max((g[0] * Pg[0] + g[1] * Pg[1] + g[2] * Pg[2]) / n2, 0.0)

    def snapshot(self) -> TiltState:
        return TiltState(
            t_ns=self.t_ns,
            initialised=self.initialised,
            up=self.u,
            bias_rad_s=self.b,
            cov=[float(v) for v in self.P.ravel()],
            residual=self.residual,
        )

    def restore(self, state: TiltState) -> None:
        self.t_ns = state.t_ns
        self.initialised = state.initialised
        self.u = state.up
        self.b = state.bias_rad_s
        self.residual = state.residual
        P = np.asarray(state.cov, dtype=float).reshape(6, 6) if state.cov else np.zeros((6, 6))
        self.Puu = tuple(float(v) for v in P[:3, :3].ravel())  # type: ignore[assignment]
        self.Pub = tuple(float(v) for v in P[:3, 3:].ravel())  # type: ignore[assignment]
        self.Pbb = tuple(float(v) for v in P[3:, 3:].ravel())  # type: ignore[assignment]


def run_tilt(
    t_ns: Sequence[int] | npt.NDArray[np.int64],
    acc: FloatArray,
    gyr: FloatArray,
    params: TiltParams,
    *,
    init_up: Sequence[float] | None = None,
) -> FloatArray:
    """The up vector (N×3, sensor frame) after each sample of a recording."""
    filt = TiltFilter(params)
    if init_up is not None:
        filt.initialise(int(t_ns[0]), init_up)
    out = np.empty((len(t_ns), 3))
    acc_l, gyr_l, t_l = (
        np.asarray(acc).tolist(),
        np.asarray(gyr).tolist(),
        np.asarray(t_ns).tolist(),
    )
    for i in range(len(t_l)):
        out[i] = filt.update(t_l[i], acc_l[i], gyr_l[i])
    return out


class TiltCore(Core):
    """The tilt filter as an operator core on one unit's samples."""

    def __init__(
        self,
        name: str,
        *,
        site: str,
        subject: str,
        unit: str,
        params: TiltParams,
        joint: str | None = None,
    ) -> None:
        super().__init__(name)
        self.params = params
        self.filter = TiltFilter(params)
        self._in = keys.imu(site, subject, unit)
        self.joint = keys.chunk(joint or f"{unit}_incl", "joint")
        self._out = keys.angle(site, subject, self.joint, "fused")
        self._bout = keys.batch(self._out)

    def inputs(self) -> Sequence[Input]:
        return (
            Input(self._in, ImuSample, monotonic=True),
            Input(keys.batch(self._in), ImuBatch, monotonic=True, optional=True),
        )

    def outputs(self) -> Sequence[str]:
        return (self._out, self._bout)

    def _fresh(self, t_ns: int) -> bool:
        """A sample after the last one stepped (else refused, counted)."""
        f = self.filter
        if f.initialised and t_ns <= f.t_ns:
            self.rejected["time went backwards" if t_ns < f.t_ns else "duplicate time"] += 1
            return False
        return True

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        f, fresh = self.filter, self._fresh
        if type(msg) is ImuBatch:
            ts: list[int] = []
            angles: list[float] = []
            variances: list[float] = []
            for s in msg.items():
                if fresh(s.t_ns):
                    f.update(s.t_ns, s.acc_m_s2, s.gyr_rad_s)
                    phi, var = f.inclination()
                    ts.append(s.t_ns)
                    angles.append(phi)
                    variances.append(var)
            if not ts:
                return ()
            batch = JointAngleBatch.of(self.joint, "fused", ts, angles, variances)
            return [(self._bout, batch)]
        assert isinstance(msg, ImuSample)
        if not fresh(msg.t_ns):
            return ()
        f.update(msg.t_ns, msg.acc_m_s2, msg.gyr_rad_s)
        phi, var = f.inclination()
        return [(self._out, JointAngle(msg.t_ns, self.joint, "fused", phi, var))]

    def notes(self) -> dict[str, str]:
        return {"accel_var_rad2": f"{self.filter.r_last:.3g}"}

    def snapshot(self) -> bytes:
        return msgspec.json.encode(self.filter.snapshot())

    def restore(self, state: bytes) -> None:
        self.filter.restore(msgspec.json.decode(state, type=TiltState))
