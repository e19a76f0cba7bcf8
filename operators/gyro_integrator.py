"""gyro-integrator: joint angles from the gyroscopes alone (Eq. 2).

Inputs:  ``jf/{site}/{subject}/imu/{unit}`` — ImuSample (gyr_rad_s rad/s, fifo).
Outputs: ``jf/{site}/{subject}/angle/{joint}/gyro`` — JointAngle (rad, no variance),
         one per sample of the joint's distal unit.

Eq. 2, θ_g = ∫ ω̃ dt, over the real (irregular) sample intervals: the joint
rate ω̃ = c_p·ω_proximal + c_d·ω_distal (docs/contract.md §1, rotation axes of the
session), the proximal unit's latest sample held; each interval integrates
the rate of the sample that opens it (ω̃⁽ᵏ⁻¹⁾·T, as Eq. 6 does). It starts at
the joint's resting pose (``rest_deg``) and drifts with the gyro bias.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import msgspec

from operators.accel_angle import load_session
from operators.joints import JointSpec, joint_specs, unit_axes
from pipeline import keys, native
from pipeline.core import Context, Core, Input, Outputs
from pipeline.messages import ImuSample, JointAngle
from pipeline.session import Session

#: ``Integrator.run`` compiled (operators/_kernel.c; None: the Python)
kernel = native.load("operators._kernel")


class Integrator:
    """Eq. 2 for one joint: ``step(t_ns, rate) -> θ_g``."""

    __slots__ = ("rate", "t_ns", "theta")

    def __init__(self, theta0: float) -> None:
        self.theta = theta0
        self.t_ns = -1
        self.rate = 0.0

    def step(self, t_ns: int, rate: float) -> float:
        if self.t_ns >= 0:
            self.theta += self.rate * (t_ns - self.t_ns) * 1e-9
        self.t_ns = t_ns
        self.rate = rate
        return self.theta

    def run(self, ts: Sequence[int], rates: Sequence[float]) -> list[float]:
        """``step`` of consecutive samples (the same sums in the same order)."""
        if kernel is not None:
            out_c: tuple[list[float], float, int, float] = kernel.integrate(
                ts, rates, self.theta, self.t_ns, self.rate
            )
            ths, self.theta, self.t_ns, self.rate = out_c
            return ths
        th, tp, rp = self.theta, self.t_ns, self.rate
        out = []
        for t, w in zip(ts, rates, strict=True):
            if tp >= 0:
                th += rp * (t - tp) * 1e-9
            tp, rp = t, w
            out.append(th)
        self.theta, self.t_ns, self.rate = th, tp, rp
        return out


class GyroIntegratorCore(Core):
    def __init__(self, name: str, session: Session) -> None:
        super().__init__(name)
        self.session = session
        ax = unit_axes(session)
        self._rot = {u: (a.i_rot, a.s_rot, a.v_rot) for u, a in ax.items()}
        self._joints: list[JointSpec] = list(joint_specs(session).values())
        self._int = {j.name: Integrator(j.rest_rad) for j in self._joints}
        self._w: dict[str, float] = {}
        s = session
        self._keys = {j.name: keys.angle(s.site, s.subject, j.name, "gyro") for j in self._joints}

    def inputs(self) -> Sequence[Input]:
        s = self.session
        return [Input(keys.imu(s.site, s.subject, "*"), ImuSample, monotonic=True)]

    def outputs(self) -> Sequence[str]:
        return list(self._keys.values())

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if not isinstance(msg, ImuSample) or msg.unit not in self._rot:
            self.rejected["unknown_unit"] += 1
            return ()
        i, s, v = self._rot[msg.unit]
        g = msg.gyr_rad_s
        self._w[msg.unit] = s * g[i] if i >= 0 else v[0] * g[0] + v[1] * g[1] + v[2] * g[2]
        out = []
        for j in self._joints:
            if j.distal != msg.unit:
                continue
            wp = self._w.get(j.proximal, 0.0) if j.proximal else 0.0
            rate = j.c_p * wp + j.c_d * self._w[msg.unit]
            th = self._int[j.name].step(msg.t_ns, rate)
            out.append((self._keys[j.name], JointAngle(msg.t_ns, j.name, "gyro", th)))
        return out

    def snapshot(self) -> bytes:
        st = {n: (g.theta, g.t_ns, g.rate) for n, g in self._int.items()}
        return msgspec.json.encode({"int": st, "w": self._w})

    def restore(self, state: bytes) -> None:
        raw = msgspec.json.decode(state)
        for n, (th, t, r) in raw["int"].items():
            g = self._int[n]
            g.theta, g.t_ns, g.rate = float(th), int(t), float(r)
        self._w = {k: float(v) for k, v in raw["w"].items()}


def make(name: str, params: dict[str, Any], ctx: Context) -> Core:
    extra = set(params) - {"session"}
    if extra:
        raise ValueError(f"gyro-integrator: unknown parameter(s) {sorted(extra)!r}")
    return GyroIntegratorCore(name, load_session(params, ctx))
