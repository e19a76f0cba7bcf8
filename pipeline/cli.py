"""The ``jointflow`` command line (DESIGN.md §5).

Each subcommand lives in its own module, imported only when it runs (so
``jointflow --help`` is fast and an optional camera backend is imported only
when chosen). A command module provides ``add_arguments(parser)`` and
``main(args) -> int``.

Errors: a user error (``UserError``, a missing file, a bad value) ends with a
one-line reason on stderr and exit code 2; a bug shows its traceback.

Files: ``FILES`` says which arguments of each command are files it reads or
writes, and they are all checked here, the same way, before the command runs
(``check_input``, ``check_output``): a missing, empty, binary or cut-short
input, or an output that cannot be written, is one line naming the file, the
reason and the next step, exit code 2, and nothing is created. One overwrite
rule: a command never replaces what is there unless given ``--force``. An
output file the command created is removed again when the command fails
(recordings excepted: what was flushed is the patient's data).

``-v`` and ``--force`` are accepted anywhere on the line. rerun's anonymous
usage analytics are off unless ``FORCE_RERUN_ANALYTICS=1`` is set (rerun 0.41
turns them off for a process when ``CI`` is set: ``quiet_rerun``).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import logging
import os
import shutil
import sys
import tempfile
import tomllib
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import msgspec

from pipeline import __version__


class UserError(Exception):
    """Something the user can fix: printed as one line, exit code 2."""


# name -> (module, one-line help). Order is the order of ``--help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("apps.demo", "run everything on this machine with simulated sensors"),
    "up": ("pipeline.up", "run one machine of a dataflow file"),
    "validate": ("pipeline.up", "check a dataflow file (keys, kinds, parameters)"),
    "record": ("operators.recorder", "record bus topics to MCAP"),
    "replay": ("apps.replay", "republish an MCAP recording on the bus"),
    "process": ("apps.process", "run the estimation over a recording, offline"),
    "axes": ("apps.axes", "find units' axes and hinges from a recording (SESSION entries)"),
    "recover": ("apps.recover", "make a recording cut short (kill -9, disk full) whole"),
    "import": ("apps.importers", "convert a public dataset (UTD-MHAD, BROAD) to MCAP"),
    "imu": ("drivers.imu", "inertial unit driver (serial port)"),
    "camera": ("drivers.camera", "skeleton camera driver (simulator, file, device)"),
    "sim": ("drivers.sim.device", "simulated devices (an IMU behind a pseudo-terminal)"),
    "view": ("operators.viewer", "live or recorded 3D view and curves (rerun)"),
    "report": ("apps.report", "HTML session report with range of motion"),
    "clinic": ("apps.clinic.cli", "the clinic's web application: sessions, trends, live"),
    "bench": (
        "apps.bench",
        "benchmarks: accuracy, real, supervisor, pipeline, load, flood, view-overhead",
    ),
}


#: what a file argument is: ``recording`` a whole MCAP file; ``mcap`` an MCAP
#: file perhaps cut short; ``dataflow``/``session`` a TOML file of that kind;
#: ``toml`` any TOML file; ``text`` any text file; ``mat`` a MATLAB file;
#: ``output`` a file written; ``folder`` a directory written into
Role = Literal[
    "recording", "mcap", "dataflow", "session", "toml", "text", "mat", "output", "folder"
]


@dataclass(frozen=True)
class FileArg:
    dest: str  # the argparse destination
    role: Role
    #: folder: the file whose presence means "already written" (needs --force)
    marker: str = ""
    #: output: keep what was written when the command fails (a recording)
    keep_on_error: bool = False


FILES: dict[str, tuple[FileArg, ...]] = {
    "demo": (
        FileArg("out", "folder", marker="session.mcap", keep_on_error=True),
        FileArg("summary_json", "output"),
    ),
    "up": (FileArg("dataflow", "dataflow"),),
    "validate": (FileArg("dataflow", "dataflow"),),
    "record": (
        FileArg("dataflow", "dataflow"),
        FileArg("session", "session"),
        FileArg("output", "output", keep_on_error=True),
    ),
    "replay": (FileArg("file", "recording"),),
    "process": (
        FileArg("file", "recording"),
        FileArg("config", "session"),
        FileArg("output", "output"),
    ),
    "axes": (
        FileArg("recording", "recording"),
        FileArg("config", "session"),
        FileArg("output", "output"),
        FileArg("plot", "output"),
    ),
    "recover": (FileArg("file", "mcap"), FileArg("output", "output")),
    "import": (
        FileArg("inertial", "mat"),
        FileArg("skeleton", "mat"),
        FileArg("trial", "mat"),
        FileArg("output", "output"),
    ),
    "imu": (FileArg("calibration", "toml"),),
    "camera": (FileArg("file", "text"),),
    "sim": (FileArg("calibration", "toml"),),
    "view": (FileArg("recording", "recording"), FileArg("save", "output")),
    "report": (
        FileArg("recording", "recording"),
        FileArg("output", "folder", marker="report.html"),
    ),
}

MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_input(path: str | Path, role: Role = "text") -> Path:
    """``path`` if it can be read as a ``role`` file, else a UserError naming it."""
    p = Path(path)
    if not p.exists():
        raise UserError(f"{p}: no such file")
    if p.is_dir():
        raise UserError(f"{p} is a folder, not a file")
    try:
        with open(p, "rb") as f:
            head = f.read(4096)
    except OSError as e:
        raise UserError(f"{p}: cannot read it ({e.strerror})") from None
    if not head:
        what = _TEXT_NAMES.get(role, "an MCAP recording" if role != "mat" else "a .mat file")
        raise UserError(f"{p} is empty (0 bytes): {what} is expected")
    if role in ("recording", "mcap"):
        if not head.startswith(MCAP_MAGIC):
            raise UserError(f"{p} is not an MCAP recording ({_looks_like(head)})")
        if role == "recording":
            _check_whole(p)
    elif role == "mat":
        if not head.startswith(b"MATLAB"):  # v5 and v7.3 files open with their text header
            raise UserError(f"{p} is not a MATLAB .mat file ({_looks_like(head)})")
    elif role in ("dataflow", "session", "toml", "text"):
        if head.startswith(MCAP_MAGIC):
            raise UserError(f"{p} is an MCAP recording, not {_TEXT_NAMES[role]}")
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise UserError(
                f"{p} is not a text file ({_looks_like(head)}): {_TEXT_NAMES[role]} is expected"
            ) from None
        if role != "text":
            _check_toml_kind(p, text, role)
    return p


_TEXT_NAMES = {
    "dataflow": "a DATAFLOW.toml",
    "session": "a SESSION.toml",
    "toml": "a TOML file",
    "text": "a text file",
}


def _looks_like(head: bytes) -> str:
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as e:
        if e.start < len(head) - 4:  # not only a character cut at the end of the sample
            return f"it starts with bytes {head[:8].hex(' ')}"
    return "it is a text file"


def _check_whole(p: Path) -> None:
    """A recording has its footer and summary (the recorder writes them when
    it closes); without them it was cut short."""
    from mcap.reader import make_reader

    recover = f"run `jointflow recover {p}` to make it whole, then use its output"
    with open(p, "rb") as f:
        f.seek(0, os.SEEK_END)
        size = f.tell()
        f.seek(max(0, size - len(MCAP_MAGIC)))
        if f.read() != MCAP_MAGIC:
            raise UserError(
                f"{p} was cut short (no end: a recorder stopped by kill -9, a crash or a "
                f"full disk): {recover}"
            )
        f.seek(0)
        try:
            summary = make_reader(f).get_summary()
        except Exception as e:  # the mcap library raises its own types on a bad file
            raise UserError(f"{p} is damaged ({type(e).__name__}): {recover}") from None
    if summary is None:
        raise UserError(f"{p} has no summary section (cut short?): {recover}")


def _check_toml_kind(p: Path, text: str, role: Role) -> None:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{p}: not valid TOML ({e})") from None
    is_dataflow = "machines" in data
    is_session = "units" in data or "joints" in data
    if role == "dataflow" and is_session and not is_dataflow:
        raise UserError(
            f"{p} is a SESSION file (units and joints): this command takes a DATAFLOW.toml "
            "(its [machines.NAME] tables); a session goes to `process --config`"
        )
    if role == "session" and is_dataflow and not is_session:
        raise UserError(
            f"{p} is a DATAFLOW file: a SESSION.toml (units and joints) is expected here"
        )


def check_output(
    path: str | Path,
    *,
    force: bool,
    folder: bool = False,
    marker: str = "",
    make_parents: bool = False,
) -> Path:
    """``path`` if the command may write it (a file, or with ``folder`` a
    directory that will hold ``marker``), else a UserError naming it. Nothing
    is created here."""
    p = Path(path)
    if folder:
        if p.exists() and not p.is_dir():
            raise UserError(
                f"{p} is a file: a folder is expected (it will hold {marker or 'the output'})"
            )
        taken = p / marker if marker else None
        if taken is not None and taken.exists() and not force:
            raise UserError(f"{taken} exists: add --force to replace it, or choose another folder")
        if p.is_dir():
            _check_writable(p, p)
            return p
    else:
        if p.is_dir():
            raise UserError(f"{p} is a folder: give the name of a file to write")
        if p.exists() and not force:
            raise UserError(f"{p} exists: add --force to replace it")
    parent = _nearest_existing(p.parent) if make_parents else p.parent
    if not parent.is_dir():
        what = "is a file" if parent.exists() else "does not exist"
        raise UserError(f"cannot write {p}: the folder {parent} {what} (create it first)")
    _check_writable(parent, p)
    return p


def _nearest_existing(p: Path) -> Path:
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_writable(folder: Path, target: Path) -> None:
    """Create an unnamed file in ``folder`` (O_TMPFILE: it never appears) to
    learn whether it can be written, root included (a read-only or pseudo
    file system refuses root too); where O_TMPFILE is not supported, a named
    probe is made and removed at once."""
    try:
        try:
            os.close(os.open(folder, os.O_TMPFILE | os.O_WRONLY, 0o600))
        except OSError as e:
            if e.errno not in (errno.EOPNOTSUPP, errno.EISDIR, errno.EINVAL):
                raise
            fd, probe = tempfile.mkstemp(dir=folder, prefix=".jointflow-probe-")
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        raise UserError(
            f"cannot write {target}: {folder} takes no new file ({e.strerror})"
        ) from None


def _check_files(
    command: str, args: argparse.Namespace, parser: argparse.ArgumentParser
) -> list[tuple[Path, bool]]:
    """Check every file argument of ``command``; returns the outputs that do not
    exist yet (path, is a folder) with ``keep_on_error`` False, to remove if it fails."""
    inputs: list[Path] = []
    created: list[tuple[Path, bool]] = []
    for fa in FILES.get(command, ()):
        value = getattr(args, fa.dest, None)
        if value is None or fa.role in ("output", "folder"):
            continue
        inputs.append(check_input(value, fa.role))
    for fa in FILES.get(command, ()):
        value = getattr(args, fa.dest, None)
        if value is None or fa.role not in ("output", "folder"):
            continue
        out = Path(value)
        for inp in inputs:
            if out.resolve() == inp.resolve():
                raise UserError(f"{out}: the output must not be an input")
        is_default = str(value) == str(parser.get_default(fa.dest))
        check_output(
            out,
            force=args.force,
            folder=fa.role == "folder",
            marker=fa.marker,
            make_parents=is_default,  # the user did not name it: its folders are ours to make
        )
        if not out.exists() and not fa.keep_on_error:
            created.append((out, fa.role == "folder"))
    return created


#: the kinds of key a person looks for first in what a recording holds
_DATA_KINDS = ("imu", "skeleton", "angle", "truth", "calib")


def holds(topics: Iterable[str]) -> str:
    """What a recording holds, for an error saying why nothing matched:
    ``sim/s01: imu (foot_right, thigh_right), skeleton (kinect0), diag (...)``."""
    kinds: dict[str, dict[str, set[str]]] = {}
    other: set[str] = set()
    for t in topics:
        parts = t.split("/")
        if len(parts) >= 5 and parts[0] == "jf":
            subject = kinds.setdefault(f"{parts[1]}/{parts[2]}", {})
            subject.setdefault(parts[3], set()).add(parts[4])
        else:
            other.add(t)
    out = []
    for who, by_kind in sorted(kinds.items()):
        order = sorted(by_kind, key=lambda k: (*_DATA_KINDS, k).index(k))
        listed = [f"{k} ({', '.join(sorted(by_kind[k]))})" for k in order]
        out.append(f"{who}: {', '.join(listed)}")
    if other:
        out.append(f"other keys: {', '.join(sorted(other)[:8])}")
    return "; ".join(out) or "no messages"


@contextlib.contextmanager
def quiet_rerun() -> Iterator[None]:
    """rerun's anonymous usage analytics off for the command (rerun 0.41 has no
    other per-process switch than ``CI``; ``FORCE_RERUN_ANALYTICS`` wins over it)."""
    if os.environ.get("FORCE_RERUN_ANALYTICS") or "CI" in os.environ:
        yield
        return
    os.environ["CI"] = "1"
    try:
        yield
    finally:
        os.environ.pop("CI", None)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(
        prog="jointflow",
        description="Joint angles from wearable inertial sensors, calibrated online by a "
        "skeleton camera, over Eclipse Zenoh.",
        epilog="-v (more logging) and --force (replace outputs) go anywhere on the line.",
    )
    parser.add_argument("--version", action="version", version=f"jointflow {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers = {}
    for name, (_, help_text) in COMMANDS.items():
        subparsers[name] = sub.add_parser(name, help=help_text, description=help_text)
        subparsers[name].add_argument(
            "-v", "--verbose", action="count", default=argparse.SUPPRESS, help="more logging"
        )
    return parser, subparsers


def _load(name: str) -> object | None:
    module_name = COMMANDS[name][0]
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name is not None and module_name.startswith(e.name):
            return None  # the command's module is not delivered yet
        raise


def _global_flags(argv: list[str]) -> tuple[list[str], int, bool]:
    """``argv`` without ``-v``/``-vv``/``--verbose`` and ``--force`` (before a
    ``--``), with how many ``-v`` and whether ``--force`` were given."""
    rest: list[str] = []
    verbose, force = 0, False
    for i, a in enumerate(argv):
        if a == "--":
            rest += argv[i:]
            break
        if a == "--verbose" or (len(a) > 1 and a.startswith("-") and set(a[1:]) == {"v"}):
            verbose += 1 if a == "--verbose" else len(a) - 1
        elif a == "--force":
            force = True
        else:
            rest.append(a)
    return rest, verbose, force


def main(argv: Sequence[str] | None = None) -> int:
    argv, verbose, force = _global_flags(list(sys.argv[1:] if argv is None else argv))
    parser, subparsers = build_parser()
    # Only the chosen command's module is imported and adds its arguments.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    module = None
    if chosen in COMMANDS:
        module = _load(chosen)
        if module is None:
            print(f"jointflow {chosen}: not delivered yet in this version", file=sys.stderr)
            return 2
        add = getattr(module, f"add_{chosen}_arguments", None) or module.add_arguments  # type: ignore[attr-defined]
        add(subparsers[chosen])
        if any(fa.role in ("output", "folder") for fa in FILES.get(chosen, ())):
            subparsers[chosen].add_argument(
                "--force", action="store_true", help="replace outputs that exist"
            )
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    args.verbose = verbose
    args.force = force
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    run = getattr(module, f"{args.command}_main", None) or module.main  # type: ignore[attr-defined]
    created: list[tuple[Path, bool]] = []
    ok = False
    try:
        created = _check_files(args.command, args, subparsers[args.command])
        with quiet_rerun():
            code = int(run(args) or 0)
        ok = code == 0
        return code
    except KeyboardInterrupt:
        return 130
    except UserError as e:
        print(f"jointflow {args.command}: {_one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"jointflow {args.command}: {_one_line(e)}", file=sys.stderr)
        return 2
    except (ValueError, msgspec.DecodeError) as e:
        # Bad configuration values surface as ValueError from the loaders.
        if args.verbose:
            raise
        print(f"jointflow {args.command}: {_one_line(e)}", file=sys.stderr)
        return 2
    finally:
        if not ok:
            for path, is_folder in created:
                with contextlib.suppress(OSError):
                    shutil.rmtree(path) if is_folder else path.unlink()


def _one_line(e: BaseException) -> str:
    if isinstance(e, OSError) and e.filename:
        if isinstance(e, FileNotFoundError):
            return f"{e.filename}: no such file"
        return f"{e.filename}: {e.strerror or type(e).__name__}"
    return " ".join(str(e).split()) or type(e).__name__


if __name__ == "__main__":
    # ``python -m pipeline.cli`` runs this file as __main__, a second copy of
    # the module: call the real one, so that its UserError is the one raised.
    from pipeline.cli import main as _main

    sys.exit(_main())
