"""Two tiny operators for dataflow tests (kind = "tests.ops:ticker" / "tests.ops:tally")."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgspec

from pipeline import keys
from pipeline.core import Context, Core, Input, Outputs, SourceIO
from pipeline.messages import ImuSample


class TickerParams(msgspec.Struct, forbid_unknown_fields=True):
    unit: str = "u1"
    rate_hz: float = 200.0


class Ticker(Core):
    """Publishes ImuSample at a fixed rate on imu/{unit}."""

    def __init__(self, name: str, params: TickerParams, ctx: Context) -> None:
        super().__init__(name)
        self.params = params
        self.key = keys.imu(ctx.site, ctx.subject, params.unit)

    def outputs(self) -> Sequence[str]:
        return [self.key]

    def run(self, io: SourceIO) -> None:
        seq = 0
        period = 1.0 / self.params.rate_hz
        while not io.stopped:
            io.publish(self.key, ImuSample(seq + 1, seq, self.params.unit, (0, 0, 9.8), (0, 0, 0)))
            seq += 1
            io.stop.wait(period)


class TallyParams(msgspec.Struct, forbid_unknown_fields=True):
    out: str
    units: str = "*"


class Tally(Core):
    """Counts ImuSamples; writes the count to a file at every sample."""

    def __init__(self, name: str, params: TallyParams, ctx: Context) -> None:
        super().__init__(name)
        self.out = Path(ctx.base_dir) / params.out
        self.key = keys.imu(ctx.site, ctx.subject, params.units)
        self.n = 0

    def inputs(self) -> Sequence[Input]:
        return [Input(self.key, ImuSample, monotonic=True)]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        self.n += 1
        self.out.write_text(str(self.n))
        return ()


def ticker(name: str, params: dict[str, Any], ctx: Context) -> Ticker:
    return Ticker(name, msgspec.convert(params, TickerParams), ctx)


def tally(name: str, params: dict[str, Any], ctx: Context) -> Tally:
    return Tally(name, msgspec.convert(params, TallyParams), ctx)
