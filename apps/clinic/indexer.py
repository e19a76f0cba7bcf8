"""The index of every session: the recordings under the data directory, read
into the clinic's database (apps/clinic/db.py).

A **session** is what one recording holds of one subject at one site with
joint angles: a clinic recorder of ``jf/**`` writes every subject it hears
into the same file, so a file gives one session per ``(site, subject)``.
Its figures are apps/report.py's (``session_from_messages``, ``analyse``,
``Analysis.summary``): repetitions and the ROM (min, max) of each, per joint;
data quality is the IMU samples lost (% of those expected, from ``seq``) and
the camera's coverage. Its **exercise** is the ``task`` of its SESSION.toml,
found in the recording's ``jointflow.session`` record or, in a clinic file
holding several subjects, through its ``jointflow.dataflow`` record (the
estimation operator of that site and subject, and the session file it names).
Its **place** is ``home`` for a site named ``home-…``, else ``clinic``.

**The calibration it ran on**: per joint, the newest ``last_calibrated_ns``
of the CalibStates on the session's own ``calib/{joint}`` key (0: the
sensors were never calibrated). *Where* it was made is the site of the first
CalibState (anywhere in the index, so a home session finds the clinic visit
that calibrated it) naming that time: the ``calibrations`` table keeps, per
recording, every calibration time its CalibStates name and the site of the
key that named it first. A camera calibrating during the session names the
session's own time and site.

Only whole files are indexed (an MCAP footer and the closing magic): a file
being written, or cut short by a kill (``jointflow recover`` makes it
whole), waits. A recording's rows are written in one transaction
(``db.replace_recording``), and the scan compares each file's size, mtime and
the analysis version with the index, so a process killed while indexing
leaves a consistent index that the next scan completes. ``ANALYSIS`` is a
hash of the code that derives the rows (this file and apps/report.py): when
it changes, every recording is indexed again.
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import sqlite3
import threading
import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from apps.clinic import db
from pipeline import keys
from pipeline.dataflow import Dataflow
from pipeline.mcap_io import MAGIC, iter_messages, read_info
from pipeline.messages import CalibState, decoder

log = logging.getLogger(__name__)

#: the version of the derived rows: the code that computes them (apps.report
#: itself is imported when the first recording is read: scipy and matplotlib
#: take seconds, which the web server need not wait for)
_REPORT = importlib.util.find_spec("apps.report")
assert _REPORT is not None and _REPORT.origin is not None
ANALYSIS = hashlib.sha256(
    Path(_REPORT.origin).read_bytes() + Path(__file__).read_bytes()
).hexdigest()[:16]
#: footer record (opcode 0x02, length 20, three fields) followed by the magic
_FOOTER_TAIL = 1 + 8 + 20 + len(MAGIC)


def session_key(recording: str, site: str, subject: str) -> str:
    """A session's id in URLs: the same after every rebuild."""
    return hashlib.sha256(f"{recording}\0{site}\0{subject}".encode()).hexdigest()[:16]


def place_of(site: str) -> str:
    return "home" if site.startswith("home") else "clinic"


def is_complete(path: Path) -> bool:
    """The file ends with an MCAP footer and the magic (a recorder closed it)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < len(MAGIC) * 2 + _FOOTER_TAIL:
                return False
            f.seek(-_FOOTER_TAIL, os.SEEK_END)
            tail = f.read(_FOOTER_TAIL)
    except OSError:
        return False
    return tail[0] == 0x02 and int.from_bytes(tail[1:9], "little") == 20 and tail[-8:] == MAGIC


def scan(root: Path) -> dict[str, os.stat_result]:
    """Every ``*.mcap`` under ``root`` (hidden directories, such as the
    database's, left out), by path relative to ``root``. Plain strings and
    ``os.scandir``: 2000 files in 18 ms (2 cores at load 6), where ``pathlib``
    took 130."""
    found: dict[str, os.stat_result] = {}
    todo = [("", str(root))]
    while todo:
        rel, directory = todo.pop()
        try:
            entries = list(os.scandir(directory))
        except OSError:
            continue  # gone, or not ours to read
        for e in entries:
            if e.name.startswith("."):
                continue
            try:
                if e.is_dir(follow_symlinks=False):
                    todo.append((f"{rel}{e.name}/", e.path))
                elif e.name.endswith(".mcap"):
                    found[rel + e.name] = e.stat()
            except OSError:
                continue  # gone between the listing and the stat
    return found


# -- one recording ----------------------------------------------------------------------


def _task_of(text: str) -> str:
    try:
        task = tomllib.loads(text).get("task", "")
    except tomllib.TOMLDecodeError:
        return ""
    return task if isinstance(task, str) else ""


def exercise_of(meta: dict[str, dict[str, str]], site: str, subject: str, *, alone: bool) -> str:
    """The ``task`` of the session that estimated ``site/subject`` (see the
    module docstring); ``alone``: the recording holds no other subject."""
    session = meta.get("jointflow.session", {}).get("text")
    if session is not None:
        try:
            raw = tomllib.loads(session)
        except tomllib.TOMLDecodeError:
            raw = {}
        if alone or (raw.get("site"), raw.get("subject")) == (site, subject):
            task = _task_of(session)
            if task:
                return task
    flow = meta.get("jointflow.dataflow", {})
    if "text" not in flow:
        return ""
    try:
        df = msgspec.convert(tomllib.loads(flow["text"]), Dataflow)
    except (tomllib.TOMLDecodeError, msgspec.ValidationError):
        return ""
    base = Path(flow.get("path", ".")).parent
    candidates = []
    for machine in df.machines.values():
        m_site, m_subject = machine.site or df.site, machine.subject or df.subject
        for op in machine.operators:
            if op.kind != "estimation":
                continue
            if (op.site or m_site, op.subject or m_subject) == (site, subject):
                candidates.append(op.params.get("session") or df.session)
    if (df.site, df.subject) == (site, subject):
        candidates.append(df.session)
    for name in candidates:
        if not isinstance(name, str):
            continue
        path = Path(name) if Path(name).is_absolute() else base / name
        try:
            task = _task_of(path.read_text())
        except OSError:
            continue
        if task:
            return task
    return ""


@dataclass
class _Calibs:
    """What one subject's CalibStates say (any site's ``calib/`` keys)."""

    own: dict[str, int] = field(default_factory=dict)  # joint -> newest last_calibrated_ns
    first: dict[tuple[str, int], tuple[int, str]] = field(default_factory=dict)
    bad: int = 0

    def add(self, site: str, own_site: str, joint: str, c: CalibState) -> None:
        if site == own_site:
            self.own[joint] = max(self.own.get(joint, 0), c.last_calibrated_ns)
        if c.last_calibrated_ns > 0:
            k = (joint, c.last_calibrated_ns)
            seen = self.first.get(k)
            if seen is None or (c.t_ns, site) < seen:
                self.first[k] = (c.t_ns, site)


def _messages(
    path: Path, site: str, subject: str, calibs: _Calibs
) -> Iterator[tuple[int, str, bytes]]:
    """The subject's messages (every site's ``calib/`` keys of the subject too),
    the CalibStates noted on the way."""
    own = f"{keys.ROOT}/{site}/{subject}/"
    calib_decoder = decoder(CalibState)

    def wanted(topic: str) -> bool:
        parts = topic.split("/")
        return topic.startswith(own) or (
            len(parts) == 5 and parts[2] == subject and parts[3] == "calib"
        )

    for m in iter_messages(path, topics=wanted):
        parts = m.topic.split("/")
        if len(parts) == 5 and parts[3] == "calib":
            try:
                calibs.add(parts[1], site, parts[4], calib_decoder.decode(m.data))
            except msgspec.DecodeError:
                calibs.bad += 1
        yield m.log_ns, m.topic, m.data


def _loss_pct(quality: dict[str, Any]) -> float | None:
    lost = expected = 0.0
    for unit in quality.get("imu", {}).values():
        received, dup, n_lost = (unit.get(k) or 0.0 for k in ("received", "duplicates", "lost"))
        lost += n_lost
        expected += received - dup + n_lost
    return round(100.0 * lost / expected, 3) if expected else None


def _coverage_pct(quality: dict[str, Any]) -> float | None:
    cov = [c.get("coverage_pct") for c in quality.get("cameras", {}).values()]
    values = [float(c) for c in cov if c is not None]
    return max(values) if values else None


def read_recording(
    root: Path, rel: str
) -> tuple[list[db.SessionRow], list[db.CalibrationRow], str]:
    """The sessions and calibrations of one whole recording, and why it gave
    none ('' when it did). ``ValueError`` when it is not a readable recording."""
    from apps import report

    path = root / rel
    info = read_info(path)
    who = sorted(
        {
            (p[1], p[2])
            for c in info.channels.values()
            if len(p := c.topic.split("/")) >= 6 and p[0] == keys.ROOT and p[3] == "angle"
        }
    )
    if not who:
        return [], [], "no joint angles (a raw recording: run jointflow process first)"
    sessions: list[db.SessionRow] = []
    calibrations: dict[tuple[str, str, int], db.CalibrationRow] = {}
    for site, subject in who:
        calibs = _Calibs()
        s = report.session_from_messages(
            _messages(path, site, subject, calibs), name=str(path), subject=f"{site}/{subject}"
        )
        summary = report.analyse(s).summary()
        quality = summary.get("quality", {})
        joints = []
        for joint, entry in sorted(summary["joints"].items()):
            reps = [
                (lo, hi, rom)
                for (lo, hi), rom in zip(entry["rom_deg"], entry["excursion_deg"], strict=True)
            ]
            joints.append(
                db.JointRow(joint, str(entry.get("source", "")), reps, calibs.own.get(joint))
            )
        if not joints:
            continue
        t0, t1 = s.span_ns
        sessions.append(
            db.SessionRow(
                key=session_key(rel, site, subject),
                site=site,
                subject=subject,
                place=place_of(site),
                t_start_ns=t0,
                t_end_ns=t1,
                exercise=exercise_of(info.metadata, site, subject, alone=len(who) == 1),
                loss_pct=_loss_pct(quality),
                camera_coverage_pct=_coverage_pct(quality),
                summary=msgspec.json.encode(summary).decode(),
                joints=joints,
            )
        )
        for (joint, t_cal), (first_ns, at) in calibs.first.items():
            calibrations[(subject, joint, t_cal)] = db.CalibrationRow(
                subject, joint, t_cal, first_ns, at
            )
    why = "" if sessions else "no joint with repetitions to count"
    return sessions, sorted(calibrations.values(), key=lambda c: (c.joint, c.calibrated_ns)), why


def index_recording(
    conn: sqlite3.Connection, root: Path, rel: str, st: os.stat_result
) -> list[db.SessionRow]:
    """Read one recording and replace its rows in the index (one transaction)."""
    try:
        sessions, calibrations, why = read_recording(root, rel)
    except (ValueError, OSError, msgspec.DecodeError) as e:
        sessions, calibrations, why = [], [], " ".join(str(e).split())
    except Exception as e:  # a bug must not stop the index: say so, go on
        log.exception("indexing %s", rel)
        sessions, calibrations, why = [], [], f"{type(e).__name__}: {e}"
    db.replace_recording(
        conn,
        rel,
        size=st.st_size,
        mtime_ns=st.st_mtime_ns,
        analysis=ANALYSIS,
        sessions=sessions,
        calibrations=calibrations,
        error=why,
    )
    return sessions


# -- the whole directory -------------------------------------------------------------------


@dataclass
class Status:
    indexed: int = 0  # recordings in the index
    waiting: int = 0  # files not whole yet (being written, or cut short)
    last_scan_s: float = 0.0  # how long the last scan took


class Indexer:
    """Brings the index up to date with the recordings under ``root``."""

    def __init__(self, root: str | Path, conn: sqlite3.Connection) -> None:
        self.root = Path(root)
        self.conn = conn
        self.status = Status()

    def pending(self, *, force: bool = False) -> tuple[list[tuple[str, os.stat_result]], set[str]]:
        """(whole files to (re)index, newest first; paths gone from the directory)."""
        t0 = time.monotonic()
        on_disk = scan(self.root)
        known = db.indexed(self.conn)
        todo, waiting = [], 0
        for rel, st in on_disk.items():
            if not force and known.get(rel) == (st.st_size, st.st_mtime_ns, ANALYSIS):
                continue
            if is_complete(self.root / rel):
                todo.append((rel, st))
            else:
                waiting += 1
        todo.sort(key=lambda item: (-item[1].st_mtime_ns, item[0]))
        self.status.waiting = waiting
        self.status.last_scan_s = time.monotonic() - t0
        return todo, set(known) - set(on_disk)

    def update(self, *, force: bool = False, stop: threading.Event | None = None) -> int:
        """Index what changed (everything with ``force``); returns how many."""
        todo, gone = self.pending(force=force)
        for rel in sorted(gone):
            db.forget_recording(self.conn, rel)
            log.info("index: %s is gone", rel)
        n = 0
        for rel, st in todo:
            if stop is not None and stop.is_set():
                break
            t0 = time.monotonic()
            sessions = index_recording(self.conn, self.root, rel, st)
            n += 1
            log.info(
                "index: %s: %d session(s) in %.2f s", rel, len(sessions), time.monotonic() - t0
            )
        self.status.indexed = len(db.indexed(self.conn))
        return n

    def run(self, stop: threading.Event, *, period_s: float = 0.5) -> None:
        """Keep the index up to date until ``stop``: a scan every ``period_s``."""
        while not stop.is_set():
            try:
                self.update(stop=stop)
            except (sqlite3.Error, OSError) as e:
                log.error("index: %s (trying again)", e)
            stop.wait(period_s)
