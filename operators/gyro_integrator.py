"""gyro-integrator: joint angles from the gyroscopes alone (Eq. 2).

Inputs:  ``jf/{site}/{subject}/imu/{unit}`` — ImuSample (gyr_rad_s rad/s, fifo), and
         ``imu/{unit}/batch`` — ImuBatch.
Outputs: ``jf/{site}/{subject}/angle/{joint}/gyro`` — JointAngle (rad, no variance),
         one per sample of the joint's distal unit; an ImuBatch is answered with a
         JointAngleBatch on ``angle/{joint}/gyro/batch``.

Eq. 2, θ_g = ∫ ω̃ dt, over the real (irregular) sample intervals: the joint
rate ω̃ = c_p·ω_proximal + c_d·ω_distal (docs/contract.md §1, rotation axes of the
session), the proximal unit's latest sample held; each interval integrates
the rate of the sample that opens it (ω̃⁽ᵏ⁻¹⁾·T, as Eq. 6 does). It starts at
the joint's resting pose (``rest_deg``) and drifts with the gyro bias.

These are the estimation's ``gyro`` angles, value for value, stepped as it
steps them (operators/accel_angle.py says how).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import msgspec
import numpy as np
from numpy.typing import NDArray

from operators import method as m
from operators.accel_angle import (
    angle_keys,
    angles_output,
    imu_inputs,
    new_samples,
    operator_session,
    segment_angles,
)
from operators.joints import JointSpec, joint_specs
from pipeline.core import Context, Core, Input, Outputs
from pipeline.messages import ImuBatch, ImuSample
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


class GyroIntegratorCore(Core):
    def __init__(self, name: str, session: Session) -> None:
        super().__init__(name)
        self.session = session
        self._seg = segment_angles(session)
        self._joints: dict[str, list[JointSpec]] = {u: [] for u in self._seg}
        for j in joint_specs(session).values():
            self._joints[j.distal].append(j)
        self._int = {j.name: Integrator(j.rest_rad) for js in self._joints.values() for j in js}
        #: per unit: ω about its rotation axis of its last sample, and that sample's time
        self._w: dict[str, float] = {}
        self._t_last: dict[str, int] = {}
        self._keys = angle_keys(session, list(self._int), "gyro")

    def inputs(self) -> Sequence[Input]:
        return imu_inputs(self.session)

    def outputs(self) -> Sequence[str]:
        return [k for pair in self._keys.values() for k in pair]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if type(msg) is not ImuSample and type(msg) is not ImuBatch:
            self.rejected["unexpected_message"] += 1
            return ()
        seg = self._seg.get(msg.unit)
        if seg is None:
            self.rejected["unknown_unit"] += 1
            return ()
        new = new_samples(msg, self._t_last, self.rejected)
        if new is None:
            return ()
        ts, acc, gyr = new
        _, _, w = seg.columns(ts, acc, gyr)
        self._w[msg.unit] = float(w[-1])
        ws = w.tolist()
        out = []
        for j in self._joints[msg.unit]:
            wp = self._w.get(j.proximal) if j.proximal else 0.0
            if wp is None:
                self.rejected["no_proximal_yet"] += len(ws)
                continue
            rates = [m.joint_combination(j.c_p, wp, j.c_d, x, 0.0) for x in ws]
            th = self._int[j.name].run(ts, rates)
            batch = type(msg) is ImuBatch
            out.append(angles_output(self._keys[j.name], j.name, "gyro", ts, th, None, batch))
        return out

    def snapshot(self) -> bytes:
        st = {n: (g.theta, g.t_ns, g.rate) for n, g in self._int.items()}
        return msgspec.json.encode({"int": st, "w": self._w, "t_last": self._t_last})

    def restore(self, state: bytes) -> None:
        raw = msgspec.json.decode(state)
        for n, (th, t, r) in raw["int"].items():
            self._int[n].set(float(th), int(t), float(r))
        self._w = {k: float(v) for k, v in raw["w"].items()}
        self._t_last = {u: int(t) for u, t in raw["t_last"].items()}


def make(name: str, params: dict[str, Any], ctx: Context) -> Core:
    extra = set(params) - {"session"}
    if extra:
        raise ValueError(f"gyro-integrator: unknown parameter(s) {sorted(extra)!r}")
    return GyroIntegratorCore(name, operator_session(params, ctx))
