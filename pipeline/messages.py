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
(docs/deviations.md 9). A batch's columns are binary: the little-endian bytes
of int64 times, float64 numbers (n × 3 for a Vec3 column), uint8 bools, which
JSON carries as base64 strings (docs/deviations.md 16). A column's attribute
(``b.acc_m_s2``) is a read-only numpy view of its bytes (field ``acc_m_s2_le``);
``T.of(...)`` builds a batch from arrays, ``items()`` gives its per-sample
messages. ``decoder(T)`` also reads the JSON lists of numbers that recordings
made before the binary columns hold (``BatchDecoder``).

Every message refuses NaN and infinities when it is decoded, and every
per-sample message when it is built as well: msgspec's encoder would silently
write them as ``null`` and its decoder turns ``1e999`` into ``inf``.
``__post_init__`` runs in both paths, and a ValueError raised there surfaces
from ``decode`` as ``msgspec.ValidationError`` (a ``msgspec.DecodeError``), so
one ``except msgspec.DecodeError`` at the edge catches malformed JSON, wrong
types and non-finite numbers alike. A batch checks its shape when built and
its numbers when decoded (``_Batch``): binary columns carry a NaN as a NaN.

Use ``encode(msg)`` and ``decoder(T).decode(buf)``: one encoder for all types
and one cached decoder per type.
"""

from __future__ import annotations

import math
import operator
import sys
from array import array
from collections.abc import Callable
from functools import cache
from operator import lt as _lt
from typing import (
    Annotated,
    Any,
    ClassVar,
    Generic,
    Literal,
    NamedTuple,
    NoReturn,
    Protocol,
    TypeVar,
)

import msgspec
import numpy as np
from msgspec import UNSET, Struct, UnsetType
from numpy.typing import NDArray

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


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")


def _finite_vec(name: str, values: Vec3 | list[float]) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {list(values)!r}")


#: the most samples one batch message may carry
MAX_BATCH = 4096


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


class HingeMounting(Struct, frozen=True):
    """A hinge found from data as e_θ was learned against it (CalibState.hinge),
    in the two units' frames: the axes j_p, j_d (unit vectors), the centres
    o_p, o_d (m), and each unit's along direction ⟂ j (unit vector: its
    gravity at the hinge's first sample), which sets θ_a's zero."""

    hinge_proximal: Vec3
    hinge_distal: Vec3
    centre_proximal_m: Vec3
    centre_distal_m: Vec3
    along_proximal: Vec3
    along_distal: Vec3

    def __post_init__(self) -> None:
        for name in self.__struct_fields__:
            _finite_vec(name, getattr(self, name))


class CalibState(Struct, frozen=True):
    """The calibration of one joint's sensors (``calib/{joint}``).

    ``gyro_bias_rad_s`` is b_ω and ``accel_offset_rad`` is e_θ of the state
    [θ, b_ω, e_θ] (docs/contract.md §1): the accelerometer measures θ − e_θ.
    ``last_calibrated_ns`` is 0 when the joint was never calibrated.
    ``hinge``: a knee's or ankle's hinge found from data (``[filter] method =
    "vqf"``), what e_θ was learned against, for a later session to adopt
    (§1.7); absent (not null) otherwise, and in every file written before it.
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
    hinge: HingeMounting | UnsetType = UNSET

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


#: the columns' byte order and types on the wire (docs/contract.md §3.4)
I64, F64, U8 = np.dtype("<i8"), np.dtype("<f8"), np.dtype("u1")
Ints = NDArray[np.int64]
Floats = NDArray[np.float64]


#: the column fields' types: bytes, described in the JSON schema
_B64 = "base64 of the bytes, sample after sample, of "
_TS = Annotated[bytes, msgspec.Meta(description=_B64 + "int64 little-endian: times, ns")]
_ACC = Annotated[bytes, msgspec.Meta(description=_B64 + "3 float64 little-endian (x y z): m/s²")]
_GYR = Annotated[bytes, msgspec.Meta(description=_B64 + "3 float64 little-endian (x y z): rad/s")]
_RAD = Annotated[bytes, msgspec.Meta(description=_B64 + "float64 little-endian: rad")]
_RAD2 = Annotated[bytes, msgspec.Meta(description=_B64 + "float64 little-endian: rad²")]
_NUM = Annotated[bytes, msgspec.Meta(description=_B64 + "float64 little-endian")]
_VAR = Annotated[
    bytes, msgspec.Meta(description=_B64 + "float64 little-endian: rad²; empty: unknown")
]
_BOOL = Annotated[bytes, msgspec.Meta(description=_B64 + "uint8, 0 or 1; empty: none")]


class Column(NamedTuple):
    """A batch column: its name on the wire (and of its array accessor; the
    bytes are the field ``raw``), its element type and numbers per sample,
    whether it may be empty (unknown for all) and must be >= 0."""

    name: str
    raw: str
    dtype: np.dtype[Any]
    width: int = 1
    optional: bool = False
    nonnegative: bool = False


def _column(name: str, dtype: np.dtype[Any], width: int = 1, **kw: bool) -> Column:
    return Column(name, f"{name}_le", dtype, width, **kw)


def _array(raw: bytes, dtype: np.dtype[Any], width: int) -> NDArray[Any]:
    a = np.frombuffer(raw, dtype)
    return a.reshape(-1, width) if width > 1 else a


def column_bytes(values: Any, dtype: np.dtype[Any]) -> bytes:
    """An array-like's numbers as the little-endian bytes of a column."""
    return np.ascontiguousarray(values, dtype=dtype).tobytes()


def packed_bytes(values: array[Any]) -> bytes:
    """An ``array.array`` of int64 ('q') or float64 ('d') as a column's
    little-endian bytes (an array is in the machine's order)."""
    if sys.byteorder == "big":
        values = array(values.typecode, values)
        values.byteswap()
    return values.tobytes()


def extend_packed(values: array[Any], raw: bytes) -> None:
    """Append a column's little-endian bytes to an ``array.array`` of its type."""
    if sys.byteorder == "little":
        values.frombytes(raw)
    else:
        values.extend(np.frombuffer(raw, I64 if values.typecode == "q" else F64).tolist())


#: x · 0 is 0 for every finite x and NaN for NaN and ±inf: one dot product
#: tells whether a column is finite (a reduction such as isfinite().all()
#: costs 2-3x as much per call at a batch's sizes)
_ZEROS = np.zeros(MAX_BATCH * 6)  # an ImuBatch's acc and gyr together
#: columns up to this many bytes are checked in Python over a memoryview (in
#: the machine's order): at a few samples a batch, a numpy call costs more
_SMALL = 256 if sys.byteorder == "little" else 0


def _increasing(raw: bytes) -> bool:
    if len(raw) <= _SMALL:
        t = memoryview(raw).cast("q")
        return all(map(_lt, t, t[1:]))
    a = np.frombuffer(raw, I64)
    return not np.count_nonzero(a[1:] <= a[:-1])


def _finite_column(raw: bytes) -> bool:
    # a NaN or an infinity makes the sum non-finite; so may finite numbers
    # near 1e308, which the exact test then tells apart
    if len(raw) <= _SMALL and math.isfinite(sum(memoryview(raw).cast("d"))):
        return True
    a = np.frombuffer(raw, F64)
    return math.isfinite(a.dot(_ZEROS[: len(a)]))


def _nonnegative(raw: bytes) -> bool:
    if len(raw) <= _SMALL:
        return min(memoryview(raw).cast("d")) >= 0.0
    return not np.count_nonzero(np.frombuffer(raw, F64) < 0.0)


class _Batch(Struct, frozen=True, gc=False):
    """What the three batch types share: binary columns (``bytes``, read as
    numpy arrays without a copy). ``__post_init__`` (built or decoded) checks
    their shape: 1..MAX_BATCH samples, every column as long as ``ts_ns`` (an
    optional one may be empty), ``t_ns`` the last time. ``check_values`` (run
    by ``decoder``'s decode) checks the numbers: finite, times strictly
    increasing, variances >= 0, bools 0 or 1. A batch built from arrays is not
    checked for values: its bytes carry a NaN as a NaN (JSON's ``null`` was
    the reason to check when built), and every decoder refuses it."""

    COLUMNS: ClassVar[tuple[Column, ...]]

    t_ns: int

    def _shape_error(self) -> NoReturn:
        """What is wrong with the shape (each type's ``__post_init__`` found
        something, in one expression)."""
        name = type(self).__name__
        for col in self.COLUMNS:
            v = getattr(self, col.raw)
            if type(v) is not bytes:
                raise TypeError(
                    f"{name}: {col.raw} is the column's little-endian bytes, got "
                    f"{type(v).__name__} ({name}.of takes arrays)"
                )
        ts_raw: bytes = getattr(self, "ts_ns_le")  # noqa: B009 (the subclasses' field)
        n, rest = divmod(len(ts_raw), 8)
        if rest or not 0 < n <= MAX_BATCH:
            raise ValueError(f"{name}: 1 to {MAX_BATCH} samples, got {len(ts_raw)} bytes of ts_ns")
        last = int.from_bytes(ts_raw[-8:], "little", signed=True)
        if last != self.t_ns:
            raise ValueError(f"{name}: t_ns {self.t_ns} is not the last sample's time {last}")
        for col in self.COLUMNS[1:]:
            size = len(getattr(self, col.raw))
            if size != n * col.width * col.dtype.itemsize and not (col.optional and not size):
                per = col.width * col.dtype.itemsize
                raise ValueError(
                    f"{name}: {col.name} has {size} bytes ({size / per:g} samples) for {n} samples"
                )
        raise AssertionError(f"{name}: a shape error not found again")

    def check_values(self) -> None:
        """Raise ValueError unless every number is finite, the times increase
        strictly, variances are >= 0 and bools 0 or 1."""
        if not _increasing(getattr(self, "ts_ns_le")):  # noqa: B009
            raise ValueError(f"{type(self).__name__}: ts_ns must increase strictly")
        for col in self.COLUMNS[1:]:
            raw = getattr(self, col.raw)
            if not raw:
                continue
            if col.dtype is U8:
                if max(raw) > 1:
                    raise ValueError(f"{col.name} must be 0 or 1, got {max(raw)}")
                continue
            if not _finite_column(raw):
                a = np.frombuffer(raw, F64)
                raise ValueError(f"{col.name} must be finite, got {float(a[~np.isfinite(a)][0])!r}")
            if col.nonnegative and not _nonnegative(raw):
                raise ValueError(
                    f"{col.name} must be >= 0, got {float(np.frombuffer(raw, F64).min())!r}"
                )

    def __len__(self) -> int:
        return len(getattr(self, "ts_ns_le")) // 8  # noqa: B009

    @property
    def ts_ns(self) -> Ints:
        """The samples' times, ns (read-only int64 view)."""
        return np.frombuffer(getattr(self, "ts_ns_le"), I64)  # noqa: B009


B = TypeVar("B", bound=_Batch)

_RENAME_IMU = {"ts_ns_le": "ts_ns", "acc_m_s2_le": "acc_m_s2", "gyr_rad_s_le": "gyr_rad_s"}


class ImuBatch(_Batch, frozen=True, gc=False, rename=_RENAME_IMU):
    """Consecutive samples of one unit (``imu/{unit}/batch``): sample i is
    ImuSample(ts_ns[i], seq + i, unit, acc_m_s2[i], gyr_rad_s[i]); ``t_ns`` is
    the last sample's time (the message's time: MCAP publish time, order checks).
    Columns: ``ts_ns`` int64, ``acc_m_s2`` and ``gyr_rad_s`` n × 3 float64."""

    COLUMNS: ClassVar[tuple[Column, ...]] = (
        _column("ts_ns", I64),
        _column("acc_m_s2", F64, 3),
        _column("gyr_rad_s", F64, 3),
    )

    seq: int
    unit: str
    ts_ns_le: _TS
    acc_m_s2_le: _ACC
    gyr_rad_s_le: _GYR

    def __post_init__(self) -> None:
        ts = self.ts_ns_le
        size = 3 * len(ts)
        if (
            len(ts) & 7
            or not 0 < len(ts) <= 8 * MAX_BATCH
            or len(self.acc_m_s2_le) != size
            or len(self.gyr_rad_s_le) != size
            or int.from_bytes(ts[-8:], "little", signed=True) != self.t_ns
        ):
            self._shape_error()

    def check_values(self) -> None:
        # the common case in two tests (acc and gyr one column), the error
        # found and told by the general check
        both = self.acc_m_s2_le + self.gyr_rad_s_le
        if not (_increasing(self.ts_ns_le) and _finite_column(both)):
            super().check_values()

    @property
    def acc_m_s2(self) -> Floats:
        """n × 3, m/s² (read-only view)."""
        return _array(self.acc_m_s2_le, F64, 3)

    @property
    def gyr_rad_s(self) -> Floats:
        """n × 3, rad/s (read-only view)."""
        return _array(self.gyr_rad_s_le, F64, 3)

    @classmethod
    def of(cls, seq: int, unit: str, ts_ns: Any, acc_m_s2: Any, gyr_rad_s: Any) -> ImuBatch:
        """From array-likes (times; n × 3 rows); ``t_ns`` is the last time."""
        ts = column_bytes(ts_ns, I64)
        t_ns = int(np.frombuffer(ts, I64)[-1]) if ts else 0
        return cls(t_ns, seq, unit, ts, column_bytes(acc_m_s2, F64),
                   column_bytes(gyr_rad_s, F64))  # fmt: skip

    def items(self) -> list[ImuSample]:
        s, u = self.seq, self.unit
        acc, gyr = map(tuple, self.acc_m_s2.tolist()), map(tuple, self.gyr_rad_s.tolist())
        return [
            ImuSample(t, s + i, u, a, g)
            for i, (t, a, g) in enumerate(zip(self.ts_ns.tolist(), acc, gyr, strict=True))
        ]


_RENAME_ANGLE = {"ts_ns_le": "ts_ns", "angle_rad_le": "angle_rad", "var_rad2_le": "var_rad2"}


class JointAngleBatch(_Batch, frozen=True, gc=False, rename=_RENAME_ANGLE):
    """Consecutive angles of one joint and source (``angle/{joint}/{source}/batch``,
    ``truth/{joint}/batch``). Columns: ``ts_ns`` int64, ``angle_rad`` float64,
    ``var_rad2`` float64 ≥ 0, empty where unknown."""

    COLUMNS: ClassVar[tuple[Column, ...]] = (
        _column("ts_ns", I64),
        _column("angle_rad", F64),
        _column("var_rad2", F64, optional=True, nonnegative=True),
    )

    joint: str
    source: str
    ts_ns_le: _TS
    angle_rad_le: _RAD
    var_rad2_le: _VAR = b""

    def __post_init__(self) -> None:
        ts = self.ts_ns_le
        size = len(ts)
        if (
            size & 7
            or not 0 < size <= 8 * MAX_BATCH
            or len(self.angle_rad_le) != size
            or len(self.var_rad2_le) not in (size, 0)
            or int.from_bytes(ts[-8:], "little", signed=True) != self.t_ns
        ):
            self._shape_error()

    @property
    def angle_rad(self) -> Floats:
        """rad (read-only view)."""
        return _array(self.angle_rad_le, F64, 1)

    @property
    def var_rad2(self) -> Floats:
        """rad², empty where unknown (read-only view)."""
        return _array(self.var_rad2_le, F64, 1)

    @classmethod
    def of(cls, joint: str, source: str, ts_ns: Any, angle_rad: Any,
           var_rad2: Any = ()) -> JointAngleBatch:  # fmt: skip
        """From array-likes; ``var_rad2`` empty: unknown for all."""
        ts = column_bytes(ts_ns, I64)
        t_ns = int(np.frombuffer(ts, I64)[-1]) if ts else 0
        return cls(t_ns, joint, source, ts, column_bytes(angle_rad, F64),
                   column_bytes(var_rad2, F64))  # fmt: skip

    def items(self) -> list[JointAngle]:
        j, src, ts, angles = self.joint, self.source, self.ts_ns.tolist(), self.angle_rad.tolist()
        if not self.var_rad2_le:
            return [JointAngle(t, j, src, a) for t, a in zip(ts, angles, strict=True)]
        return [
            JointAngle(t, j, src, a, v)
            for t, a, v in zip(ts, angles, self.var_rad2.tolist(), strict=True)
        ]


_RENAME_DIAG = {
    "ts_ns_le": "ts_ns",
    "innovation_rad_le": "innovation_rad",
    "nis_le": "nis",
    "r_rad2_le": "r_rad2",
    "rejected_le": "rejected",
}


class FilterDiagBatch(_Batch, frozen=True, gc=False, rename=_RENAME_DIAG):
    """Consecutive corrections of one joint's filter from one source, in one mode
    (``diag/{operator}/filter/{joint}/batch``). Columns: ``ts_ns`` int64,
    ``innovation_rad``, ``nis``, ``r_rad2`` float64, ``rejected`` uint8 0/1,
    empty: none was."""

    COLUMNS: ClassVar[tuple[Column, ...]] = (
        _column("ts_ns", I64),
        _column("innovation_rad", F64),
        _column("nis", F64),
        _column("r_rad2", F64),
        _column("rejected", U8, optional=True),
    )

    joint: str
    source: str
    mode: Mode
    ts_ns_le: _TS
    innovation_rad_le: _RAD
    nis_le: _NUM
    r_rad2_le: _RAD2
    rejected_le: _BOOL = b""

    def __post_init__(self) -> None:
        ts = self.ts_ns_le
        size = len(ts)
        if (
            size & 7
            or not 0 < size <= 8 * MAX_BATCH
            or len(self.innovation_rad_le) != size
            or len(self.nis_le) != size
            or len(self.r_rad2_le) != size
            or len(self.rejected_le) not in (size >> 3, 0)
            or int.from_bytes(ts[-8:], "little", signed=True) != self.t_ns
        ):
            self._shape_error()

    @property
    def innovation_rad(self) -> Floats:
        return _array(self.innovation_rad_le, F64, 1)

    @property
    def nis(self) -> Floats:
        return _array(self.nis_le, F64, 1)

    @property
    def r_rad2(self) -> Floats:
        return _array(self.r_rad2_le, F64, 1)

    @property
    def rejected(self) -> NDArray[np.uint8]:
        """0/1, empty: none was rejected."""
        return _array(self.rejected_le, U8, 1)

    @classmethod
    def of(cls, joint: str, source: str, mode: Mode, ts_ns: Any, innovation_rad: Any,
           nis: Any, r_rad2: Any, rejected: Any = ()) -> FilterDiagBatch:  # fmt: skip
        """From array-likes; ``rejected`` (bools) empty: none was."""
        ts = column_bytes(ts_ns, I64)
        t_ns = int(np.frombuffer(ts, I64)[-1]) if ts else 0
        return cls(t_ns, joint, source, mode, ts, column_bytes(innovation_rad, F64),
                   column_bytes(nis, F64), column_bytes(r_rad2, F64),
                   column_bytes(rejected, U8))  # fmt: skip

    def items(self) -> list[FilterDiag]:
        n = len(self)
        rej = self.rejected.astype(bool).tolist() if self.rejected_le else [False] * n
        j, src, m = self.joint, self.source, self.mode
        ts, ys = self.ts_ns.tolist(), self.innovation_rad.tolist()
        nis, rs = self.nis.tolist(), self.r_rad2.tolist()
        return [
            FilterDiag(t, j, src, m, y, s, r, x)
            for t, y, s, r, x in zip(ts, ys, nis, rs, rej, strict=True)
        ]


#: a batch's ``ts_ns`` as a reader that only counts samples declares it: the
#: binary column, or the list of a recording made before it
TimesColumn = bytes | list[int]


def sample_count(ts_ns: TimesColumn) -> int:
    """The samples of a batch's ``ts_ns`` read as a TimesColumn."""
    return len(ts_ns) // 8 if type(ts_ns) is bytes else len(ts_ns)


def as_lists(batch: _Batch) -> dict[str, Any]:
    """A batch as the JSON object of its list form (the columns as lists of
    numbers, bools for a bool column): what a recording made before the
    binary columns holds, for tools and comparisons."""
    out: dict[str, Any] = {}
    cols = {c.raw: c for c in batch.COLUMNS}
    for f in msgspec.structs.fields(batch):
        v = getattr(batch, f.name)
        c = cols.get(f.name)
        if c is not None:
            a = _array(v, c.dtype, c.width)
            v = (a.astype(bool) if c.dtype is U8 else a).tolist()
        out[f.encode_name] = v
    return out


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
M_co = TypeVar("M_co", covariant=True)

_encoder = msgspec.json.Encoder()


#: JSON bytes of a message (its own ``__post_init__`` already refused NaN)
encode: Callable[[Struct], bytes] = _encoder.encode


class Decoder(Protocol[M_co]):
    def decode(self, buf: bytes | bytearray | memoryview, /) -> M_co: ...


class BatchDecoder(Generic[B]):
    """A batch type's decoder. Its columns are base64 of little-endian binary;
    a recording made before that (docs/deviations.md 16) has them as JSON
    lists of numbers, which are read too (into the same binary columns, checked
    alike): tried when the binary form does not validate, so that a current
    payload pays nothing for it, and a bad payload's error is the one of the
    form it is in."""

    def __init__(self, batch_type: type[B]) -> None:
        self.type = batch_type
        self._binary = msgspec.json.Decoder(batch_type)
        self._either = msgspec.json.Decoder(_either_form(batch_type))

    def decode(self, buf: bytes | bytearray | memoryview, /) -> B:
        try:
            b = self._binary.decode(buf)
            b.check_values()
            return b
        except (msgspec.ValidationError, ValueError):
            return self.decode_form(buf)[0]  # the error, or the list form

    def decode_form(self, buf: bytes | bytearray | memoryview) -> tuple[B, bool]:
        """The batch, and whether ``buf`` had its columns in the list form."""
        try:
            b = self._binary.decode(buf)
        except msgspec.ValidationError:
            pass
        else:
            try:
                b.check_values()
            except ValueError as e:
                raise msgspec.ValidationError(str(e)) from None
            return b, False
        w = self._either.decode(buf)  # raises this form's own error
        values = msgspec.structs.asdict(w)
        for col in self.type.COLUMNS:
            v = values[col.raw]
            if type(v) is list:
                try:
                    values[col.raw] = column_bytes(v, col.dtype)
                except (ValueError, OverflowError) as e:
                    raise msgspec.ValidationError(f"{col.name}: {e}") from None
        try:
            b = self.type(**values)
            b.check_values()
        except ValueError as e:
            raise msgspec.ValidationError(str(e)) from None
        return b, True


#: a column's numbers in the list form of recordings before the binary columns
_LIST_ITEM: dict[tuple[str, int], Any] = {
    ("i", 1): int,
    ("f", 1): float,
    ("f", 3): Vec3,
    ("u", 1): bool,
}


@cache
def _either_form(batch_type: type[_Batch]) -> type[Struct]:
    """``batch_type`` with each column either binary (base64) or a list of
    numbers, unchecked."""
    cols = {c.raw: c for c in batch_type.COLUMNS}
    fields: list[Any] = []
    for f in msgspec.structs.fields(batch_type):
        kind: Any = f.type
        if f.name in cols:
            c = cols[f.name]
            kind = operator.or_(bytes, list.__class_getitem__(_LIST_ITEM[c.dtype.kind, c.width]))
        fields.append((f.name, kind) if f.required else (f.name, kind, f.default))
    rename = {f.name: f.encode_name for f in msgspec.structs.fields(batch_type)}
    return msgspec.defstruct(f"{batch_type.__name__}Either", fields, rename=rename)


@cache
def decoder(msg_type: type[M]) -> Decoder[M]:
    """The one reused decoder of a message type (a batch type's: BatchDecoder)."""
    if issubclass(msg_type, _Batch):
        return BatchDecoder(msg_type)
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
