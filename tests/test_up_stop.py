"""``jointflow up`` ends on SIGTERM in well under a second (issue 21: "every
process exits on SIGTERM in under 0.5 s"; ``up`` took 2.5 s).

One machine: a simulated IMU, a recorder and a probe in the main process, the
estimation ``isolate = true`` in a child process. Where the time went: each
process's interpreter teardown after everything was closed (freeing numba's
objects: 0.7-1.3 s a process here, the child's, then the parent's), and a
child that got SIGTERM while importing numba, which finished its import and
was killed at the 1 s deadline. The bound below is twice the goal, for a
loaded machine; the old code took 1.4-2.5 s.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

from tests.support import stop_within, wait_for
from tests.support.faults import (
    ISOLATED_ESTIMATION,
    PROBE_OPERATOR,
    SWING_OPERATOR,
    children,
    hub_flow,
    read_probe,
    recorder_operator,
    start_up,
)

#: the goal is 0.5 s; twice that on a loaded 2-core machine
BOUND_S = 1.0


def start(tmp_path: Path) -> subprocess.Popen[bytes]:
    flow = hub_flow(
        tmp_path,
        SWING_OPERATOR,
        PROBE_OPERATOR,
        recorder_operator(isolate=False),
        ISOLATED_ESTIMATION,
    )
    return start_up(flow)


def stop_s(up: subprocess.Popen[bytes]) -> float:
    """SIGTERM to ``up``; the seconds until it has exited (its children reaped)."""
    kids = children(up.pid)
    code, took = stop_within(up, timeout=20)
    assert code == 0
    assert kids and not any(Path(f"/proc/{k}").exists() for k in kids)
    return took


def test_up_running_ends_on_sigterm_within_the_bound(tmp_path: Path) -> None:
    up = start(tmp_path)
    try:
        probe = tmp_path / "probe.jsonl"
        assert wait_for(lambda: any(r["kind"] == "fused" for r in read_probe(probe)), 120), (
            tmp_path / "up.log"
        ).read_text()
    finally:
        took = stop_s(up)
    print(f"up (estimation in a child, running) ended {took:.3f} s after SIGTERM")
    assert took < BOUND_S, (took, (tmp_path / "up.log").read_text())
    assert (tmp_path / "rec.mcap").stat().st_size > 0


def test_up_with_a_child_still_importing_ends_on_sigterm_within_the_bound(
    tmp_path: Path,
) -> None:
    up = start(tmp_path)
    try:
        # the main process is up and its child started: the child imports numba
        # and builds its core for seconds (13 s here) before it opens a session
        log = tmp_path / "up.log"
        assert wait_for(lambda: b"jointflow up: hub:" in log.read_bytes(), timeout=120)
        assert wait_for(lambda: children(up.pid), timeout=10)
        assert b"jointflow up: hub: estimation" not in log.read_bytes()
    finally:
        took = stop_s(up)
    print(f"up (its child still importing) ended {took:.3f} s after SIGTERM")
    assert took < BOUND_S, (took, log.read_text())
