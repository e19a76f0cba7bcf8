"""gyro-integrator: joint angles from the gyroscopes alone (Eq. 2).

Inputs:  ``jf/{site}/{subject}/imu/{unit}`` — ImuSample (gyr_rad_s rad/s, fifo), and
         ``imu/{unit}/batch`` — ImuBatch.
Outputs: ``jf/{site}/{subject}/angle/{joint}/gyro`` — JointAngle (rad, no variance),
         one per sample of the joint's distal unit; an ImuBatch is answered with a
         JointAngleBatch on ``angle/{joint}/gyro/batch``.

Eq. 2, θ_g = ∫ ω̃ dt, over the real (irregular) sample intervals: the joint
rate ω̃ = c_p·ω_proximal + c_d·ω_distal (docs/contract.md §1, rotation axes of the
session), with the proximal unit's sample at or before each distal sample's
time (as the estimation pairs them); each interval integrates
the rate of the sample that opens it (ω̃⁽ᵏ⁻¹⁾·T, as Eq. 6 does). It starts at
the joint's resting pose (``rest_deg``) and drifts with the gyro bias.

These are the estimation's ``gyro`` angles, value for value, stepped as it
steps them (operators/accel_angle.py's PairedCore).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from operators import method as m
from operators.accel_angle import Columns, PairedCore, Times, angles_output, operator_session
from operators.joints import JointSpec, joint_specs
from pipeline.core import Context, Core, Output
from pipeline.session import Session


class Integrator:
    """Eq. 2 for one joint (method.eq2_integral): ``step(t_ns, rate) -> θ_g``.
    Its state is two arrays: [θ_g, ω̃ held] and [time of the last sample]."""

    __slots__ = ("g_f", "g_t")

    def __init__(self, theta0: float) -> None:
        self.g_f = np.array([theta0, 0.0])
        self.g_t = np.array([-1], dtype=np.int64)

    @property
    def theta(self) -> float:
        return float(self.g_f[0])

    @property
    def rate(self) -> float:
        return float(self.g_f[1])

    @property
    def t_ns(self) -> int:
        return int(self.g_t[0])

    def set(self, theta: float, t_ns: int, rate: float) -> None:
        self.g_f[:] = (theta, rate)
        self.g_t[0] = t_ns

    def step(self, t_ns: int, rate: float) -> float:
        """One sample (a batch of one)."""
        return self.run([t_ns], [rate])[0]

    def run(self, ts: Sequence[int] | NDArray[np.int64], rates: Sequence[float]) -> list[float]:
        """θ_g at each of consecutive samples."""
        out = np.empty(len(ts))
        m.eq2_integral(np.asarray(ts, dtype=np.int64), np.asarray(rates, dtype=np.float64),
                       self.g_f, self.g_t, out)  # fmt: skip
        result: list[float] = out.tolist()
        return result


class GyroIntegratorCore(PairedCore):
    """Eq. 2 per joint, standalone: the estimation's ``gyro`` angles."""

    def __init__(self, name: str, session: Session) -> None:
        super().__init__(name, session, "gyro")
        self._int = {j.name: Integrator(j.rest_rad) for j in joint_specs(session).values()}

    def answer_joint(
        self, j: JointSpec, ts: Times, distal: Columns, proximal: Columns, batch: bool
    ) -> Output:
        c_p, c_d = j.c_p, j.c_d
        rates = [m.joint_combination(c_p, p, c_d, d, 0.0)
                 for p, d in zip(proximal[:, m.RATE].tolist(), distal[:, m.RATE].tolist(),
                                 strict=True)]  # fmt: skip
        th = self._int[j.name].run(ts, rates)
        return angles_output(self._keys[j.name], j.name, "gyro", ts, th, None, batch)

    def _state(self) -> dict[str, Any]:
        d = super()._state()
        d["int"] = {n: (g.theta, g.t_ns, g.rate) for n, g in self._int.items()}
        return d

    def _set_state(self, d: dict[str, Any]) -> None:
        super()._set_state(d)
        for n, (th, t, r) in d["int"].items():
            self._int[n].set(float(th), int(t), float(r))


def make(name: str, params: dict[str, Any], ctx: Context) -> Core:
    extra = set(params) - {"session"}
    if extra:
        raise ValueError(f"gyro-integrator: unknown parameter(s) {sorted(extra)!r}")
    return GyroIntegratorCore(name, operator_session(params, ctx))
