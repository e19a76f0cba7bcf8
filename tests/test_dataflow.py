"""Dataflow files: parsing, validation, and `jointflow up` across processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import dataflow
from tests.support import REPO, free_port, wait_for


def write_flow(tmp: Path, port: int, *, tally_units: str = "*", extra: str = "") -> Path:
    path = tmp / "flow.toml"
    path.write_text(f"""
site = "lab"
subject = "p01"
{extra}

[machines.hub.bus]
mode = "peer"
listen = ["tcp/127.0.0.1:{port}"]

[[machines.hub.operators]]
name = "ticker"
kind = "tests.support.ops:ticker"
params = {{ unit = "u1", rate_hz = 200 }}

[machines.server.bus]
mode = "peer"
connect = ["tcp/127.0.0.1:{port}"]

[[machines.server.operators]]
name = "tally"
kind = "tests.support.ops:tally"
params = {{ out = "count.txt", units = "{tally_units}" }}
""")
    return path


def up(flow: Path, machine: str) -> subprocess.Popen[bytes]:
    with open(flow.parent / f"{machine}.log", "wb") as log:
        return subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", "up", str(flow), "--machine", machine],
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
        )


def count(path: Path) -> int:
    try:
        return int(path.read_text() or 0)
    except (FileNotFoundError, ValueError):
        return 0


def test_two_machines_over_loopback_and_sigterm_ends_both(tmp_path: Path) -> None:
    flow = write_flow(tmp_path, free_port())
    server = up(flow, "server")
    hub = up(flow, "hub")
    procs = [server, hub]
    try:
        assert wait_for(lambda: count(tmp_path / "count.txt") > 50, timeout=15), [
            (tmp_path / f"{m}.log").read_text() for m in ("server", "hub")
        ]
        t0 = time.monotonic()
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(timeout=5)
        elapsed = time.monotonic() - t0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert elapsed < 2.0, f"SIGTERM took {elapsed:.2f} s"
    assert [p.returncode for p in procs] == [0, 0]


def test_a_client_exits_promptly_when_its_router_is_gone(tmp_path: Path) -> None:
    """A zenoh session whose peer vanished can hang in close(): ours must not."""
    flow = write_flow(tmp_path, free_port())
    hub = up(flow, "hub")  # listens: plays the router
    server = up(flow, "server")
    try:
        assert wait_for(lambda: count(tmp_path / "count.txt") > 20, timeout=15)
        hub.kill()
        hub.wait()
        time.sleep(0.3)  # on purpose: the server runs on a while with its peer gone
        t0 = time.monotonic()
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=5)
        assert time.monotonic() - t0 < 2.0
        assert server.returncode == 0
    finally:
        for p in (hub, server):
            if p.poll() is None:
                p.kill()
                p.wait()


def test_validate_refuses_an_input_that_matches_no_output(tmp_path: Path) -> None:
    flow = write_flow(tmp_path, 7447, tally_units="u2")
    with pytest.raises(ValueError, match=r"operator 'tally': input jf/lab/p01/imu/u2 matches no"):
        dataflow.validate(dataflow.load(flow))
    ok = write_flow(tmp_path, 7447, tally_units="u2", extra='external = ["jf/lab/p01/imu/u2"]')
    assert [c.name for c in dataflow.validate(dataflow.load(ok))["server"]] == ["tally"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('site = "a"\nsubject = "b"\nmachines = {}\ncolour = "red"', "unknown field `colour`"),
        ('site = "a"\nmachines = {}', "missing required field `subject`"),
        (
            'site = "a"\nsubject = "b"\n[machines.m]\noperators = [{name="x", kind="nope"}]',
            "unknown operator kind 'nope'",
        ),
        (
            'site = "a"\nsubject = "b"\n[machines.m]\noperators = [{name="x", kind="a.b:c"}]',
            "cannot import a.b",
        ),
        (
            'site = "a"\nsubject = "b"\n[machines.m]\n'
            'operators = [{name="x", kind="tests.support.ops:ticker", params={rate="x"}}]',
            "unknown field `rate`",
        ),
        ("site = [", "not valid TOML"),
        # regressions (the thorough fuzz run, docs/reliability.md): a key
        # expression zenoh refuses raised zenoh.ZError, not a ValueError
        (
            'site = "a"\nsubject = "b"\nexternal = [""]\nmachines = {}',
            "external '' is not a valid zenoh key expression: Invalid Key Expr",
        ),
        (
            'site = "a"\nsubject = "b"\nexternal = ["jf/a//b"]\nmachines = {}',
            "external 'jf/a//b' is not a valid zenoh key expression",
        ),
        (
            'site = "a"\nsubject = "b"\n[machines.m]\n'
            'operators = [{name="rec", kind="recorder", params={out="r.mcap", keyexprs=["jf/"]}}]',
            "operator 'rec': key expression 'jf/' is not a valid zenoh key expression",
        ),
        (
            'site = "a"\nsubject = "**"\n[machines.m]\n'
            'operators = [{name="rec", kind="recorder", params={out="r.mcap"}}]',
            "operator 'rec': key 'jf/a/",  # **/** (a regular expression here): not canon
        ),
    ],
)
def test_bad_dataflows_are_refused_with_a_clear_reason(
    tmp_path: Path, text: str, message: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        dataflow.validate(dataflow.load(path))


def test_cli_user_errors_are_one_line(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for argv, needle in [
        (["up", str(tmp_path / "missing.toml"), "--machine", "x"], "no such file"),
        (["validate", str(write_flow(tmp_path, 1, tally_units="u9"))], "matches no output"),
    ]:
        r = subprocess.run(
            [sys.executable, "-m", "pipeline.cli", *argv],
            cwd=REPO,
            capture_output=True,
            text=True,
            env=env,
            timeout=30,
        )
        assert r.returncode == 2
        assert needle in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "Traceback" not in r.stderr


def test_help_lists_the_contract_commands() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 0
    for command in ("demo", "up", "record", "replay", "process"):
        assert f"    {command} " in r.stdout
