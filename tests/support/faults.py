"""Helpers of the fault tests: a one-leg session, a simulated IMU source usable
from dataflow files (``kind = "tests.support.faults:swing"``), ``Rig``, a
real adapter on the test's session running the estimation and the recorder
(``LiveRig``: on the wall clock; both as fixtures in tests/support/fixtures.py),
and ``hub_flow`` / ``start_up``: one machine's dataflow under ``jointflow up``.

The source publishes ImuSample at ``rate_hz`` from a thigh swinging about the
hip (φ = A·sin 2πft), stamped with the wall clock plus ``offset_ms`` (a
simulated clock skew), ``seq`` from 0. The session estimates that thigh's
inclination (``thigh_right_incl``) from unit ``u1`` (x along the segment,
z anterior, y the joint axis, as drivers.sim's units).
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from operators.estimation import EstimationCore
from operators.recorder import Recorder
from pipeline import keys
from pipeline import session as session_file
from pipeline.adapter import Host, Node
from pipeline.core import Context, Core, Input, Outputs, SourceIO
from pipeline.messages import CalibState, ImuSample, JointAngle, SkeletonFrame, decode, encode
from tests.support import REPO, free_port, wait_for

G = 9.80665
JOINT = "thigh_right_incl"


def session_toml(site: str, subject: str, *, unit: str = "u1", extra: str = "") -> str:
    return f"""
site = "{site}"
subject = "{subject}"

[units.{unit}]
segment = "thigh_right"

[joints.{JOINT}]
kind = "inclination"
distal = "{unit}"
{extra}
"""


def one_leg_session(site: str, subject: str, **kw: Any) -> session_file.Session:
    return session_file.loads(session_toml(site, subject, **kw))


def swing_sample(t_ns: int, seq: int, unit: str, t_s: float, *, amp: float = 0.4) -> ImuSample:
    """The IMU sample of the swinging thigh at ``t_s`` seconds (stamped ``t_ns``)."""
    w = 2 * math.pi * 0.5
    phi = amp * math.sin(w * t_s)
    rate = amp * w * math.cos(w * t_s)
    return ImuSample(t_ns, seq, unit, (G * math.cos(phi), 0.0, G * math.sin(phi)), (0.0, rate, 0.0))


class SwingParams(msgspec.Struct, forbid_unknown_fields=True):
    unit: str = "u1"
    rate_hz: float = 200.0
    offset_ms: float = 0.0


class Swing(Core):
    """A simulated IMU in real time (see the module docstring)."""

    def __init__(
        self,
        name: str,
        params: SwingParams,
        *,
        site: str,
        subject: str,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        super().__init__(name)
        self.params = params
        self.key = keys.imu(site, subject, params.unit)
        self.offset_ns = int(params.offset_ms * 1e6)
        self.base_clock = clock
        self.published: list[ImuSample] = []

    def outputs(self) -> Sequence[str]:
        return [self.key]

    def run(self, io: SourceIO) -> None:
        period = 1.0 / self.params.rate_hz
        start = time.monotonic()
        seq = 0
        while not io.stopped:
            s = swing_sample(
                self.base_clock() + self.offset_ns, seq, self.params.unit, time.monotonic() - start
            )
            io.publish(self.key, s)
            self.published.append(s)
            seq += 1
            delay = start + seq * period - time.monotonic()
            if delay > 0:
                io.stop.wait(delay)


def swing(name: str, params: dict[str, Any], ctx: Context) -> Swing:
    return Swing(name, msgspec.convert(params, SwingParams), site=ctx.site, subject=ctx.subject)


class ProbeParams(msgspec.Struct, forbid_unknown_fields=True):
    out: str


class Probe(Core):
    """Appends every fused angle and CalibState of the subject to a file, one
    JSON line each with the receive time (``kind = "tests.support.faults:probe"``):
    how a test sees, while it runs, what an isolated child process publishes."""

    def __init__(self, name: str, out: Path, *, site: str, subject: str) -> None:
        super().__init__(name)
        self.out = out
        self.prefix = keys.prefix(site, subject)
        self._file: Any = None

    def inputs(self) -> Sequence[Input]:
        return [
            Input(f"{self.prefix}/angle/*/fused", JointAngle),
            Input(f"{self.prefix}/calib/*", CalibState),
        ]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if self._file is None:
            self._file = open(self.out, "ab")  # noqa: SIM115 - closed in close()
        kind = "calib" if isinstance(msg, CalibState) else "fused"
        self._file.write(msgspec.json.encode({"recv_ns": recv_ns, "kind": kind, "msg": msg}))
        self._file.write(b"\n")
        self._file.flush()
        return ()

    def close(self) -> Outputs:
        if self._file is not None:
            self._file.close()
        return ()


def probe(name: str, params: dict[str, Any], ctx: Context) -> Probe:
    p = msgspec.convert(params, ProbeParams)
    return Probe(name, Path(ctx.base_dir) / p.out, site=ctx.site, subject=ctx.subject)


def read_probe(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    lines = path.read_bytes().split(b"\n")
    return [msgspec.json.decode(line) for line in lines[:-1] if line]


SITE, SUBJECT = "lab", "p01"


IMU = keys.imu(SITE, SUBJECT, "u1")


SKEL = keys.skeleton(SITE, SUBJECT, "kinect")


FUSED = keys.angle(SITE, SUBJECT, JOINT, "fused")


ACCEL = keys.angle(SITE, SUBJECT, JOINT, "accel")


PERIOD_NS = 10_000_000  # 100 Hz


T0 = 1_700_000_000_000_000_000


class Rig:
    def __init__(self, session: zenoh.Session, out: Path) -> None:
        self.session = session
        self.node = Node(session)
        self.est_core = EstimationCore("estimation", one_leg_session(SITE, SUBJECT), persist=False)
        self.est: Host = self.node.add(self.est_core, site=SITE, subject=SUBJECT)
        self.rec_core = Recorder(
            "recorder", out=out, keyexprs=[IMU, SKEL], query_calibration=False, overwrite=True
        )
        self.rec: Host = self.node.add(self.rec_core, site=SITE, subject=SUBJECT)
        self.fused: list[JointAngle] = []
        self.accel: list[JointAngle] = []
        self.subs = [
            session.declare_subscriber(
                FUSED, lambda s: self.fused.append(decode(JointAngle, s.payload.to_bytes()))
            ),
            session.declare_subscriber(
                ACCEL, lambda s: self.accel.append(decode(JointAngle, s.payload.to_bytes()))
            ),
        ]
        self.pub = session.declare_publisher(
            IMU,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self.skel_pub = session.declare_publisher(SKEL)
        self.seq = 0
        self.good_t: list[int] = []  # t_ns of every good sample sent
        self.sent = 0
        self.closed = False
        self.node.start()

    def good_sample(self, **kw: object) -> ImuSample:
        t = T0 + self.seq * PERIOD_NS
        s = swing_sample(t, self.seq, "u1", self.seq * PERIOD_NS * 1e-9)
        if kw:
            s = ImuSample(t, self.seq, "u1", kw.get("acc", s.acc_m_s2), s.gyr_rad_s)  # type: ignore[arg-type]
        self.seq += 1
        return s

    def put(self, payload: bytes, key: str = IMU) -> None:
        (self.pub if key == IMU else self.skel_pub).put(payload)
        self.sent += 1

    def good(self, n: int) -> list[ImuSample]:
        out = []
        for _ in range(n):
            s = self.good_sample()
            self.put(encode(s))
            self.good_t.append(s.t_ns)
            out.append(s)
        return out

    def settle(self) -> None:
        assert wait_for(
            lambda: self.est.received >= self.sent_imu() and not self.est._fifo, timeout=10
        )

    def sent_imu(self) -> int:
        return self.sent - self.skel_sent

    skel_sent = 0

    def frame(self, frame: SkeletonFrame) -> None:
        self.skel_pub.put(encode(frame))
        self.skel_sent += 1
        self.sent += 1

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.node.stop()
        for s in self.subs:
            s.undeclare()  # type: ignore[no-untyped-call]
        self.pub.undeclare()  # type: ignore[no-untyped-call]
        self.skel_pub.undeclare()  # type: ignore[no-untyped-call]

    def all_good_fused(self) -> None:
        def missing_now() -> list[int]:
            fused = {f.t_ns for f in self.fused}
            return [t for t in self.good_t if t not in fused]

        # the last ones may still be on their way from the operator's thread
        wait_for(lambda: not missing_now(), timeout=5)
        missing = missing_now()
        assert not missing, f"{len(missing)} good samples not fused, first {missing[:3]}"


class LiveRig(Rig):
    """The fault rig with samples stamped on the wall clock (as a live unit's):
    the stream starts 20 s ago, so that it stays behind the receive clock."""

    def __init__(self, session: zenoh.Session, out: Path) -> None:
        super().__init__(session, out)
        self.t0 = time.time_ns() - 20_000_000_000

    def good_sample(self, **kw: object) -> ImuSample:
        s = swing_sample(self.t0 + self.seq * PERIOD_NS, self.seq, "u1", self.seq * 0.01)
        self.seq += 1
        return s


# -- one machine under ``jointflow up`` ---------------------------------------------

#: operators of ``hub_flow``: the swinging thigh's unit at 200 Hz, a probe
#: (probe.jsonl), the estimation in a child process
SWING_OPERATOR = """
[[machines.hub.operators]]
name = "imu-u1"
kind = "tests.support.faults:swing"
params = { unit = "u1", rate_hz = 200 }
"""
PROBE_OPERATOR = """
[[machines.hub.operators]]
name = "probe"
kind = "tests.support.faults:probe"
params = { out = "probe.jsonl" }
"""
ISOLATED_ESTIMATION = """
[[machines.hub.operators]]
name = "estimation"
kind = "estimation"
isolate = true
"""


def recorder_operator(*, isolate: bool) -> str:
    """A recorder to rec.mcap, in ``up``'s process or in a child of its own."""
    return f"""
[[machines.hub.operators]]
name = "recorder"
kind = "recorder"
isolate = {str(isolate).lower()}
params = {{ out = "rec.mcap", query_calibration = false }}
"""


def hub_flow(folder: Path, *operators: str) -> Path:
    """``folder/flow.toml``: one machine, ``hub``, listening on a free port of
    127.0.0.1 and running ``operators`` (its ``[[machines.hub.operators]]``
    tables), on the one-leg session (``folder/session.toml``, written too)."""
    (folder / "session.toml").write_text(session_toml(SITE, SUBJECT))
    flow = folder / "flow.toml"
    head = f"""
site = "{SITE}"
subject = "{SUBJECT}"
session = "session.toml"
external = ["jf/{SITE}/{SUBJECT}/skeleton/*"]

[machines.hub.bus]
listen = ["tcp/127.0.0.1:{free_port()}"]
"""
    flow.write_text(head + "".join(operators))
    return flow


def children(pid: int, *, spares: bool | None = None) -> list[int]:
    """The child processes of ``pid``: all of them, or (``spares`` False) the
    active ones, or (True) the spares that ``up`` keeps ready beside them
    (``--standby``)."""
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except FileNotFoundError:
        return []
    out = []
    for c in map(int, text.split()):
        try:
            argv = Path(f"/proc/{c}/cmdline").read_bytes().split(b"\0")
        except FileNotFoundError:
            continue
        if spares is None or (b"--standby" in argv) == spares:
            out.append(c)
    return out


def start_up(flow: Path) -> subprocess.Popen[bytes]:
    """``jointflow up FLOW --machine hub``, its output in ``up.log`` beside ``flow``."""
    with open(flow.parent / "up.log", "wb") as log:  # the child keeps its own descriptor
        return subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", "up", str(flow), "--machine", "hub"],
            cwd=REPO,
            stdout=log,
            stderr=subprocess.STDOUT,
        )


def leg_frame(
    t_ns: int, seq: int, phi: float, **over: tuple[float, float, float] | None
) -> SkeletonFrame:
    hip = (0.0, 1.0, 2.5)
    knee = (0.0, hip[1] - 0.45 * math.cos(phi), hip[2] - 0.45 * math.sin(phi))
    joints = {
        "hip_left": (-0.2, 1.0, 2.5),
        "hip_right": hip,
        "knee_right": knee,
        "ankle_right": (0.0, 0.1, 2.5),
    }
    for name, value in over.items():
        if value is None:
            del joints[name]
        else:
            joints[name] = value
    return SkeletonFrame(t_ns, seq, "kinect", joints)
