"""The clinic's database: one SQLite file, its schema versioned by migrations.

``PRAGMA user_version`` is the schema's version; ``MIGRATIONS[i]`` takes a
database from version i to i + 1, each in one transaction, so an old file is
brought up to date when it is opened and a file newer than this program is
refused. WAL mode: the web server's readers never wait for the indexer's
writer, and a process killed in the middle of a transaction leaves the file as
it was before the transaction (SQLite rolls the unfinished WAL frames back at
the next open). ``synchronous = NORMAL`` (WAL's durable-against-crash setting):
a power cut may lose the last transactions, never consistency, and the index is
re-derived from the recordings anyway.

What is in it:

- the index (``recordings``, ``sessions``, ``session_joints``, ``repetitions``,
  ``calibrations``): derived from the recordings alone, rebuilt by
  ``jointflow clinic index``; one recording's rows are written in one
  transaction (``replace_recording``);
- the people (``users``, ``grants``, ``logins``): argon2 hashes, which
  subjects a clinician may see, and the open login sessions (only the SHA-256
  of a cookie's token is stored, so a copy of the file opens no session).
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import secrets
import sqlite3
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: where the database and the report cache live under the data directory
STATE_DIR = ".clinic"
DB_NAME = "index.sqlite"
#: a login lasts a working day, then the clinician logs in again
LOGIN_TTL_S = 12 * 3600

MIGRATIONS: Sequence[str] = (
    # 0 -> 1
    """
    CREATE TABLE recordings (
        path TEXT PRIMARY KEY,          -- relative to the data directory, '/' separated
        size INTEGER NOT NULL,
        mtime_ns INTEGER NOT NULL,
        analysis TEXT NOT NULL,         -- version of the analysis that indexed it
        indexed_ns INTEGER NOT NULL,    -- wall clock of the indexing (not derived data)
        error TEXT NOT NULL DEFAULT ''  -- why it could not be read; '' when indexed
    ) STRICT;
    CREATE TABLE sessions (
        key TEXT PRIMARY KEY,           -- stable: from (recording, site, subject)
        recording TEXT NOT NULL REFERENCES recordings(path) ON DELETE CASCADE,
        site TEXT NOT NULL,
        subject TEXT NOT NULL,
        place TEXT NOT NULL CHECK (place IN ('home', 'clinic')),
        t_start_ns INTEGER NOT NULL,
        t_end_ns INTEGER NOT NULL,
        exercise TEXT NOT NULL,         -- the session's task; '' when unknown
        loss_pct REAL,                  -- IMU samples lost, % of expected; NULL: no IMU data
        camera_coverage_pct REAL,       -- NULL: no camera
        summary TEXT NOT NULL           -- apps.report's summary, JSON
    ) STRICT;
    CREATE INDEX sessions_by_subject ON sessions(subject, t_start_ns);
    CREATE INDEX sessions_by_recording ON sessions(recording);
    CREATE TABLE session_joints (
        session TEXT NOT NULL REFERENCES sessions(key) ON DELETE CASCADE,
        joint TEXT NOT NULL,
        source TEXT NOT NULL,           -- the angle the repetitions were counted on
        repetitions INTEGER NOT NULL,
        calibrated_ns INTEGER,          -- the calibration it ran on (0: never; NULL: unknown)
        PRIMARY KEY (session, joint)
    ) STRICT;
    CREATE TABLE repetitions (
        session TEXT NOT NULL,
        joint TEXT NOT NULL,
        n INTEGER NOT NULL,             -- 1, 2, ... in time order
        min_deg REAL,                   -- the angle's range in the repetition
        max_deg REAL,
        rom_deg REAL,                   -- its range of motion (apps.report's excursion)
        PRIMARY KEY (session, joint, n),
        FOREIGN KEY (session, joint) REFERENCES session_joints(session, joint) ON DELETE CASCADE
    ) STRICT;
    CREATE TABLE calibrations (         -- every calibration a recording names
        recording TEXT NOT NULL REFERENCES recordings(path) ON DELETE CASCADE,
        subject TEXT NOT NULL,
        joint TEXT NOT NULL,
        calibrated_ns INTEGER NOT NULL, -- CalibState.last_calibrated_ns
        first_ns INTEGER NOT NULL,      -- t_ns of the first CalibState naming it
        site TEXT NOT NULL,             -- the site of that CalibState's key
        PRIMARY KEY (recording, subject, joint, calibrated_ns)
    ) STRICT;
    CREATE INDEX calibrations_by_time ON calibrations(subject, joint, calibrated_ns);
    CREATE TABLE users (
        id INTEGER PRIMARY KEY,
        name TEXT NOT NULL UNIQUE,
        password_hash TEXT NOT NULL,    -- argon2id, PHC string
        admin INTEGER NOT NULL DEFAULT 0,
        created_ns INTEGER NOT NULL
    ) STRICT;
    CREATE TABLE grants (
        user INTEGER NOT NULL REFERENCES users(id) ON DELETE CASCADE,
        subject TEXT NOT NULL,
        PRIMARY KEY (user, subject)
    ) STRICT;
    CREATE TABLE logins (
        token_sha256 TEXT PRIMARY KEY,
        user INTEGER NOT NULL REFERENCES users(id) ON DELETE CASCADE,
        csrf TEXT NOT NULL,
        created_ns INTEGER NOT NULL,
        expires_ns INTEGER NOT NULL
    ) STRICT;
    """,
)
SCHEMA_VERSION = len(MIGRATIONS)


class DatabaseError(RuntimeError):
    """The database cannot be used (newer than this program, not SQLite, ...)."""


def state_dir(data: str | Path, db: str | Path | None = None) -> Path:
    """The directory of the database and the report cache."""
    return Path(db).parent if db is not None else Path(data) / STATE_DIR


def db_path(data: str | Path, db: str | Path | None = None) -> Path:
    return Path(db) if db is not None else Path(data) / STATE_DIR / DB_NAME


def connect(path: str | Path) -> sqlite3.Connection:
    """Open (creating it if needed) and migrate the database at ``path``.

    Autocommit mode: every write goes through ``transaction``. The directory
    and the file are made readable by the owner only (password hashes)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    new = not p.exists()
    try:
        conn = sqlite3.connect(p, isolation_level=None, timeout=10.0, check_same_thread=False)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("PRAGMA busy_timeout = 10000")
        mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        conn.execute("PRAGMA synchronous = NORMAL")
    except sqlite3.DatabaseError as e:
        raise DatabaseError(f"{p}: not a usable SQLite database ({e})") from None
    if mode != "wal":
        raise DatabaseError(f"{p}: cannot use WAL mode (journal_mode is {mode})")
    if new:
        os.chmod(p, 0o600)
    migrate(conn, str(p))
    return conn


@contextlib.contextmanager
def transaction(conn: sqlite3.Connection) -> Iterator[sqlite3.Connection]:
    """``BEGIN IMMEDIATE`` … ``COMMIT``, rolled back on any exception."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        yield conn
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    conn.execute("COMMIT")


def migrate(conn: sqlite3.Connection, name: str = "database") -> int:
    """Apply the migrations the database lacks; returns its version."""
    latest = len(MIGRATIONS)
    while True:
        with transaction(conn):
            version = int(conn.execute("PRAGMA user_version").fetchone()[0])
            if version > latest:
                raise DatabaseError(
                    f"{name}: schema version {version} is newer than this program's "
                    f"({latest}); upgrade jointflow"
                )
            if version == latest:
                return version
            for statement in _statements(MIGRATIONS[version]):
                conn.execute(statement)
            conn.execute(f"PRAGMA user_version = {version + 1}")


def _statements(script: str) -> list[str]:
    """A migration's statements (sqlite3's ``executescript`` would commit first)."""
    out, buf = [], ""
    for line in script.splitlines(keepends=True):
        buf += line
        if sqlite3.complete_statement(buf):
            if buf.strip():
                out.append(buf.strip())
            buf = ""
    if buf.strip():
        raise ValueError(f"migration ends inside a statement: {buf.strip()[:60]!r}")
    return out


# -- the index -------------------------------------------------------------------------


@dataclass(frozen=True)
class JointRow:
    joint: str
    source: str
    #: per repetition: (min, max, range of motion), degrees (None: not finite)
    repetitions: list[tuple[float | None, float | None, float | None]]
    calibrated_ns: int | None


@dataclass(frozen=True)
class SessionRow:
    key: str
    site: str
    subject: str
    place: str
    t_start_ns: int
    t_end_ns: int
    exercise: str
    loss_pct: float | None
    camera_coverage_pct: float | None
    summary: str
    joints: list[JointRow]


@dataclass(frozen=True)
class CalibrationRow:
    subject: str
    joint: str
    calibrated_ns: int
    first_ns: int
    site: str


def replace_recording(
    conn: sqlite3.Connection,
    path: str,
    *,
    size: int,
    mtime_ns: int,
    analysis: str,
    sessions: Sequence[SessionRow] = (),
    calibrations: Sequence[CalibrationRow] = (),
    error: str = "",
) -> None:
    """Everything the index holds of one recording, in one transaction: a
    process killed half-way leaves the recording's old rows (or none), never
    half of the new ones, and the next scan indexes it again."""
    with transaction(conn):
        conn.execute("DELETE FROM recordings WHERE path = ?", (path,))  # cascades
        conn.execute(
            "INSERT INTO recordings (path, size, mtime_ns, analysis, indexed_ns, error) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            (path, size, mtime_ns, analysis, time.time_ns(), error),
        )
        for s in sessions:
            conn.execute(
                "INSERT INTO sessions (key, recording, site, subject, place, t_start_ns, "
                "t_end_ns, exercise, loss_pct, camera_coverage_pct, summary) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    s.key,
                    path,
                    s.site,
                    s.subject,
                    s.place,
                    s.t_start_ns,
                    s.t_end_ns,
                    s.exercise,
                    s.loss_pct,
                    s.camera_coverage_pct,
                    s.summary,
                ),
            )
            for j in s.joints:
                conn.execute(
                    "INSERT INTO session_joints (session, joint, source, repetitions, "
                    "calibrated_ns) VALUES (?, ?, ?, ?, ?)",
                    (s.key, j.joint, j.source, len(j.repetitions), j.calibrated_ns),
                )
                conn.executemany(
                    "INSERT INTO repetitions (session, joint, n, min_deg, max_deg, rom_deg) "
                    "VALUES (?, ?, ?, ?, ?, ?)",
                    [(s.key, j.joint, n, *rep) for n, rep in enumerate(j.repetitions, 1)],
                )
        conn.executemany(
            "INSERT INTO calibrations (recording, subject, joint, calibrated_ns, first_ns, site) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            [(path, c.subject, c.joint, c.calibrated_ns, c.first_ns, c.site) for c in calibrations],
        )


def forget_recording(conn: sqlite3.Connection, path: str) -> None:
    """A recording that is gone from the data directory leaves the index."""
    with transaction(conn):
        conn.execute("DELETE FROM recordings WHERE path = ?", (path,))


def indexed(conn: sqlite3.Connection) -> dict[str, tuple[int, int, str]]:
    """path -> (size, mtime_ns, analysis) of every recording in the index."""
    rows = conn.execute("SELECT path, size, mtime_ns, analysis FROM recordings")
    return {r["path"]: (r["size"], r["mtime_ns"], r["analysis"]) for r in rows}


def index_rows(conn: sqlite3.Connection) -> dict[str, list[tuple[Any, ...]]]:
    """Every derived row, in a fixed order, without the indexing's wall-clock
    time: what a rebuild must reproduce exactly."""
    queries = {
        "recordings": "SELECT path, size, mtime_ns, analysis, error FROM recordings ORDER BY path",
        "sessions": "SELECT * FROM sessions ORDER BY key",
        "session_joints": "SELECT * FROM session_joints ORDER BY session, joint",
        "repetitions": "SELECT * FROM repetitions ORDER BY session, joint, n",
        "calibrations": "SELECT * FROM calibrations ORDER BY recording, subject, joint, "
        "calibrated_ns",
    }
    return {t: [tuple(r) for r in conn.execute(q)] for t, q in queries.items()}


def check_consistent(conn: sqlite3.Connection) -> list[str]:
    """What is wrong with the file (empty: nothing): SQLite's own integrity
    check, the foreign keys, and that every session has its joints and every
    joint its repetitions."""
    problems = [r[0] for r in conn.execute("PRAGMA integrity_check") if r[0] != "ok"]
    problems += [f"foreign key: {tuple(r)}" for r in conn.execute("PRAGMA foreign_key_check")]
    for r in conn.execute(
        "SELECT key FROM sessions s WHERE NOT EXISTS "
        "(SELECT 1 FROM session_joints j WHERE j.session = s.key)"
    ):
        problems.append(f"session {r[0]} has no joints")
    for r in conn.execute(
        "SELECT j.session, j.joint, j.repetitions, COUNT(r.n) FROM session_joints j "
        "LEFT JOIN repetitions r ON r.session = j.session AND r.joint = j.joint "
        "GROUP BY j.session, j.joint HAVING COUNT(r.n) != j.repetitions"
    ):
        problems.append(f"session {r[0]} joint {r[1]}: {r[3]} of {r[2]} repetitions")
    return problems


# -- people ----------------------------------------------------------------------------


@dataclass(frozen=True)
class User:
    id: int
    name: str
    admin: bool


@dataclass(frozen=True)
class Login:
    """An open login session, as a request sees it."""

    user: User
    csrf: str
    subjects: frozenset[str]  # what a clinician may see (an admin sees all)

    def may_see(self, subject: str) -> bool:
        return self.user.admin or subject in self.subjects


def add_user(conn: sqlite3.Connection, name: str, password_hash: str, *, admin: bool) -> int:
    with transaction(conn):
        if conn.execute("SELECT 1 FROM users WHERE name = ?", (name,)).fetchone():
            raise ValueError(f"user {name!r} exists")
        cur = conn.execute(
            "INSERT INTO users (name, password_hash, admin, created_ns) VALUES (?, ?, ?, ?)",
            (name, password_hash, int(admin), time.time_ns()),
        )
        return int(cur.lastrowid or 0)


def user_hash(conn: sqlite3.Connection, name: str) -> tuple[User, str] | None:
    r = conn.execute(
        "SELECT id, name, admin, password_hash FROM users WHERE name = ?", (name,)
    ).fetchone()
    if r is None:
        return None
    return User(r["id"], r["name"], bool(r["admin"])), r["password_hash"]


def set_hash(conn: sqlite3.Connection, user_id: int, password_hash: str) -> None:
    with transaction(conn):
        conn.execute("UPDATE users SET password_hash = ? WHERE id = ?", (password_hash, user_id))


def grant(conn: sqlite3.Connection, name: str, subject: str, *, allow: bool = True) -> bool:
    """Give (or take back) ``name``'s access to ``subject``; False if nothing changed."""
    with transaction(conn):
        r = conn.execute("SELECT id FROM users WHERE name = ?", (name,)).fetchone()
        if r is None:
            raise ValueError(f"no user {name!r} (add it first: jointflow clinic user add)")
        if allow:
            cur = conn.execute(
                "INSERT OR IGNORE INTO grants (user, subject) VALUES (?, ?)", (r[0], subject)
            )
        else:
            cur = conn.execute("DELETE FROM grants WHERE user = ? AND subject = ?", (r[0], subject))
        return cur.rowcount > 0


def _sha256(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def open_login(conn: sqlite3.Connection, user_id: int, *, ttl_s: float = LOGIN_TTL_S) -> str:
    """A new login session; returns the cookie's token (only its hash is kept)."""
    token = secrets.token_urlsafe(32)
    now = time.time_ns()
    with transaction(conn):
        conn.execute("DELETE FROM logins WHERE expires_ns <= ?", (now,))
        conn.execute(
            "INSERT INTO logins (token_sha256, user, csrf, created_ns, expires_ns) "
            "VALUES (?, ?, ?, ?, ?)",
            (_sha256(token), user_id, secrets.token_urlsafe(32), now, now + int(ttl_s * 1e9)),
        )
    return token


def find_login(conn: sqlite3.Connection, token: str) -> Login | None:
    r = conn.execute(
        "SELECT u.id, u.name, u.admin, l.csrf FROM logins l JOIN users u ON u.id = l.user "
        "WHERE l.token_sha256 = ? AND l.expires_ns > ?",
        (_sha256(token), time.time_ns()),
    ).fetchone()
    if r is None:
        return None
    subjects = frozenset(
        g[0] for g in conn.execute("SELECT subject FROM grants WHERE user = ?", (r["id"],))
    )
    return Login(User(r["id"], r["name"], bool(r["admin"])), r["csrf"], subjects)


def close_login(conn: sqlite3.Connection, token: str) -> None:
    with transaction(conn):
        conn.execute("DELETE FROM logins WHERE token_sha256 = ?", (_sha256(token),))


# -- reading the index for the pages -----------------------------------------------------


def subjects(conn: sqlite3.Connection, login: Login) -> list[dict[str, Any]]:
    """The subjects ``login`` may see: those with sessions, and those granted
    before their first session arrived."""
    rows = conn.execute(
        "SELECT subject, COUNT(*) AS sessions, MAX(t_start_ns) AS last_ns, "
        "GROUP_CONCAT(DISTINCT site) AS sites FROM sessions GROUP BY subject"
    )
    out = {
        r["subject"]: {
            "subject": r["subject"],
            "sessions": r["sessions"],
            "last_ns": r["last_ns"],
            "sites": sorted(r["sites"].split(",")),
        }
        for r in rows
        if login.may_see(r["subject"])
    }
    for subject in login.subjects - set(out):
        out[subject] = {"subject": subject, "sessions": 0, "last_ns": None, "sites": []}
    return [out[s] for s in sorted(out)]


def sessions(
    conn: sqlite3.Connection, *, subject: str | None = None, key: str | None = None
) -> list[dict[str, Any]]:
    """Sessions of ``subject`` (oldest first), or the one session ``key``,
    each with its joints, repetitions, and where each joint's calibration was
    made (``calibrated_site``, None when no recording in the index says)."""
    if key is not None:
        rows = conn.execute("SELECT * FROM sessions WHERE key = ?", (key,)).fetchall()
    else:
        rows = conn.execute(
            "SELECT * FROM sessions WHERE subject = ? ORDER BY t_start_ns, key", (subject,)
        ).fetchall()
    out = []
    for r in rows:
        joints: dict[str, dict[str, Any]] = {}
        for j in conn.execute(
            "SELECT joint, source, repetitions, calibrated_ns FROM session_joints "
            "WHERE session = ? ORDER BY joint",
            (r["key"],),
        ):
            where = None
            if j["calibrated_ns"]:
                found = conn.execute(
                    "SELECT site FROM calibrations WHERE subject = ? AND joint = ? AND "
                    "calibrated_ns = ? ORDER BY first_ns, site LIMIT 1",
                    (r["subject"], j["joint"], j["calibrated_ns"]),
                ).fetchone()
                where = found[0] if found else None
            reps = conn.execute(
                "SELECT min_deg, max_deg, rom_deg FROM repetitions WHERE session = ? AND "
                "joint = ? ORDER BY n",
                (r["key"], j["joint"]),
            ).fetchall()
            joints[j["joint"]] = {
                "repetitions": j["repetitions"],
                "rom_deg": [[x[0], x[1]] for x in reps],
                "excursion_deg": [x[2] for x in reps],
                "source": j["source"],
                "calibrated_ns": j["calibrated_ns"],
                "calibrated_site": where,
            }
        out.append(
            {
                "key": r["key"],
                "recording": r["recording"],
                "site": r["site"],
                "subject": r["subject"],
                "place": r["place"],
                "t_start_ns": r["t_start_ns"],
                "t_end_ns": r["t_end_ns"],
                "exercise": r["exercise"],
                "loss_pct": r["loss_pct"],
                "camera_coverage_pct": r["camera_coverage_pct"],
                "joints": joints,
            }
        )
    return out
