"""Helpers the test modules share (fixtures everyone uses are in
tests/conftest.py; ``stop_within``: a process's exit after a signal, timed).

Test modules import from here, never from one another: ``faults`` (the fault
rig and its operators, one machine's dataflow under ``jointflow up``),
``fixtures`` (fixtures some modules share: ``rig = fixtures.rig``),
``squat`` (a synthetic squat recording), ``sim`` (the simulator through the
estimation, as records), ``mcap`` (batches, schemas, the independent
checker), ``bus`` (a recorder on the test's session), ``offline`` (a tiny
core for ``process``), ``ops`` (tiny operators for dataflow files),
``zenoh_deploy`` / ``zenoh_router`` (the shipped router as a process),
``netns`` / ``netns_agent`` (network namespaces).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
#: the public recordings (docs/datasets.md): $JOINTFLOW_DATA, else the team's
#: layout, a shared/data folder beside the repository
SHARED_DATA = Path(os.environ.get("JOINTFLOW_DATA", REPO.parent / "shared" / "data"))


def free_port() -> int:
    """A TCP port of 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for(predicate: Callable[[], object], timeout: float = 5.0, period: float = 0.005) -> bool:
    """Poll ``predicate`` until it is true or ``timeout`` passes; whether it became true."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return bool(predicate())


def wait_until(
    predicate: Callable[[], object], timeout: float, what: str, period: float = 0.002
) -> float:
    """Poll ``predicate`` until it is true; the seconds it took. Raises
    TimeoutError naming ``what`` (what was awaited) if ``timeout`` passes first."""
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError(f"{what}: not within {timeout:g} s")
        time.sleep(period)
    return time.monotonic() - t0


def stop_within(
    proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM, timeout: float = 30.0
) -> tuple[int, float]:
    """Send ``sig`` to ``proc``; its exit code and the seconds it took to
    exit. Killed (and the wait's TimeoutExpired raised) past ``timeout``."""
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        code = proc.wait(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return code, time.monotonic() - t0
