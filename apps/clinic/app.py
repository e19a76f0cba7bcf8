"""The clinic's web application (Starlette on uvicorn): pages, JSON API, live stream.

Why Starlette and uvicorn: an ASGI application, so the live page's event
stream (Server-Sent Events of the angles the bus brings) is a coroutine per
client, not a thread; both are small and well kept (encode), with no
dependencies of their own beyond anyio.

Pages (server-rendered by Jinja2; the only script is the live page's):
``/`` the subjects, ``/subjects/{subject}`` a subject's trend and sessions,
``/sessions/{key}`` a session with its report (apps/report.py, generated on
first view and cached under the database's directory), ``/live`` who is
streaming now. API: ``/api/subjects``, ``/api/subjects/{subject}/sessions``,
``/api/sessions/{key}``, ``/api/live``.

Access (docs/clinic.md): every path but ``/login`` and ``/static/`` needs a
login session; without one a page redirects to ``/login`` and an API call is
401. A clinician sees the subjects granted to them (``jointflow clinic grant``),
an admin sees all; anything else is 404, as if it did not exist. Cookies are
HttpOnly, SameSite=Strict, and Secure when the request came over HTTPS (a
reverse proxy on 127.0.0.1 saying ``X-Forwarded-Proto: https``). A form that
changes something carries the login's CSRF token, and a browser's request that
changes something must come from the page's own origin (``Origin``).
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import hmac
import json
import logging
import shutil
import sqlite3
import tempfile
import threading
from collections.abc import AsyncIterator, Awaitable, Callable, MutableMapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import (
    HTMLResponse,
    JSONResponse,
    PlainTextResponse,
    RedirectResponse,
    Response,
    StreamingResponse,
)
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles
from starlette.templating import Jinja2Templates

from apps.clinic import db, trend
from apps.clinic.indexer import ANALYSIS, Indexer
from apps.clinic.live import LiveAngles
from pipeline import keys
from pipeline.bus import BusOptions

log = logging.getLogger(__name__)

HERE = Path(__file__).parent
COOKIE = "jf_clinic"
PUBLIC = ("/login", "/static/")
LIVE_PERIOD_S = 0.25  # the live page's angles, 4 times a second
#: the pages' policy: only this origin's files, no inline script or style
CSP = (
    "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
    "frame-src 'self'; frame-ancestors 'none'; form-action 'self'; base-uri 'none'; "
    "object-src 'none'"
)
#: the report's policy: self-contained HTML (inline style, PNG data URIs), no script
REPORT_CSP = (
    "default-src 'none'; img-src data:; style-src 'unsafe-inline'; frame-ancestors 'self'; "
    "base-uri 'none'; form-action 'none'"
)

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


@dataclass(frozen=True)
class Settings:
    data: Path  # the recordings
    db: Path
    stale_days: float = 7.0
    bus: BusOptions = field(default_factory=BusOptions)
    site: str = "clinic"  # of the server's own keys on the bus
    subject: str = "web"
    index_period_s: float = 0.5
    live: bool = True


class Clinic:
    """What the handlers share: settings, a database connection per thread,
    the live sink, the report cache."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.reports = settings.db.parent / "reports"
        self.live = LiveAngles()
        #: the live page's bus: "isolated" (no endpoint given), "connecting" (a
        #: client waits for its router), "connected", or what went wrong
        self.bus_state = "isolated" if settings.bus.isolated else "connecting"
        self.stop = threading.Event()
        self.hasher = PasswordHasher()
        self._dummy = self.hasher.hash("not a password anybody has")
        self._local = threading.local()
        self._report_locks: dict[str, threading.Lock] = {}
        self._locks_lock = threading.Lock()
        db.connect(settings.db).close()  # create and migrate before serving

    def conn(self) -> sqlite3.Connection:
        c: sqlite3.Connection | None = getattr(self._local, "conn", None)
        if c is None:
            c = db.connect(self.settings.db)
            self._local.conn = c
        return c

    def run_bus(self) -> None:
        """The live sink on its own zenoh session, until ``stop`` (a thread: a
        client's open waits for its router, and the pages must not)."""
        from pipeline.adapter import Node

        try:
            node = Node(self.settings.bus)
        except Exception as e:  # a bad zenoh file, an unreachable certificate
            self.bus_state = f"cannot open the bus: {e}"
            log.error("live page: %s", self.bus_state)
            return
        try:
            if not self.stop.is_set():
                node.add(self.live, site=self.settings.site, subject=self.settings.subject)
                node.start()
                if self.bus_state == "connecting":
                    self.bus_state = "connected"
                self.stop.wait()
        finally:
            node.stop()

    # -- logins ------------------------------------------------------------------

    def login(self, token: str) -> db.Login | None:
        return db.find_login(self.conn(), token)

    def authenticate(self, name: str, password: str) -> str | None:
        """A new login's token, or None (same work whether the name exists or not)."""
        found = db.user_hash(self.conn(), name)
        stored = found[1] if found else self._dummy
        try:
            self.hasher.verify(stored, password)
        except (VerificationError, InvalidHashError):
            return None
        if found is None:
            return None
        user = found[0]
        if self.hasher.check_needs_rehash(stored):
            db.set_hash(self.conn(), user.id, self.hasher.hash(password))
        return db.open_login(self.conn(), user.id)

    # -- the index, as the pages show it ---------------------------------------------

    def sessions(self, login: db.Login, subject: str) -> list[dict[str, Any]] | None:
        """The subject's sessions, None when ``login`` may not see it or it is
        unknown (the same answer for both)."""
        if not login.may_see(subject):
            return None
        found = [self._present(s) for s in db.sessions(self.conn(), subject=subject)]
        if not found and subject not in login.subjects:
            return None
        return found

    def session(self, login: db.Login, key: str) -> dict[str, Any] | None:
        found = db.sessions(self.conn(), key=key)
        if not found or not login.may_see(found[0]["subject"]):
            return None
        return self._present(found[0])

    def _present(self, s: dict[str, Any]) -> dict[str, Any]:
        """A session with its times written out and its calibration judged."""
        out = dict(s)
        out["t_start"] = iso(s["t_start_ns"])
        out["t_end"] = iso(s["t_end_ns"])
        out["when"] = local_time(s["t_start_ns"])
        out["duration_s"] = round((s["t_end_ns"] - s["t_start_ns"]) / 1e9, 1)
        cal = [j["calibrated_ns"] for j in s["joints"].values()]
        known = [c for c in cal if c is not None]
        oldest = min(known) if known and len(known) == len(cal) else None
        stale_ns = int(self.settings.stale_days * 86_400e9)
        if oldest is None:
            state, age = "not recorded", None
        elif oldest == 0:
            state, age = "never calibrated", None
        else:
            age = max(0.0, (s["t_start_ns"] - oldest) / 86_400e9)
            during = oldest >= s["t_start_ns"]
            state = "during this session" if during else f"{_days(age)} before"
        sites = {
            j["calibrated_site"] for j in s["joints"].values() if j["calibrated_site"] is not None
        }
        out["calibration"] = {
            "calibrated_ns": oldest,
            "calibrated_at": iso(oldest) if oldest else None,
            "where": ", ".join(sorted(sites)) or None,
            "age_days": None if age is None else round(age, 2),
            "state": state,
            "stale": oldest is None or oldest == 0 or s["t_start_ns"] - oldest > stale_ns,
        }
        out["stale"] = out["calibration"]["stale"]
        for j in out["joints"].values():
            values = trend.known(j["excursion_deg"])
            j["rom_mean_deg"] = round(sum(values) / len(values), 1) if values else None
        return out

    # -- reports --------------------------------------------------------------------

    def report_html(self, s: dict[str, Any]) -> Path:
        """The session's report, made by apps.report the first time it is
        asked for and kept under the database's directory (made again when the
        recording or the analysis changes)."""
        from apps import report

        rec = self.settings.data / s["recording"]
        st = rec.stat()
        name = f"{s['key']}-{ANALYSIS}-{st.st_size}-{st.st_mtime_ns}"
        done = self.reports / name / "report.html"
        with self._locks_lock:
            lock = self._report_locks.setdefault(s["key"], threading.Lock())
        with lock:
            if done.is_file():
                return done
            self.reports.mkdir(parents=True, exist_ok=True, mode=0o700)
            tmp = Path(tempfile.mkdtemp(dir=self.reports, prefix=".tmp-"))
            try:
                report.build_report(rec, tmp / "out", subject=f"{s['site']}/{s['subject']}")
                for old in self.reports.glob(f"{s['key']}-*"):
                    shutil.rmtree(old, ignore_errors=True)
                (tmp / "out").rename(self.reports / name)
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        return done


def iso(t_ns: int) -> str:
    """UTC, ISO 8601, to the millisecond."""
    t = dt.datetime.fromtimestamp(t_ns / 1e9, tz=dt.UTC)
    return t.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def local_time(t_ns: int) -> str:
    return dt.datetime.fromtimestamp(t_ns / 1e9).astimezone().strftime("%Y-%m-%d %H:%M %Z")


def _days(d: float) -> str:
    if d < 1:
        return f"{d * 24:.0f} h"
    return f"{d:.0f} day" + ("" if round(d) == 1 else "s")


# -- access -------------------------------------------------------------------------------


def same_origin(request: Request) -> bool:
    """A browser's request that changes something names the page's origin
    (``Origin``; browsers send it on every POST). Tools send none: allowed,
    the login's CSRF token still guards its forms."""
    origin = request.headers.get("origin")
    if origin is None:
        return True
    return urlsplit(origin).netloc == request.headers.get("host", "")


class Guard:
    """The gate in front of every route (pure ASGI, so the event stream
    streams): the login session from the cookie, the redirect or 401 without
    one, the origin check, and the security headers on every response."""

    def __init__(self, app: ASGIApp, clinic: Clinic) -> None:
        self.app = app
        self.clinic = clinic

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        path: str = scope["path"]
        static = path.startswith("/static/")

        async def send_secured(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = message.setdefault("headers", [])
                have = {k.lower() for k, _ in headers}
                extra = [
                    (b"content-security-policy", CSP.encode()),
                    (b"x-content-type-options", b"nosniff"),
                    (b"referrer-policy", b"same-origin"),
                    (b"x-frame-options", b"DENY"),
                    (b"cache-control", b"no-store" if not static else b"max-age=3600"),
                ]
                headers += [(k, v) for k, v in extra if k not in have]
            await send(message)

        if scope["method"] not in ("GET", "HEAD") and not same_origin(request):
            response: Response = PlainTextResponse("cross-origin request refused", 403)
            await response(scope, receive, send_secured)
            return
        token = request.cookies.get(COOKIE)
        login = await run_in_threadpool(self.clinic.login, token) if token else None
        scope.setdefault("state", {})["login"] = login
        if login is None and not any(path == p or path.startswith(p) for p in PUBLIC):
            if path.startswith("/api/"):
                response = JSONResponse({"error": "login required"}, 401)
            else:
                response = RedirectResponse(f"/login?next={quote(path, safe='/')}", 303)
            await response(scope, receive, send_secured)
            return
        await self.app(scope, receive, send_secured)


def _next(value: object) -> str:
    """Where to go after the login: a path of this site only."""
    text = value if isinstance(value, str) else ""
    if not text.startswith("/") or text.startswith("//") or "\\" in text:
        return "/"
    return text


def _subject(request: Request) -> str | None:
    subject = str(request.path_params["subject"])
    try:
        keys.chunk(subject, "subject")
    except ValueError:
        return None
    return subject if subject not in ("*", "**") else None


# -- the application ----------------------------------------------------------------------


def create_app(settings: Settings) -> ASGIApp:
    clinic = Clinic(settings)
    templates = Jinja2Templates(directory=HERE / "templates")

    def page(request: Request, name: str, status: int = 200, **context: Any) -> Response:
        context.setdefault("login", request.state.login)
        return templates.TemplateResponse(request, name, context, status_code=status)

    def not_found(request: Request) -> Response:
        if request.url.path.startswith("/api/"):
            return JSONResponse({"error": "not found"}, 404)
        return page(request, "error.html", 404, message="Not found, or not yours to see.")

    async def login_page(request: Request) -> Response:
        if request.state.login is not None:
            return RedirectResponse(_next(request.query_params.get("next")), 303)
        return page(request, "login.html", next=_next(request.query_params.get("next")))

    async def login_post(request: Request) -> Response:
        form = await request.form()
        name, password = form.get("username"), form.get("password")
        goto = _next(form.get("next"))
        if not isinstance(name, str) or not isinstance(password, str) or not name:
            return page(request, "login.html", 400, next=goto, error="Name and password, please.")
        token = await run_in_threadpool(clinic.authenticate, name, password)
        if token is None:
            log.warning("login refused for %r from %s", name, request.client)
            return page(request, "login.html", 401, next=goto, error="Wrong name or password.")
        response = RedirectResponse(goto, 303)
        response.set_cookie(
            COOKIE,
            token,
            max_age=db.LOGIN_TTL_S,
            path="/",
            httponly=True,
            samesite="strict",
            secure=request.url.scheme == "https",
        )
        return response

    async def logout(request: Request) -> Response:
        form = await request.form()
        login: db.Login = request.state.login
        given = form.get("csrf")
        if not isinstance(given, str) or not hmac.compare_digest(given, login.csrf):
            return PlainTextResponse("the form's CSRF token is missing or wrong", 403)
        await run_in_threadpool(db.close_login, clinic.conn(), request.cookies[COOKIE])
        response = RedirectResponse("/login", 303)
        response.delete_cookie(
            COOKIE, path="/", httponly=True, samesite="strict", secure=request.url.scheme == "https"
        )
        return response

    def subjects_page(request: Request) -> Response:
        rows = db.subjects(clinic.conn(), request.state.login)
        for r in rows:
            r["last"] = local_time(r["last_ns"]) if r["last_ns"] else "—"
        return page(request, "subjects.html", subjects=rows)

    def subject_page(request: Request) -> Response:
        subject = _subject(request)
        found = None if subject is None else clinic.sessions(request.state.login, subject)
        if found is None:
            return not_found(request)
        return page(
            request,
            "subject.html",
            subject=subject,
            sessions=list(reversed(found)),
            plots=trend.plots(found),
            stale_days=settings.stale_days,
        )

    def session_page(request: Request) -> Response:
        s = clinic.session(request.state.login, str(request.path_params["key"]))
        if s is None:
            return not_found(request)
        return page(request, "session.html", s=s)

    def session_report(request: Request) -> Response:
        s = clinic.session(request.state.login, str(request.path_params["key"]))
        if s is None:
            return not_found(request)
        try:
            path = clinic.report_html(s)
        except (OSError, ValueError) as e:
            return page(request, "error.html", 500, message=f"No report: {e}")
        return HTMLResponse(
            path.read_text(encoding="utf-8"),
            headers={"Content-Security-Policy": REPORT_CSP, "X-Frame-Options": "SAMEORIGIN"},
        )

    def live_page(request: Request) -> Response:
        now = clinic.live.streaming(request.state.login.may_see)
        return page(request, "live.html", streaming=now, bus=clinic.bus_state)

    async def live_events(request: Request) -> Response:
        login: db.Login = request.state.login
        token = request.cookies[COOKIE]

        async def stream() -> AsyncIterator[str]:
            last, quiet, checked = "", 0, 0
            while not clinic.stop.is_set():
                checked += 1
                if checked * LIVE_PERIOD_S >= 5.0:  # logged out meanwhile? then stop
                    checked = 0
                    if await run_in_threadpool(clinic.login, token) is None:
                        yield "event: logout\ndata: {}\n\n"
                        return
                data = json.dumps(clinic.live.streaming(login.may_see), separators=(",", ":"))
                if data != last:
                    last, quiet = data, 0
                    yield f"data: {data}\n\n"
                else:
                    quiet += 1
                    if quiet * LIVE_PERIOD_S >= 15.0:  # keep proxies from closing it
                        quiet = 0
                        yield ": still here\n\n"
                await asyncio.sleep(LIVE_PERIOD_S)

        return StreamingResponse(
            stream(), media_type="text/event-stream", headers={"X-Accel-Buffering": "no"}
        )

    def api_subjects(request: Request) -> Response:
        return JSONResponse(db.subjects(clinic.conn(), request.state.login))

    def api_sessions(request: Request) -> Response:
        subject = _subject(request)
        found = None if subject is None else clinic.sessions(request.state.login, subject)
        if found is None:
            return not_found(request)
        return JSONResponse(found)

    def api_session(request: Request) -> Response:
        s = clinic.session(request.state.login, str(request.path_params["key"]))
        return not_found(request) if s is None else JSONResponse(s)

    def api_live(request: Request) -> Response:
        return JSONResponse(
            {
                "bus": clinic.bus_state,
                "streaming": clinic.live.streaming(request.state.login.may_see),
            }
        )

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        indexer = Indexer(settings.data, db.connect(settings.db))
        threads = [
            threading.Thread(
                target=indexer.run,
                args=(clinic.stop,),
                kwargs={"period_s": settings.index_period_s},
                name="clinic-index",
                daemon=True,
            )
        ]
        if settings.live:
            threads.append(threading.Thread(target=clinic.run_bus, name="clinic-bus", daemon=True))
        for t in threads:
            t.start()
        try:
            yield
        finally:
            clinic.stop.set()
            for t in threads:  # a client still waiting for its router is left behind
                await run_in_threadpool(t.join, 10.0)
            indexer.conn.close()

    routes = [
        Route("/login", login_page, methods=["GET"]),
        Route("/login", login_post, methods=["POST"]),
        Route("/logout", logout, methods=["POST"]),
        Route("/", subjects_page),
        Route("/subjects/{subject}", subject_page),
        Route("/sessions/{key}", session_page),
        Route("/sessions/{key}/report", session_report),
        Route("/live", live_page),
        Route("/live/events", live_events),
        Route("/api/subjects", api_subjects),
        Route("/api/subjects/{subject}/sessions", api_sessions),
        Route("/api/sessions/{key}", api_session),
        Route("/api/live", api_live),
        Mount("/static", StaticFiles(directory=HERE / "static"), name="static"),
    ]

    async def on_404(request: Request, exc: Exception) -> Response:
        return not_found(request)

    app = Starlette(routes=routes, lifespan=lifespan, exception_handlers={404: on_404})
    app.state.clinic = clinic
    return Guard(app, clinic)


def serve(settings: Settings, host: str, port: int) -> int:
    """Run the web application until SIGINT/SIGTERM."""
    import uvicorn

    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=host,
        port=port,
        proxy_headers=True,
        forwarded_allow_ips="127.0.0.1",  # only a proxy on this machine says "https"
        server_header=False,
        timeout_graceful_shutdown=2,
        log_level="warning",
        access_log=False,
    )
    print(f"jointflow clinic: http://{host}:{port}/ (data {settings.data})", flush=True)
    uvicorn.Server(config).run()
    return 0
