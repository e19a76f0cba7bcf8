"""``jointflow clinic``: the clinic's web application and its index (docs/clinic.md).

::

    jointflow clinic index DIR [--db FILE] [--changed]
    jointflow clinic user add NAME --password-stdin [--admin] --data DIR
    jointflow clinic user passwd NAME --password-stdin --data DIR
    jointflow clinic grant NAME SUBJECT --data DIR
    jointflow clinic revoke NAME SUBJECT --data DIR
    jointflow clinic serve --data DIR [--listen 127.0.0.1:8080] [--allow-any-address]
                           [--stale-days D] [bus flags: --zenoh-config FILE, ...]

``DIR`` holds the recordings (``*.mcap``, in any sub-directory); the database
is ``DIR/.clinic/index.sqlite`` unless ``--db`` names another file (the report
cache goes next to it).
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import sys
import time
from pathlib import Path

log = logging.getLogger(__name__)

MIN_PASSWORD = 10


def _data_arguments(p: argparse.ArgumentParser, *, positional: bool = False) -> None:
    if positional:
        p.add_argument("data", metavar="DIR", help="the directory of the recordings")
    else:
        p.add_argument(
            "--data", required=True, metavar="DIR", help="the directory of the recordings"
        )
    p.add_argument("--db", metavar="FILE", help="the database (default: DIR/.clinic/index.sqlite)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="clinic", metavar="ACTION", required=True)

    p = sub.add_parser("index", help="build or rebuild the index of the recordings under DIR")
    _data_arguments(p, positional=True)
    p.add_argument(
        "--changed", action="store_true", help="only new and changed recordings (default: all)"
    )

    user = sub.add_parser("user", help="clinicians and admins").add_subparsers(
        dest="user_action", metavar="ACTION", required=True
    )
    for name, help_text in (("add", "add a user"), ("passwd", "change a user's password")):
        p = user.add_parser(name, help=help_text)
        p.add_argument("name", metavar="NAME")
        p.add_argument(
            "--password-stdin",
            action="store_true",
            help="read the password from the first line of standard input (required)",
        )
        if name == "add":
            p.add_argument("--admin", action="store_true", help="may see every subject")
        _data_arguments(p)

    for name, help_text in (
        ("grant", "give a clinician access to a subject"),
        ("revoke", "take a clinician's access to a subject back"),
    ):
        p = sub.add_parser(name, help=help_text)
        p.add_argument("name", metavar="NAME")
        p.add_argument("subject", metavar="SUBJECT", help="the pseudonymous subject id")
        _data_arguments(p)

    p = sub.add_parser("serve", help="the web application (behind a TLS reverse proxy)")
    _data_arguments(p)
    p.add_argument(
        "--listen",
        default="127.0.0.1:8080",
        metavar="HOST:PORT",
        help="address to serve on (default: %(default)s)",
    )
    p.add_argument(
        "--allow-any-address",
        action="store_true",
        help="allow listening on all interfaces (0.0.0.0, ::); without a proxy in front, "
        "passwords and patient data cross the network in clear",
    )
    p.add_argument(
        "--stale-days",
        type=float,
        default=7.0,
        metavar="D",
        help="flag sessions that ran on a calibration older than D days (default: %(default)s)",
    )
    p.add_argument(
        "--scan-period",
        type=float,
        default=0.5,
        metavar="S",
        help="look for new and closed recordings every S seconds (default: %(default)s)",
    )
    p.add_argument(
        "--site", default="clinic", help="site of the server's own diag/alive keys on the bus"
    )
    p.add_argument(
        "--subject", default="web", help="subject of the server's own diag/alive keys on the bus"
    )
    # the bus, for the live page: not pipeline.bus's flags, whose --listen (zenoh's
    # endpoints) this command's --listen (the web address) would clash with
    bus = p.add_argument_group("bus (zenoh), for the live page")
    bus.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="the clinic server's zenoh file (deploy/zenoh/clinic-server.json5); "
        "default: an isolated session, the live page shows nobody",
    )
    bus.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447"
    )
    bus.add_argument(
        "--mode",
        choices=["client", "peer"],
        help="zenoh mode (default: the file's; with --connect, client: a router forwards "
        "the hubs' samples to clients, not to peers)",
    )


def parse_listen(text: str, *, allow_any: bool) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6); all interfaces only if allowed."""
    from pipeline.cli import UserError

    host, sep, port_text = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise UserError(f"--listen {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    try:
        unspecified = ipaddress.ip_address(host).is_unspecified
    except ValueError:
        unspecified = host in ("", "*")
    if unspecified and not allow_any:
        raise UserError(
            f"--listen {text}: refusing to listen on all interfaces; the documented way to "
            "expose the clinic is a TLS reverse proxy in front of 127.0.0.1 (docs/clinic.md), "
            "or say --allow-any-address on purpose"
        )
    return host, int(port_text)


def _password() -> str:
    from pipeline.cli import UserError

    line = sys.stdin.readline()
    password = line[:-1] if line.endswith("\n") else line
    if len(password) < MIN_PASSWORD:
        raise UserError(f"the password must have at least {MIN_PASSWORD} characters")
    return password


def main(args: argparse.Namespace) -> int:
    from apps.clinic import db
    from pipeline.cli import UserError

    data = Path(args.data)
    if not data.is_dir():
        raise UserError(f"{data} is not a directory (the directory of the recordings)")
    if args.clinic == "serve":  # refused before anything is written
        listen = parse_listen(args.listen, allow_any=args.allow_any_address)
        for flag in ("stale_days", "scan_period"):
            if not getattr(args, flag) > 0:
                raise UserError(
                    f"--{flag.replace('_', '-')} must be > 0, got {getattr(args, flag)}"
                )
    try:
        conn = db.connect(db.db_path(data, args.db))
    except db.DatabaseError as e:
        raise UserError(str(e)) from None
    action = args.clinic
    if action == "index":
        from apps.clinic.indexer import Indexer

        t0 = time.monotonic()
        indexer = Indexer(data, conn)
        n = indexer.update(force=not args.changed)
        bad = conn.execute("SELECT path, error FROM recordings WHERE error != ''").fetchall()
        count = conn.execute("SELECT COUNT(*) FROM sessions").fetchone()[0]
        for r in bad:
            print(f"{r['path']}: {r['error']}", file=sys.stderr)
        waiting = indexer.status.waiting
        print(
            f"indexed {n} recording(s) in {time.monotonic() - t0:.1f} s: {count} session(s) in "
            f"the index; {len(bad)} without sessions; {waiting} not whole yet (being written, "
            "or cut short: `jointflow recover`)"
        )
        return 0
    if action == "user":
        if not args.password_stdin:
            raise UserError("give the password on standard input, with --password-stdin")
        from argon2 import PasswordHasher

        hashed = PasswordHasher().hash(_password())
        if args.user_action == "add":
            try:
                db.add_user(conn, args.name, hashed, admin=args.admin)
            except ValueError as e:
                raise UserError(str(e)) from None
            print(f"added {'admin' if args.admin else 'clinician'} {args.name}")
        else:
            found = db.user_hash(conn, args.name)
            if found is None:
                raise UserError(f"no user {args.name!r}")
            db.set_hash(conn, found[0].id, hashed)
            print(f"changed the password of {args.name}")
        return 0
    if action in ("grant", "revoke"):
        from pipeline import keys

        try:
            keys.chunk(args.subject, "subject")
            changed = db.grant(conn, args.name, args.subject, allow=action == "grant")
        except ValueError as e:
            raise UserError(str(e)) from None
        verb = "may see" if action == "grant" else "may no longer see"
        print(f"{args.name} {verb} {args.subject}" + ("" if changed else " (as before)"))
        return 0
    assert action == "serve"
    from apps.clinic.app import Settings, serve
    from pipeline.bus import BusOptions

    conn.close()
    settings = Settings(
        data=data,
        db=db.db_path(data, args.db),
        stale_days=args.stale_days,
        index_period_s=args.scan_period,
        bus=BusOptions(
            mode=args.mode or ("client" if args.connect and not args.zenoh_config else "peer"),
            connect=tuple(args.connect),
            config_file=args.zenoh_config,
        ),
        site=args.site,
        subject=args.subject,
    )
    return serve(settings, *listen)
