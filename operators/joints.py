"""A session's joints resolved for fast stepping: which unit is distal and
proximal, which sensor axes and signs, and the joint form of docs/contract.md §1
(θ = c_p·φ_proximal + c_d·φ_distal + c_0). No keys, no messages: shared by the
accel-angle, gyro-integrator and estimation cores.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from pipeline.session import JOINT_FORM, SEGMENT_JOINTS, Session, axis_vector, plane_of, side_of

_AX = {"x": 0, "y": 1, "z": 2}
V3 = tuple[float, float, float]


@dataclass(frozen=True)
class Axes:
    """A unit's along, normal and rotation axes: as index and sign when the
    session gives a signed sensor axis (``i_* >= 0``), else ``i_* = -1`` and the
    unit vector ``v_*`` to project on (pipeline/session.py normalises it)."""

    i_along: int
    s_along: float
    i_normal: int
    s_normal: float
    i_rot: int
    s_rot: float
    alpha: float
    v_along: V3 = (1.0, 0.0, 0.0)
    v_normal: V3 = (0.0, 0.0, 1.0)
    v_rot: V3 = (0.0, 1.0, 0.0)

    @property
    def simple(self) -> bool:
        """All three axes are signed sensor axes (index the sample, no dot product)."""
        return self.i_along >= 0 and self.i_normal >= 0 and self.i_rot >= 0


def axis(spec: str | Sequence[float]) -> tuple[int, float]:
    """``"+x"`` → (0, 1.0), ``"-z"`` → (2, -1.0); a vector → (-1, 1.0)."""
    if not isinstance(spec, str):
        return -1, 1.0
    return _AX[spec[1]], (1.0 if spec[0] == "+" else -1.0)


def project(v: V3, x: Sequence[float]) -> float:
    return v[0] * x[0] + v[1] * x[1] + v[2] * x[2]


@dataclass(frozen=True)
class JointSpec:
    name: str
    kind: str
    distal: str  # unit id
    proximal: str  # unit id, or "" when the proximal segment has no unit
    c_p: float
    c_d: float
    c_0: float
    rest_rad: float
    distal_segment: str
    proximal_segment: str  # "" for an inclination, "trunk" when upright without a unit
    plane: str
    side: str


def unit_axes(session: Session, alpha: float | None = None) -> dict[str, Axes]:
    out = {}
    for name, u in session.units.items():
        ia, sa = axis(u.along)
        i_n, sn = axis(u.normal)
        ir, sr = axis(u.rotation)
        a = u.alpha if u.alpha is not None else (session.filter.alpha if alpha is None else alpha)
        out[name] = Axes(
            ia,
            sa,
            i_n,
            sn,
            ir,
            sr,
            a,
            axis_vector(u.along),
            axis_vector(u.normal),
            axis_vector(u.rotation),
        )
    return out


def joint_specs(session: Session) -> dict[str, JointSpec]:
    out = {}
    for name, j in session.joints.items():
        cp, cd, c0 = JOINT_FORM[j.kind]
        prox_unit = j.proximal if j.proximal in session.units else ""
        dseg = session.units[j.distal].segment
        pseg: str = session.units[prox_unit].segment if prox_unit else j.proximal
        out[name] = JointSpec(
            name=name,
            kind=j.kind,
            distal=j.distal,
            proximal=prox_unit,
            c_p=cp,
            c_d=cd,
            c_0=c0,
            rest_rad=math.radians(j.rest_deg),
            distal_segment=dseg,
            proximal_segment=pseg,
            plane=plane_of(dseg),
            side=side_of(dseg),
        )
    return out


def segment_of(spec: JointSpec, role: str) -> tuple[str, str] | None:
    seg = spec.distal_segment if role == "distal" else spec.proximal_segment
    return SEGMENT_JOINTS.get(seg)
