"""Helpers of the fault tests (no tests here): a one-leg session and a simulated
IMU source usable from dataflow files (``kind = "tests.test_faults_ops:swing"``).

The source publishes ImuSample at ``rate_hz`` from a thigh swinging about the
hip (φ = A·sin 2πft), stamped with the wall clock plus ``offset_ms`` (a
simulated clock skew), ``seq`` from 0. The session estimates that thigh's
inclination (``thigh_right_incl``) from unit ``u1`` (x along the segment,
z anterior, y the joint axis, as drivers.sim's units).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgspec

from pipeline import keys
from pipeline import session as session_file
from pipeline.core import Context, Core, Input, Outputs, SourceIO
from pipeline.messages import CalibState, ImuSample, JointAngle

G = 9.80665
JOINT = "thigh_right_incl"


def session_toml(site: str, subject: str, *, unit: str = "u1", extra: str = "") -> str:
    return f"""
site = "{site}"
subject = "{subject}"

[units.{unit}]
segment = "thigh_right"

[joints.{JOINT}]
kind = "inclination"
distal = "{unit}"
{extra}
"""


def one_leg_session(site: str, subject: str, **kw: Any) -> session_file.Session:
    return session_file.loads(session_toml(site, subject, **kw))


def swing_sample(t_ns: int, seq: int, unit: str, t_s: float, *, amp: float = 0.4) -> ImuSample:
    """The IMU sample of the swinging thigh at ``t_s`` seconds (stamped ``t_ns``)."""
    w = 2 * math.pi * 0.5
    phi = amp * math.sin(w * t_s)
    rate = amp * w * math.cos(w * t_s)
    return ImuSample(t_ns, seq, unit, (G * math.cos(phi), 0.0, G * math.sin(phi)), (0.0, rate, 0.0))


class SwingParams(msgspec.Struct, forbid_unknown_fields=True):
    unit: str = "u1"
    rate_hz: float = 200.0
    offset_ms: float = 0.0


class Swing(Core):
    """A simulated IMU in real time (see the module docstring)."""

    def __init__(
        self,
        name: str,
        params: SwingParams,
        *,
        site: str,
        subject: str,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        super().__init__(name)
        self.params = params
        self.key = keys.imu(site, subject, params.unit)
        self.offset_ns = int(params.offset_ms * 1e6)
        self.base_clock = clock
        self.published: list[ImuSample] = []

    def outputs(self) -> Sequence[str]:
        return [self.key]

    def run(self, io: SourceIO) -> None:
        period = 1.0 / self.params.rate_hz
        start = time.monotonic()
        seq = 0
        while not io.stopped:
            s = swing_sample(
                self.base_clock() + self.offset_ns, seq, self.params.unit, time.monotonic() - start
            )
            io.publish(self.key, s)
            self.published.append(s)
            seq += 1
            delay = start + seq * period - time.monotonic()
            if delay > 0:
                io.stop.wait(delay)


def swing(name: str, params: dict[str, Any], ctx: Context) -> Swing:
    return Swing(name, msgspec.convert(params, SwingParams), site=ctx.site, subject=ctx.subject)


class ProbeParams(msgspec.Struct, forbid_unknown_fields=True):
    out: str


class Probe(Core):
    """Appends every fused angle and CalibState of the subject to a file, one
    JSON line each with the receive time (``kind = "tests.test_faults_ops:probe"``):
    how a test sees, while it runs, what an isolated child process publishes."""

    def __init__(self, name: str, out: Path, *, site: str, subject: str) -> None:
        super().__init__(name)
        self.out = out
        self.prefix = keys.prefix(site, subject)
        self._file: Any = None

    def inputs(self) -> Sequence[Input]:
        return [
            Input(f"{self.prefix}/angle/*/fused", JointAngle),
            Input(f"{self.prefix}/calib/*", CalibState),
        ]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if self._file is None:
            self._file = open(self.out, "ab")  # noqa: SIM115 - closed in close()
        kind = "calib" if isinstance(msg, CalibState) else "fused"
        self._file.write(msgspec.json.encode({"recv_ns": recv_ns, "kind": kind, "msg": msg}))
        self._file.write(b"\n")
        self._file.flush()
        return ()

    def close(self) -> Outputs:
        if self._file is not None:
            self._file.close()
        return ()


def probe(name: str, params: dict[str, Any], ctx: Context) -> Probe:
    p = msgspec.convert(params, ProbeParams)
    return Probe(name, Path(ctx.base_dir) / p.out, site=ctx.site, subject=ctx.subject)


def read_probe(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    lines = path.read_bytes().split(b"\n")
    return [msgspec.json.decode(line) for line in lines[:-1] if line]
