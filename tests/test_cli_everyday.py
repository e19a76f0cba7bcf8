"""Everyday use of the command line (issue 19, items 3-7): empty results are
errors that say what the file holds; one overwrite rule; device drops apart
from loss; a status line that fits the terminal (plain lines in a log); the
demo's next commands; process without --config; -v anywhere; bare
``jointflow``; rerun's analytics off."""

from __future__ import annotations

import fcntl
import io
import logging
import os
import struct
import subprocess
import sys
import termios
import time
from pathlib import Path

import pytest

from apps.demo import StatusLine, status_text
from operators.recorder import Recorder, format_recording, lost, not_sent
from pipeline import cli, keys
from pipeline.mcap_io import iter_messages, read_info
from pipeline.messages import ImuSample, SkeletonFrame, encode
from tests.support import REPO
from tests.support.mcap import write_recording
from tests.support.sim import demo_recording


@pytest.fixture(scope="module")
def squat(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 s of the demo's squat, as recorded (sensors, camera, estimation,
    its session in the file)."""
    return demo_recording("squat", tmp_path_factory.mktemp("squat") / "s.mcap", duration_s=12.0)[1]


def one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


# -- 3. empty results are errors ----------------------------------------------------


def test_process_with_a_session_that_matches_nothing(
    squat: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "other.toml"
    text = read_info(squat).metadata["jointflow.session"]["text"]
    cfg.write_text(text.replace('site = "sim"', 'site = "clinic-b"'))
    out = tmp_path / "out.mcap"
    assert cli.main(["process", str(squat), "--config", str(cfg), "-o", str(out)]) == 2
    line = one_line(capsys)
    assert "nothing in it is an input of the estimation for clinic-b/s01" in line
    assert "sim/s01: imu (foot_right, shank_right, thigh_right), skeleton (kinect0)" in line
    assert not out.exists()


def test_replay_matching_nothing(
    squat: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("pipeline.bus.open_session", pytest.fail)  # never reaches the bus
    assert cli.main(["replay", str(squat), "--topics", "jf/other/**"]) == 2
    assert "no key matches --topics jf/other/**; the file holds sim/s01: imu" in one_line(capsys)
    assert cli.main(["replay", str(squat), "--start", "99"]) == 2
    assert "after the end (the recording is 12.0 s long)" in one_line(capsys)


# -- 4. one overwrite rule -------------------------------------------------------------


def test_every_command_that_writes_needs_force_to_replace(
    squat: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec = write_recording(tmp_path / "in.mcap")
    commands = [
        ["recover", str(rec), "-o", str(tmp_path / "copy.mcap")],
        ["recover", str(rec)],  # its default output
        ["view", str(squat), "--save", str(tmp_path / "v.rrd")],
        ["report", str(squat), "-o", str(tmp_path / "report")],
        ["process", str(squat), "-o", str(tmp_path / "p.mcap"), "--no-progress"],
    ]
    for argv in commands:
        assert cli.main(argv) == 0, argv
        capsys.readouterr()
        before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
        assert cli.main(argv) == 2, argv
        assert "exists: add --force to replace it" in one_line(capsys)
        assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before
        assert cli.main([*argv, "--force"]) == 0, argv
        capsys.readouterr()


# -- 5. device drops apart from loss -----------------------------------------------------


def skeleton(seq: int) -> bytes:
    return encode(SkeletonFrame(1_000_000_000 + seq * 33_000_000, seq, "kinect0", {}))


def imu(seq: int) -> bytes:
    return encode(ImuSample(1_000_000_000 + seq * 10_000_000, seq, "u", (0, 0, 9.8), (0, 0, 0)))


def test_frames_the_camera_did_not_send_are_not_loss(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    core = Recorder("rec", out=tmp_path / "r.mcap", query_calibration=False)
    cam, unit = keys.skeleton("s", "p", "kinect0"), keys.imu("s", "p", "u")
    with caplog.at_level(logging.INFO, logger="operators.recorder"):
        for seq in [0, 1, 2, 5, 6, 9]:  # 4 frames the camera skipped
            core.step(cam, skeleton(seq), 1_000_000_000 + seq)
        for seq in [0, 1, 3]:  # 1 sample lost on the way
            core.step(unit, imu(seq), 2_000_000_000 + seq)
    stats = core.stats
    assert (lost(stats), not_sent(stats)) == (1, 4)
    notes = core.notes()
    assert (notes["missed"], notes["not_sent"]) == ("1", "4")
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and unit in errors[0].getMessage()  # only the loss asks for action
    assert sum(r.levelno == logging.INFO and cam in r.getMessage() for r in caplog.records) == 2
    head = format_recording(stats).splitlines()[0]
    assert "1 lost on the way; 4 frames the camera did not send" in head
    core.close()


def test_the_status_says_frames_not_sent_apart(tmp_path: Path) -> None:
    from apps.demo import Status

    core = Recorder("rec", out=tmp_path / "r.mcap", query_calibration=False)
    for seq in [0, 1, 4]:
        core.step(keys.skeleton("s", "p", "kinect0"), skeleton(seq), seq + 1)
    text = status_text(Status("status", "s", "p"), core, time.time_ns(), 60.0, True)
    assert "camera present (2 frames not sent)" in text and "lost 0" in text
    core.close()


# -- 6. the status line and the demo's end -------------------------------------------------


def test_the_status_line_fits_an_80_column_terminal() -> None:
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 80, 0, 0))
    with open(slave, "w", encoding="utf-8", closefd=True) as tty:
        line = StatusLine(tty)
        assert line.tty
        line.show("x" * 300)
        line.show("short")
        line.end()
        os.set_blocking(master, False)
        written = os.read(master, 10_000).decode()
    os.close(master)
    redraws = written.replace("\r\n", "\n").split("\r")[1:]
    assert len(redraws) == 2
    assert all(len(r.rstrip("\n")) <= 79 for r in redraws), [len(r) for r in redraws]


def test_the_status_is_plain_periodic_lines_in_a_log() -> None:
    log = io.StringIO()
    line = StatusLine(log, period_s=0.1)
    began = time.monotonic()
    while time.monotonic() - began < 0.55:
        line.show("12/60 s  camera present")
        time.sleep(0.01)  # on purpose: calls at 100 Hz, what the line must thin out
    line.end()
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue()
    assert 4 <= len(lines) <= 7  # one every 0.1 s, not one a call (~50)


def test_the_demo_ends_with_the_next_commands_and_keeps_its_calibration(tmp_path: Path) -> None:
    """In a real process, its stderr a pipe: plain status lines, the
    statistics with device drops apart, the next commands; a second demo
    into the same folder needs --force, says it starts from the first one's
    calibration, and does: the knee has its angle within its 5 s (with
    ``method = "vqf"`` its hinge is the stored one, not learned again over
    10 s: fed once VQF's first rest is over in both units, at most 3 s).
    The first demo runs 12 s: a hinge is found from its motion (the
    sit-to-stand's knee, about 10 s with the camera's half), before which
    there is nothing to store."""
    out = tmp_path / "demo"
    argv = [sys.executable, "-m", "pipeline.cli", "demo", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    r = subprocess.run(
        [*argv, "--duration", "12"], cwd=REPO, capture_output=True, text=True, timeout=240, env=env
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert "\r" not in r.stderr and "camera present" in r.stderr
    assert "0 lost on the way;" in r.stderr and "frames the camera did not send" in r.stderr
    assert "ERROR" not in r.stderr
    rec = out / "session.mcap"
    assert f"jointflow report {rec} -o {out / 'report'}" in r.stdout
    assert f"jointflow view {rec}" in r.stdout
    again = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=240, env=env)
    assert again.returncode == 2 and "exists: add --force" in again.stderr
    stored = sorted(p.stem for p in (out / "state" / "calib").glob("*/*.json"))
    assert "knee_right" in stored
    forced = subprocess.run(
        [*argv, "--duration", "5", "--force", "--quiet"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
    )
    assert forced.returncode == 0, forced.stderr[-3000:]
    assert f"starting from the calibration an earlier demo stored in {out / 'state' / 'calib'}" in (
        forced.stderr
    )
    knee = keys.angle("sim", "s01", "knee_right", "fused")
    assert any(m.topic in (knee, keys.batch(knee)) for m in iter_messages(rec))


# -- 7. process's session, -v, bare jointflow, rerun's analytics ------------------------------


def test_process_takes_the_session_recorded_in_the_file(squat: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    assert cli.main(["process", str(squat), "-o", str(out), "--no-progress"]) == 0
    topics = {m.topic for m in iter_messages(out)}
    assert keys.angle("sim", "s01", "knee_right", "fused") in topics
    meta = read_info(out).metadata["jointflow.session"]
    assert meta["path"] == "s.mcap (jointflow.session)"
    assert meta["text"] == read_info(squat).metadata["jointflow.session"]["text"]


def test_a_recording_without_its_session_asks_for_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.support.squat import squat_recording

    rec = squat_recording(tmp_path / "bare.mcap")
    assert cli.main(["process", str(rec), "-o", str(tmp_path / "o.mcap")]) == 2
    assert "holds no session" in one_line(capsys) and not (tmp_path / "o.mcap").exists()


def test_verbose_is_accepted_anywhere(tmp_path: Path) -> None:
    rec = write_recording(tmp_path / "in.mcap")
    for i, argv in enumerate(
        (["-v", "recover"], ["recover", "-v"], ["recover", "-vv"], ["recover", "--verbose"])
    ):
        assert cli.main([*argv, str(rec), "-o", str(tmp_path / f"o{i}.mcap")]) == 0
    assert cli._global_flags(["x", "-vv", "--force", "-v", "y"]) == (["x", "y"], 3, True)


def test_bare_jointflow_prints_the_help_and_exits_2() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "pipeline.cli"], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2
    assert r.stderr.startswith("usage: jointflow") and "report" in r.stderr
    assert r.stdout == ""


def rerun_cli(home: Path, rrd: Path) -> set[str]:
    """Run the real rerun binary once with ``home`` as its home; the files it
    leaves there (its analytics config and queued events)."""
    rerun = Path(sys.executable).with_name("rerun")
    if not rerun.exists():
        pytest.skip("no rerun binary next to the interpreter")
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "FORCE_RERUN_ANALYTICS")}
    if "CI" in os.environ:  # as the CLI left it for this process
        env["CI"] = os.environ["CI"]
    env.update(
        HOME=str(home), XDG_CONFIG_HOME=str(home / "config"), XDG_DATA_HOME=str(home / "data")
    )
    subprocess.run([str(rerun), "rrd", "stats", str(rrd)], env=env, capture_output=True, timeout=60)
    return {str(p.relative_to(home)) for p in home.rglob("*") if p.is_file()}


def test_rerun_analytics_are_off_unless_turned_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    rrd = tmp_path / "v.rrd"
    rec = write_recording(tmp_path / "in.mcap")
    assert cli.main(["view", str(rec), "--save", str(rrd)]) == 0
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("FORCE_RERUN_ANALYTICS", raising=False)
    # what rerun does on its own: an analytics id and events queued to send
    assert any("analytics" in f for f in rerun_cli(tmp_path / "home-a", rrd))
    # what it does under jointflow's CLI: nothing
    with cli.quiet_rerun():
        assert rerun_cli(tmp_path / "home-b", rrd) == set()
    assert "CI" not in os.environ  # only for the command's time
    monkeypatch.setenv("FORCE_RERUN_ANALYTICS", "1")
    with cli.quiet_rerun():
        assert "CI" not in os.environ  # the user turned them on


def test_every_command_runs_with_analytics_off(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A command module of its own, run through cli.main: it sees CI=1."""
    (tmp_path / "probe_command.py").write_text(
        "import os\n"
        "seen = []\n"
        "def add_arguments(parser):\n    pass\n"
        "def main(args):\n    seen.append(os.environ.get('CI'))\n    return 0\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("FORCE_RERUN_ANALYTICS", raising=False)
    monkeypatch.setitem(cli.COMMANDS, "probe", ("probe_command", "a test command"))
    assert cli.main(["probe"]) == 0
    import probe_command  # type: ignore[import-not-found]

    assert probe_command.seen == ["1"] and "CI" not in os.environ
