"""Key builders and parsers for the key scheme of docs/contract.md §2.

Every key is ``jf/{site}/{subject}/{kind}/...``. Builders validate each
chunk (no ``/``, no wildcards, not empty) and the whole key with zenoh's
KeyExpr, so a bad site or joint name fails where it is written, not on the bus.
"""

from __future__ import annotations

import re
from typing import Literal, NamedTuple

import zenoh

ROOT = "jf"
Kind = Literal["imu", "skeleton", "angle", "calib", "diag", "alive", "truth"]
KINDS: tuple[Kind, ...] = ("imu", "skeleton", "angle", "calib", "diag", "alive", "truth")
SOURCES = ("gyro", "accel", "camera", "fused", "truth")

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


class KeyError_(ValueError):
    """A key or key part that does not follow docs/contract.md §2."""


def chunk(value: str, what: str) -> str:
    """Check one key chunk (a site, subject, unit, joint, ... name).

    ``*`` and ``**`` are accepted, so the same builders make subscriptions
    (``keys.imu(site, subject, "*")``).
    """
    if value in ("*", "**"):
        return value
    if not _CHUNK.match(value):
        raise KeyError_(
            f"{what} {value!r} is not a valid key chunk "
            "(letters, digits, '_', '-', '.'; no '/', '*', '$' or spaces)"
        )
    return value


def _key(*parts: str) -> str:
    key = "/".join(parts)
    keyexpr(key, "key")  # KeyError_ on anything zenoh would refuse (``jf/a/**/**``)
    return key


def prefix(site: str, subject: str) -> str:
    return _key(ROOT, chunk(site, "site"), chunk(subject, "subject"))


def imu(site: str, subject: str, unit: str) -> str:
    return _key(prefix(site, subject), "imu", chunk(unit, "unit"))


def skeleton(site: str, subject: str, camera: str) -> str:
    return _key(prefix(site, subject), "skeleton", chunk(camera, "camera"))


def angle(site: str, subject: str, joint: str, source: str) -> str:
    return _key(prefix(site, subject), "angle", chunk(joint, "joint"), chunk(source, "source"))


def truth(site: str, subject: str, joint: str) -> str:
    return _key(prefix(site, subject), "truth", chunk(joint, "joint"))


def calib(site: str, subject: str, joint: str) -> str:
    return _key(prefix(site, subject), "calib", chunk(joint, "joint"))


def diag(site: str, subject: str, operator: str, *rest: str) -> str:
    tail = [chunk(r, "diagnostics path") for r in rest]
    return _key(prefix(site, subject), "diag", chunk(operator, "operator"), *tail)


def alive(site: str, subject: str, operator: str) -> str:
    return _key(prefix(site, subject), "alive", chunk(operator, "operator"))


#: the last chunk of a batch key: the per-sample key + ``/batch`` carries the
#: same messages column by column (pipeline/messages.py: ImuBatch, ...)
BATCH = "batch"


def batch(key: str) -> str:
    """The batch key of a per-sample key (or subscription): ``imu/thigh`` →
    ``imu/thigh/batch``."""
    return _key(key, BATCH)


def subject_all(site: str, subject: str) -> str:
    """``jf/{site}/{subject}/**``: everything of one subject at one site."""
    return _key(prefix(site, subject), "**")


class ParsedKey(NamedTuple):
    site: str
    subject: str
    kind: Kind
    rest: tuple[str, ...]  # unit / camera / (joint, source) / joint / (operator, ...)
    batch: bool = False  # the key ends in /batch (not part of rest)


def parse(key: str) -> ParsedKey:
    """Split a concrete key into its parts; raises KeyError_ on a foreign key."""
    parts = str(key).split("/")
    if len(parts) < 5 or parts[0] != ROOT:
        raise KeyError_(f"{key!r} is not a jointflow key (jf/{{site}}/{{subject}}/{{kind}}/...)")
    _, site, subject, kind_, *rest = parts
    kind: Kind = kind_  # type: ignore[assignment]
    if kind not in KINDS:
        raise KeyError_(f"{key!r}: unknown kind {kind!r} (one of {', '.join(KINDS)})")
    expected = {"imu": 1, "skeleton": 1, "angle": 2, "calib": 1, "alive": 1, "truth": 1}
    n = expected.get(kind)
    is_batch = False
    if (
        rest
        and rest[-1] == BATCH
        and (
            (kind in ("imu", "angle", "truth") and len(rest) == (n or 0) + 1)
            or (kind == "diag" and len(rest) == 4 and rest[1] == "filter")
        )
    ):
        rest, is_batch = rest[:-1], True
    if (n is not None and len(rest) != n) or (kind == "diag" and not rest):
        raise KeyError_(f"{key!r}: wrong number of parts for a {kind} key")
    for part in (site, subject, *rest):
        if part in ("*", "**") or not _CHUNK.match(part):
            raise KeyError_(f"{key!r}: {part!r} is not a concrete key part")
    return ParsedKey(site, subject, kind, tuple(rest), is_batch)


def keyexpr(expr: str, what: str = "key expression") -> zenoh.KeyExpr:
    """``expr`` as a zenoh key expression; ``KeyError_`` (a ValueError) naming
    it when zenoh refuses it (``""``, ``a//b``, ``a/``, ``**/**`` …), so a
    file that names one fails like any other bad value, not with zenoh's
    ``ZError`` (found by the thorough fuzz run, docs/reliability.md)."""
    try:
        return zenoh.KeyExpr(expr)
    except zenoh.ZError as e:
        why = str(e).split(" at /", 1)[0]  # without zenoh's source file and line
        raise KeyError_(f"{what} {expr!r} is not a valid zenoh key expression: {why}") from None


def intersects(a: str, b: str) -> bool:
    """Whether two key expressions can match a common key (zenoh's rule);
    ``KeyError_`` when either is not a key expression."""
    return bool(keyexpr(a).intersects(keyexpr(b)))
