"""operators/_kernel.c: the estimation's hot loops compiled (see that file)."""

from collections.abc import Sequence
from typing import Any

def steps(
    f: Any,
    ts: Sequence[int],
    ws: Sequence[float],
    zs: Sequence[float],
    rs: Sequence[float],
    out: tuple[list[float], list[float], list[float], list[float]] | None,
) -> int: ...
def run(
    f: Any,
    lo: int,
    hi: int,
    refresh: bool,
    out: tuple[list[float], list[float], list[float], list[float]] | None,
) -> None: ...
def unit(
    accs: Sequence[Sequence[float]],
    gys: Sequence[Sequence[float]],
    unit: tuple[Any, ...],
) -> tuple[list[float], list[float], list[float]]: ...
def integrate(
    ts: Sequence[int], ws: Sequence[float], th: float, t_prev: int, w_prev: float
) -> tuple[list[float], float, int, float]: ...
def combine(
    phis: Sequence[float],
    ws: Sequence[float],
    rs: Sequence[float],
    c_p: float,
    c_d: float,
    c_0: float,
    pp: float,
    pw: float,
    pr: float,
) -> tuple[list[float], list[float], list[float]]: ...
def camera_now(f: Any, t_ns: int, z: float, r: float) -> bool: ...
def batch(
    ts: Sequence[int],
    accs: Sequence[Sequence[float]],
    gys: Sequence[Sequence[float]],
    unit: tuple[Any, ...],
    latest: dict[str, tuple[float, float, float]],
    joints: tuple[tuple[Any, ...], ...],
) -> tuple[tuple[float, float, float], list[float]] | None: ...
