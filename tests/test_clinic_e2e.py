"""Issue 20's end to end: a home session reaches the clinic through the
deployment's own path and a clinician follows it in a real browser.

The shipped deploy/clinic.toml, installed as tests/support/zenoh_deploy.py installs
it (certificates by deploy/certs/make-certs.sh, 127.0.0.1 endpoints, the
simulator's ptys), with one change: the home hub's own recording goes to its
own directory (on the real machines it is another disk). Processes, each
``jointflow up clinic.toml --machine NAME``: the router (TLS, access
control), subject s-0412's home hub (three ``jointflow sim imu`` squats on
ptys, drivers, estimation, local recorder, forwarder) and the clinic server
(recorder of ``jf/**``, catch-up); and ``jointflow clinic serve`` on the
clinic's recordings, a client of the router with the clinic server's zenoh
file (the live page). The home hub starts from a calibration made at the
clinic 21 days ago (its calibration store, as a previous visit leaves it);
the clinic's archive holds that visit and two home sessions since.

Proven, in headless Chromium (Debian's ``chromium``, driven by Playwright):
a clinician sees the subject streaming on the live page with its angles
changing; the home session stops and the clinic's recording closes; the
session is in the index within 5 s of the close; the clinician opens the
subject, sees the trend with the new session in it (flagged: its calibration
is 21 days old) and opens its report; a second clinician without access gets
neither the page nor the API data; without a login the page redirects to the
login. Rebuilding the index from the recordings gives the live rows.

``JF_CLINIC_SCREENSHOT=PATH`` keeps the subject page's screenshot there.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from argon2 import PasswordHasher

from apps.clinic import db
from apps.clinic.indexer import Indexer
from pipeline import keys
from pipeline.messages import encode
from tests.support import free_port, wait_until
from tests.support.sim import DAY_NS, write_session
from tests.support.zenoh_deploy import (
    SQUAT_UNITS,
    Proc,
    install_clinic,
    jointflow,
    make_certs,
    sim_imus,
)

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
PASSWORD = "correct horse battery"
SITE, SUBJECT = "home-0412", "s-0412"
#: the browser resolves no name but 127.0.0.1 (Playwright already turns
#: Chromium's background networking off)
NO_NETWORK = ["--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1", "--no-sandbox"]


def wait(pred: Callable[[], object], timeout: float, what: str, *, procs: list[Proc]) -> float:
    """``wait_until``, failing at once if one of ``procs`` died meanwhile."""

    def done() -> bool:
        if pred():
            return True
        for p in procs:
            assert p.alive(), f"{p.log.name} died: {p.tail()}"
        return False

    return wait_until(done, timeout, what, period=0.05)


def _session_of(path: Path, recording: str) -> tuple[str, int] | None:
    """(session key, indexed_ns) of the home subject's session in ``recording``."""
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5) as c:
            r = c.execute(
                "SELECT s.key, r.indexed_ns FROM sessions s JOIN recordings r "
                "ON r.path = s.recording WHERE s.recording = ? AND s.site = ? AND s.subject = ?",
                (recording, SITE, SUBJECT),
            ).fetchone()
    except sqlite3.OperationalError:
        return None
    return None if r is None else (r[0], r[1])


def test_a_home_session_reaches_the_clinician_in_a_browser(tmp_path: Path) -> None:
    if not CHROMIUM.is_file():
        pytest.skip(f"no {CHROMIUM} (Debian: apt-get install chromium)")
    from playwright.sync_api import Page, expect, sync_playwright

    t_start = time.monotonic()
    port, web = free_port(), free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    certs = make_certs(tmp_path / "certs")
    etc = tmp_path / "etc"
    flow = install_clinic(
        etc,
        certs,
        router_listen=[endpoint],
        connect=dict.fromkeys(["clinic-server", "wearable-hub", "kinect-pc", "home-hub"], endpoint),
        sim_dir=tmp_path / "sim",
    )
    text = flow.read_text()
    assert text.count('"recordings/home.mcap"') == 2  # the hub's recorder and forwarder
    flow.write_text(text.replace('"recordings/home.mcap"', '"hub-disk/home.mcap"'))
    recordings = etc / "recordings"
    logs = tmp_path / "logs"
    logs.mkdir()
    procs: list[Proc] = []
    up: dict[str, Proc] = {}

    # the clinic's archive: a visit 21 days ago calibrates s-0412's sensors, a
    # home session since ran on that calibration; the hub's store holds it
    now = time.time_ns()
    archive = recordings / "archive"
    archive.mkdir(parents=True)
    cal = write_session(
        archive / "visit.mcap",
        start_ns=now - 21 * DAY_NS,
        site="clinic-a",
        subject=SUBJECT,
        camera=True,
        duration_s=10.0,
    )
    store = etc / "state" / "home-hub" / "calib" / SUBJECT
    store.mkdir(parents=True)
    for key, c in cal:
        (store / f"{keys.parse(key).rest[0]}.json").write_bytes(encode(c))

    try:
        procs += sim_imus(tmp_path / "sim" / "home", SQUAT_UNITS, logs, seed=1)
        for machine in ("clinic-router", "clinic-server", "home-hub"):
            up[machine] = Proc(
                jointflow("up", str(flow), "--machine", machine), logs / f"{machine}.log"
            )
            procs.append(up[machine])
        up["serve"] = serve = Proc(
            jointflow(
                "-v",
                "clinic",
                "serve",
                "--data",
                str(recordings),
                "--listen",
                f"127.0.0.1:{web}",
                "--zenoh-config",
                str(etc / "zenoh" / "clinic-server.json5"),
            ),
            logs / "serve.log",
        )
        procs.append(serve)
        write_session(
            archive / "home-10.mcap",
            start_ns=now - 10 * DAY_NS,
            site=SITE,
            subject=SUBJECT,
            seed=2,
            calibration=cal,
            duration_s=10.0,
        )
        database = db.db_path(recordings)
        wait(database.exists, 30, "the clinic's database", procs=procs)
        conn = db.connect(database)
        hasher = PasswordHasher()
        for name in ("ana", "bob"):
            db.add_user(conn, name, hasher.hash(PASSWORD), admin=False)
        db.grant(conn, "ana", SUBJECT)
        print(f"set up in {time.monotonic() - t_start:.1f} s")

        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=NO_NETWORK)
            base = f"http://127.0.0.1:{web}"

            def log_in(name: str, path: str) -> Page:
                page = browser.new_context(viewport={"width": 1200, "height": 900}).new_page()
                page.goto(base + path)
                page.fill("input[name=username]", name)
                page.fill("input[name=password]", PASSWORD)
                page.click("button[type=submit]")
                page.wait_for_url(base + path)
                return page

            wait(lambda: _up(base), 60, "the web server", procs=procs)
            ana = log_in("ana", "/live")
            print(f"browser up, logged in at {_t(t_start)}")
            # the home subject is streaming, its angles change in the page
            knee = ana.locator(f'tr[data-subject="{SUBJECT}"] .angle[data-joint="knee_right"] b')
            t_live = wait(lambda: knee.count() == 1, 60, "the subject live", procs=procs)
            t_seen = time.monotonic()
            first = knee.inner_text()
            wait(
                lambda: knee.count() == 1 and knee.inner_text() != first,
                10,
                "angles moving",
                procs=procs,
            )
            print(
                f"live in the browser after {t_live:.1f} s: knee {first}° then {knee.inner_text()}°"
            )
            # the archive is in the index (a server with no backlog: what is
            # measured below is a new recording's way in, not the queue before it)
            wait(lambda: _count(database) == 2, 90, "the archive indexed", procs=procs)
            # on purpose: a session of at least 10 s, a squat or two more
            time.sleep(max(0.0, 10.0 - (time.monotonic() - t_seen)))

            # the session ends at home, then the clinic's recorder closes its file
            print(f"stopping the home hub at {_t(t_start)}")
            assert up["home-hub"].stop() == 0, up["home-hub"].tail()
            print(f"stopping the clinic server at {_t(t_start)}")
            assert up["clinic-server"].stop() == 0, up["clinic-server"].tail()
            (closed,) = list(recordings.glob("clinic*.mcap"))
            closed_ns = closed.stat().st_mtime_ns
            wait(
                lambda: _session_of(database, closed.name), 30, "the session indexed", procs=[serve]
            )
            found = _session_of(database, closed.name)
            assert found is not None
            key, indexed_ns = found
            took = (indexed_ns - closed_ns) / 1e9
            print(f"in the index {took:.2f} s after the recording closed (at {_t(t_start)})")
            assert took < 5.0

            # the subject's page: the trend holds the new session, flagged stale
            ana.goto(f"{base}/subjects/{SUBJECT}")
            knee_plot = ana.locator('figure.trend[data-joint="knee_right"]')
            expect(knee_plot.locator("a.point")).to_have_count(3)
            new_point = knee_plot.locator(f'a.point[data-session="{key}"]')
            expect(new_point).to_have_attribute("data-place", "home")
            expect(new_point).to_have_attribute("data-stale", "true")  # 21 days old
            row = ana.locator(f'tr[data-session="{key}"]')
            expect(row).to_contain_text("21 days before, at clinic-a")
            shot = Path(os.environ.get("JF_CLINIC_SCREENSHOT", tmp_path / "subject.png"))
            ana.screenshot(path=str(shot), full_page=True)
            print(f"screenshot: {shot}")
            # ... and opens its report
            new_point.click()
            ana.wait_for_url(f"{base}/sessions/{key}")
            report = ana.frame_locator("iframe.report")
            # apps.report's page (its words are its own): the subject, and its figures
            expect(report.locator("body")).to_contain_text(SUBJECT, timeout=60_000)
            expect(report.locator("img").first).to_be_visible()

            # a clinician without access: neither the page nor the data
            bob = log_in("bob", "/")
            for path in (f"/subjects/{SUBJECT}", f"/sessions/{key}"):
                r = bob.goto(base + path)
                assert (
                    r is not None
                    and r.status == 404
                    and SUBJECT not in bob.locator("main").inner_text()
                )
            assert bob.request.get(f"{base}/api/subjects").json() == []
            assert bob.request.get(f"{base}/api/subjects/{SUBJECT}/sessions").status == 404
            assert SUBJECT in ana.request.get(f"{base}/api/subjects").text()
            # no login: to the login page
            anon = browser.new_context().new_page()
            anon.goto(f"{base}/subjects/{SUBJECT}")
            assert anon.url == f"{base}/login?next=/subjects/{SUBJECT}"
            expect(anon.locator("input[name=password]")).to_be_visible()
            browser.close()
        print(f"browser done at {_t(t_start)}")

        # the index from the recordings alone is the live one
        rebuilt = db.connect(tmp_path / "rebuilt.sqlite")
        assert Indexer(recordings, rebuilt).update(force=True) == 3
        assert db.index_rows(rebuilt) == db.index_rows(conn)
        print(f"end to end in {time.monotonic() - t_start:.1f} s")
    finally:
        for p in reversed(procs):
            p.stop()
    assert "Traceback" not in up["serve"].log.read_text(), up["serve"].tail()
    shutil.rmtree(tmp_path / "sim", ignore_errors=True)


def _count(path: Path) -> int:
    with sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5) as c:
        return int(c.execute("SELECT COUNT(*) FROM sessions").fetchone()[0])


def _t(t0: float) -> str:
    return f"{time.monotonic() - t0:.1f} s"


def _up(base: str) -> bool:
    import urllib.request

    try:
        with urllib.request.urlopen(base + "/login", timeout=2) as r:
            return bool(r.status == 200)
    except OSError:
        return False
