"""pipeline/_columns.c: the batch messages' checks in C (see that file)."""

from typing import Any

def valid(
    ts: Any,
    t_ns: Any,
    max_n: int,
    cols: tuple[Any, ...],
    variances: tuple[Any, ...],
    rows: tuple[Any, ...],
) -> bool: ...
