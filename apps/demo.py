"""``jointflow demo``: the main job on one machine, in one command.

Simulated inertial units (drivers/sim) write binary frames (or CSV lines) to
real pseudo-terminal serial ports in real time; one IMU driver per unit reads
its port, exactly as it would read a USB adapter. A simulated camera publishes
skeletons (at their arrival times, stamped with their capture times) for the
first half of the session, then goes away (its liveliness token with it). The
estimation operator, the recorder (``DIR/session.mcap``) and a status sink run
on the same isolated zenoh session: no router, no configuration, nothing on
the network.

The fused angle of every joint is compared with the simulated truth as it
comes (``Accuracy``), while the camera was present and after it had gone; at
the end (or at once on SIGINT/SIGTERM) that summary and the next commands to
try are printed. The live status is one line redrawn in place on
a terminal (cut to its width), a plain line every few seconds otherwise (a
log file). ``--out`` holding an earlier demo's recording is replaced only
with ``--force``; the calibration an earlier demo stored there
(``DIR/state/calib``) is the one this demo starts from, and it says so.
"""

from __future__ import annotations

import argparse
import heapq
import json
import logging
import math
import os
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from operator import itemgetter
from pathlib import Path
from typing import Any, TypeVar

import msgspec
import numpy as np

from drivers.imu import ImuDriver, ImuParams
from drivers.sim import TASKS, Options, SessionPlan, plan, windows
from drivers.sim.device import Chunk, PtyDevice, render
from operators.estimation import EstimationCore
from operators.recorder import Recorder, config_metadata, format_recording, lost, not_sent
from operators.viewrelay import ViewRelayCore, ViewRelayParams
from pipeline import cpus, keys
from pipeline import session as session_file
from pipeline.adapter import Node, stop_on_signals
from pipeline.bus import BusOptions, add_bus_arguments, options_from_args
from pipeline.core import Core, Input, Outputs, SourceIO
from pipeline.mcap_io import ChannelStats
from pipeline.messages import (
    CalibState,
    ImuBatch,
    ImuSample,
    JointAngle,
    JointAngleBatch,
    Message,
    OperatorDiag,
    decoder,
)

CAMERA_OPERATOR = "camera"
#: the simulated session is evaluated this many seconds at a time, as it plays
WINDOW_S = 2.0
T = TypeVar("T")


class Scheduled(Core):
    """A source that publishes messages ``(due_ns, key, msg)`` at their due
    wall-clock times.

    The simulated camera and the simulated truth are such sources: what the
    simulator evaluates, window by window as the session plays (``items`` in
    due order, on ``keys``), played in real time, ``offset_ns`` late (the
    demo's set-up took longer than the lead it had: every time, due and
    ``t_ns``, moves by it, so that nothing comes in a burst). Without
    ``keys``, ``items`` is everything at once, in any order.
    """

    def __init__(
        self,
        name: str,
        items: Iterable[tuple[int, str, Message]],
        *,
        keys: Sequence[str] | None = None,
        offset_ns: int = 0,
    ) -> None:
        super().__init__(name)
        if keys is None:
            items = sorted(items, key=itemgetter(0))
            keys = sorted({key for _, key, _ in items})
        self.keys = list(keys)
        self.items = iter(items)
        self.next: tuple[int, str, Message] | None = None  # due, not yet published
        self.sent = 0
        self.offset_ns = offset_ns

    def outputs(self) -> Sequence[str]:
        return self.keys

    def run(self, io: SourceIO) -> None:
        offset = self.offset_ns
        while True:
            if self.next is None:
                self.next = next(self.items, None)
                if self.next is None:
                    return
            due_ns, key, msg = self.next
            delay = (due_ns + offset - time.time_ns()) * 1e-9
            if delay > 0 and io.stop.wait(delay):
                return
            if io.stopped:
                return
            io.publish(key, msg if not offset else _later(msg, offset))
            self.next = None
            self.sent += 1


def _later(msg: Message, offset_ns: int) -> Message:
    """``msg`` (a frame, a truth angle) stamped ``offset_ns`` later."""
    return msgspec.structs.replace(msg, t_ns=msg.t_ns + offset_ns)


class Status(Core):
    """Newest fused angle and mode per joint, and sample counts per unit."""

    def __init__(self, name: str, site: str, subject: str) -> None:
        super().__init__(name)
        self.prefix = keys.prefix(site, subject)
        self.counts: Counter[str] = Counter()
        self.angle_deg: dict[str, float] = {}
        self.mode: dict[str, str] = {}

    def inputs(self) -> Sequence[Input]:
        return [
            Input(f"{self.prefix}/imu/*", None, rate_check=True),
            Input(keys.batch(f"{self.prefix}/imu/*"), ImuBatch, optional=True, rate_check=True),
            Input(f"{self.prefix}/angle/*/fused", JointAngle, queue="latest"),
            Input(f"{self.prefix}/calib/*", CalibState, queue="latest"),
            Input(f"{self.prefix}/diag/estimation", OperatorDiag, queue="latest"),
        ]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if isinstance(msg, JointAngle):
            self.angle_deg[msg.joint] = math.degrees(msg.angle_rad)
        elif isinstance(msg, CalibState):
            self.mode[msg.joint] = msg.mode
        elif isinstance(msg, OperatorDiag):  # a joint that stopped says so at once
            for note in msg.notes:
                if note.startswith("stopped/"):
                    self.mode[note.removeprefix("stopped/")] = "STOPPED"
        elif isinstance(msg, ImuBatch):
            self.counts[msg.unit] += len(msg.ts_ns)
        else:
            self.counts[key.rsplit("/", 1)[-1]] += 1
        return ()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--duration",
        type=float,
        default=60.0,
        metavar="S",
        help="session length in seconds (default: 60)",
    )
    parser.add_argument("--task", choices=TASKS, default="sit_to_stand")
    parser.add_argument(
        "--out",
        default="out/demo",
        metavar="DIR",
        help="where session.mcap and session.toml go (default: out/demo)",
    )
    parser.add_argument("--summary-json", metavar="FILE", help="write the accuracy summary")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--camera-until",
        type=float,
        default=None,
        metavar="S",
        help="the camera leaves at this time (default: half the session)",
    )
    parser.add_argument(
        "--format",
        choices=["binary", "csv"],
        default="binary",
        help="what the simulated units send over the serial ports",
    )
    parser.add_argument(
        "--batch-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="the IMU drivers publish ImuBatch of MS ms on imu/{unit}/batch (default 0: "
        "one ImuSample per sample)",
    )
    parser.add_argument("--quiet", action="store_true", help="no live status line")
    cpus.add_argument(parser, "all", "all-but-last to watch it live on a small machine")
    add_bus_arguments(parser)
    parser.epilog = (
        "By default the demo talks to nobody (an isolated session). To watch it live: "
        "jointflow demo --listen tcp/127.0.0.1:7447 --cpus all-but-last, then jointflow "
        "view --connect tcp/127.0.0.1:7447 (which keeps to the last CPU)."
    )


def main(args: argparse.Namespace) -> int:
    if not args.duration > 0:
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    if args.cpus != "all":
        print(f"demo: {cpus.place(args.cpus)}", file=sys.stderr)
    camera_until = args.duration / 2 if args.camera_until is None else args.camera_until
    stop = threading.Event()
    stop_on_signals(stop)
    summary = run(
        task=args.task,
        duration_s=args.duration,
        out=Path(args.out),
        seed=args.seed,
        camera_until_s=camera_until,
        fmt=args.format,
        batch_ms=args.batch_ms,
        stop=stop,
        status=not args.quiet,
        bus=options_from_args(args),
    )
    print(format_summary(summary))
    if args.summary_json:
        Path(args.summary_json).write_text(json.dumps(summary, indent=2) + "\n")
    print(next_commands(Path(summary["recording"])))
    # Everything is closed (the recording, the session, the devices), as in
    # pipeline/up.py: the interpreter's teardown only frees numba's objects
    # and joins zenoh's and the windows' threads, and once in about twenty
    # SIGTERMs under a full test run it did not end within 30 s.
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def next_commands(recording: Path) -> str:
    folder = recording.parent
    return "\n".join(
        [
            "next:",
            f"  jointflow report {recording} -o {folder / 'report'}   "
            "# the session report (open report.html)",
            f"  jointflow view {recording}   # the 3D view and the curves (rerun)",
            f"  jointflow process {recording} -o {folder / 'processed.mcap'}   "
            "# the estimation again, offline",
        ]
    )


def run(
    *,
    task: str,
    duration_s: float,
    out: Path,
    seed: int = 1,
    camera_until_s: float,
    fmt: str = "binary",
    batch_ms: float = 0.0,
    stop: threading.Event | None = None,
    status: bool = False,
    bus: BusOptions | None = None,
) -> dict[str, Any]:
    """Run the demo; returns the summary (also usable from tests and benchmarks)."""
    stop = stop or threading.Event()
    out.mkdir(parents=True, exist_ok=True)
    earlier = sorted((out / "state" / "calib").glob("*/*.json"))
    if earlier:
        print(
            f"demo: starting from the calibration an earlier demo stored in "
            f"{out / 'state' / 'calib'} ({', '.join(p.stem for p in earlier)}); "
            f"delete {out / 'state'} for a fresh start",
            file=sys.stderr,
        )
    lead_ns = 500_000_000  # time to open ports and sessions before the first sample
    t0_ns = time.time_ns() + lead_ns
    sim = plan(task, seed, duration_s, Options(camera_until_s=camera_until_s, start_ns=t0_ns))  # type: ignore[arg-type]
    sess = msgspec.structs.replace(
        sim.session,
        supervisor=msgspec.structs.replace(sim.session.supervisor, camera_operator=CAMERA_OPERATOR),
    )
    (out / "session.toml").write_text(session_file.dumps(sess))
    site, subject = sess.site, sess.subject

    devices = {unit: PtyDevice() for unit in sess.units}
    node = Node(bus)
    recording = out / "session.mcap"
    recorder = Recorder(
        "recorder",
        out=recording,
        keyexprs=[keys.subject_all(site, subject)],
        metadata=lambda: config_metadata(
            dataflow=None,
            session=str(out / "session.toml"),
            tool="jointflow demo",
            keyexprs=[keys.subject_all(site, subject)],
        ),
        overwrite=True,
        rate_check=True,  # a flood on one key is shed, counted, not recorded
    )
    node.add(recorder, site=site, subject=subject)
    node.add(
        EstimationCore("estimation", sess, store_dir=str(out / "state" / "calib")),
        site=site,
        subject=subject,
    )
    # what a live viewer takes at display rate, instead of the full-rate keys
    view = ViewRelayCore("view-relay", site, subject, ViewRelayParams())
    node.add(view, site=site, subject=subject)
    watch = Status("status", site, subject)
    node.add(watch, site=site, subject=subject)
    for unit, device in devices.items():
        params = ImuParams(port=device.path, unit=unit, format=fmt, batch_ms=batch_ms)  # type: ignore[arg-type]
        node.add(
            ImuDriver(f"imu-{unit}", params, site=site, subject=subject), site=site, subject=subject
        )
    # A set-up that takes longer than the lead: rather than send what is
    # overdue in a burst (a 1200 s demo's first seconds: its summary said 42.9°
    # where every window after was under 1°), everything plays, and is
    # stamped, that much later.
    offset_ns = max(0, time.time_ns() + lead_ns - t0_ns)
    skeleton = keys.skeleton(site, subject, sim.camera_name)
    camera = node.add(
        Scheduled(
            CAMERA_OPERATOR,
            _ahead(
                [(arrival, skeleton, frame) for arrival, frame in sim.camera_window(t0, t1)]
                for t0, t1 in windows(duration_s, WINDOW_S)
            ),
            keys=[skeleton],
            offset_ns=offset_ns,
        ),
        site=site,
        subject=subject,
    )
    truth_keys = {joint: keys.truth(site, subject, joint) for joint in sess.joints}
    node.add(
        Scheduled(
            "truth", _truth(sim, truth_keys), keys=list(truth_keys.values()), offset_ns=offset_ns
        ),
        site=site,
        subject=subject,
    )
    t0_ns += offset_ns
    camera_gone_ns = t0_ns + int(camera_until_s * 1e9)
    accuracy = Accuracy("accuracy", sim, camera_gone_ns, offset_ns=offset_ns)
    node.add(accuracy, site=site, subject=subject)
    node.start()

    writer = threading.Thread(
        target=_write_devices, args=(sim, devices, fmt, seed, offset_ns, stop), daemon=True
    )
    writer.start()
    end_ns = t0_ns + int(duration_s * 1e9)
    camera_on = True
    line = StatusLine(sys.stderr)
    try:
        while not stop.is_set() and time.time_ns() < end_ns + 300_000_000:
            if camera_on and time.time_ns() >= camera_gone_ns:
                camera.stop()  # the camera leaves: frames stop and its token goes
                camera_on = False
            if status:
                line.show(status_text(watch, recorder, t0_ns, duration_s, camera_on))
            stop.wait(0.25)
    finally:
        stop.set()
        writer.join(2.0)
        node.stop(timeout=3.0)
        for device in devices.values():
            device.close()
        if status:
            line.end()
    if recorder.error is not None:
        raise recorder.error
    print(format_recording(recorder.stats), file=sys.stderr)
    return accuracy.summary(recording, recorder.stats)


def _ahead(windows: Iterator[list[T]]) -> Iterator[T]:
    """The items of every window in turn, the next window evaluated (in a
    thread) while this one plays: evaluating a window of a session does not
    hold up its messages (it held up a 10 s window's first samples 30-60 ms)."""
    with ThreadPoolExecutor(1) as pool:
        upcoming = pool.submit(next, windows, None)
        while (items := upcoming.result()) is not None:
            upcoming = pool.submit(next, windows, None)
            yield from items


def _truth(sim: SessionPlan, truth_keys: dict[str, str]) -> Iterator[tuple[int, str, JointAngle]]:
    """Every joint's truth, in time order."""

    def window(t0: float, t1: float) -> list[tuple[int, str, JointAngle]]:
        due = [
            (a.t_ns, key, a) for j, key in truth_keys.items() for a in sim.truth_window(j, t0, t1)
        ]
        return sorted(due, key=itemgetter(0))

    return _ahead(window(t0, t1) for t0, t1 in windows(sim.duration_s, WINDOW_S))


def _write_devices(
    sim: SessionPlan,
    devices: dict[str, PtyDevice],
    fmt: str,
    seed: int,
    offset_ns: int,
    stop: threading.Event,
) -> None:
    """All units' frames, merged in time order, each written at its sample
    time (``offset_ns`` later), evaluated and rendered window by window as
    they are due rather than all first (the render of a long session took
    seconds: the start-up burst; its simulation, memory)."""

    def samples(unit: str) -> Iterator[ImuSample]:
        return _ahead(sim.imu_window(unit, t0, t1) for t0, t1 in windows(sim.duration_s, WINDOW_S))

    def stream(n: int, unit: str) -> Iterator[tuple[int, int, str, Chunk]]:
        for c in render(samples(unit), fmt=fmt, unit_number=n, seed=seed + n):  # type: ignore[arg-type]
            yield c.t_ns, n, unit, c

    streams = [stream(n, unit) for n, unit in enumerate(devices)]
    for t_ns, _, unit, chunk in heapq.merge(*streams, key=itemgetter(0, 1)):
        delay = (t_ns + offset_ns - time.time_ns()) * 1e-9
        if delay > 0 and stop.wait(delay):
            return
        devices[unit].write(chunk.data)


class StatusLine:
    """A live status on ``stream``: on a terminal one line redrawn in place,
    cut to the terminal's width; otherwise (a pipe, a log file) a plain line
    every ``period_s``."""

    def __init__(self, stream: Any, *, period_s: float = 5.0) -> None:
        self.stream = stream
        self.tty = stream.isatty()
        self.period_s = period_s
        self._next = 0.0

    def width(self) -> int:
        try:
            return os.get_terminal_size(self.stream.fileno()).columns
        except (OSError, ValueError):
            return 80

    def show(self, text: str) -> None:
        if self.tty:
            w = max(20, self.width() - 1)  # the last column would wrap on some terminals
            self.stream.write("\r" + text[:w].ljust(w))
            self.stream.flush()
        elif time.monotonic() >= self._next:
            self._next = time.monotonic() + self.period_s
            print(text, file=self.stream, flush=True)

    def end(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


MODE_WORDS = {"calibrating": "with camera", "inertial": "sensors only"}


def status_text(
    watch: Status, recorder: Recorder, t0_ns: int, duration_s: float, camera_on: bool
) -> str:
    """Most important first (a narrow terminal cuts the end): time, camera,
    the joints' angles, loss, the units' rates."""
    elapsed = max(0.0, (time.time_ns() - t0_ns) * 1e-9)
    stats = recorder.stats
    dropped = not_sent(stats)
    cam = "camera present" if camera_on else "camera gone"
    if dropped:
        cam += f" ({dropped} frames not sent)"
    joints = "  ".join(
        f"{j} {a:5.1f}° {MODE_WORDS.get(watch.mode.get(j, ''), watch.mode.get(j, '?'))}"
        for j, a in sorted(watch.angle_deg.items())
    )
    rates = " ".join(
        f"{u} {n / max(elapsed, 1e-3):.0f} Hz" for u, n in sorted(watch.counts.items())
    )
    return f"{elapsed:4.0f}/{duration_s:.0f} s  {cam}  {joints}  lost {lost(stats)}  {rates}"


class Accuracy(Core):
    """Every fused angle against the simulator's exact truth as it comes, with
    and without the camera (``camera_gone_ns``; the session played
    ``offset_ns`` after the simulation's times). Comparing as the session runs
    makes the summary ready at its end, however long: reading the recording
    back after the signal took 1 s per 20 s of session. What cannot be used (a
    joint the session does not have, a payload that does not decode) is
    counted, not a crash (issue 21)."""

    #: fused angles of a joint compared at once (the truth evaluated for all)
    CHUNK = 256

    def __init__(
        self, name: str, sim: SessionPlan, camera_gone_ns: int, *, offset_ns: int = 0
    ) -> None:
        super().__init__(name)
        self.sim, self.camera_gone_ns, self.offset_ns = sim, camera_gone_ns, offset_ns
        self.prefix = keys.prefix(sim.session.site, sim.session.subject)
        self.counts: Counter[str] = Counter()
        #: per joint: the times (ns) and angles (rad) not yet compared
        self.pending: dict[str, tuple[list[int], list[float]]] = {}
        #: per joint, with and without the camera: sum of squared errors (deg²), count
        self.sums: dict[str, tuple[list[float], list[float]]] = {}
        self._decode = decoder(JointAngle).decode
        self._decode_batch = decoder(JointAngleBatch).decode

    def inputs(self) -> Sequence[Input]:
        fused = f"{self.prefix}/angle/*/fused"
        return [
            Input(fused, None, rate_check=True),
            Input(keys.batch(fused), None, optional=True, rate_check=True),
        ]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        try:
            if key.endswith("/batch"):
                angles: Iterable[JointAngle] = self._decode_batch(msg).items()
            else:
                angles = [self._decode(msg)]
        except msgspec.DecodeError:
            self.counts["(undecodable)"] += 1
            return ()
        known = self.sim.session.joints
        for a in angles:
            if a.joint not in known:
                self.counts["(other)"] += 1
                continue
            t_ns, angle_rad = self.pending.setdefault(a.joint, ([], []))
            t_ns.append(a.t_ns)
            angle_rad.append(a.angle_rad)
            if len(t_ns) >= self.CHUNK:
                self._compare(a.joint)
        return ()

    def _compare(self, joint: str) -> None:
        t_ns, angle_rad = (np.array(x) for x in self.pending.pop(joint))
        sq = np.degrees(angle_rad - self.sim.truth_at(joint, t_ns - self.offset_ns)) ** 2
        present = t_ns < self.camera_gone_ns
        with_cam, without = self.sums.setdefault(joint, ([0.0, 0.0], [0.0, 0.0]))
        for sums, part in ((with_cam, present), (without, ~present)):
            sums[0] += float(sq[part].sum())
            sums[1] += int(part.sum())

    def summary(self, recording: Path, stats: dict[str, ChannelStats]) -> dict[str, Any]:
        """Fused RMSE per joint, with and without the camera, and what the
        recording holds per kind (``stats``: the recorder's)."""
        for joint in list(self.pending):
            self._compare(joint)
        counts: Counter[str] = Counter()
        for topic, s in stats.items():  # a message on the bare subject key too
            parts = topic.split("/")
            counts[parts[3] if len(parts) > 3 else "(other)"] += s.messages + s.invalid
        counts.update(self.counts)

        def rmse(sums: list[float]) -> float:
            return round(math.sqrt(sums[0] / sums[1]), 3) if sums[1] else math.nan

        joints = {
            joint: {
                "rmse_with_camera_deg": rmse(w),
                "rmse_without_camera_deg": rmse(wo),
                "samples": int(w[1] + wo[1]),
            }
            for joint, (w, wo) in sorted(self.sums.items())
        }
        return {"recording": str(recording), "messages": dict(counts), "joints": joints}


def format_summary(summary: dict[str, Any]) -> str:
    lines = [
        f"recording: {summary['recording']}",
        "fused angle vs simulated truth (RMSE, degrees):",
        f"  {'joint':28s} {'camera present':>15s} {'camera gone':>12s}",
    ]
    for joint, s in summary["joints"].items():
        lines.append(
            f"  {joint:28s} {s['rmse_with_camera_deg']:15.2f} {s['rmse_without_camera_deg']:12.2f}"
        )
    return "\n".join(lines)
