"""The clinic's database (apps/clinic/db.py): migrations, one transaction per
recording through a SIGKILL, people, logins."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from apps.clinic import db
from tests.support.zenoh_deploy import REPO


def _row(key: str, joints: int = 2, reps: int = 3) -> db.SessionRow:
    return db.SessionRow(
        key=key,
        site="home-0412",
        subject="s-0412",
        place="home",
        t_start_ns=1,
        t_end_ns=2,
        exercise="squat",
        loss_pct=0.0,
        camera_coverage_pct=None,
        summary="{}",
        joints=[
            db.JointRow(f"j{i}", "fused", [(0.0, 10.0 + n, 10.0 + n) for n in range(reps)], 5)
            for i in range(joints)
        ],
    )


def test_a_new_database_is_at_the_current_version_in_wal_mode(tmp_path: Path) -> None:
    conn = db.connect(tmp_path / "a" / "index.sqlite")
    assert conn.execute("PRAGMA user_version").fetchone()[0] == db.SCHEMA_VERSION >= 1
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert (tmp_path / "a" / "index.sqlite").stat().st_mode & 0o077 == 0  # password hashes
    assert db.check_consistent(conn) == []
    conn.close()
    assert db.migrate(db.connect(tmp_path / "a" / "index.sqlite")) == db.SCHEMA_VERSION


def test_migrations_apply_in_order_and_a_newer_file_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "index.sqlite"
    conn = db.connect(path)
    db.replace_recording(conn, "a.mcap", size=1, mtime_ns=1, analysis="x", sessions=[_row("k")])
    conn.close()
    # a later version of the program adds a column: the old file is migrated, its rows kept
    step = "ALTER TABLE sessions ADD COLUMN note TEXT NOT NULL DEFAULT '';"
    monkeypatch.setattr(db, "MIGRATIONS", (*db.MIGRATIONS, step))
    conn = db.connect(path)
    assert conn.execute("PRAGMA user_version").fetchone()[0] == db.SCHEMA_VERSION + 1
    assert [tuple(r) for r in conn.execute("SELECT key, note FROM sessions")] == [("k", "")]
    conn.close()
    monkeypatch.undo()
    with pytest.raises(db.DatabaseError, match="newer than this program"):
        db.connect(path)
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(db.DatabaseError, match="not a usable SQLite database"):
        db.connect(tmp_path / "junk.sqlite")


def test_sigkill_in_the_middle_of_a_recordings_transaction_leaves_none_of_it(
    tmp_path: Path,
) -> None:
    """A process is killed with SIGKILL while ``replace_recording`` writes (a
    session of 30 MB written into the WAL, then the kill inside the same
    transaction): the next open has the recording's old rows, whole, and none
    of the new ones."""
    path = tmp_path / "index.sqlite"
    conn = db.connect(path)
    db.replace_recording(conn, "a.mcap", size=1, mtime_ns=1, analysis="old", sessions=[_row("k")])
    before = db.index_rows(conn)
    conn.close()
    script = textwrap.dedent(
        f"""
        import os, signal
        from apps.clinic import db

        class Bomb(list):
            def __iter__(self):  # reached inside the transaction, after the big session
                os.kill(os.getpid(), signal.SIGKILL)
                return super().__iter__()

        conn = db.connect({str(path)!r})
        row = db.SessionRow("big", "home-0412", "s-0412", "home", 1, 2, "squat", 0.0, None,
                            "x" * 30_000_000, [db.JointRow("knee", "fused", [(0.0, 1.0, 1.0)], 0)])
        bomb = db.JointRow("ankle", "fused", Bomb([(0.0, 1.0, 1.0)]), 0)
        row2 = db.SessionRow("k2", "home-0412", "s-0412", "home", 1, 2, "squat", 0.0, None,
                             "{{}}", [bomb])
        db.replace_recording(conn, "a.mcap", size=2, mtime_ns=2, analysis="new",
                             sessions=[row, row2])
        print("not killed")
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == -9, done.stdout + done.stderr
    wal = Path(f"{path}-wal")
    assert wal.stat().st_size > 10_000_000  # the transaction had reached the file
    conn = db.connect(path)
    assert db.check_consistent(conn) == []
    assert db.index_rows(conn) == before


def test_users_grants_and_logins(tmp_path: Path) -> None:
    conn = db.connect(tmp_path / "index.sqlite")
    ana = db.add_user(conn, "ana", "hash-a", admin=False)
    db.add_user(conn, "root", "hash-r", admin=True)
    with pytest.raises(ValueError, match="exists"):
        db.add_user(conn, "ana", "again", admin=False)
    assert db.grant(conn, "ana", "s-0412") is True
    assert db.grant(conn, "ana", "s-0412") is False  # nothing changed
    with pytest.raises(ValueError, match="no user"):
        db.grant(conn, "nobody", "s-0412")
    token = db.open_login(conn, ana)
    login = db.find_login(conn, token)
    assert login is not None and login.user.name == "ana" and login.may_see("s-0412")
    assert not login.may_see("s-0977")
    assert token not in str(conn.execute("SELECT * FROM logins").fetchall())  # only a hash
    root = db.find_login(conn, db.open_login(conn, 2))
    assert root is not None and root.may_see("s-0977")  # an admin sees every subject
    db.grant(conn, "ana", "s-0412", allow=False)
    login = db.find_login(conn, token)
    assert login is not None and not login.may_see("s-0412")
    db.close_login(conn, token)
    assert db.find_login(conn, token) is None
    expired = db.open_login(conn, ana, ttl_s=0.001)
    time.sleep(0.01)  # on purpose: the login's 1 ms lifetime runs out
    assert db.find_login(conn, expired) is None
    assert db.find_login(conn, "made-up") is None


def test_the_file_is_plain_sqlite_for_other_tools(tmp_path: Path) -> None:
    """Other tools read the file with any SQLite: the schema is plain tables."""
    conn = db.connect(tmp_path / "index.sqlite")
    db.replace_recording(conn, "a.mcap", size=1, mtime_ns=1, analysis="x", sessions=[_row("k")])
    with sqlite3.connect(tmp_path / "index.sqlite") as other:
        n = other.execute("SELECT COUNT(*) FROM repetitions WHERE session = 'k'").fetchone()[0]
    assert n == 6
