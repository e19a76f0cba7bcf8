"""``jointflow up DATAFLOW --machine NAME`` and ``jointflow validate DATAFLOW``.

``up`` runs the operators the dataflow gives one machine: by default all in
this process on one zenoh session (docs/contract.md §6). It builds (checks)
that machine's operators only; ``validate`` checks the whole file, where it is
written. An operator marked
``isolate = true`` runs in a child process of its own (``up --only NAME``),
connected to this process's session over loopback, and is started again with
back-off when it dies (the restart policy); an in-process operator that raises
is rebuilt from its checkpoint by the adapter. SIGINT/SIGTERM stop everything
in well under a second (children killed after STOP_WAIT_S), also when the
router is gone.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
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
    parser.add_argument("--standby", action="store_true", help=argparse.SUPPRESS)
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


def free_loopback_port() -> int:
    """A TCP port of 127.0.0.1 that was free a moment ago (the viewer's too)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


#: a child that ran HEALTHY_S was healthy: restarted at once when it dies; one
#: that dies sooner waits BACKOFF_S, doubled at each such crash up to
#: BACKOFF_MAX_S (a crash loop costs little)
BACKOFF_S = 0.1
BACKOFF_MAX_S = 5.0
HEALTHY_S = 10.0
#: how often up looks at its children (a dead one is seen within this)
POLL_S = 0.02
#: a child's spare is started this long after a new process: not beside its
#: start, which it would slow down (an estimation imports numba for seconds);
#: half a second after a spare took over
SPARE_AFTER_S = 10.0
#: on SIGTERM, the children have this long together to end before being killed
STOP_WAIT_S = 1.0


@dataclass
class Child:
    """An isolated operator in a process of its own, restarted with back-off.

    A spare process waits beside it (``--standby``: imported, its core built,
    no session yet), so that a restart is the spare opening its session, not
    a new interpreter importing everything (~1 s on a busy machine: what a
    killed recorder lost on top of what it had not flushed)."""

    name: str
    argv: list[str]
    proc: subprocess.Popen[bytes] | None = None
    spare: subprocess.Popen[bytes] | None = None
    #: the running one was started as a new process (not a spare that was ready)
    fresh: bool = True
    restarts: int = 0
    next_start: float = 0.0
    backoff_s: float = BACKOFF_S
    history: list[float] = field(default_factory=list)

    def poll(self, now: float) -> None:
        if self.proc is not None and self.proc.poll() is None:
            wait = SPARE_AFTER_S if self.fresh else 0.5
            if self.spare is None and now - self.history[-1] >= wait:
                self.spare = subprocess.Popen([*self.argv, "--standby"], stdin=subprocess.PIPE)
            return
        if self.proc is not None:
            delay = self.backoff_s
            if self.history and now - self.history[-1] >= HEALTHY_S:
                # it had been healthy: not a crash loop, back at once
                delay, self.backoff_s = 0.0, BACKOFF_S
            else:
                self.backoff_s = min(BACKOFF_MAX_S, self.backoff_s * 2)
            log.warning(
                "%s exited with %s; restarting in %.1f s", self.name, self.proc.returncode, delay
            )
            self.next_start = now + delay
            self.restarts += 1
            self.proc = None
        if now >= self.next_start:
            spare, self.spare = self.spare, None
            if spare is not None and spare.poll() is None and spare.stdin is not None:
                spare.stdin.write(b"go\n")
                spare.stdin.close()
                self.proc, self.fresh = spare, False
            else:
                self.proc, self.fresh = subprocess.Popen(self.argv), True
            if self.history:
                how = "a new process" if self.fresh else "its spare, ready"
                log.warning("%s restarted: pid %d, %s", self.name, self.proc.pid, how)
            self.history.append(now)

    def stop(self) -> None:
        if self.spare is not None:
            self.spare.kill()  # it holds nothing yet (no session, no file)
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)

    def wait(self, timeout: float) -> None:
        for proc in (self.proc, self.spare):
            if proc is None:
                continue
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def up_main(args: argparse.Namespace) -> int:
    if args.cpus != "all":
        print(f"up: {cpus.place(args.cpus)}", file=sys.stderr)  # children inherit it
    loaded = dataflow.load(args.dataflow)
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
    if args.only is None:
        # This machine's operators, the isolated ones too (a bad parameter is
        # refused here, not a child's crash loop); not the other machines'
        # (``validate``'s): the router imported the estimation's numba for that.
        built = zip(machine.operators, dataflow.build_machine(loaded, args.machine), strict=True)
        cores = [(op, core) for op, core in built if not op.isolate]
    else:  # the parent checked it
        cores = [(op, loaded.build(args.machine, op)) for op in local]

    children: list[Child] = []
    if isolated:
        # Isolated operators reach this process's session over loopback.
        if not bus.listen:
            bus = replace(bus, listen=(f"tcp/127.0.0.1:{free_loopback_port()}",))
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

    Path(loaded.context(args.machine, ops[0]).state_dir if ops else ".").mkdir(
        parents=True, exist_ok=True
    )
    if args.standby and not sys.stdin.readline():  # ready; "go", or the parent is gone
        return 0
    # Only now: until here SIGTERM ends the process at once (nothing is open
    # yet), where a handler would have let a child import numba for seconds.
    stop = threading.Event()
    stop_on_signals(stop)
    node = Node(bus)
    for op, core in cores:
        ctx = loaded.context(args.machine, op)
        node.add(
            core,
            site=ctx.site,
            subject=ctx.subject,
            factory=functools.partial(loaded.build, args.machine, op),
            restart=RestartPolicy(mode=op.restart),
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
            stop.wait(POLL_S)
    finally:
        for child in children:
            child.stop()
        node.stop()
        deadline = time.monotonic() + STOP_WAIT_S
        for child in children:
            child.wait(max(0.0, deadline - time.monotonic()))
    # Everything is closed (files, session, children). The interpreter's own
    # teardown frees numba's objects: 0.7-1.3 s of the exit here, for nothing.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
