"""Per-unit calibration of an inertial unit: raw counts (or device numbers) to SI.

A TOML file per unit (deploy/imu-calibration.example.toml shows every field)::

    unit = "thigh_right"       # optional; when given it must match --unit
    input = "raw"              # CSV only: "raw" counts, or "si" (m/s², rad/s, the
                               # CSV default); binary frames are always "raw"

    [accelerometer]
    scale = 0.00478803         # SI per count: one number, or one per sensor axis
    offset = [12.0, -3.0, 40.0]  # in input units, per sensor axis, subtracted first
    axes = ["x", "-z", "y"]    # output x, y, z = these sensor axes with signs

    [gyroscope]
    scale = 0.00106526
    offset = [0.0, 0.0, 0.0]
    axes = ["x", "y", "z"]

For output axis i: ``si[i] = sign_i * (value[a_i] - offset[a_i]) * scale[a_i]``
where ``axes[i]`` is ``±a_i``. Binary frames always carry int16 raw counts; the
defaults (no file, or a section left out) are ±16 g and ±2000 °/s full scale on
int16, identity axes, no offset. CSV lines are SI unless the file says
``input = "raw"``; SI input defaults to scale 1.

Unknown fields are refused and every bad value is named with its place in the
file (``accelerometer.scale[1] = 0.0: ...``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import msgspec

from pipeline.messages import Vec3

G = 9.80665
ACC_SCALE_DEFAULT = 16.0 * G / 32768.0  # m/s² per count at ±16 g
GYR_SCALE_DEFAULT = math.radians(2000.0) / 32768.0  # rad/s per count at ±2000 °/s
_AXES = {"x": 0, "y": 1, "z": 2}


class SensorCalibration(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """One 3-axis sensor; ``scale`` None means the default of the input kind."""

    scale: float | list[float] | None = None
    offset: list[float] = msgspec.field(default_factory=lambda: [0.0, 0.0, 0.0])
    axes: list[str] = msgspec.field(default_factory=lambda: ["x", "y", "z"])


class CalibrationFile(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    unit: str | None = None
    input: Literal["raw", "si"] | None = None  # None: raw for binary, si for CSV
    accelerometer: SensorCalibration = SensorCalibration()
    gyroscope: SensorCalibration = SensorCalibration()


class AxisMap:
    """Derived coefficients of one sensor: per output axis (source, sign*scale, offset)."""

    __slots__ = ("gain", "offset", "source")

    def __init__(self, source: tuple[int, int, int], gain: Vec3, offset: Vec3) -> None:
        self.source = source
        self.gain = gain  # sign * scale of the source axis
        self.offset = offset  # offset of the source axis

    def to_si(self, v: tuple[float, float, float]) -> Vec3:
        s, g, o = self.source, self.gain, self.offset
        return (
            (v[s[0]] - o[0]) * g[0],
            (v[s[1]] - o[1]) * g[1],
            (v[s[2]] - o[2]) * g[2],
        )

    def from_si(self, si: Vec3) -> Vec3:
        """The input values that give ``si`` (the simulator's inverse)."""
        out = [0.0, 0.0, 0.0]
        for i in range(3):
            out[self.source[i]] = si[i] / self.gain[i] + self.offset[i]
        return (out[0], out[1], out[2])


class Calibration:
    """A unit's calibration, ready to apply."""

    def __init__(
        self,
        spec: CalibrationFile | None = None,
        *,
        fmt: Literal["binary", "csv"] = "binary",
        source: str = "calibration",
    ) -> None:
        spec = spec or CalibrationFile()
        self.spec = spec
        self.unit = spec.unit
        if fmt == "binary" and spec.input == "si":
            raise ValueError(f'{source}: input = "si" is for CSV lines; binary frames are raw')
        self.input: Literal["raw", "si"] = spec.input or ("raw" if fmt == "binary" else "si")
        self.acc = _axis_map(
            spec.accelerometer, "accelerometer", ACC_SCALE_DEFAULT, self.input, source
        )
        self.gyr = _axis_map(spec.gyroscope, "gyroscope", GYR_SCALE_DEFAULT, self.input, source)

    @classmethod
    def load(cls, path: str | Path, *, fmt: Literal["binary", "csv"] = "binary") -> Calibration:
        p = Path(path)
        data = p.read_bytes()  # FileNotFoundError is the user's one-line error
        try:
            spec = msgspec.toml.decode(data, type=CalibrationFile)
        except msgspec.DecodeError as e:
            raise ValueError(f"calibration {p}: {e}") from None
        return cls(spec, fmt=fmt, source=f"calibration {p}")

    def to_si(
        self, acc: tuple[float, float, float], gyr: tuple[float, float, float]
    ) -> tuple[Vec3, Vec3]:
        return self.acc.to_si(acc), self.gyr.to_si(gyr)


def _axis_map(
    spec: SensorCalibration, name: str, raw_default: float, input_kind: str, source: str
) -> AxisMap:
    default = raw_default if input_kind == "raw" else 1.0

    def bad(field: str, value: object, why: str) -> ValueError:
        return ValueError(f"{source}: {name}.{field} = {value!r}: {why}")

    if spec.scale is None:
        scale = [default] * 3
    elif isinstance(spec.scale, list):
        if len(spec.scale) != 3:
            raise bad("scale", spec.scale, "give one number or three (one per sensor axis)")
        scale = list(spec.scale)
    else:
        scale = [spec.scale] * 3
    for i, s in enumerate(scale):
        where = "scale" if not isinstance(spec.scale, list) else f"scale[{i}]"
        if not math.isfinite(s) or not 0.0 < s < 1e3:
            raise bad(where, s, "must be finite, > 0 and < 1000 (SI units per count)")
    if len(spec.offset) != 3:
        raise bad("offset", spec.offset, "give three numbers (one per sensor axis)")
    for i, o in enumerate(spec.offset):
        if not math.isfinite(o) or abs(o) > 1e6:
            raise bad(f"offset[{i}]", o, "must be finite and within ±1e6")
    if len(spec.axes) != 3:
        raise bad("axes", spec.axes, 'give three axes, e.g. ["x", "-z", "y"]')
    sources: list[int] = []
    signs: list[float] = []
    for i, a in enumerate(spec.axes):
        text = a.strip().lower()
        sign = -1.0 if text.startswith("-") else 1.0
        letter = text.lstrip("+-")
        if letter not in _AXES or len(text) - len(letter) > 1:
            raise bad(f"axes[{i}]", a, "must be one of x, y, z with an optional sign (-z, +y)")
        sources.append(_AXES[letter])
        signs.append(sign)
    if sorted(sources) != [0, 1, 2]:
        raise bad("axes", spec.axes, "must name each of x, y, z exactly once")
    gain = tuple(signs[i] * scale[sources[i]] for i in range(3))
    offset = tuple(float(spec.offset[sources[i]]) for i in range(3))
    return AxisMap(
        (sources[0], sources[1], sources[2]),
        (gain[0], gain[1], gain[2]),
        (offset[0], offset[1], offset[2]),
    )
