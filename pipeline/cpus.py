"""CPU placement: a live viewer and the estimation on disjoint CPUs.

On a small machine (the 2-core demo box) a viewer beside the estimation moves
the estimation's 95th-percentile latency by 15-20 % although it takes only
~2.5 % of a core and runs as ``SCHED_IDLE``: the scheduler counts a CPU that
runs only idle-class work as idle and wakes the estimation's threads there,
behind the viewer. On disjoint CPUs (the estimation ``all-but-last``, the
viewer ``last``) the same viewer moves it by under 5 % (docs/viewing.md).

A placement is ``all`` (no change), ``last``, ``all-but-last`` or a list in
``taskset``'s form (``0-2,5``), taken from the CPUs this process may use.
"""

from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Set as AbstractSet

PLACEMENTS = ("all", "last", "all-but-last")


def parse(spec: str, available: frozenset[int]) -> frozenset[int]:
    """The CPUs ``spec`` names among ``available``; raises ValueError with the
    reason when it names none of them or is not a placement."""
    if spec == "all" or (spec == "all-but-last" and len(available) == 1):
        return available  # one CPU: nothing to keep apart
    if spec == "last":
        return frozenset({max(available)})
    if spec == "all-but-last":
        return available - {max(available)}
    cpus: set[int] = set()
    for part in spec.split(","):
        first, _, last = part.strip().partition("-")
        if not first.isdigit() or (last and not last.isdigit()):
            raise ValueError(
                f"--cpus: {spec!r} is not one of {', '.join(PLACEMENTS)} or a list like 0-2,5"
            )
        cpus.update(range(int(first), int(last or first) + 1))
    chosen = frozenset(cpus) & available
    if not chosen:
        raise ValueError(f"--cpus {spec}: none of these CPUs is available ({sorted(available)})")
    return chosen


def place(spec: str) -> str:
    """Run this process, every thread it has and every thread it starts, on
    the CPUs ``spec`` names; returns what it did, for the log."""
    available = frozenset(os.sched_getaffinity(0))
    cpus = parse(spec, available)
    if cpus == available:
        return f"on all {len(available)} CPUs"
    pin(cpus)
    return f"on CPUs {_ranges(cpus)} of {_ranges(available)}"


def pin(cpus: AbstractSet[int]) -> None:
    """Every thread of this process on ``cpus`` (threads it starts inherit it)."""
    for tid in os.listdir("/proc/self/task"):
        with contextlib.suppress(ProcessLookupError):  # a thread that just ended
            os.sched_setaffinity(int(tid), cpus)


def _ranges(cpus: frozenset[int]) -> str:
    """``0-2,5``, as taskset writes them."""
    runs: list[list[int]] = []
    for c in sorted(cpus):
        if runs and c == runs[-1][-1] + 1:
            runs[-1].append(c)
        else:
            runs.append([c])
    return ",".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)


def add_argument(parser: argparse.ArgumentParser, default: str, why: str) -> None:
    parser.add_argument(
        "--cpus",
        default=default,
        metavar="CPUS",
        help=f"run on these CPUs: {', '.join(PLACEMENTS)} or a list like 0-2,5 "
        f"(default: {default}; {why})",
    )
