"""The message contract (docs/contract.md §3): msgspec Structs, JSON on the wire.

The three contract messages (ImuSample, SkeletonFrame, JointAngle) keep their
field names and types forever; new fields only with defaults. CalibState,
OperatorDiag and FilterDiag are jointflow's own (docs/contract.md §2 leaves them to
us) and follow the same rules.

ImuBatch, JointAngleBatch and FilterDiagBatch are the same messages column by
column, several consecutive samples in one message, on the key of the
per-sample message with ``/batch`` appended (``keys.batch``). At 1 kHz one
message per sample costs more in zenoh, JSON and Python per message than the
estimation itself; a batch of 10 ms divides those costs by ten
(docs/deviations.md). ``items()`` gives a batch's per-sample messages.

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
from collections.abc import Callable
from functools import cache
from itertools import chain
from operator import lt as _lt
from typing import Any, Literal, TypeVar

import msgspec
from msgspec import UNSET, Struct, UnsetType

Vec3 = tuple[float, float, float]

#: The skeleton joint names (docs/contract.md §3): the 20 of the Kinect v1 skeleton in
#: snake_case. A driver for another camera maps its joints onto these.
SKELETON_JOINTS: tuple[str, ...] = (
    *("hip_center", "spine", "shoulder_center", "head"),
    *("shoulder_left", "elbow_left", "wrist_left", "hand_left"),
    *("shoulder_right", "elbow_right", "wrist_right", "hand_right"),
    *("hip_left", "knee_left", "ankle_left", "foot_left"),
    *("hip_right", "knee_right", "ankle_right", "foot_right"),
)
Mode = Literal["calibrating", "inertial"]


_isfinite = math.isfinite
_chain = chain.from_iterable


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")


def _finite_vec(name: str, values: Vec3 | list[float]) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {list(values)!r}")


#: the most samples one batch message may carry
MAX_BATCH = 4096


def _columns(name: str, ts: list[int], t_ns: int, *cols: tuple[str, list[Any], bool]) -> None:
    """A batch's shape: 1..MAX_BATCH samples, times strictly increasing and the
    last one ``t_ns``, every column as long as ``ts_ns`` (an optional one may
    be empty), every number finite."""
    n = len(ts)
    if not 0 < n <= MAX_BATCH:
        raise ValueError(f"{name}: 1 to {MAX_BATCH} samples, got {n}")
    if ts[-1] != t_ns:
        raise ValueError(f"{name}: t_ns {t_ns} is not the last sample's time {ts[-1]}")
    if not all(map(_lt, ts, ts[1:])):  # C-level: a generator costs 8x
        raise ValueError(f"{name}: ts_ns must increase strictly")
    for field, col, optional in cols:
        if len(col) != n and not (optional and not col):
            raise ValueError(f"{name}: {field} has {len(col)} values for {n} samples")


def _finite_rows(name: str, rows: list[Vec3]) -> None:
    # one C-level sum over every number instead of a Python test per number: a
    # NaN or an infinity makes it non-finite (so would values near 1e308, garbage)
    if not math.isfinite(sum(_chain(rows))):
        bad = next((r for r in rows if not math.isfinite(sum(r))), None)
        if bad is not None:
            raise ValueError(f"{name} must be finite, got {list(bad)!r}")
        raise ValueError(f"{name} must be finite, got values whose sum overflows")


def _finite_col(name: str, col: list[float]) -> None:
    if not math.isfinite(sum(col)):
        bad = next(v for v in col if not math.isfinite(v))
        raise ValueError(f"{name} must be finite, got {bad!r}")


class ImuSample(Struct, frozen=True, gc=False):
    """One sample of a 3-axis accelerometer + 3-axis gyroscope unit."""

    t_ns: int
    seq: int
    unit: str
    acc_m_s2: Vec3
    gyr_rad_s: Vec3

    def __post_init__(self) -> None:
        # one C-level sum per vector (a NaN or an infinity makes it non-finite)
        if not _isfinite(sum(self.acc_m_s2)):
            _finite_vec("acc_m_s2", self.acc_m_s2)
        if not _isfinite(sum(self.gyr_rad_s)):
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
        if not _isfinite(self.angle_rad):
            _finite("angle_rad", self.angle_rad)
        v = self.var_rad2
        if v is not UNSET and not (v >= 0.0 and _isfinite(v)):
            _finite("var_rad2", v)
            raise ValueError(f"var_rad2 must be >= 0, got {v!r}")


class CalibState(Struct, frozen=True):
    """The calibration of one joint's sensors (``calib/{joint}``).

    ``gyro_bias_rad_s`` is b_ω and ``accel_offset_rad`` is e_θ of the state
    [θ, b_ω, e_θ] (docs/contract.md §1): the accelerometer measures θ − e_θ.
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


class ImuBatch(Struct, frozen=True, gc=False):
    """Consecutive samples of one unit (``imu/{unit}/batch``): sample i is
    ImuSample(ts_ns[i], seq + i, unit, acc_m_s2[i], gyr_rad_s[i]); ``t_ns`` is
    the last sample's time (the message's time: MCAP publish time, order checks)."""

    t_ns: int
    seq: int
    unit: str
    ts_ns: list[int]
    acc_m_s2: list[Vec3]
    gyr_rad_s: list[Vec3]

    def __post_init__(self) -> None:
        _columns(
            "ImuBatch",
            self.ts_ns,
            self.t_ns,
            ("acc_m_s2", self.acc_m_s2, False),
            ("gyr_rad_s", self.gyr_rad_s, False),
        )
        _finite_rows("acc_m_s2", self.acc_m_s2)
        _finite_rows("gyr_rad_s", self.gyr_rad_s)

    def items(self) -> list[ImuSample]:
        s, u = self.seq, self.unit
        return [
            ImuSample(t, s + i, u, a, g)
            for i, (t, a, g) in enumerate(
                zip(self.ts_ns, self.acc_m_s2, self.gyr_rad_s, strict=True)
            )
        ]


class JointAngleBatch(Struct, frozen=True, gc=False):
    """Consecutive angles of one joint and source (``angle/{joint}/{source}/batch``,
    ``truth/{joint}/batch``); ``var_rad2`` empty where unknown."""

    t_ns: int
    joint: str
    source: str
    ts_ns: list[int]
    angle_rad: list[float]
    var_rad2: list[float] = []

    def __post_init__(self) -> None:
        _columns(
            "JointAngleBatch",
            self.ts_ns,
            self.t_ns,
            ("angle_rad", self.angle_rad, False),
            ("var_rad2", self.var_rad2, True),
        )
        _finite_col("angle_rad", self.angle_rad)
        if self.var_rad2:
            _finite_col("var_rad2", self.var_rad2)
            if min(self.var_rad2) < 0.0:
                raise ValueError(f"var_rad2 must be >= 0, got {min(self.var_rad2)!r}")

    def items(self) -> list[JointAngle]:
        j, src = self.joint, self.source
        if not self.var_rad2:
            return [
                JointAngle(t, j, src, a) for t, a in zip(self.ts_ns, self.angle_rad, strict=True)
            ]
        return [
            JointAngle(t, j, src, a, v)
            for t, a, v in zip(self.ts_ns, self.angle_rad, self.var_rad2, strict=True)
        ]


class FilterDiagBatch(Struct, frozen=True, gc=False):
    """Consecutive corrections of one joint's filter from one source, in one mode
    (``diag/{operator}/filter/{joint}/batch``); ``rejected`` empty: none was."""

    t_ns: int
    joint: str
    source: str
    mode: Mode
    ts_ns: list[int]
    innovation_rad: list[float]
    nis: list[float]
    r_rad2: list[float]
    rejected: list[bool] = []

    def __post_init__(self) -> None:
        _columns(
            "FilterDiagBatch",
            self.ts_ns,
            self.t_ns,
            ("innovation_rad", self.innovation_rad, False),
            ("nis", self.nis, False),
            ("r_rad2", self.r_rad2, False),
            ("rejected", self.rejected, True),
        )
        _finite_col("innovation_rad", self.innovation_rad)
        _finite_col("nis", self.nis)
        _finite_col("r_rad2", self.r_rad2)

    def items(self) -> list[FilterDiag]:
        rej = self.rejected or [False] * len(self.ts_ns)
        j, src, m = self.joint, self.source, self.mode
        return [
            FilterDiag(t, j, src, m, y, n, r, x)
            for t, y, n, r, x in zip(
                self.ts_ns, self.innovation_rad, self.nis, self.r_rad2, rej, strict=True
            )
        ]


#: a batch type -> the type of its items
BATCH_OF: dict[type[Struct], type[Struct]] = {
    ImuBatch: ImuSample,
    JointAngleBatch: JointAngle,
    FilterDiagBatch: FilterDiag,
}
#: a per-sample type -> its batch type
BATCH_FOR: dict[type[Struct], type[Struct]] = {v: k for k, v in BATCH_OF.items()}


def items(msg: Struct) -> list[Any]:
    """The per-sample messages of ``msg``: a batch's items, or ``[msg]``."""
    if type(msg) in BATCH_OF:
        return msg.items()  # type: ignore[attr-defined,no-any-return]
    return [msg]


Message = (
    ImuSample
    | SkeletonFrame
    | JointAngle
    | CalibState
    | OperatorDiag
    | FilterDiag
    | ImuBatch
    | JointAngleBatch
    | FilterDiagBatch
)
M = TypeVar("M", bound=Struct)

_encoder = msgspec.json.Encoder()


#: JSON bytes of a message (its own ``__post_init__`` already refused NaN)
encode: Callable[[Struct], bytes] = _encoder.encode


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
