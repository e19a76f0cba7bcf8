"""``jointflow up DATAFLOW --machine NAME`` and ``jointflow validate DATAFLOW``.

``up`` runs the operators the dataflow gives one machine: by default all in
this process on one zenoh session (docs/contract.md §6). An operator marked
``isolate = true`` runs in a child process of its own (``up --only NAME``),
connected to this process's session over loopback, and is started again with
back-off when it dies (the restart policy); an in-process operator that raises
is rebuilt from its checkpoint by the adapter. SIGINT/SIGTERM stop everything
within about a second, also when the router is gone.
"""

from __future__ import annotations

import argparse
import functools
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from pipeline import cpus, dataflow
from pipeline.adapter import Node, RestartPolicy, stop_on_signals
from pipeline.bus import add_bus_arguments, options_from_args

log = logging.getLogger(__name__)


def add_up_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataflow", help="DATAFLOW.toml")
    parser.add_argument("--machine", required=True, help="which machine of the file this is")
    parser.add_argument(
        "--only",
        metavar="OPERATOR",
        default=None,
        help="run just this operator (used for isolated operators' child processes)",
    )
    cpus.add_argument(parser, "all", "all-but-last beside a live viewer on a small machine")
    add_bus_arguments(parser)


def add_validate_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dataflow", help="DATAFLOW.toml")


def validate_main(args: argparse.Namespace) -> int:
    loaded = dataflow.load(args.dataflow)
    cores = dataflow.validate(loaded)
    for machine, built in cores.items():
        names = ", ".join(c.name for c in built) or "(none)"
        print(f"{machine}: {names}")
    print(f"{args.dataflow}: valid")
    return 0


def _free_loopback_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


#: an isolated operator's first restart waits this long; each crash soon after
#: a start doubles it, up to BACKOFF_MAX_S (a crash loop costs little)
BACKOFF_S = 0.1
BACKOFF_MAX_S = 5.0
#: a child that ran this long was healthy: its next restart waits BACKOFF_S again
HEALTHY_S = 10.0


@dataclass
class Child:
    """An isolated operator in a process of its own, restarted with back-off."""

    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    next_start: float = 0.0
    backoff_s: float = BACKOFF_S
    history: list[float] = field(default_factory=list)

    def poll(self, now: float) -> None:
        if self.proc is not None and self.proc.poll() is None:
            return
        if self.proc is not None:
            if self.history and now - self.history[-1] >= HEALTHY_S:
                self.backoff_s = BACKOFF_S  # it had recovered: not a crash loop
            log.warning(
                "%s exited with %s; restarting in %.1f s",
                self.name,
                self.proc.returncode,
                self.backoff_s,
            )
            self.next_start = now + self.backoff_s
            self.backoff_s = min(BACKOFF_MAX_S, self.backoff_s * 2)
            self.restarts += 1
            self.proc = None
        if now >= self.next_start:
            self.proc = subprocess.Popen(self.argv)
            self.history.append(now)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)

    def wait(self, timeout: float) -> None:
        if self.proc is None:
            return
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def up_main(args: argparse.Namespace) -> int:
    if args.cpus != "all":
        print(f"up: {cpus.place(args.cpus)}", file=sys.stderr)  # children inherit it
    loaded = dataflow.load(args.dataflow)
    dataflow.validate(loaded)
    machine = loaded.machine(args.machine)
    bus = loaded.bus(args.machine)
    cli_bus = options_from_args(args)
    if not cli_bus.isolated or cli_bus.mode != "peer":
        bus = cli_bus  # flags on the command line win over the file
    ops = [op for op in machine.operators if args.only in (None, op.name)]
    if args.only is not None and not ops:
        raise ValueError(f"machine {args.machine!r} has no operator {args.only!r}")
    local = ops if args.only else [op for op in ops if not op.isolate]
    isolated = [] if args.only else [op for op in ops if op.isolate]

    children: list[Child] = []
    if isolated:
        # Isolated operators reach this process's session over loopback.
        if not bus.listen:
            bus = replace(bus, listen=(f"tcp/127.0.0.1:{_free_loopback_port()}",))
        for op in isolated:
            argv = [
                sys.executable,
                "-m",
                "pipeline.cli",
                "up",
                str(loaded.path),
                "--machine",
                args.machine,
                "--only",
                op.name,
                "--connect",
                bus.listen[0],
            ]
            children.append(Child(op.name, argv))

    stop = threading.Event()
    stop_on_signals(stop)
    Path(loaded.context(args.machine, ops[0]).state_dir if ops else ".").mkdir(
        parents=True, exist_ok=True
    )
    node = Node(bus)
    for op in local:
        ctx = loaded.context(args.machine, op)
        policy = RestartPolicy(mode=op.restart)
        core = loaded.build(args.machine, op)
        node.add(
            core,
            site=ctx.site,
            subject=ctx.subject,
            factory=functools.partial(loaded.build, args.machine, op),
            restart=policy,
        )
    node.start()
    names = ", ".join(op.name for op in ops)
    print(f"jointflow up: {args.machine}: {names}", file=sys.stderr, flush=True)
    code = 0
    try:
        while not stop.is_set():
            now = time.monotonic()
            for child in children:
                child.poll(now)
            if node.failed:
                log.error("operator(s) failed for good: %s", ", ".join(h.name for h in node.failed))
                code = 1
                break
            stop.wait(0.1)
    finally:
        for child in children:
            child.stop()
        node.stop()
        for child in children:
            child.wait(1.0)
    return code
