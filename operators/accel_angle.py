"""accel-angle: joint angles from the accelerometers alone (Eq. 3, Eq. 5, Eq. 4).

Inputs:  ``jf/{site}/{subject}/imu/{unit}`` — ImuSample (acc_m_s2 m/s², fifo).
Outputs: ``jf/{site}/{subject}/angle/{joint}/accel`` — JointAngle (rad), with
         ``var_rad2`` = the adaptive variance r(f) of Eq. 4 (rad²), published on
         each sample of the joint's distal unit, the proximal unit's latest held.

Per segment, from the unit's two in-plane axes (pipeline/session.py): f_along
reads |g|·cos φ and f_normal reads |g|·sin φ at rest. Eq. 3 (the paper's form)
θ_a = α·arccos(f_x/|g|) + (1−α)·arcsin(f_z/|g|), with both arguments clipped to
[−1, 1] so that a ±2 % scale error never gives NaN, and the arccos term signed
by f_normal (arccos alone cannot tell +φ from −φ; the shank's φ is negative in
a squat). The atan2 form φ = atan2(f_normal, f_along) is exact for any φ when
only gravity acts. Eq. 5: r_i(f) = (|g| − |f|)/|g|. Eq. 4: r(f) = r +
λ·(exp(β·|r_i(f)|) − 1)/exp(β). A joint's angle combines its two segments by
docs/contract.md §1; its variance is the sum of the two units' r(f).

The accelerometer measures θ − e_θ: e_θ (the mounting offset) is the Kalman
filter's, not this operator's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import msgspec

from operators.joints import Axes, JointSpec, joint_specs, unit_axes
from pipeline import keys
from pipeline.core import Context, Core, Input, Outputs
from pipeline.messages import ImuSample, JointAngle
from pipeline.session import Session

_acos = math.acos
_asin = math.asin
_atan2 = math.atan2
_sqrt = math.sqrt
_exp = math.exp
#: Eq. 4's exponent is capped here: beyond it the accelerometer already has no
#: weight, and an absurd |f| (a spike of hundreds of g) must not overflow.
EXP_CAP = 60.0


def eq3_alpha(f_along: float, f_normal: float, g: float, alpha: float) -> float:
    """Eq. 3, the paper's form, arguments clipped, arccos signed by f_normal."""
    ca = f_along / g
    cn = f_normal / g
    ca = 1.0 if ca > 1.0 else (-1.0 if ca < -1.0 else ca)
    cn = 1.0 if cn > 1.0 else (-1.0 if cn < -1.0 else cn)
    ac = _acos(ca)
    if f_normal < 0.0:
        ac = -ac
    return alpha * ac + (1.0 - alpha) * _asin(cn)


def eq3_atan2(f_along: float, f_normal: float) -> float:
    """The atan2 form of Eq. 3: φ = atan2(f_normal, f_along)."""
    return _atan2(f_normal, f_along)


def eq5_residual(f: Sequence[float], g: float) -> float:
    """Eq. 5: r_i(f) = (|g| − |f|)/|g|."""
    return (g - _sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])) / g


def eq4_variance(r: float, lam: float, beta: float, ri: float) -> float:
    """Eq. 4: r(f) = r + λ·(exp(β·|r_i(f)|) − 1)/exp(β)."""
    return r + lam * (_exp(min(beta * abs(ri), EXP_CAP)) - 1.0) / _exp(beta)


class SegmentAngle:
    """φ and r(f) of one unit's segment from one sample (Eq. 3-5)."""

    __slots__ = (
        "_alpha",
        "_atan2",
        "_beta",
        "_eb",
        "_g",
        "_ia",
        "_in",
        "_lam",
        "_r",
        "_sa",
        "_sn",
        "_va",
        "_vn",
    )

    def __init__(self, ax: Axes, *, form: str, g: float, r: float, lam: float, beta: float):
        self._ia, self._sa, self._in, self._sn = ax.i_along, ax.s_along, ax.i_normal, ax.s_normal
        self._va, self._vn = ax.v_along, ax.v_normal
        self._alpha = ax.alpha
        self._atan2 = form == "atan2"
        self._g, self._r, self._lam, self._beta = g, r, lam, beta
        self._eb = lam / _exp(beta)

    def atan2_axes(self) -> tuple[int, float, int, float] | None:
        """(i_along, s_along, i_normal, s_normal) when φ is the atan2 form on
        signed sensor axes (the case a caller may write out in place:
        φ = atan2(s_normal·f[i_normal], s_along·f[i_along])), else None."""
        if self._atan2 and self._ia >= 0 and self._in >= 0:
            return self._ia, self._sa, self._in, self._sn
        return None

    def variance_constants(self) -> tuple[float, float, float, float]:
        """(|g|, r, λ/exp(β), β): Eq. 5 and Eq. 4 as ``__call__`` computes them,
        r(f) = r + λ/exp(β)·(exp(β·|r_i|) − 1), r_i = (|g| − |f|)/|g|."""
        return self._g, self._r, self._eb, self._beta

    def project(self, acc: Sequence[float]) -> tuple[float, float]:
        """(f_along, f_normal) of one sample."""
        if self._ia >= 0 and self._in >= 0:
            return self._sa * acc[self._ia], self._sn * acc[self._in]
        va, vn = self._va, self._vn
        return (
            va[0] * acc[0] + va[1] * acc[1] + va[2] * acc[2],
            vn[0] * acc[0] + vn[1] * acc[1] + vn[2] * acc[2],
        )

    def __call__(self, acc: Sequence[float]) -> tuple[float, float]:
        if self._ia >= 0 and self._in >= 0:
            fa = self._sa * acc[self._ia]
            fn = self._sn * acc[self._in]
        else:
            fa, fn = self.project(acc)
        phi = _atan2(fn, fa) if self._atan2 else eq3_alpha(fa, fn, self._g, self._alpha)
        g = self._g
        ri = (g - _sqrt(acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2])) / g
        x = self._beta * (ri if ri > 0.0 else -ri)
        r = self._r + self._eb * (_exp(x if x < EXP_CAP else EXP_CAP) - 1.0)
        return phi, r


def segment_angles(session: Session, *, form: str | None = None) -> dict[str, SegmentAngle]:
    f = session.filter
    return {
        u: SegmentAngle(
            ax,
            form=form or f.accel_form,
            g=f.gravity_m_s2,
            r=f.r_accel,
            lam=f.lambda_,
            beta=f.beta,
        )
        for u, ax in unit_axes(session).items()
    }


class AccelAngleCore(Core):
    """Eq. 3 per joint, standalone (the estimation core uses the same pieces)."""

    def __init__(self, name: str, session: Session) -> None:
        super().__init__(name)
        self.session = session
        self._seg = segment_angles(session)
        self._joints: list[JointSpec] = list(joint_specs(session).values())
        self._latest: dict[str, tuple[float, float]] = {}
        s = session
        self._keys = {j.name: keys.angle(s.site, s.subject, j.name, "accel") for j in self._joints}

    def inputs(self) -> Sequence[Input]:
        s = self.session
        return [Input(keys.imu(s.site, s.subject, "*"), ImuSample, monotonic=True)]

    def outputs(self) -> Sequence[str]:
        return list(self._keys.values())

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if not isinstance(msg, ImuSample) or msg.unit not in self._seg:
            self.rejected["unknown_unit"] += 1
            return ()
        self._latest[msg.unit] = self._seg[msg.unit](msg.acc_m_s2)
        out = []
        for j in self._joints:
            if j.distal != msg.unit:
                continue
            phi_d, r_d = self._latest[msg.unit]
            if j.proximal:
                if j.proximal not in self._latest:
                    self.rejected["no_proximal_yet"] += 1
                    continue
                phi_p, r_p = self._latest[j.proximal]
            else:
                phi_p, r_p = 0.0, 0.0
            theta = j.combine(phi_p, phi_d)
            out.append(
                (
                    self._keys[j.name],
                    JointAngle(msg.t_ns, j.name, "accel", theta, r_d + r_p * (j.c_p != 0.0)),
                )
            )
        return out

    def snapshot(self) -> bytes:
        return msgspec.json.encode(self._latest)

    def restore(self, state: bytes) -> None:
        raw = msgspec.json.decode(state, type=dict[str, tuple[float, float]])
        self._latest = dict(raw)


class _Params(msgspec.Struct, forbid_unknown_fields=True):
    session: str = ""


def load_session(params: dict[str, Any], ctx: Context) -> Session:
    """The session of a factory's params: ``session`` = a path (relative to the
    dataflow's directory) or an inline table; else the dataflow's SESSION.toml."""
    from pathlib import Path

    from pipeline import session as sess

    ref = params.get("session", "")
    if isinstance(ref, dict):
        return sess.from_dict(ref)
    if ref:
        p = Path(ref)
        if not p.is_absolute():
            p = Path(ctx.base_dir) / p
        return sess.load(p)
    if ctx.session_file:
        return sess.load(ctx.session_file)
    raise ValueError("no session: give params.session (a path or a table) or a SESSION.toml")


def make(name: str, params: dict[str, Any], ctx: Context) -> Core:
    extra = set(params) - {"session"}
    if extra:
        raise ValueError(f"accel-angle: unknown parameter(s) {sorted(extra)!r}")
    return AccelAngleCore(name, load_session(params, ctx))
