"""Every command that reads or writes a file, against every kind of bad file
(issue 19, item 2): one line on stderr that names the file and the reason
(and the next step where there is one), exit code 2, no traceback, the inputs
unchanged and nothing created.

The commands run in this process (``pipeline.cli.main``), a few as real
subprocesses at the end (the console script's path: ``python -m pipeline.cli``).
"""

from __future__ import annotations

import hashlib
import os
import re
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline import cli
from tests.support import REPO
from tests.support.mcap import SESSION_TOML, write_recording

DATAFLOW_TOML = """[machines.m]
"""


@dataclass
class Files:
    root: Path
    recording: Path
    session: Path
    mat: Path

    def new(self, name: str) -> Path:
        """A path in a folder that exists, nothing there yet."""
        return self.root / "new" / name


@pytest.fixture
def files(tmp_path: Path) -> Files:
    (tmp_path / "new").mkdir()
    rec = write_recording(tmp_path / "good.mcap")
    session = tmp_path / "session.toml"
    session.write_text(SESSION_TOML)
    mat = tmp_path / "good.mat"
    mat.write_bytes(b"MATLAB 5.0 MAT-file, a header and nothing else" + bytes(80))
    return Files(tmp_path, rec, session, mat)


# -- bad inputs ---------------------------------------------------------------------


def bad_input(case: str, f: Files) -> Path:
    p = f.root / "bad" / f"input-{case}"
    p.parent.mkdir(exist_ok=True)
    if case == "missing":
        return p
    if case == "folder":
        p.mkdir()
    elif case == "empty":
        p.write_bytes(b"")
    elif case == "random":
        p.write_bytes(hashlib.sha512(b"seed").digest() * 64)
    elif case == "text":
        p.write_text("time,acc\n0.01,9.81\nthis is not a recording = [\n")
    elif case == "truncated":  # cut inside its first chunk: nothing whole in it
        data = f.recording.read_bytes()
        p.write_bytes(data[: len(data) // 3])
    return p


#: command -> (argv with the bad input X, the role's reason per case)
RECORDING = {
    "missing": "no such file",
    "folder": "is a folder, not a file",
    "empty": "is empty",
    "random": "is not an MCAP recording .it starts with bytes",
    "text": "is not an MCAP recording .it is a text file",
    "truncated": "cut short.*run `jointflow recover",
}
TOML = {
    "missing": "no such file",
    "folder": "is a folder, not a file",
    "empty": "is empty",
    "random": "is not a text file",
    "text": "not valid TOML",
    "truncated": "is an MCAP recording, not",
}
TEXT = {k: v for k, v in TOML.items() if k != "text"}  # any text is a text file
MAT = {
    "missing": "no such file",
    "folder": "is a folder, not a file",
    "empty": "is empty",
    "random": "is not a MATLAB .mat file",
    "text": "is not a MATLAB .mat file .it is a text file",
    "truncated": "is not a MATLAB .mat file",
}
RECOVER = {**RECORDING, "truncated": "not one message could be read.*nothing to recover"}

Argv = Callable[[Path, Files], list[str]]
INPUTS: dict[str, tuple[Argv, dict[str, str]]] = {
    "process FILE": (
        lambda x, f: ["process", str(x), "--config", str(f.session), "-o", str(f.new("o.mcap"))],
        RECORDING,
    ),
    "process --config": (
        lambda x, f: ["process", str(f.recording), "--config", str(x), "-o", str(f.new("o"))],
        TOML,
    ),
    "replay FILE": (lambda x, f: ["replay", str(x)], RECORDING),
    "recover FILE": (lambda x, f: ["recover", str(x), "-o", str(f.new("o.mcap"))], RECOVER),
    "report FILE": (lambda x, f: ["report", str(x), "-o", str(f.new("report"))], RECORDING),
    "view FILE": (lambda x, f: ["view", str(x), "--save", str(f.new("v.rrd"))], RECORDING),
    "validate DATAFLOW": (lambda x, f: ["validate", str(x)], TOML),
    "up DATAFLOW": (lambda x, f: ["up", str(x), "--machine", "m"], TOML),
    "record --session": (
        lambda x, f: ["record", "-o", str(f.new("r.mcap")), "--session", str(x)],
        TOML,
    ),
    "record --dataflow": (
        lambda x, f: ["record", "-o", str(f.new("r.mcap")), "--dataflow", str(x)],
        TOML,
    ),
    "import utd-mhad INERTIAL": (
        lambda x, f: ["import", "utd-mhad", str(x), str(f.mat), "-o", str(f.new("u.mcap"))],
        MAT,
    ),
    "import broad TRIAL": (
        lambda x, f: ["import", "broad", str(x), "-o", str(f.new("b.mcap"))],
        MAT,
    ),
    "imu --calibration": (
        lambda x, f: [
            *("imu", "--port", "/dev/null", "--unit", "u", "--site", "s", "--subject", "p"),
            *("--calibration", str(x)),
        ],
        TOML,
    ),
    "sim imu --calibration": (lambda x, f: ["sim", "imu", "--calibration", str(x)], TOML),
    "camera --file": (
        lambda x, f: [
            *("camera", "--source", "file", "--site", "s", "--subject", "p"),
            *("--file", str(x)),
        ],
        TEXT,
    ),
}


# -- bad outputs --------------------------------------------------------------------


def bad_output(case: str, f: Files, *, folder: bool, marker: str) -> Path:
    if case == "unwritable":
        return Path("/proc/jointflow-output")  # refused even to root
    if case == "missing folder":
        return f.root / "not-there" / "deeper" / "out"
    p = f.root / "bad" / f"output-{case}"
    p.parent.mkdir(exist_ok=True)
    if case == "existing":
        if folder:
            p.mkdir()
            (p / marker).write_text("an earlier run")
        else:
            p.write_text("an earlier run")
    elif case == "wrong kind":  # a folder where a file is written, or the reverse
        if folder:
            p.write_text("a file")
        else:
            p.mkdir()
    return p


FILE_OUT = {
    "unwritable": "cannot write .*/proc takes no new file",
    "existing": "exists: add --force to replace it",
    "wrong kind": "is a folder: give the name of a file",
    "missing folder": "does not exist .create it first",
}
FOLDER_OUT = {**FILE_OUT, "wrong kind": "is a file: a folder is expected"}

#: command -> (argv with the bad output X, is a folder, its marker)
OUTPUTS: dict[str, tuple[Argv, bool, str]] = {
    "process -o": (
        lambda x, f: ["process", str(f.recording), "--config", str(f.session), "-o", str(x)],
        False,
        "",
    ),
    "recover -o": (lambda x, f: ["recover", str(f.recording), "-o", str(x)], False, ""),
    "report -o": (lambda x, f: ["report", str(f.recording), "-o", str(x)], True, "report.html"),
    "view --save": (lambda x, f: ["view", str(f.recording), "--save", str(x)], False, ""),
    "record -o": (lambda x, f: ["record", "-o", str(x), "--duration", "1"], False, ""),
    "demo --out": (lambda x, f: ["demo", "--out", str(x), "--duration", "1"], True, "session.mcap"),
    "demo --summary-json": (
        lambda x, f: ["demo", "--summary-json", str(x), "--out", str(f.new("demo"))],
        False,
        "",
    ),
    "import utd-mhad -o": (
        lambda x, f: ["import", "utd-mhad", str(f.mat), str(f.mat), "-o", str(x)],
        False,
        "",
    ),
    "import broad -o": (lambda x, f: ["import", "broad", str(f.mat), "-o", str(x)], False, ""),
}


def snapshot(root: Path) -> dict[str, str]:
    """Every path under ``root`` with a digest of its bytes (folders: '/')."""
    out = {}
    for p in sorted(root.rglob("*")):
        out[str(p.relative_to(root))] = (
            "/" if p.is_dir() else hashlib.sha1(p.read_bytes()).hexdigest()
        )
    return out


def run_cell(
    argv: list[str], root: Path, named: Path, reason: str, capsys: pytest.CaptureFixture[str]
) -> str:
    before = snapshot(root)
    code = cli.main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == 2, (argv, err)
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert str(named) in lines[0], lines[0]
    assert re.search(reason, lines[0]), (reason, lines[0])
    assert snapshot(root) == before, "an input changed or a file was created"
    return lines[0]


INPUT_CELLS = [(c, case) for c, (_, reasons) in INPUTS.items() for case in reasons]
OUTPUT_CELLS = [(c, case) for c in OUTPUTS for case in FILE_OUT]


@pytest.mark.parametrize("command, case", INPUT_CELLS, ids=[f"{c} {k}" for c, k in INPUT_CELLS])
def test_a_bad_input_is_one_line_exit_2_and_changes_nothing(
    command: str, case: str, files: Files, capsys: pytest.CaptureFixture[str]
) -> None:
    argv, reasons = INPUTS[command]
    x = bad_input(case, files)
    run_cell(argv(x, files), files.root, x, reasons[case], capsys)


@pytest.mark.parametrize("command, case", OUTPUT_CELLS, ids=[f"{c} {k}" for c, k in OUTPUT_CELLS])
def test_a_bad_output_is_one_line_exit_2_and_creates_nothing(
    command: str, case: str, files: Files, capsys: pytest.CaptureFixture[str]
) -> None:
    argv, folder, marker = OUTPUTS[command]
    x = bad_output(case, files, folder=folder, marker=marker)
    reason = (FOLDER_OUT if folder else FILE_OUT)[case]
    run_cell(argv(x, files), files.root, x, reason, capsys)
    assert not (files.root / "not-there").exists()


def test_the_wrong_kind_of_toml_says_which_kind_is_expected(
    files: Files, capsys: pytest.CaptureFixture[str]
) -> None:
    flow = files.root / "flow.toml"
    flow.write_text(DATAFLOW_TOML)
    line = run_cell(["validate", str(files.session)], files.root, files.session, "SESSION", capsys)
    assert "takes a DATAFLOW.toml" in line
    argv = ["process", str(files.recording), "--config", str(flow), "-o", str(files.new("o"))]
    run_cell(argv, files.root, flow, "is a DATAFLOW file: a SESSION.toml", capsys)
    run_cell(["validate", str(files.recording)], files.root, files.recording, "MCAP", capsys)


def test_the_output_must_not_be_the_input(files: Files, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["process", str(files.recording), "-o", str(files.recording), "--force"]
    run_cell(argv, files.root, files.recording, "must not be an input", capsys)


def test_a_failing_command_leaves_no_output_behind(
    files: Files, capsys: pytest.CaptureFixture[str]
) -> None:
    """A recording whose magic is right and the rest garbage: recover makes
    its output, finds nothing, and takes it away again."""
    bad = files.root / "magic-only.mcap"
    bad.write_bytes(cli.MCAP_MAGIC + bytes(range(256)) * 4)
    for argv in (["recover", str(bad)], ["recover", str(bad), "-o", str(files.new("x.mcap"))]):
        run_cell(argv, files.root, bad, "nothing to recover", capsys)


# -- a few as real processes --------------------------------------------------------


def jointflow(*argv: str, cwd: Path = REPO) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *argv],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )


def test_in_a_real_process_too(files: Files) -> None:
    x = bad_input("random", files)
    for argv in (
        ["process", str(x), "-o", str(files.new("o.mcap"))],
        ["view", str(x), "--save", "/proc/x.rrd"],
        ["report", str(bad_input("truncated", files)), "-o", str(files.new("r"))],
    ):
        r = jointflow(*argv)
        assert r.returncode == 2, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    assert sorted(p.name for p in (files.root / "new").iterdir()) == []
