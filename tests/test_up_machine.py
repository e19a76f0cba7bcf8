"""``jointflow up --machine NAME`` builds that machine's operators only.

Every machine of deploy/clinic.toml ran ``validate`` over the whole file at
start, building every machine's operators: the router, the wearable hub and
the Kinect PC imported the estimation (numba, ~2 s of CPU each) for nothing,
on the path of every machine's first message. A machine's own operators are
still refused at start when their kind or parameters are wrong; the whole
file (another machine's kinds, the wiring) is ``jointflow validate``'s.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.support import REPO, stop_within, wait_for


def write_flow(tmp: Path, *, rate: str = "200") -> Path:
    """Machine ``hub`` (isolated session): a ticker and a tally of its samples;
    machine ``server``: an operator whose module does not exist here, and a
    session file that is not installed on the hub."""
    path = tmp / "flow.toml"
    path.write_text(f"""
site = "lab"
subject = "p01"
session = "sessions/not-installed-here.toml"

[[machines.hub.operators]]
name = "ticker"
kind = "tests.support.ops:ticker"
params = {{ unit = "u1", rate_hz = {rate} }}

[[machines.hub.operators]]
name = "tally"
kind = "tests.support.ops:tally"
params = {{ out = "count.txt" }}

[[machines.server.operators]]
name = "theirs"
kind = "tests.support.not_on_this_machine:make"
""")
    return path


def jointflow(*args: str, log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", *args],
            cwd=REPO,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def test_up_runs_its_machine_without_the_other_machines_modules(tmp_path: Path) -> None:
    flow = write_flow(tmp_path)
    log = tmp_path / "hub.log"
    up = jointflow("up", str(flow), "--machine", "hub", log=log)
    count = tmp_path / "count.txt"

    def counted() -> bool:
        return count.exists() and int(count.read_text() or 0) > 20

    try:
        wait_for(lambda: counted() or up.poll() is not None, 60)
        assert counted(), log.read_text()
    finally:
        code, _took = stop_within(up, timeout=20)
    assert code == 0, log.read_text()
    assert "not_on_this_machine" not in log.read_text()

    # the whole file is validate's, and it refuses the server's kind
    check = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "validate", str(flow)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert check.returncode == 2
    assert "operator kind 'tests.support.not_on_this_machine:make'" in check.stderr


def test_up_refuses_a_bad_parameter_of_its_own_machine(tmp_path: Path) -> None:
    flow = write_flow(tmp_path, rate='"fast"')
    log = tmp_path / "hub.log"
    up = jointflow("up", str(flow), "--machine", "hub", log=log)
    assert up.wait(timeout=60) == 2
    out = log.read_text()
    assert "machine 'hub' operator 'ticker'" in out and "rate_hz" in out, out
    assert "jointflow up: hub" not in out  # nothing was started
    assert not (tmp_path / "count.txt").exists()
