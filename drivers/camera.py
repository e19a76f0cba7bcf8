"""Skeleton camera driver: a source of ``SkeletonFrame``.

Output: ``jf/{site}/{subject}/skeleton/{camera}`` — SkeletonFrame (``t_ns`` the
capture time on the shared clock, joints in metres in the camera frame, named
as the 20 joints of the Kinect v1 skeleton, docs/contract.md §3). The adapter
declares the liveliness token ``alive/{operator}`` (operator name default
``camera``) and keeps it while the camera runs, person or not.

Sources (``--source``):

* ``sim``: the camera of the motion simulator (drivers/sim), in real time:
  each frame is published at its simulated arrival time (capture time plus the
  camera's latency), its ``t_ns`` the capture time, shifted to now.
* ``file``: JSON lines of SkeletonFrame, replayed with their original timing
  (the intervals of ``t_ns``), shifted to now unless ``--keep-time``. A line
  with no joints is a capture without a person; a line that does not decode is
  counted (``bad_line``) and skipped.
* ``azure-kinect``: Azure Kinect body tracking through pykinect-azure (the
  optional extra ``jointflow[azure-kinect]``), imported only when chosen.

When the person is lost (a capture without a body, or no frame for
``lost_after_s``) nothing is published; ``notes()`` (so ``diag/{operator}``)
says ``person = lost`` and counts the losses; the liveliness token stays.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import msgspec

from pipeline import keys
from pipeline.core import Context, Core, Fatal, SourceIO
from pipeline.messages import SkeletonFrame, decoder

log = logging.getLogger(__name__)

Source = Literal["sim", "file", "azure-kinect"]

# One event of a backend: when to publish it, on the backend's own clock in ns
# (None: now), and the frame, or None for a capture in which no person was seen.
Event = tuple[int | None, SkeletonFrame | None]


class CameraParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    source: Source
    camera: str = "kinect0"
    file: str | None = None
    keep_time: bool = False
    speed: float = 1.0
    loop: bool = False
    task: str = "squat"
    seed: int = 0
    duration_s: float = 120.0
    #: sim: the camera sees the person only until then (None: all along)
    camera_until_s: float | None = None
    #: sim: where the simulated session starts on the shared clock (ns). A camera
    #: (re)started later joins the session where it is now, as a real camera
    #: sees the person where they are; None: the session starts when it does.
    start_ns: int | None = None
    #: no frame for this long: the person is lost
    lost_after_s: float = 0.5
    device_index: int = 0

    def __post_init__(self) -> None:
        keys.chunk(self.camera, "camera")
        if self.source == "file" and not self.file:
            raise ValueError("camera source 'file' needs a file (--file F.jsonl)")
        if not 0.01 <= self.speed <= 100.0:
            raise ValueError(f"speed = {self.speed!r}: must be in 0.01..100")
        if not 0.05 <= self.lost_after_s <= 60.0:
            raise ValueError(f"lost_after_s = {self.lost_after_s!r}: must be in 0.05..60")
        if self.duration_s <= 0:
            raise ValueError(f"duration_s = {self.duration_s!r}: must be > 0")


class CameraDriver(Core):
    """Publishes the frames of one backend; tracks whether a person is seen."""

    def __init__(self, name: str, params: CameraParams, *, site: str, subject: str) -> None:
        super().__init__(name)
        self.params = params
        self.site, self.subject = site, subject
        self.key = keys.skeleton(site, subject, params.camera)
        self.frames = 0
        self.person = "unknown"
        self.losses = 0
        self._last_frame_mono: float | None = None

    def outputs(self) -> Sequence[str]:
        return [self.key]

    def events(self, io: SourceIO) -> Iterator[Event]:
        p = self.params
        if p.source == "sim":
            return sim_events(p, site=self.site, subject=self.subject)
        if p.source == "file":
            assert p.file is not None
            return file_events(Path(p.file), p, io)
        return azure_kinect_events(p, io)

    def run(self, io: SourceIO) -> None:
        p = self.params
        start_mono, start_wall = time.monotonic(), time.time_ns()
        t0: int | None = None  # the backend's clock at the start
        anchored = p.source == "sim" and p.start_ns is not None
        if anchored:
            t0 = start_wall  # the backend's clock is the shared clock
        restamp = (p.source == "sim" and not anchored) or (p.source == "file" and not p.keep_time)
        for due, frame in self.events(io):
            if due is not None:
                if anchored and due < start_wall:
                    continue  # already past when this camera started
                if t0 is None:
                    t0 = due
                if not self._wait_until(start_mono + (due - t0) * 1e-9 / p.speed, io):
                    break
            if io.stopped:
                break
            if frame is None or not frame.joints:
                self._lost("no person in the capture")
                continue
            if restamp and t0 is not None:
                t_ns = start_wall + round((frame.t_ns - t0) / p.speed)
                frame = msgspec.structs.replace(frame, t_ns=t_ns)
            if frame.camera != p.camera:
                frame = msgspec.structs.replace(frame, camera=p.camera)
            if self.person != "present":
                log.info("%s: person seen", self.name)
            self.person = "present"
            self._last_frame_mono = time.monotonic()
            self.frames += 1
            io.publish(self.key, frame)
        # The source ended (file, simulation): keep the liveliness until stopped.
        while not io.stopped and not io.stop.wait(0.1):
            self._check_timeout()

    def _wait_until(self, due_mono: float, io: SourceIO) -> bool:
        while True:
            self._check_timeout()
            delay = due_mono - time.monotonic()
            if delay <= 0:
                return True
            if io.stop.wait(min(delay, 0.05)):
                return False

    def _check_timeout(self) -> None:
        last = self._last_frame_mono
        if (
            self.person == "present"
            and last is not None
            and time.monotonic() - last > self.params.lost_after_s
        ):
            self._lost(f"no frame for {self.params.lost_after_s} s")

    def _lost(self, why: str) -> None:
        if self.person != "lost":
            self.losses += 1
            log.warning("%s: person lost (%s)", self.name, why)
        self.person = "lost"

    def notes(self) -> dict[str, str]:
        out = {
            "source": self.params.source,
            "person": self.person,
            "person_losses": str(self.losses),
            "frames": str(self.frames),
        }
        if self._last_frame_mono is not None:
            out["last_frame_age_s"] = f"{time.monotonic() - self._last_frame_mono:.2f}"
        return out


#: the simulated session is evaluated this many seconds at a time
SIM_WINDOW_S = 10.0


# -- backends --------------------------------------------------------------------


def sim_events(p: CameraParams, *, site: str, subject: str) -> Iterator[Event]:
    """The simulator's camera frames, due at their simulated arrival times."""
    from drivers.sim import TASKS, Options, plan, windows

    task = next((t for t in TASKS if t == p.task), None)
    if task is None:
        raise ValueError(f"task {p.task!r}: one of {', '.join(TASKS)}")
    anchor: dict[str, Any] = {} if p.start_ns is None else {"start_ns": p.start_ns}
    # planned, then evaluated a window at a time: memory bounded by the window
    sim = plan(
        task,
        p.seed,
        p.duration_s,
        Options(
            camera_until_s=p.camera_until_s,
            site=site,
            subject=subject,
            camera_name=p.camera,
            **anchor,
        ),
    )
    loops = 0
    while True:
        base = loops * round(p.duration_s * 1e9)
        for t0, t1 in windows(p.duration_s, SIM_WINDOW_S):
            for arrival, frame in sim.camera_window(t0, t1):
                yield arrival + base, msgspec.structs.replace(frame, t_ns=frame.t_ns + base)
        loops += 1
        if not p.loop:
            return


def file_events(path: Path, p: CameraParams, io: SourceIO) -> Iterator[Event]:
    """JSON lines of SkeletonFrame, due at their capture times (original intervals)."""
    dec = decoder(SkeletonFrame)
    if not path.is_file():
        raise FileNotFoundError(2, "No such file", str(path))
    base = 0
    while True:
        first: int | None = None
        last = 0
        with path.open("rb") as f:
            for lineno, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    frame = dec.decode(line)
                except msgspec.DecodeError as e:
                    io.bad["bad_line"] += 1
                    if io.bad["bad_line"] <= 5:
                        log.warning("%s:%d: %s", path, lineno, e)
                    continue
                if first is None:
                    first = frame.t_ns
                if frame.t_ns < last:
                    io.bad["time_backwards"] += 1
                    continue
                last = frame.t_ns
                if base:
                    frame = msgspec.structs.replace(frame, t_ns=frame.t_ns + base)
                yield frame.t_ns, frame
        if not p.loop or first is None:
            return
        base += last - first + 33_000_000


# Kinect v1 joint names <- Azure Kinect body tracking joints (K4ABT_JOINT_*).
K4ABT_TO_V1 = {
    "hip_center": 0,  # PELVIS
    "spine": 1,  # SPINE_NAVEL
    "shoulder_center": 3,  # NECK (v1's shoulder centre sits at the base of the neck)
    "head": 26,
    "shoulder_left": 5,
    "elbow_left": 6,
    "wrist_left": 7,
    "hand_left": 8,
    "shoulder_right": 12,
    "elbow_right": 13,
    "wrist_right": 14,
    "hand_right": 15,
    "hip_left": 18,
    "knee_left": 19,
    "ankle_left": 20,
    "foot_left": 21,
    "hip_right": 22,
    "knee_right": 23,
    "ankle_right": 24,
    "foot_right": 25,
}
# K4ABT_JOINT_CONFIDENCE_NONE, LOW, MEDIUM, HIGH
CONFIDENCE = (0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0)


def azure_kinect_events(p: CameraParams, io: SourceIO) -> Iterator[Event]:
    """Azure Kinect body tracking (pykinect-azure): the first body of each capture.

    Capture time: the depth image's host timestamp (CLOCK_MONOTONIC when the
    image came off USB) moved onto the shared clock; if the SDK does not give
    it, the device timestamp mapped by drivers.clock against arrival times.
    """
    from drivers.clock import ClockMapper

    try:
        import pykinect_azure as pykinect
    except ImportError:
        raise Fatal(
            "the azure-kinect camera needs pykinect-azure and the Azure Kinect SDKs: "
            "pip install 'jointflow[azure-kinect]'"
        ) from None
    try:
        pykinect.initialize_libraries(track_body=True)
        config = pykinect.default_configuration
        config.color_resolution = pykinect.K4A_COLOR_RESOLUTION_OFF
        config.depth_mode = pykinect.K4A_DEPTH_MODE_NFOV_UNBINNED
        device = pykinect.start_device(device_index=p.device_index, config=config)
        tracker = pykinect.start_body_tracker()
    except Exception as e:  # the SDK raises plain Exceptions or exits via VERIFY
        raise Fatal(f"no Azure Kinect with body tracking: {' '.join(str(e).split())}") from e
    clock = ClockMapper()
    mono_to_wall = time.time_ns() - time.monotonic_ns()
    seq = 0
    while not io.stopped:
        device.update()
        body_frame = tracker.update()
        arrival = time.time_ns()
        t_ns = _kinect_capture_ns(body_frame, mono_to_wall)
        if t_ns is None:
            t_ns = clock.map(int(body_frame.get_device_timestamp_usec()) * 1000, arrival)
        if t_ns is None or body_frame.get_num_bodies() < 1:
            yield None, None
            continue
        skeleton = body_frame.get_body_skeleton(0)
        joints: dict[str, tuple[float, float, float]] = {}
        confidence: dict[str, float] = {}
        for name, index in K4ABT_TO_V1.items():
            joint = skeleton.joints[index]
            xyz = joint.position.xyz
            joints[name] = (xyz.x / 1000.0, xyz.y / 1000.0, xyz.z / 1000.0)  # mm -> m
            level = int(joint.confidence_level)
            confidence[name] = CONFIDENCE[max(0, min(3, level))]
        seq += 1
        yield (
            None,
            SkeletonFrame(
                t_ns=t_ns, seq=seq, camera=p.camera, joints=joints, confidence=confidence
            ),
        )


def _kinect_capture_ns(body_frame: Any, mono_to_wall: int) -> int | None:
    try:
        depth = body_frame.get_capture().get_depth_image_object()
        ts = int(depth.get_system_timestamp_nsec())
    except Exception:  # older pykinect-azure: no such accessors
        return None
    return ts + mono_to_wall if ts > 0 else None


# -- factory and command line ---------------------------------------------------------


def make(name: str, params: dict[str, Any], ctx: Context) -> CameraDriver:
    """Dataflow factory: ``kind = "camera"`` with CameraParams fields."""
    try:
        p = msgspec.convert(params, CameraParams)
    except msgspec.ValidationError as e:
        raise ValueError(f"operator {name}: {e}") from None
    if p.file is not None and not Path(p.file).is_absolute():
        p = msgspec.structs.replace(p, file=str(Path(ctx.base_dir) / p.file))
    return CameraDriver(name, p, site=ctx.site, subject=ctx.subject)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.bus import add_bus_arguments

    parser.add_argument("--source", choices=["sim", "file", "azure-kinect"], required=True)
    parser.add_argument("--site", required=True)
    parser.add_argument("--subject", required=True)
    parser.add_argument("--camera", default="kinect0", help="camera name (the key's last part)")
    parser.add_argument("--name", default="camera", help="operator name (default camera)")
    parser.add_argument("--file", metavar="F.jsonl", help="file: JSON lines of SkeletonFrame")
    parser.add_argument("--keep-time", action="store_true", help="file: keep the original t_ns")
    parser.add_argument("--speed", type=float, default=1.0, help="file/sim: replay speed")
    parser.add_argument("--loop", action="store_true", help="file/sim: start again at the end")
    parser.add_argument("--task", default="squat", help="sim: the simulated task")
    parser.add_argument("--seed", type=int, default=0, help="sim: seed")
    parser.add_argument("--duration", type=float, default=120.0, help="sim: seconds")
    parser.add_argument("--camera-until", type=float, help="sim: the camera leaves at (s)")
    parser.add_argument(
        "--start-ns",
        type=int,
        default=None,
        help="sim: the session's start on the shared clock (ns); a restarted camera rejoins it",
    )
    parser.add_argument("--device-index", type=int, default=0, help="azure-kinect: device")
    add_bus_arguments(parser)


def main(args: argparse.Namespace) -> int:
    from pipeline.adapter import Node, serve
    from pipeline.bus import options_from_args
    from pipeline.cli import UserError

    try:
        keys.prefix(args.site, args.subject)
        params = CameraParams(
            source=args.source,
            camera=args.camera,
            file=args.file,
            keep_time=args.keep_time,
            speed=args.speed,
            loop=args.loop,
            task=args.task,
            seed=args.seed,
            duration_s=args.duration,
            camera_until_s=args.camera_until,
            start_ns=args.start_ns,
            device_index=args.device_index,
        )
    except keys.KeyError_ as e:
        raise UserError(str(e)) from None
    if params.file is not None and not Path(params.file).is_file():
        raise UserError(f"no such file: {params.file}")
    if params.source == "azure-kinect":
        try:
            import pykinect_azure  # noqa: F401
        except ImportError:
            raise UserError(
                "--source azure-kinect needs pykinect-azure: pip install 'jointflow[azure-kinect]'"
            ) from None

    def build() -> CameraDriver:
        return CameraDriver(args.name, params, site=args.site, subject=args.subject)

    core = build()
    node = Node(options_from_args(args))
    node.add(core, site=args.site, subject=args.subject)
    node.start()
    log.info("publishing on %s", core.key)
    return serve(node)
