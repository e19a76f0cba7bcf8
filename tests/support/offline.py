"""A tiny core of the tests' own for ``jointflow process`` (apps/process.py),
and the recording it runs on: log-time order, stamping, ticks on log time."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipeline import keys
from pipeline.core import Context, Core, Input, Outputs, Skip
from pipeline.mcap_io import McapSink
from pipeline.messages import FilterDiag, ImuSample, JointAngle, encode

SITE, SUBJECT = "clinic-a", "p7"


class Integrator(Core):
    """Integrates gyr_rad_s[1] of each unit (Eq. 2); a FilterDiag every tick."""

    tick_period_s = 0.5

    def __init__(self, ctx: Context) -> None:
        super().__init__("estimation")
        self.ctx = ctx
        self.theta: dict[str, float] = {}
        self.last_t: dict[str, int] = {}
        self.seen_recv: list[int] = []
        self.ticks: list[int] = []

    def inputs(self) -> Sequence[Input]:
        return [Input(keys.imu(SITE, SUBJECT, "*"), ImuSample, monotonic=True)]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        self.seen_recv.append(recv_ns)
        if msg.unit == "bad":
            raise Skip("unit refused")
        last = self.last_t.get(msg.unit)
        self.last_t[msg.unit] = msg.t_ns
        if last is None:
            self.theta[msg.unit] = 0.0
        else:
            self.theta[msg.unit] += msg.gyr_rad_s[1] * (msg.t_ns - last) / 1e9
        joint = f"{msg.unit}_incl"
        yield (
            keys.angle(SITE, SUBJECT, joint, "gyro"),
            JointAngle(msg.t_ns, joint, "gyro", self.theta[msg.unit]),
        )

    def tick(self, now_ns: int) -> Outputs:
        self.ticks.append(now_ns)
        return [
            (
                keys.diag(SITE, SUBJECT, "estimation", "filter", "thigh_incl"),
                FilterDiag(now_ns, "thigh_incl", "accel", "inertial", 0.0, 0.0, 1e-3),
            )
        ]


def recording(path: Path, seconds: float = 3.0) -> int:
    """A thigh swinging at 0.5 Hz, 200 Hz IMU, truth at 100 Hz, a late-arriving
    message, a duplicate time; log time = t_ns + 2 ms."""
    n = int(seconds * 200)
    with McapSink(path) as sink:
        for i in range(n):
            t = 10**12 + i * 5_000_000
            w = 0.5 * 2 * math.pi * 0.4 * math.cos(2 * math.pi * 0.5 * i / 200)
            imu = ImuSample(t, i, "thigh", (0.0, 0.0, 9.81), (0.0, w, 0.0))
            sink.write(keys.imu(SITE, SUBJECT, "thigh"), encode(imu), t + 2_000_000)
            if i % 2 == 0:
                a = 0.4 * math.sin(2 * math.pi * 0.5 * i / 200)
                truth = JointAngle(t, "thigh_incl", "truth", a)
                sink.write(keys.truth(SITE, SUBJECT, "thigh_incl"), encode(truth), t + 2_000_000)
            if i == 100:  # same t_ns again: refused as a duplicate time
                sink.write(keys.imu(SITE, SUBJECT, "thigh"), encode(imu), t + 2_500_000)
            if i == 200:
                bad = ImuSample(t, 0, "bad", (0.0, 0.0, 9.81), (0.0, 0.0, 0.0))
                sink.write(keys.imu(SITE, SUBJECT, "bad"), encode(bad), t + 2_600_000)
    return n
