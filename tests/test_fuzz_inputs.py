"""Property-based fuzzing of every input edge (issue 8, item 2).

Each target takes at least 10 000 cases in the thorough profile
(``JOINTFLOW_HYPOTHESIS=thorough``), 300 in the default CI profile:

* the message decoders, on *structured, near-valid* JSON (a valid message
  with one or more fields dropped, added, retyped or set to extreme values) —
  tests/test_messages.py fuzzes them with random bytes; a decode either
  gives a valid, finite message that round-trips, or raises
  ``msgspec.DecodeError`` (what the adapter catches), with a stable reason;
* the dataflow loader (``dataflow.load`` + ``validate``) and the session
  loader (``session.loads``), on near-valid TOML: only ``ValueError`` with a
  message, never another exception (and, for a dataflow whose ``session``
  names no file, ``FileNotFoundError`` with the file name, which the command
  line reports in one line like a ValueError);
* the MCAP importers (``read_utd``, ``read_broad``) on corrupted ``.mat``
  bytes: a result or ``ImportError_`` (a ValueError) with the file named;
* ``jointflow recover`` on truncated or corrupted MCAP bytes: a whole,
  readable file holding a prefix of the original messages.

The serial frame and CSV parsers are fuzzed by tests/test_drivers_frames.py.
"""

from __future__ import annotations

import io
import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from apps.importers import ImportError_, read_broad, read_utd
from apps.recover import recover
from pipeline import dataflow
from pipeline import session as session_file
from pipeline.adapter import classify
from pipeline.mcap_io import McapSink, iter_messages, read_info
from pipeline.messages import (
    CalibState,
    FilterDiag,
    FilterDiagBatch,
    ImuBatch,
    ImuSample,
    JointAngle,
    JointAngleBatch,
    OperatorDiag,
    SkeletonFrame,
    decode,
    encode,
)
from tests.support.faults import session_toml

FILES = settings(suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def examples(ci: int) -> int:
    """Fewer cases than the profile's in the CI run for a slow target; the
    thorough profile's (>= 10 000) otherwise."""
    current = settings.default.max_examples if settings.default is not None else ci
    return ci if current < 1000 else current


# -- structured near-valid JSON --------------------------------------------------

VALID: dict[type[msgspec.Struct], dict[str, Any]] = {
    ImuSample: {
        "t_ns": 1,
        "seq": 0,
        "unit": "u1",
        "acc_m_s2": [0.0, 0.0, 9.8],
        "gyr_rad_s": [0.0, 0.1, 0.0],
    },
    SkeletonFrame: {
        "t_ns": 1,
        "seq": 0,
        "camera": "kinect",
        "joints": {"knee_right": [0.0, 0.5, 2.8], "hip_right": [0.0, 0.9, 2.8]},
        "confidence": {"knee_right": 0.9},
    },
    JointAngle: {
        "t_ns": 1,
        "joint": "knee_right",
        "source": "fused",
        "angle_rad": 0.5,
        "var_rad2": 1e-4,
    },
    CalibState: {
        "t_ns": 1,
        "subject": "p01",
        "joint": "knee_right",
        "mode": "inertial",
        "gyro_bias_rad_s": 0.01,
        "gyro_bias_var": 1e-6,
        "accel_offset_rad": 0.02,
        "accel_offset_var": 1e-5,
    },
    OperatorDiag: {
        "t_ns": 1,
        "operator": "est",
        "received": 10,
        "published": 5,
        "bad": {"malformed": 1},
        "notes": {"x": "y"},
    },
    FilterDiag: {
        "t_ns": 1,
        "joint": "knee_right",
        "source": "accel",
        "mode": "inertial",
        "innovation_rad": 0.01,
        "nis": 0.5,
        "r_rad2": 4e-3,
    },
    ImuBatch: {
        "t_ns": 2,
        "seq": 0,
        "unit": "u1",
        "ts_ns": [1, 2],
        "acc_m_s2": [[0.0, 0.0, 9.8], [0.1, 0.0, 9.8]],
        "gyr_rad_s": [[0.0, 0.1, 0.0], [0.0, 0.2, 0.0]],
    },
    JointAngleBatch: {
        "t_ns": 2,
        "joint": "knee_right",
        "source": "fused",
        "ts_ns": [1, 2],
        "angle_rad": [0.5, 0.6],
        "var_rad2": [1e-4, 1e-4],
    },
    FilterDiagBatch: {
        "t_ns": 2,
        "joint": "knee_right",
        "source": "accel",
        "mode": "inertial",
        "ts_ns": [1, 2],
        "innovation_rad": [0.01, 0.02],
        "nis": [0.5, 0.6],
        "r_rad2": [4e-3, 4e-3],
    },
}

# JSON text that msgspec may read as numbers or not: the extremes and non-JSON
RAW_VALUES = [
    "NaN",
    "Infinity",
    "-Infinity",
    "1e999",
    "-1e999",
    "1e308",
    "-0.0",
    "1e-400",
    "9223372036854775808",
    "-9223372036854775809",
    "18446744073709551616",
    "00",
    "1.",
    ".5",
    "+1",
    "0x10",
    "true",
    "null",
    '""',
    '"1"',
    "[]",
    "{}",
    "[[]]",
    '{"a":1}',
]
json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=8,
)


@st.composite
def near_valid(draw: st.DrawFn) -> tuple[type[msgspec.Struct], bytes]:
    t = draw(st.sampled_from(list(VALID)))
    doc: dict[str, Any] = json.loads(json.dumps(VALID[t]))
    raw: dict[str, str] = {}
    fields = list(doc)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["drop", "add", "retype", "raw", "element", "vector"]))
        name = draw(st.sampled_from(fields))
        if op == "drop":
            doc.pop(name, None)
        elif op == "add":
            doc[draw(st.text(min_size=1, max_size=8))] = draw(json_values)
        elif op == "retype":
            doc[name] = draw(json_values)
        elif op == "raw":
            doc[name] = f"@RAW{len(raw)}@"
            raw[f'"@RAW{len(raw)}@"'] = draw(st.sampled_from(RAW_VALUES))
        elif op == "element" and isinstance(doc.get(name), list) and doc[name]:
            i = draw(st.integers(0, len(doc[name]) - 1))
            token = f"@RAW{len(raw)}@"
            doc[name][i] = token
            raw[f'"{token}"'] = draw(st.sampled_from(RAW_VALUES))
        elif op == "vector" and isinstance(doc.get(name), list | dict):
            doc[name] = draw(st.lists(st.floats(width=64), max_size=5))
    text = json.dumps(doc, allow_nan=True)
    for token, value in raw.items():
        text = text.replace(token, value)
    return t, text.encode()


def _finite_everywhere(value: Any) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list | tuple):
        return all(_finite_everywhere(v) for v in value)
    if isinstance(value, dict):
        return all(_finite_everywhere(v) for v in value.values())
    return True


@given(near_valid())
def test_fuzz_decoders_on_near_valid_json(case: tuple[type[msgspec.Struct], bytes]) -> None:
    t, data = case
    try:
        msg = decode(t, data)
    except msgspec.DecodeError as e:
        assert classify(e) in ("malformed", "non-finite", "invalid")
        assert str(e)  # a reason, for the log
        return
    builtins = msgspec.to_builtins(msg)
    assert _finite_everywhere(builtins), data
    assert decode(t, encode(msg)) == msg  # what was accepted re-encodes faithfully


# -- TOML: dataflow and session ----------------------------------------------------


def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string is a JSON string, nearly
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return (
            "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + "}"
        )
    return '""'


def toml_doc(doc: dict[str, Any]) -> str:
    return "\n".join(f"{json.dumps(str(k))} = {toml_value(v)}" for k, v in doc.items()) + "\n"


toml_leaf = (
    st.booleans()
    | st.integers(-(2**63), 2**63 - 1)
    | st.floats(width=64)
    | st.text(max_size=12)
    | st.sampled_from(["*", "**", "a/b", "", "tcp/127.0.0.1:7447", "tcp/0.0.0.0:7447", "x y"])
)
toml_values = st.recursive(
    toml_leaf,
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3)
    ),
    max_leaves=6,
)


def mutate(
    draw: Callable[[st.SearchStrategy[Any]], Any], doc: dict[str, Any], depth: int = 0
) -> dict[str, Any]:
    """Drop, add, retype one entry of ``doc`` or of one of its tables."""
    if not doc:
        return {draw(st.text(max_size=6)): draw(toml_values)}
    name = draw(st.sampled_from(sorted(doc)))
    op = draw(st.sampled_from(["drop", "add", "retype", "descend"]))
    if op == "drop":
        doc.pop(name)
    elif op == "add":
        doc[draw(st.text(min_size=1, max_size=8))] = draw(toml_values)
    elif op == "retype":
        doc[name] = draw(toml_values)
    elif isinstance(doc[name], dict) and depth < 4:
        doc[name] = mutate(draw, doc[name], depth + 1)
    elif isinstance(doc[name], list) and doc[name] and isinstance(doc[name][0], dict):
        doc[name][0] = mutate(draw, doc[name][0], depth + 1)
    else:
        doc[name] = draw(toml_values)
    return doc


def valid_dataflow() -> dict[str, Any]:
    return {
        "site": "lab",
        "subject": "p01",
        "session": "session.toml",
        "external": ["jf/lab/p01/skeleton/*"],
        "machines": {
            "hub": {
                "bus": {"mode": "peer", "connect": ["tcp/127.0.0.1:7447"]},
                "operators": [
                    {
                        "name": "ticker",
                        "kind": "tests.support.ops:ticker",
                        "params": {"unit": "u1"},
                    },
                    {"name": "estimation", "kind": "estimation", "params": {"persist": False}},
                    {"name": "rec", "kind": "recorder", "params": {"out": "x.mcap"}},
                ],
            },
            "server": {
                "bus": {"mode": "client"},
                "operators": [
                    {"name": "tally", "kind": "tests.support.ops:tally", "params": {"out": "n"}}
                ],
            },
        },
    }


@pytest.fixture(scope="module")
def flow_dir() -> Any:
    with tempfile.TemporaryDirectory() as d:
        Path(d, "session.toml").write_text(session_toml("lab", "p01"))
        yield Path(d)


@settings(
    max_examples=examples(100),
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(st.data())
def test_fuzz_dataflow_loader_only_value_errors(flow_dir: Path, data: st.DataObject) -> None:
    doc = valid_dataflow()
    for _ in range(data.draw(st.integers(1, 3))):
        doc = mutate(data.draw, doc)
    text = toml_doc(doc)
    if data.draw(st.booleans()):  # sometimes cut the text short, or garble a byte
        cut = data.draw(st.integers(0, len(text)))
        text = text[:cut] + data.draw(st.text(max_size=3))
    path = flow_dir / "flow.toml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        dataflow.validate(dataflow.load(path))
    except ValueError as e:
        assert str(e)
    except (FileNotFoundError, IsADirectoryError) as e:
        # a `session` naming no file: the command line reports it in one line
        assert e.filename, e


def valid_session() -> dict[str, Any]:
    return {
        "site": "lab",
        "subject": "p01",
        "units": {"u1": {"segment": "thigh_right"}, "u2": {"segment": "shank_right", "alpha": 0.5}},
        "joints": {
            "knee_right": {"kind": "knee", "proximal": "u1", "distal": "u2", "rest_deg": 0.0},
            "thigh_right_incl": {"kind": "inclination", "distal": "u1"},
        },
        "filter": {"q_theta": 1e-4, "lambda": 1e6, "accel_form": "atan2"},
        "supervisor": {"init": "auto", "frame_timeout_ms": 220.0},
    }


@given(st.data())
def test_fuzz_session_loader_only_value_errors(data: st.DataObject) -> None:
    doc = valid_session()
    for _ in range(data.draw(st.integers(1, 3))):
        doc = mutate(data.draw, doc)
    text = toml_doc(doc)
    if data.draw(st.booleans()):
        cut = data.draw(st.integers(0, len(text)))
        text = text[:cut] + data.draw(st.text(max_size=3))
    try:
        s = session_file.loads(text)
    except ValueError as e:
        assert str(e)
        return
    assert session_file.loads(session_file.dumps(s)) == s  # what loads, dumps and reloads


# -- corrupted files: .mat importers and recover ------------------------------------


def _mat_bytes(variables: dict[str, Any]) -> bytes:
    from scipy.io import savemat

    buf = io.BytesIO()
    savemat(buf, variables)
    return buf.getvalue()


def _utd_files() -> tuple[bytes, bytes]:
    rng = np.random.default_rng(1)
    return (
        _mat_bytes({"d_iner": rng.normal(size=(40, 6))}),
        _mat_bytes({"d_skel": rng.normal(size=(20, 3, 5))}),
    )


UTD = _utd_files()
BROAD_VARIABLES: dict[str, Any] = {
    "imu_acc": np.ones((30, 3)),
    "imu_gyr": np.zeros((30, 3)),
    "opt_quat": np.tile([1.0, 0, 0, 0], (30, 1)),
    "sampling_rate": 100.0,
    "movement": np.zeros(30, dtype=bool),
}
BROAD = _mat_bytes(BROAD_VARIABLES)


@st.composite
def corrupted(draw: st.DrawFn, original: bytes) -> bytes:
    data = bytearray(original)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "zero"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "cut":
            del data[i:]
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        else:
            n = draw(st.integers(1, 64))
            data[i : i + n] = bytes(min(n, len(data) - i))
    return bytes(data)


def _in_child(call: Callable[[], object]) -> str:
    """Run ``call`` in a forked child: "" when it returned or raised ImportError_,
    else what went wrong (another exception, or the signal that killed it:
    scipy's loadmat can crash the process on corrupted bytes)."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child
        os.close(r)
        msg = b""
        try:
            call()
        except ImportError_ as e:
            msg = b"" if "a22_s1_t1" in str(e) or "01_trial" in str(e) else repr(e).encode()
        except BaseException as e:
            msg = repr(e).encode() or b"?"
        os.write(w, msg[:4000])
        os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        out = f.read().decode(errors="replace")
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        return f"the process died of signal {os.WTERMSIG(status)}"
    return out


@pytest.mark.parametrize(
    ("which", "offset", "value"),
    [("utd-inertial", 184, 0x00), ("utd-inertial", 185, 0xFF), ("broad", 145, 0xFF)],
)
def test_regression_a_mat_file_that_crashes_scipy_is_an_import_error(
    tmp_path: Path, which: str, offset: int, value: int
) -> None:
    """scipy 1.17's loadmat can die of SIGSEGV on these (one byte of a
    variable's header changed; found by the thorough fuzz run). Whether it
    does depends on what its reader finds in memory (30 of 30 tries of a
    bare ``loadmat`` crashed, about half of them under pytest), hence a few
    tries: the importer reads in a child process, so every try ends in an
    ``ImportError_`` naming the file, and the caller lives on."""
    files = {"utd-inertial": UTD[0], "broad": BROAD}
    bad = bytearray(files[which])
    bad[offset] = value
    inertial, skeleton = tmp_path / "a22_s1_t1_inertial.mat", tmp_path / "a22_s1_t1_skeleton.mat"
    inertial.write_bytes(bytes(bad) if which == "utd-inertial" else UTD[0])
    skeleton.write_bytes(UTD[1])
    broad = tmp_path / "01_trial.mat"
    broad.write_bytes(bytes(bad) if which == "broad" else BROAD)
    bad_file = broad if which == "broad" else inertial

    def read() -> None:
        try:
            read_broad(broad) if which == "broad" else read_utd(inertial, skeleton)
        except ImportError_ as e:
            assert str(bad_file) in str(e), e
            raise AssertionError("ok") from None  # reported back by _in_child
        raise AssertionError("no error")

    for _ in range(8):
        assert _in_child(read) == "AssertionError('ok')"


def test_regression_absurd_but_finite_values_are_an_import_error(tmp_path: Path) -> None:
    """Found by the thorough fuzz run: 1e308 g is finite, in m/s² it is inf
    (numpy's overflow, then a non-finite sample); a BROAD sampling_rate of
    1e-300 Hz is finite and > 0, its sample times are not (OverflowError)."""
    inertial, skeleton = tmp_path / "a22_s1_t1_inertial.mat", tmp_path / "a22_s1_t1_skeleton.mat"
    d = np.zeros((40, 6))
    d[7, 1] = 1e308
    inertial.write_bytes(_mat_bytes({"d_iner": d}))
    skeleton.write_bytes(UTD[1])
    with pytest.raises(ImportError_, match=r"a22_s1_t1_inertial.mat: d_iner holds values too"):
        read_utd(inertial, skeleton)
    for rate in (1e-300, 1e300, 0.0):
        broad = tmp_path / "01_trial.mat"
        broad.write_bytes(_mat_bytes({**BROAD_VARIABLES, "sampling_rate": rate}))
        with pytest.raises(ImportError_, match=r"01_trial.mat: sampling_rate = "):
            read_broad(broad)


@pytest.mark.slow
@settings(FILES, max_examples=examples(100))  # each case a child process: ~0.3 s
@given(st.data())
def test_fuzz_importers_on_corrupted_mat(tmp_path: Path, data: st.DataObject) -> None:
    which = data.draw(st.sampled_from(["utd-inertial", "utd-skeleton", "broad"]))
    d = Path(tempfile.mkdtemp(dir=tmp_path))
    inertial, skeleton = d / "a22_s1_t1_inertial.mat", d / "a22_s1_t1_skeleton.mat"
    inertial.write_bytes(data.draw(corrupted(UTD[0])) if which == "utd-inertial" else UTD[0])
    skeleton.write_bytes(data.draw(corrupted(UTD[1])) if which == "utd-skeleton" else UTD[1])
    broad = d / "01_trial.mat"
    broad.write_bytes(data.draw(corrupted(BROAD)) if which == "broad" else BROAD)
    if which == "broad":
        problem = _in_child(lambda: read_broad(broad))
    else:
        problem = _in_child(lambda: read_utd(inertial, skeleton))
    assert problem == "", f"{which}: {problem}"  # a result, or ImportError_ naming the file


def _recording() -> tuple[bytes, list[bytes]]:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "r.mcap"
        payloads = []
        with McapSink(path) as sink:
            for i in range(300):
                m = encode(ImuSample(1_000 + i, i, "u1", (0.0, float(i % 7), 9.8), (0.1, 0.0, 0.0)))
                payloads.append(m)
                sink.write("jf/lab/p01/imu/u1", m, 1_000 + i)
                if i % 100 == 99:
                    sink.flush()  # several chunks
        return path.read_bytes(), payloads


MCAP, MCAP_PAYLOADS = _recording()


@FILES
@given(st.data())
def test_fuzz_recover_on_truncated_or_corrupted_mcap(tmp_path: Path, data: st.DataObject) -> None:
    truncate_only = data.draw(st.booleans())
    if truncate_only:
        blob = MCAP[: data.draw(st.integers(0, len(MCAP)))]
    else:
        blob = data.draw(corrupted(MCAP))
    fd, name = tempfile.mkstemp(dir=tmp_path, suffix=".mcap")
    os.write(fd, blob)
    os.close(fd)
    src = Path(name)
    out = src.with_name(src.stem + "-recovered.mcap")
    try:
        result = recover(src, out)
    except ValueError as e:  # a clear refusal is allowed, never another exception
        assert str(e)
        return
    read_info(out)  # whole: it has its summary and footer
    got = [m.data for m in iter_messages(out)]
    assert len(got) == result.messages
    if truncate_only:
        assert got == MCAP_PAYLOADS[: len(got)]  # a prefix of what was written
        assume(len(got) > 0)
