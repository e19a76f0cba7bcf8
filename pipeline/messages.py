"""The message contract (DESIGN.md §3): msgspec Structs, JSON on the wire.

The three contract messages (ImuSample, SkeletonFrame, JointAngle) keep their
field names and types forever; new fields only with defaults. CalibState,
OperatorDiag and FilterDiag are jointflow's own (DESIGN.md §2 leaves them to
us) and follow the same rules.

Every message refuses NaN and infinities when it is built *and* when it is
decoded: msgspec's encoder would silently write them as ``null`` and its
decoder turns ``1e999`` into ``inf``. ``__post_init__`` runs in both paths, and
a ValueError raised there surfaces from ``decode`` as ``msgspec.ValidationError``
(a ``msgspec.DecodeError``), so one ``except msgspec.DecodeError`` at the edge
catches malformed JSON, wrong types and non-finite numbers alike.

Use ``encode(msg)`` and ``decoder(T).decode(buf)``: one encoder for all types
and one cached decoder per type.
"""

from __future__ import annotations

import math
from functools import cache
from typing import Any, Literal, TypeVar

import msgspec
from msgspec import UNSET, Struct, UnsetType

Vec3 = tuple[float, float, float]

#: The skeleton joint names (DESIGN.md §3): the 20 of the Kinect v1 skeleton in
#: snake_case. A driver for another camera maps its joints onto these.
SKELETON_JOINTS: tuple[str, ...] = (
    *("hip_center", "spine", "shoulder_center", "head"),
    *("shoulder_left", "elbow_left", "wrist_left", "hand_left"),
    *("shoulder_right", "elbow_right", "wrist_right", "hand_right"),
    *("hip_left", "knee_left", "ankle_left", "foot_left"),
    *("hip_right", "knee_right", "ankle_right", "foot_right"),
)
Mode = Literal["calibrating", "inertial"]


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")


def _finite_vec(name: str, values: Vec3 | list[float]) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {list(values)!r}")


class ImuSample(Struct, frozen=True, gc=False):
    """One sample of a 3-axis accelerometer + 3-axis gyroscope unit."""

    t_ns: int
    seq: int
    unit: str
    acc_m_s2: Vec3
    gyr_rad_s: Vec3

    def __post_init__(self) -> None:
        _finite_vec("acc_m_s2", self.acc_m_s2)
        _finite_vec("gyr_rad_s", self.gyr_rad_s)


class SkeletonFrame(Struct, frozen=True):
    """One skeleton from the camera; ``t_ns`` is the capture time."""

    t_ns: int
    seq: int
    camera: str
    joints: dict[str, Vec3]
    confidence: dict[str, float] = {}

    def __post_init__(self) -> None:
        for name, xyz in self.joints.items():
            _finite_vec(f"joints[{name}]", xyz)
        for name, c in self.confidence.items():
            _finite(f"confidence[{name}]", c)
            if not 0.0 <= c <= 1.0:
                raise ValueError(f"confidence[{name}] must be in 0..1, got {c!r}")


class JointAngle(Struct, frozen=True, gc=False):
    """A joint angle (or a segment inclination) from one source."""

    t_ns: int
    joint: str
    source: str
    angle_rad: float
    var_rad2: float | UnsetType = UNSET  # absent, not null, where unknown

    def __post_init__(self) -> None:
        _finite("angle_rad", self.angle_rad)
        if self.var_rad2 is not UNSET:
            _finite("var_rad2", self.var_rad2)
            if self.var_rad2 < 0.0:
                raise ValueError(f"var_rad2 must be >= 0, got {self.var_rad2!r}")


class CalibState(Struct, frozen=True):
    """The calibration of one joint's sensors (``calib/{joint}``).

    ``gyro_bias_rad_s`` is b_ω and ``accel_offset_rad`` is e_θ of the state
    [θ, b_ω, e_θ] (DESIGN.md §1): the accelerometer measures θ − e_θ.
    ``last_calibrated_ns`` is 0 when the joint was never calibrated.
    """

    t_ns: int
    subject: str
    joint: str
    mode: Mode
    gyro_bias_rad_s: float
    gyro_bias_var: float
    accel_offset_rad: float
    accel_offset_var: float
    last_calibrated_ns: int = 0
    site: str = ""
    recalibration_needed: bool = False
    reason: str = ""

    def __post_init__(self) -> None:
        for name in ("gyro_bias_rad_s", "gyro_bias_var", "accel_offset_rad", "accel_offset_var"):
            _finite(name, getattr(self, name))


class OperatorDiag(Struct, frozen=True):
    """Counts an operator adapter publishes on ``diag/{operator}`` (about 1 Hz).

    ``bad`` and ``dropped`` are keyed by reason; every message that came in is
    in ``received``; every message the core published is in ``published``.
    """

    t_ns: int
    operator: str
    received: int
    published: int
    bad: dict[str, int] = {}
    dropped: dict[str, int] = {}
    queue_depth: int = 0
    queue_high_water: int = 0
    uptime_s: float = 0.0
    notes: dict[str, str] = {}


class FilterDiag(Struct, frozen=True, gc=False):
    """One correction of the Kalman filter (``diag/{operator}/filter/{joint}``).

    ``source`` is ``accel`` or ``camera``; ``innovation_rad`` is z − Hx⁻,
    ``nis`` the normalised innovation squared y²/S, ``r_rad2`` the measurement
    variance used (Eq. 4 for the accelerometer), ``rejected`` whether the
    innovation test refused the measurement.
    """

    t_ns: int
    joint: str
    source: str
    mode: Mode
    innovation_rad: float
    nis: float
    r_rad2: float
    rejected: bool = False

    def __post_init__(self) -> None:
        _finite("innovation_rad", self.innovation_rad)
        _finite("nis", self.nis)
        _finite("r_rad2", self.r_rad2)


Message = ImuSample | SkeletonFrame | JointAngle | CalibState | OperatorDiag | FilterDiag
M = TypeVar("M", bound=Struct)

_encoder = msgspec.json.Encoder()


def encode(msg: Struct) -> bytes:
    """JSON bytes of a message (its own ``__post_init__`` already refused NaN)."""
    return _encoder.encode(msg)


@cache
def decoder(msg_type: type[M]) -> msgspec.json.Decoder[M]:
    """The one reused decoder of a message type."""
    return msgspec.json.Decoder(msg_type)


def decode(msg_type: type[M], data: bytes | bytearray | memoryview) -> M:
    """Decode and validate; raises ``msgspec.DecodeError`` with a clear reason."""
    result: M = decoder(msg_type).decode(data)
    return result


def json_schema(msg_type: type[Struct]) -> dict[str, Any]:
    """A self-contained JSON schema of a message, as MCAP viewers want it.

    msgspec emits ``$ref`` into ``$defs`` and ``anyOf`` unions; Foxglove and
    Lichtblick want neither, so the references are inlined and the UNSET
    alternative (an absent field) is not a type of its own.
    """
    raw = msgspec.json.schema(msg_type)
    defs = raw.get("$defs", {})

    def inline(node: Any) -> Any:
        if isinstance(node, dict):
            if "$ref" in node:
                name = node["$ref"].rsplit("/", 1)[-1]
                return inline(defs[name])
            if "anyOf" in node:
                options = [inline(o) for o in node["anyOf"] if o.get("type") != "null"]
                if len(options) == 1:
                    return options[0]
                return {**{k: v for k, v in node.items() if k != "anyOf"}, "anyOf": options}
            return {k: inline(v) for k, v in node.items() if k != "$defs"}
        if isinstance(node, list):
            return [inline(v) for v in node]
        return node

    schema: dict[str, Any] = inline(raw)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema.setdefault("title", msg_type.__name__)
    return schema
