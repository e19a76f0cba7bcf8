"""Compare two ``process`` outputs message by message (tests/golden/README.md)."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgspec

from pipeline.mcap_io import iter_messages, message_type
from pipeline.messages import BATCH_OF, as_lists, decoder

GOLDEN = Path(__file__).resolve().parent
#: numbers equal to this, absolute or relative (rad for the angles)
TOL = 1e-9


def by_topic(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """Every message of a recording as (log time, decoded JSON), per topic."""
    out: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    for m in iter_messages(path):
        out[m.topic].append((m.log_ns, plain(m.topic, m.data)))
    return out


def plain(topic: str, data: bytes) -> Any:
    """A payload as JSON values; a batch's columns as lists of numbers, so
    that binary columns and the list form of older recordings compare."""
    t = message_type(topic)
    if t in BATCH_OF:
        return as_lists(decoder(t).decode(data))
    return msgspec.json.decode(data)


def _differences(want: Any, got: Any, where: str) -> list[str]:
    """Where ``got`` is not ``want``: numbers beyond TOL, anything else unequal."""
    if isinstance(want, dict) and isinstance(got, dict):
        if want.keys() != got.keys():
            return [f"{where}: fields {sorted(want)} != {sorted(got)}"]
        return [d for k in want for d in _differences(want[k], got[k], f"{where}.{k}")]
    if isinstance(want, list) and isinstance(got, list):
        if len(want) != len(got):
            return [f"{where}: {len(want)} values != {len(got)}"]
        return [d for i, (a, b) in enumerate(zip(want, got, strict=True))
                for d in _differences(a, b, f"{where}[{i}]")]  # fmt: skip
    if type(want) is float or type(got) is float:
        if isinstance(got, int | float) and math.isclose(want, got, rel_tol=TOL, abs_tol=TOL):
            return []
        return [f"{where}: {want!r} != {got!r}"]
    return [] if want == got else [f"{where}: {want!r} != {got!r}"]


def differences(want_path: Path, got_path: Path) -> list[str]:
    """Every difference of ``got_path`` from ``want_path`` (empty: equal)."""
    want, got = by_topic(want_path), by_topic(got_path)
    if sorted(got) != sorted(want):
        return [f"topics {sorted(want)} != {sorted(got)}"]
    diffs: list[str] = []
    for topic, msgs in want.items():
        if len(msgs) != len(got[topic]):
            diffs.append(f"{topic}: {len(msgs)} messages != {len(got[topic])}")
            continue
        for i, ((t_want, a), (t_got, b)) in enumerate(zip(msgs, got[topic], strict=True)):
            if t_want != t_got:
                diffs.append(f"{topic}[{i}]: log time {t_want} != {t_got}")
            diffs += _differences(a, b, f"{topic}[{i}]")
    return diffs
