"""Recordings and their checks: per-sample messages grouped into batches as a
driver groups them, Foxglove's rules for a JSON schema, the independent
checker (tests/mcapcheck, the ``checker`` fixture of tests/conftest.py), and a
small whole recording of one unit for the command-line tests."""

from __future__ import annotations

import json
import subprocess
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import msgspec
from msgspec import Struct

from pipeline import keys
from pipeline.mcap_io import McapSink
from pipeline.messages import (
    BATCH_FOR,
    FilterDiag,
    FilterDiagBatch,
    ImuBatch,
    ImuSample,
    JointAngle,
    JointAngleBatch,
    encode,
)
from tests.support.squat import Record


def check(checker: Path, *files: Path) -> list[dict[str, Any]]:
    done = subprocess.run(
        [str(checker), *map(str, files)], capture_output=True, text=True, timeout=120
    )
    reports = [json.loads(line) for line in done.stdout.splitlines()]
    assert (done.returncode == 0) == all(r["ok"] for r in reports), done.stderr
    return reports


def foxglove_parsable(schema: dict[str, Any], path: str = "") -> None:
    """The rules of Foxglove's (and Lichtblick's) parseJsonSchema: every
    object has ``properties``, every field a supported ``type``, every array
    an ``items`` object with a supported ``type``."""
    assert schema.get("type") == "object", path
    assert isinstance(schema.get("properties"), dict), f"{path}: object without properties"
    for name, field in schema["properties"].items():
        where = f"{path}.{name}"
        kind = field.get("type")
        assert kind in ("boolean", "string", "number", "integer", "object", "array"), where
        if kind == "object":
            foxglove_parsable(field, where)
        if kind == "array":
            items = field.get("items")
            assert isinstance(items, dict), f"{where}: array items must be a schema"
            assert items.get("type") in ("boolean", "string", "number", "integer", "object")
            if items["type"] == "object":
                foxglove_parsable(items, where)


def _fits(prev: Struct, msg: Struct) -> bool:
    """Whether ``msg`` may follow ``prev`` in one batch."""
    if prev.t_ns >= msg.t_ns:  # type: ignore[attr-defined]
        return False
    if isinstance(prev, ImuSample) and isinstance(msg, ImuSample):
        return msg.seq == prev.seq + 1 and msg.unit == prev.unit
    if isinstance(prev, JointAngle) and isinstance(msg, JointAngle):
        return (prev.var_rad2 is msgspec.UNSET) == (msg.var_rad2 is msgspec.UNSET)
    if isinstance(prev, FilterDiag) and isinstance(msg, FilterDiag):
        return (prev.mode, prev.source) == (msg.mode, msg.source)
    return False


def to_batch(msgs: Sequence[Struct]) -> Struct:
    """The batch of consecutive per-sample messages of one key."""
    first, last = msgs[0], msgs[-1]
    ts = [m.t_ns for m in msgs]  # type: ignore[attr-defined]
    if isinstance(first, ImuSample):
        s = [m for m in msgs if isinstance(m, ImuSample)]
        return ImuBatch.of(first.seq, first.unit, ts, [m.acc_m_s2 for m in s],
                           [m.gyr_rad_s for m in s])  # fmt: skip
    if isinstance(first, JointAngle):
        a = [m for m in msgs if isinstance(m, JointAngle)]
        var = [m.var_rad2 for m in a if not isinstance(m.var_rad2, msgspec.UnsetType)]
        assert len(var) in (0, len(a))  # ``_fits``: all or none
        return JointAngleBatch.of(first.joint, first.source, ts, [m.angle_rad for m in a], var)
    assert isinstance(first, FilterDiag) and isinstance(last, FilterDiag)
    d = [m for m in msgs if isinstance(m, FilterDiag)]
    rejected = [m.rejected for m in d] if any(m.rejected for m in d) else []
    return FilterDiagBatch.of(
        first.joint,
        first.source,
        first.mode,
        ts,
        [m.innovation_rad for m in d],
        [m.nis for m in d],
        [m.r_rad2 for m in d],
        rejected,
    )


def batched(records: Iterable[Record], n: int, *, kinds: Sequence[str] = ()) -> list[Record]:
    """Per key, runs of at most ``n`` consecutive per-sample messages (of the
    key kinds ``kinds``, default all that have a batch type) as one batch on
    ``keys.batch(key)``, at the log time of its last sample; a run ends where
    the next message could not follow in a batch (a ``seq`` jump, a mode
    change). Everything else as it is; log-time order."""
    out: list[Record] = []
    runs: dict[str, list[Record]] = {}

    def close(key: str) -> None:
        run = runs.pop(key)
        out.append((run[-1][0], keys.batch(key), to_batch([m for _, _, m in run])))

    for rec in records:
        _log, key, msg = rec
        if type(msg) not in BATCH_FOR or (kinds and keys.parse(key).kind not in kinds):
            out.append(rec)
            continue
        run = runs.get(key)
        if run and not _fits(run[-1][2], msg):
            close(key)
        runs.setdefault(key, []).append(rec)
        if len(runs[key]) == n:
            close(key)
    for key in list(runs):
        close(key)
    out.sort(key=lambda r: r[0])
    return out


SESSION_TOML = """site = "s"
subject = "p"

[units.shank_right]
segment = "shank_right"

[joints.knee_right]
kind = "knee"
distal = "shank_right"
proximal = "thigh_right"
"""


def write_recording(path: Path, n: int = 400) -> Path:
    """A whole recording of one unit, with its session recorded."""
    meta = {"jointflow.session": {"path": "session.toml", "text": SESSION_TOML}}
    with McapSink(path, metadata=meta) as sink:
        for seq in range(n):
            msg = ImuSample(1_000_000_000 + seq * 10_000_000, seq, "u", (0, 0, 9.8), (0, 0, 0))
            sink.write(keys.imu("s", "p", "u"), encode(msg), msg.t_ns)
    return path
