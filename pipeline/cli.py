"""The ``jointflow`` command line (docs/contract.md §5).

Each subcommand lives in its own module, imported only when it runs (so
``jointflow --help`` is fast and an optional camera backend is imported only
when chosen). A command module provides ``add_arguments(parser)`` and
``main(args) -> int``.

Errors: a user error (``UserError``, a missing file, a bad value) ends with a
one-line reason on stderr and exit code 2; a bug shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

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
    "recover": ("apps.recover", "make a recording cut short (kill -9, disk full) whole"),
    "import": ("apps.importers", "convert a public dataset (UTD-MHAD, BROAD) to MCAP"),
    "imu": ("drivers.imu", "inertial unit driver (serial port)"),
    "camera": ("drivers.camera", "skeleton camera driver (simulator, file, device)"),
    "sim": ("drivers.sim.device", "simulated devices (an IMU behind a pseudo-terminal)"),
    "view": ("operators.viewer", "live or recorded 3D view and curves (rerun)"),
    "report": ("apps.report", "HTML session report with range of motion"),
    "bench": ("apps.bench", "benchmarks: accuracy, real, pipeline, load"),
}


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(
        prog="jointflow",
        description="Joint angles from wearable inertial sensors, calibrated online by a "
        "skeleton camera, over Eclipse Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"jointflow {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers = {}
    for name, (_, help_text) in COMMANDS.items():
        subparsers[name] = sub.add_parser(name, help=help_text, description=help_text)
    return parser, subparsers


def _load(name: str) -> object | None:
    module_name = COMMANDS[name][0]
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name is not None and module_name.startswith(e.name):
            return None  # the command's module is not delivered yet
        raise


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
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
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    run = getattr(module, f"{args.command}_main", None) or module.main  # type: ignore[attr-defined]
    try:
        return int(run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (UserError, FileNotFoundError, IsADirectoryError, PermissionError) as e:
        print(f"jointflow {args.command}: {_one_line(e)}", file=sys.stderr)
        return 2
    except (ValueError, msgspec.DecodeError) as e:
        # Bad configuration values surface as ValueError from the loaders.
        if args.verbose:
            raise
        print(f"jointflow {args.command}: {_one_line(e)}", file=sys.stderr)
        return 2


def _one_line(e: BaseException) -> str:
    if isinstance(e, FileNotFoundError) and e.filename:
        return f"no such file: {e.filename}"
    return " ".join(str(e).split()) or type(e).__name__


if __name__ == "__main__":
    # ``python -m pipeline.cli`` runs this file as __main__, a second copy of
    # the module: call the real one, so that its UserError is the one raised.
    from pipeline.cli import main as _main

    sys.exit(_main())
