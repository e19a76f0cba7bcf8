"""CPU placement (pipeline/cpus.py): what a placement names, that it moves
every thread of a real process (those it had and those it starts), and that
a bad one is a clear error on the command line."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from pipeline.cpus import parse, place
from tests.support import REPO

FOUR = frozenset({2, 3, 4, 5})  # a container's cpuset need not start at 0


@pytest.mark.parametrize(
    "spec, cpus",
    [
        ("all", FOUR),
        ("last", {5}),
        ("all-but-last", {2, 3, 4}),
        ("3", {3}),
        ("2-3,5", {2, 3, 5}),
        ("0-3", {2, 3}),  # only the available ones
    ],
)
def test_a_placement_names_cpus_among_the_available_ones(spec: str, cpus: set[int]) -> None:
    assert parse(spec, FOUR) == cpus


def test_one_cpu_keeps_nothing_apart() -> None:
    assert parse("all-but-last", frozenset({0})) == {0}
    assert parse("last", frozenset({0})) == {0}


@pytest.mark.parametrize(
    "spec, reason",
    [("7", "none of these CPUs is available"), ("first", "is not one of"), ("1-x", "not one")],
)
def test_a_bad_placement_says_why(spec: str, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        parse(spec, FOUR)


def test_place_moves_the_threads_a_process_has_and_those_it_starts() -> None:
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one CPU: there is nothing to place")
    script = textwrap.dedent(
        """
        import os, threading
        from pipeline.cpus import place
        hold = threading.Event()
        before = threading.Thread(target=hold.wait)
        before.start()
        print(place("last"))
        after = threading.Thread(target=hold.wait)
        after.start()
        for tid in sorted(os.listdir("/proc/self/task")):
            print(tid, sorted(os.sched_getaffinity(int(tid))))
        hold.set()
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=30
    )
    assert out.returncode == 0, out.stderr
    said, *threads = out.stdout.splitlines()
    last = max(os.sched_getaffinity(0))
    assert said.startswith(f"on CPUs {last} of ")
    assert len(threads) == 3  # main, before, after
    assert all(line.split(" ", 1)[1] == f"[{last}]" for line in threads), threads


def test_place_all_changes_nothing() -> None:
    mine = os.sched_getaffinity(0)
    assert place("all") == f"on all {len(mine)} CPUs"
    assert os.sched_getaffinity(0) == mine


def test_a_bad_placement_on_the_command_line_is_one_line_and_exit_2() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "demo", "--duration", "1", "--cpus", "4096"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert out.stderr.strip().startswith("jointflow demo: --cpus 4096: none of these CPUs")
    assert len(out.stderr.strip().splitlines()) == 1
