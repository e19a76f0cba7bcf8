"""The message contract, the keys and the bus configuration."""

from __future__ import annotations

import contextlib
import ipaddress
import json
import math

import msgspec
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pipeline import keys
from pipeline.bus import BusOptions, build_config
from pipeline.messages import (
    BATCH_OF,
    CalibState,
    FilterDiag,
    ImuSample,
    JointAngle,
    OperatorDiag,
    SkeletonFrame,
    decode,
    encode,
    json_schema,
)


def test_contract_field_names_and_json() -> None:
    s = ImuSample(5, 1, "thigh_right", (0.1, 0.2, 9.8), (0.0, -0.5, 1.0))
    assert json.loads(encode(s)) == {
        "t_ns": 5,
        "seq": 1,
        "unit": "thigh_right",
        "acc_m_s2": [0.1, 0.2, 9.8],
        "gyr_rad_s": [0.0, -0.5, 1.0],
    }
    f = SkeletonFrame(7, 2, "kinect", {"knee_right": (0.0, 0.5, 2.8)})
    assert json.loads(encode(f)) == {
        "t_ns": 7,
        "seq": 2,
        "camera": "kinect",
        "joints": {"knee_right": [0.0, 0.5, 2.8]},
        "confidence": {},
    }
    assert decode(SkeletonFrame, b'{"t_ns":1,"seq":0,"camera":"k","joints":{}}').confidence == {}


def test_variance_is_absent_not_null_where_unknown() -> None:
    assert b"var_rad2" not in encode(JointAngle(1, "knee_right", "gyro", 0.5))
    assert json.loads(encode(JointAngle(1, "knee_right", "fused", 0.5, 1e-4)))["var_rad2"] == 1e-4
    with pytest.raises(msgspec.ValidationError):
        decode(JointAngle, b'{"t_ns":1,"joint":"k","source":"s","angle_rad":0,"var_rad2":null}')


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused_when_built(bad: float) -> None:
    with pytest.raises(ValueError, match="finite"):
        ImuSample(1, 1, "u", (bad, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="finite"):
        JointAngle(1, "j", "fused", bad)
    with pytest.raises(ValueError, match="finite"):
        SkeletonFrame(1, 1, "k", {"head": (0.0, bad, 0.0)})


@pytest.mark.parametrize(
    "payload",
    [
        b'{"t_ns":1,"seq":1,"unit":"u","acc_m_s2":[NaN,0,0],"gyr_rad_s":[0,0,0]}',
        b'{"t_ns":1,"seq":1,"unit":"u","acc_m_s2":[1e999,0,0],"gyr_rad_s":[0,0,0]}',
        b'{"t_ns":1,"seq":1,"unit":"u","acc_m_s2":[0,0,0],"gyr_rad_s":[-Infinity,0,0]}',
        b'{"t_ns":1,"seq":1,"unit":"u","acc_m_s2":[0,0],"gyr_rad_s":[0,0,0]}',
        b'{"t_ns":1.5,"seq":1,"unit":"u","acc_m_s2":[0,0,0],"gyr_rad_s":[0,0,0]}',
    ],
)
def test_decode_refuses_with_a_decode_error(payload: bytes) -> None:
    with pytest.raises(msgspec.DecodeError):
        decode(ImuSample, payload)


def test_confidence_outside_zero_one_is_refused() -> None:
    with pytest.raises(msgspec.ValidationError, match=r"0\.\.1"):
        decode(SkeletonFrame, b'{"t_ns":1,"seq":0,"camera":"k","joints":{},"confidence":{"a":2}}')


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
vec = st.tuples(finite, finite, finite)


@given(st.integers(-(2**63), 2**63 - 1), st.integers(0, 2**63 - 1), st.text(), vec, vec)
def test_imu_roundtrip(
    t: int, seq: int, unit: str, acc: tuple[float, ...], gyr: tuple[float, ...]
) -> None:
    s = ImuSample(t, seq, unit, acc, gyr)  # type: ignore[arg-type]
    assert decode(ImuSample, encode(s)) == s


@given(st.binary(max_size=200))
def test_fuzz_decoders_never_raise_anything_but_decode_error(data: bytes) -> None:
    for t in (
        ImuSample,
        SkeletonFrame,
        JointAngle,
        CalibState,
        OperatorDiag,
        FilterDiag,
        *BATCH_OF,
    ):
        with contextlib.suppress(msgspec.DecodeError):
            decode(t, data)


@pytest.mark.parametrize(
    "t", [ImuSample, SkeletonFrame, JointAngle, CalibState, OperatorDiag, FilterDiag, *BATCH_OF]
)
def test_schemas_have_no_refs_and_no_null_unions(t: type[msgspec.Struct]) -> None:
    text = json.dumps(json_schema(t))
    assert "$ref" not in text and "$defs" not in text
    assert '"null"' not in text


def test_keys_build_parse_and_refuse() -> None:
    k = keys.angle("clinic-a", "p0412", "knee_right", "fused")
    assert k == "jf/clinic-a/p0412/angle/knee_right/fused"
    assert keys.parse(k) == ("clinic-a", "p0412", "angle", ("knee_right", "fused"), False)
    assert keys.parse(keys.batch(k)).batch and keys.parse(keys.batch(k)).rest == (
        "knee_right",
        "fused",
    )
    assert keys.parse(keys.diag("s", "p", "est", "filter", "knee")).rest == (
        "est",
        "filter",
        "knee",
    )
    assert keys.intersects(keys.imu("s", "p", "*"), keys.imu("s", "p", "u1"))
    for bad in ("a/b", "", "x y", "$*", "a*"):
        with pytest.raises(keys.KeyError_):
            keys.imu("s", "p", bad)
    for foreign in ("jf/s/p/imu", "other/s/p/imu/u", "jf/s/p/colour/x", "jf/s/*/imu/u"):
        with pytest.raises(keys.KeyError_):
            keys.parse(foreign)
    # regressions (the thorough fuzz run): zenoh's refusals are KeyError_ (a
    # ValueError naming the expression), not zenoh.ZError
    for a, b in [("", "jf/**"), ("jf/**", "jf//x"), ("jf/x/", "jf/**"), ("jf/**/**", "jf/x")]:
        with pytest.raises(keys.KeyError_, match="is not a valid zenoh key expression"):
            keys.intersects(a, b)
    with pytest.raises(keys.KeyError_, match=r"key 'jf/s/\*\*/\*\*' is not a valid zenoh"):
        keys.subject_all("s", "**")


def test_default_bus_is_isolated() -> None:
    c = build_config(BusOptions())
    assert json.loads(c.get_json("listen/endpoints")) == []
    assert json.loads(c.get_json("connect/endpoints")) == []
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("scouting/gossip/enabled")) is False


def test_bus_refuses_to_listen_on_all_interfaces() -> None:
    any4, any6 = ipaddress.IPv4Address(0), ipaddress.IPv6Address(0)  # the unspecified addresses
    for endpoint in (f"tcp/{any4}:7447", f"tcp/[{any6}]:7447", "tcp/:7447"):
        with pytest.raises(ValueError, match="all interfaces"):
            build_config(BusOptions(listen=(endpoint,)))
    c = build_config(BusOptions(connect=("tcp/127.0.0.1:7447",)))
    assert json.loads(c.get_json("connect/timeout_ms")) == -1


def test_batches_are_their_samples_column_by_column() -> None:
    from pipeline.messages import BATCH_FOR, FilterDiagBatch, ImuBatch, JointAngleBatch, items

    acc, gyr = [(0.1, 0.2, 9.8), (0.0, 0.1, 9.7)], [(0.01, 0.0, 0.0), (0.02, 0.0, 0.0)]
    b = decode(ImuBatch, encode(ImuBatch.of(7, "shank", [10, 20], acc, gyr)))
    assert items(b) == [
        ImuSample(10, 7, "shank", acc[0], gyr[0]),
        ImuSample(20, 8, "shank", acc[1], gyr[1]),
    ]
    a = JointAngleBatch.of("knee", "fused", [10, 20], [0.1, 0.2], [1e-4, 2e-4])
    assert [x.var_rad2 for x in a.items()] == [1e-4, 2e-4]
    assert (
        JointAngleBatch.of("knee", "gyro", [10, 20], [0.1, 0.2]).items()[0].var_rad2
        is msgspec.UNSET
    )
    d = FilterDiagBatch.of(
        "knee", "accel", "inertial", [10, 20], [0.0, 0.1], [0.0, 1.0], [1e-3] * 2
    )
    assert [x.rejected for x in d.items()] == [False, False]
    assert BATCH_FOR[ImuSample] is ImuBatch
    assert items(a.items()[0]) == [a.items()[0]]


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b'{"t_ns":20,"seq":0,"unit":"u","ts_ns":[],"acc_m_s2":[],"gyr_rad_s":[]}', "1 to"),
        (
            b'{"t_ns":30,"seq":0,"unit":"u","ts_ns":[10,20],"acc_m_s2":[[0,0,9],[0,0,9]],"gyr_rad_s":[[0,0,0],[0,0,0]]}',
            "last sample",
        ),
        (
            b'{"t_ns":20,"seq":0,"unit":"u","ts_ns":[20,20],"acc_m_s2":[[0,0,9],[0,0,9]],"gyr_rad_s":[[0,0,0],[0,0,0]]}',
            "increase",
        ),
        (
            b'{"t_ns":20,"seq":0,"unit":"u","ts_ns":[10,20],"acc_m_s2":[[0,0,9]],"gyr_rad_s":[[0,0,0],[0,0,0]]}',
            "acc_m_s2 has 24 bytes",
        ),
        (
            b'{"t_ns":20,"seq":0,"unit":"u","ts_ns":[10,20],"acc_m_s2":[[0,0,9],[0,0,9]],"gyr_rad_s":[[0,0,0],[0,0,1e999]]}',
            "range",
        ),
    ],
)
def test_a_malformed_batch_is_refused_with_its_reason(payload: bytes, reason: str) -> None:
    from pipeline.messages import ImuBatch

    with pytest.raises(msgspec.DecodeError, match=reason):
        decode(ImuBatch, payload)
