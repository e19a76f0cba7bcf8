"""The clinic's web application as a real server (``jointflow clinic serve``, a
subprocess on 127.0.0.1) over HTTP: access without and with a login, the
cookie's flags, CSRF and origin checks, per-subject access, the report, the
live stream of angles from the bus (a zenoh router on 127.0.0.1 in this
process), and the command line's refusals."""

from __future__ import annotations

import http.client
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

import pytest
import zenoh
from argon2 import PasswordHasher

from apps.clinic import db
from apps.clinic.cli import parse_listen
from pipeline import keys
from pipeline.bus import BusOptions, build_config
from pipeline.cli import UserError
from pipeline.messages import JointAngle, encode
from tests.support import wait_until
from tests.support.sim import DAY_NS, write_session
from tests.support.zenoh_deploy import REPO, drop, free_port

PASSWORD = "correct horse battery"


def jointflow(*args: str, stdin: str = "", timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "pipeline.cli", *args],
        input=stdin,
        cwd=REPO,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@dataclass
class Reply:
    status: int
    headers: http.client.HTTPMessage
    body: bytes

    def json(self) -> Any:
        return json.loads(self.body)

    def cookie(self) -> str | None:
        """The ``jf_clinic`` value this reply sets."""
        for value in self.headers.get_all("set-cookie") or []:
            name, _, rest = value.partition("=")
            if name == "jf_clinic":
                return rest.split(";", 1)[0]
        return None


class Client:
    def __init__(self, port: int) -> None:
        self.port = port
        self.cookie: str | None = None

    def request(
        self,
        method: str,
        path: str,
        form: dict[str, str] | None = None,
        headers: dict[str, str] | None = None,
    ) -> Reply:
        conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=120)
        h = dict(headers or {})
        body = None
        if form is not None:
            body = urlencode(form)
            h["Content-Type"] = "application/x-www-form-urlencoded"
        if self.cookie:
            h["Cookie"] = f"jf_clinic={self.cookie}"
        conn.request(method, path, body=body, headers=h)
        r = conn.getresponse()
        reply = Reply(r.status, r.headers, r.read())
        conn.close()
        return reply

    def get(self, path: str, **kw: dict[str, str]) -> Reply:
        return self.request("GET", path, **kw)

    def login(self, name: str, password: str = PASSWORD) -> Reply:
        r = self.request("POST", "/login", {"username": name, "password": password})
        self.cookie = r.cookie() or self.cookie
        return r


@dataclass
class Server:
    port: int
    data: Path
    router: zenoh.Session
    keys: dict[str, str]  # recording name -> session key

    def client(self, name: str | None = None) -> Client:
        c = Client(self.port)
        if name is not None:
            assert c.login(name).status == 303
        return c


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    base = tmp_path_factory.mktemp("web")
    data = base / "recordings"
    data.mkdir()
    t_now = time.time_ns()
    cal = write_session(
        data / "visit.mcap",
        start_ns=t_now - 10 * DAY_NS,
        site="clinic-a",
        subject="s-0412",
        camera=True,
        duration_s=15.0,
    )
    write_session(
        data / "home.mcap",
        start_ns=t_now - 1 * DAY_NS,
        site="home-0412",
        subject="s-0412",
        seed=1,
        duration_s=15.0,
        calibration=cal,
    )
    write_session(
        data / "other.mcap",
        start_ns=t_now - 2 * DAY_NS,
        site="clinic-a",
        subject="s-0977",
        seed=2,
        duration_s=12.0,
        camera=True,
    )
    done = jointflow(
        "clinic",
        "user",
        "add",
        "ana",
        "--password-stdin",
        "--data",
        str(data),
        stdin=PASSWORD + "\n",
    )
    assert done.returncode == 0, done.stderr
    conn = db.connect(db.db_path(data))  # the others without a process each
    for name, admin in (("bob", False), ("root", True)):
        db.add_user(conn, name, PasswordHasher().hash(PASSWORD), admin=admin)
    conn.close()
    assert jointflow("clinic", "grant", "ana", "s-0412", "--data", str(data)).returncode == 0
    bus = free_port()
    router = zenoh.open(build_config(BusOptions(mode="router", listen=(f"tcp/127.0.0.1:{bus}",))))
    port = free_port()
    log = base / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pipeline.cli",
                "clinic",
                "serve",
                "--data",
                str(data),
                "--listen",
                f"127.0.0.1:{port}",
                "--connect",
                f"tcp/127.0.0.1:{bus}",
            ],
            cwd=REPO,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        root = Client(port)
        found: dict[str, str] = {}

        def indexed() -> bool:
            assert proc.poll() is None, log.read_text()[-3000:]
            try:
                if root.cookie is None:
                    root.login("root")
                for subject in ("s-0412", "s-0977"):
                    r = root.get(f"/api/subjects/{subject}/sessions")
                    if r.status == 200:
                        found.update((x["recording"], x["key"]) for x in r.json())
            except ConnectionError:
                pass
            return len(found) >= 3

        wait_until(indexed, 60, "the server up and the three recordings indexed", period=0.2)
        yield Server(port, data, router, found)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        finally:
            if proc.poll() is None:
                proc.kill()
            drop(router)
    assert "Traceback" not in log.read_text(), log.read_text()[-3000:]


def test_without_a_login_pages_redirect_to_it_and_the_api_is_refused(server: Server) -> None:
    anon = server.client()
    key = server.keys["home.mcap"]
    for path in ("/", "/subjects/s-0412", f"/sessions/{key}", f"/sessions/{key}/report", "/live"):
        r = anon.get(path)
        assert r.status == 303, path
        assert r.headers["location"] == f"/login?next={path}"
    for path in ("/api/subjects", "/api/subjects/s-0412/sessions", f"/api/sessions/{key}"):
        r = anon.get(path)
        assert r.status == 401 and r.json() == {"error": "login required"}, path
    anon.cookie = "made-up-token"
    assert anon.get("/api/subjects").status == 401
    assert anon.get("/live/events").status == 303
    assert anon.get("/login").status == 200
    assert anon.get("/static/style.css").status == 200  # no patient data in it


def test_login_cookie_csrf_origin_and_logout(server: Server) -> None:
    c = server.client()
    for name, password in (("ana", "wrong password"), ("nobody", PASSWORD), ("", "")):
        r = c.login(name, password)
        assert r.status in (400, 401) and r.cookie() is None, name
    r = c.request("POST", "/login", {"username": "ana", "password": PASSWORD, "next": "/live"})
    assert r.status == 303 and r.headers["location"] == "/live"
    cookie = r.headers["set-cookie"].lower()
    assert "httponly" in cookie and "samesite=strict" in cookie and "secure" not in cookie
    r = c.request("POST", "/login", {"username": "ana", "password": PASSWORD, "next": "//evil"})
    assert r.headers["location"] == "/"  # only this site's paths
    # behind the documented proxy (on 127.0.0.1, saying https): the cookie is Secure
    r = c.request(
        "POST",
        "/login",
        {"username": "ana", "password": PASSWORD},
        headers={"X-Forwarded-Proto": "https"},
    )
    assert "secure" in r.headers["set-cookie"].lower()
    c.cookie = r.cookie()
    page = c.get("/").body.decode()
    csrf = page.split('name="csrf" value="', 1)[1].split('"', 1)[0]
    assert c.request("POST", "/logout", {}).status == 403  # no token
    assert c.request("POST", "/logout", {"csrf": "x" + csrf}).status == 403
    other_site = {"Origin": "http://evil.example"}
    assert c.request("POST", "/logout", {"csrf": csrf}, headers=other_site).status == 403
    assert c.get("/api/subjects").status == 200  # still logged in
    r = c.request(
        "POST", "/logout", {"csrf": csrf}, headers={"Origin": f"http://127.0.0.1:{server.port}"}
    )
    assert r.status == 303 and r.headers["location"] == "/login"
    assert c.get("/api/subjects").status == 401  # the session is gone on the server
    # a cross-site login is refused too (login CSRF)
    r = c.request("POST", "/login", {"username": "ana", "password": PASSWORD}, headers=other_site)
    assert r.status == 403 and r.cookie() is None


def test_a_clinician_sees_only_the_subjects_granted(server: Server) -> None:
    ana, bob, root = server.client("ana"), server.client("bob"), server.client("root")
    assert [s["subject"] for s in ana.get("/api/subjects").json()] == ["s-0412"]
    assert bob.get("/api/subjects").json() == []
    assert [s["subject"] for s in root.get("/api/subjects").json()] == ["s-0412", "s-0977"]
    sessions = ana.get("/api/subjects/s-0412/sessions").json()
    assert isinstance(sessions, list) and len(sessions) == 2
    for s in sessions:
        assert {"t_start", "exercise", "joints"} <= set(s)
        assert s["exercise"] == "squat"
        for joint in ("knee_right", "ankle_right"):
            rom = s["joints"][joint]["rom_deg"]
            assert rom and all(lo < hi for lo, hi in rom)
    home = next(s for s in sessions if s["place"] == "home")
    # it ran on the visit's calibration, made at the clinic 9 days before: stale (> 7 days)
    assert home["calibration"]["where"] == "clinic-a"
    assert 8.9 < home["calibration"]["age_days"] < 9.1 and home["calibration"]["stale"]
    visit = next(s for s in sessions if s["place"] == "clinic")
    assert visit["calibration"]["state"] == "during this session"
    assert not visit["calibration"]["stale"]
    key = server.keys["home.mcap"]
    for path in (
        "/subjects/s-0412",
        f"/sessions/{key}",
        f"/sessions/{key}/report",
        "/api/subjects/s-0412/sessions",
        f"/api/sessions/{key}",
        "/api/subjects/s-9999/sessions",
    ):
        assert bob.get(path).status == 404, path
    # the same answer for a subject that does not exist and one not granted
    assert bob.get("/subjects/s-0412").body == bob.get("/subjects/s-9999").body
    assert ana.get("/api/subjects/s-0977/sessions").status == 404
    assert root.get("/api/subjects/s-0977/sessions").status == 200


def test_the_session_page_shows_its_report(server: Server) -> None:
    ana = server.client("ana")
    key = server.keys["home.mcap"]
    page = ana.get(f"/sessions/{key}")
    assert page.status == 200 and f'src="/sessions/{key}/report"' in page.body.decode()
    t0 = time.monotonic()
    r = ana.get(f"/sessions/{key}/report")
    first = time.monotonic() - t0
    assert r.status == 200 and "s-0412" in r.body.decode() and "<img" in r.body.decode()
    assert "script-src" not in r.headers["content-security-policy"]  # no script at all
    t0 = time.monotonic()
    assert ana.get(f"/sessions/{key}/report").body == r.body
    print(f"report: {first:.2f} s the first time, {time.monotonic() - t0:.3f} s cached")
    assert len(list((server.data / ".clinic" / "reports").glob(f"{key}-*"))) == 1


def _events(c: Client, until: float) -> Iterator[Any]:
    """The live page's Server-Sent Events, decoded, until ``until`` (monotonic)."""
    conn = http.client.HTTPConnection("127.0.0.1", c.port, timeout=5)
    conn.request("GET", "/live/events", headers={"Cookie": f"jf_clinic={c.cookie}"})
    r = conn.getresponse()
    assert r.status == 200 and r.headers["content-type"].startswith("text/event-stream")
    try:
        while time.monotonic() < until:
            line = r.fp.readline()
            if line.startswith(b"data: "):
                yield json.loads(line[6:])
    finally:
        conn.close()


def test_the_live_stream_shows_who_is_streaming_with_current_angles(server: Server) -> None:
    key = keys.angle("home-0412", "s-0412", "knee_right", "fused")
    pub = server.router.declare_publisher(key)
    stop = threading.Event()

    def publish() -> None:  # a hub's fused knee angle, 50 Hz, 0.01 rad a step
        i = 0
        while not stop.is_set():
            msg = JointAngle(
                t_ns=time.time_ns(), joint="knee_right", source="fused", angle_rad=i / 100
            )
            pub.put(encode(msg))
            i += 1
            time.sleep(0.02)  # on purpose: a hub's rate

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        ana, bob = server.client("ana"), server.client("bob")
        seen: list[float] = []
        for event in _events(ana, time.monotonic() + 20):
            for s in event:
                assert s["subject"] == "s-0412" and s["site"] == "home-0412"
                seen.append(s["joints"]["knee_right"])
            if len(set(seen)) >= 3:
                break
        assert len(set(seen)) >= 3, seen  # it moves: new angles, not one snapshot
        assert seen == sorted(seen)  # 0.01 rad a step: increasing
        live = bob.get("/api/live").json()
        assert live == {"bus": "connected", "streaming": []}  # not bob's subject
        assert [
            s["subject"] for s in server.client("root").get("/api/live").json()["streaming"]
        ] == ["s-0412"]
    finally:
        stop.set()
        thread.join()
        drop(pub)


def test_the_command_line_refuses_what_it_must(tmp_path: Path) -> None:
    with pytest.raises(UserError, match="refusing to listen on all interfaces"):
        parse_listen("0.0.0.0:8080", allow_any=False)
    with pytest.raises(UserError, match="refusing"):
        parse_listen("[::]:8080", allow_any=False)
    assert parse_listen("0.0.0.0:8080", allow_any=True) == ("0.0.0.0", 8080)
    assert parse_listen("127.0.0.1:8080", allow_any=False) == ("127.0.0.1", 8080)
    with pytest.raises(UserError, match="HOST:PORT"):
        parse_listen("8080", allow_any=False)
    done = jointflow("clinic", "serve", "--data", str(tmp_path), "--listen", "0.0.0.0:1")
    assert done.returncode == 2 and "refusing to listen on all interfaces" in done.stderr
    assert list(tmp_path.iterdir()) == []  # refused before anything was written


def test_users_are_added_only_with_a_password_on_stdin(tmp_path: Path) -> None:
    d = str(tmp_path)
    done = jointflow("clinic", "user", "add", "eve", "--data", d)
    assert done.returncode == 2 and "--password-stdin" in done.stderr
    done = jointflow(
        "clinic", "user", "add", "eve", "--password-stdin", "--data", d, stdin="short\n"
    )
    assert done.returncode == 2 and "at least" in done.stderr
    done = jointflow("clinic", "grant", "nobody", "s-0412", "--data", d)
    assert done.returncode == 2 and "no user 'nobody'" in done.stderr
    done = jointflow("clinic", "grant", "nobody", "s/0412", "--data", d)
    assert done.returncode == 2 and "not a valid key chunk" in done.stderr
