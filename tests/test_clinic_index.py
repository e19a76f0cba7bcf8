"""The clinic's index (apps/clinic/indexer.py) on simulated sessions.

Recordings are made as a recorder makes them: the simulator's sensors
through the estimation core (operators.estimation), every message written by
pipeline.mcap_io's McapSink with the session in the metadata. A clinic
visit calibrates subject s-0412's sensors with the camera; home sessions
days later start from that calibration (the startup query's replies, recorded
and stepped as on a hub) and run inertial.

Proven: the index's figures are apps/report.py's for the same recording; the
calibration each session ran on, when and where; the exercise of a subject
in a many-subject clinic file from its dataflow; a file being written waits
until it is whole; a rebuild gives the rows of the live indexing; a server
killed with SIGKILL while indexing leaves a consistent index that completes
itself on restart.
"""

from __future__ import annotations

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

from apps import report
from apps.clinic import db, indexer
from tests.support import wait_until
from tests.support.sim import DAY_NS, write_session
from tests.support.zenoh_deploy import REPO, free_port


def patient_history(root: Path, t_now_ns: int) -> dict[str, Path]:
    """Subject s-0412: a clinic visit 21 days ago (the camera calibrates), home
    sessions 15 and 3 days ago on that calibration; subject s-0977 at the
    clinic 2 days ago."""
    root.mkdir(parents=True, exist_ok=True)
    visit = root / "clinic" / "visit.mcap"
    visit.parent.mkdir(exist_ok=True)
    cal = write_session(
        visit, start_ns=t_now_ns - 21 * DAY_NS, site="clinic-a", subject="s-0412", camera=True
    )
    out = {"visit": visit}
    for name, days, seed in (("home-15", 15, 1), ("home-3", 3, 2)):
        out[name] = root / "home" / f"{name}.mcap"
        out[name].parent.mkdir(exist_ok=True)
        write_session(
            out[name],
            start_ns=t_now_ns - days * DAY_NS,
            site="home-0412",
            subject="s-0412",
            seed=seed,
            calibration=cal,
        )
    out["other"] = root / "clinic" / "other.mcap"
    write_session(
        out["other"],
        start_ns=t_now_ns - 2 * DAY_NS,
        site="clinic-a",
        subject="s-0977",
        seed=3,
        camera=True,
        duration_s=15.0,
    )
    return out


@pytest.fixture(scope="module")
def history(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Path], int]:
    root = tmp_path_factory.mktemp("clinic") / "recordings"
    t_now = time.time_ns()
    return root, patient_history(root, t_now), t_now


def copy_tree(src: Path, dst: Path) -> Path:
    """The recordings without the index (a fresh data directory)."""
    shutil.copytree(
        src, dst, ignore=shutil.ignore_patterns(db.STATE_DIR), copy_function=shutil.copy2
    )
    return dst


def test_index_holds_the_reports_figures_and_the_calibration_each_session_ran_on(
    history: tuple[Path, dict[str, Path], int], tmp_path: Path
) -> None:
    src, _, _ = history
    root = copy_tree(src, tmp_path / "data")
    conn = db.connect(db.db_path(root))
    assert indexer.Indexer(root, conn).update() == 4
    assert db.check_consistent(conn) == []
    rows = {s["recording"]: s for s in db.sessions(conn, subject="s-0412")}
    assert set(rows) == {"clinic/visit.mcap", "home/home-15.mcap", "home/home-3.mcap"}
    for rel, s in rows.items():
        expected = report.analyse(report.load_session(root / rel, subject=f"{s['site']}/s-0412"))
        summary = expected.summary()
        assert s["exercise"] == "squat"
        assert (s["t_start_ns"], s["t_end_ns"]) == expected.session.span_ns
        assert set(s["joints"]) == set(summary["joints"]) == {"knee_right", "ankle_right"}
        for joint, j in s["joints"].items():
            assert j["repetitions"] == summary["joints"][joint]["repetitions"] > 0
            assert j["rom_deg"] == summary["joints"][joint]["rom_deg"]
            assert j["excursion_deg"] == summary["joints"][joint]["excursion_deg"]
        assert s["loss_pct"] == 0.0
    visit, home15 = rows["clinic/visit.mcap"], rows["home/home-15.mcap"]
    assert visit["place"] == "clinic" and home15["place"] == "home"
    assert visit["camera_coverage_pct"] > 50 and home15["camera_coverage_pct"] is None
    # the visit calibrated during itself, at the clinic; the home sessions ran
    # on the visit's last calibration, made at the clinic
    for joint, j in visit["joints"].items():
        assert visit["t_start_ns"] < j["calibrated_ns"] <= visit["t_end_ns"], joint
        assert j["calibrated_site"] == "clinic-a"
        for home in (rows["home/home-15.mcap"], rows["home/home-3.mcap"]):
            assert home["joints"][joint]["calibrated_ns"] == j["calibrated_ns"]
            assert home["joints"][joint]["calibrated_site"] == "clinic-a"
    # the other subject's session is its own, not s-0412's
    (other,) = db.sessions(conn, subject="s-0977")
    assert other["recording"] == "clinic/other.mcap" and other["site"] == "clinic-a"


def test_a_home_subject_in_a_clinic_file_gets_its_exercise_from_the_dataflow(
    tmp_path: Path,
) -> None:
    """A clinic recorder of jf/** holds the home subject too; its session file
    is named by the home hub's estimation in the dataflow."""
    etc = tmp_path / "etc"
    (etc / "sessions").mkdir(parents=True)
    (etc / "sessions" / "home.toml").write_text(
        'site = "home-0412"\nsubject = "s-0412"\ntask = "sit_to_stand"\n'
    )
    flow = (
        'site = "clinic-a"\nsubject = "s-0977"\nsession = "sessions/clinic.toml"\n'
        '[machines.home-hub]\nsite = "home-0412"\nsubject = "s-0412"\n'
        '[[machines.home-hub.operators]]\nname = "estimation"\nkind = "estimation"\n'
        'params = { session = "sessions/home.toml" }\n'
    )
    meta = {
        "jointflow.session": {
            "path": str(etc / "sessions/clinic.toml"),
            "text": 'site = "clinic-a"\nsubject = "s-0977"\ntask = "squat"\n',
        },
        "jointflow.dataflow": {"path": str(etc / "clinic.toml"), "text": flow},
    }
    assert indexer.exercise_of(meta, "home-0412", "s-0412", alone=False) == "sit_to_stand"
    assert indexer.exercise_of(meta, "clinic-a", "s-0977", alone=False) == "squat"
    assert indexer.exercise_of(meta, "home-0977", "s-0001", alone=False) == ""
    (etc / "sessions" / "home.toml").unlink()  # the session file is gone: unknown, not wrong
    assert indexer.exercise_of(meta, "home-0412", "s-0412", alone=False) == ""


def test_a_file_being_written_waits_until_it_is_whole(
    history: tuple[Path, dict[str, Path], int], tmp_path: Path
) -> None:
    _, files, _ = history
    root = tmp_path / "data"
    root.mkdir()
    whole = files["home-15"].read_bytes()
    part = root / "being-written.mcap"
    part.write_bytes(whole[: len(whole) // 2])
    (root / "not-mcap.mcap").write_bytes(b"\x89MCAP0\r\n" + b"x" * 100)  # a bad file: counted
    conn = db.connect(db.db_path(root))
    ix = indexer.Indexer(root, conn)
    assert ix.update() == 0
    assert ix.status.waiting == 2 and db.indexed(conn) == {}
    part.write_bytes(whole)  # the recorder closed it
    assert ix.update() == 1
    (s,) = db.sessions(conn, subject="s-0412")
    assert s["recording"] == "being-written.mcap"
    part.unlink()  # gone from the directory: gone from the index
    ix.update()
    assert db.sessions(conn, subject="s-0412") == [] and db.check_consistent(conn) == []


def _serve(root: Path, port: int, log: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    argv = [sys.executable, "-m", "pipeline.cli", "-v", "clinic", "serve", "--data", str(root)]
    with open(log, "ab") as out:
        return subprocess.Popen(
            [*argv, "--listen", f"127.0.0.1:{port}"],
            cwd=REPO,
            env=env,
            stdout=out,
            stderr=subprocess.STDOUT,
        )


def _count(path: Path) -> int:
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5) as c:
            return int(c.execute("SELECT COUNT(*) FROM recordings").fetchone()[0])
    except sqlite3.OperationalError:  # not created yet
        return 0


@pytest.mark.slow
def test_kill_9_while_indexing_leaves_a_consistent_index_that_completes_itself(
    history: tuple[Path, dict[str, Path], int], tmp_path: Path
) -> None:
    """The server indexes 8 recordings; SIGKILL after the first ones; the file
    passes SQLite's integrity check, holds whole recordings only, and the
    restarted server completes it to exactly the rows of a rebuild."""
    _, files, _ = history
    root = tmp_path / "data"
    for i in range(8):
        name = ("visit", "home-15", "home-3", "other")[i % 4]
        (root / f"r{i}").mkdir(parents=True)
        shutil.copy2(files[name], root / f"r{i}" / f"{name}.mcap")
    path = db.db_path(root)
    log = tmp_path / "serve.log"
    proc = _serve(root, free_port(), log)
    try:
        wait_until(lambda: _count(path) >= 2, 90, "the first recordings indexed", period=0.02)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    at_kill = _count(path)
    print(f"killed with {at_kill} of 8 recordings indexed")
    assert 2 <= at_kill < 8, log.read_text()[-2000:]
    conn = db.connect(path)
    assert db.check_consistent(conn) == []
    per_recording = conn.execute(
        "SELECT r.path, COUNT(s.key) FROM recordings r "
        "LEFT JOIN sessions s ON s.recording = r.path GROUP BY r.path"
    ).fetchall()
    assert all(n == 1 for _, n in per_recording), per_recording
    conn.close()

    proc = _serve(root, free_port(), log)
    try:
        wait_until(
            lambda: _count(path) == 8, 90, "the index completed after the restart", period=0.02
        )
    finally:
        proc.terminate()
        # uvicorn shuts down, then raises the signal again (exit status -15)
        assert proc.wait(20) in (0, -signal.SIGTERM), log.read_text()[-2000:]
    assert "Traceback" not in log.read_text()
    conn = db.connect(path)
    assert db.check_consistent(conn) == []
    assert len(db.index_rows(conn)["sessions"]) == 8
    assert rows_equal_after_rebuild(root, conn, tmp_path / "rebuilt.sqlite") == []


def rows_equal_after_rebuild(root: Path, live: sqlite3.Connection, out: Path) -> Sequence[str]:
    """``jointflow clinic index DIR --db OUT`` from the recordings alone:
    which tables differ from the live index (empty: none)."""
    done = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "clinic", "index", str(root), "--db", str(out)],
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    a, b = db.index_rows(live), db.index_rows(db.connect(out))
    return [t for t in a if a[t] != b[t]]
