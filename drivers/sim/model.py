"""The simulator of the paper's three tasks (docs/simulator.md); walking in 3D
is drivers/sim/walk.py, which shares the error model and the camera below.

Planar segment kinematics (minimum-jerk movements between poses, Flash & Hogan
1985) give every unit its specific force (gravity plus the linear acceleration
of its mounting point on the skin: tangential and centripetal) and its angular
rate; a low-cost MEMS error model corrupts them; a Kinect-like camera sees the
skeleton at 30 Hz, late, noisy, with dropped frames and gross errors. Every
random number comes from one ``numpy.random.Generator`` seeded by ``seed``.

A planar session is a Plan (a walking one a walk.WalkPlan; both Planned):
what is fixed up front (the motion's key poses, the subject, each unit's
rate, mounting, scale errors and initial bias, the camera's pose and gross
errors) and, for every run of draws (sample intervals, bias random walks,
noise, drops, latencies), the generator's state every EVERY draws with the
running sums there; any time window is evaluated on demand from them, the
same samples bit for bit as the whole session.

World frame: X anterior, Y up, Z to the subject's right (metres). A segment's
inclination φ (docs/contract.md §1) is the angle of its distal direction
d = (sin φ, −cos φ) from the downward vertical in its plane of motion.
"""

from __future__ import annotations

import bisect
import math
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Generic, Literal, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from drivers.imu import Batcher
from pipeline import keys
from pipeline.messages import (
    MAX_BATCH,
    ImuBatch,
    ImuSample,
    JointAngle,
    JointAngleBatch,
    SkeletonFrame,
)
from pipeline.session import JOINT_FORM, Filter, Joint, Session, Supervisor, Unit


class Body(Protocol):
    """A 3D subject's kinematics (drivers/sim/walk.py's WalkBody)."""

    def joint_angle(self, joint: str, t: NDArray[np.float64]) -> NDArray[np.float64]: ...


Task = Literal["sit_to_stand", "squat", "shoulder_abduction", "walk"]
#: the paper's tasks: planar segment kinematics (issue 3's accuracy table)
PLANAR_TASKS: tuple[Task, ...] = ("sit_to_stand", "squat", "shoulder_abduction")
#: and walking in 3D (drivers/sim/walk.py)
TASKS: tuple[Task, ...] = (*PLANAR_TASKS, "walk")
G = 9.80665
DEG = math.pi / 180.0
Arr = NDArray[np.float64]
#: what ``Simulation.messages`` yields
SimMessage = ImuSample | ImuBatch | SkeletonFrame | JointAngle | JointAngleBatch
#: a camera's pose: world (x, y, z) -> camera coordinates (Kinect: y up, z away)
ToCamera = Callable[[float, float, float], tuple[float, float, float]]
_T = TypeVar("_T")


@dataclass(frozen=True)
class ImuErrors:
    """The MEMS error model (defaults: issue 3, see docs/simulator.md)."""

    gyro_bias_deg_s: tuple[float, float] = (0.5, 3.0)  # |bias| per axis, uniform
    gyro_bias_rw_deg_s_sqrt_s: float = 0.005
    gyro_noise_deg_s_sqrt_hz: float = 0.01
    accel_noise_ug_sqrt_hz: float = 300.0
    scale_error: float = 0.02  # ± per axis, accelerometer and gyroscope
    net_offset_deg: tuple[float, float] = (3.0, 10.0)  # |distal − proximal| per joint
    rate_hz: tuple[float, float] = (100.0, 200.0)
    jitter_ms: float = 0.3  # σ of each sample interval
    mount_fraction: tuple[float, float] = (0.4, 0.6)  # along the segment, from proximal
    skin_offset_m: tuple[float, float] = (0.03, 0.06)  # off the bone axis


@dataclass(frozen=True)
class CameraErrors:
    """The camera model (defaults: issue 3, see docs/simulator.md)."""

    rate_hz: float = 30.0
    jitter_ms: float = 5.0
    latency_ms: tuple[float, float] = (60.0, 120.0)
    noise_m: float = 0.015
    drop: float = 0.05
    gross_per_min: float = 1.0
    gross_m: tuple[float, float] = (0.15, 0.25)
    gross_frames: tuple[int, int] = (3, 10)
    #: a joint the camera does not track (walking: the far leg side-on) is in
    #: the frame at the tracker's guess with confidence 0 ("inferred", as a
    #: Kinect reports it), or left out of the frame ("missing")
    untracked: Literal["inferred", "missing"] = "inferred"


@dataclass(frozen=True)
class Displacement:
    """A unit that slips on the skin at ``at_s`` (or at ``at_fraction`` of the
    session, when given): it turns by ``delta_deg`` about the joint axis (its
    accelerometer offset jumps) and its bias changes."""

    unit: str
    at_s: float = 0.0
    delta_deg: float = 6.0
    bias_change_deg_s: float = 0.5
    at_fraction: float | None = None

    def start_s(self, duration_s: float) -> float:
        return self.at_s if self.at_fraction is None else self.at_fraction * duration_s


@dataclass(frozen=True)
class GrossError:
    t0_ns: int
    t1_ns: int
    joint: str  # skeleton joint moved
    offset_m: tuple[float, float, float]


@dataclass
class UnitTruth:
    """What the simulator did to one unit (for tests and documentation)."""

    segment: str
    rate_hz: float
    misalignment_rad: float
    gyro_bias_rad_s: tuple[float, float, float]
    accel_scale: tuple[float, float, float]
    gyro_scale: tuple[float, float, float]
    mount_fraction: float
    skin_offset_m: float
    #: walking (3D): the unit's orientation on its segment (sensor -> segment
    #: frame, rows) and its position in the segment frame from the proximal joint
    mounting: tuple[tuple[float, float, float], ...] | None = None
    lever_arm_m: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Options:
    """What a simulated session is, besides its task, seed and length."""

    camera_until_s: float | None = None
    displace: Displacement | None = None
    imu_errors: ImuErrors = field(default_factory=ImuErrors)
    camera_errors: CameraErrors = field(default_factory=CameraErrors)
    start_ns: int = 1_700_000_000_000_000_000
    site: str = "sim"
    subject: str = "s01"
    camera_name: str = "kinect0"


@dataclass
class Simulation:
    """One simulated session (see drivers/sim/__init__.py)."""

    task: Task
    seed: int
    duration_s: float
    start_ns: int
    session: Session
    camera_name: str
    imu: dict[str, list[ImuSample]]
    camera: list[tuple[int, SkeletonFrame]]  # (arrival_ns, frame), in arrival order
    truth: dict[str, list[JointAngle]]  # per joint, at its distal unit's sample times
    units: dict[str, UnitTruth]
    net_offset_rad: dict[str, float]  # per joint, the true e_θ = θ − θ_a at rest
    gross_errors: list[GrossError]
    segment_lengths_m: dict[str, float]
    _traj: dict[str, _Trajectory] = field(repr=False, default_factory=dict)
    #: walking: the subject's kinematics (drivers/sim/walk.py)
    body: Body | None = field(repr=False, default=None)

    def truth_at(self, joint: str, t_ns: int | NDArray[np.int64]) -> Arr:
        """The true joint angle (rad) at any time(s)."""
        t = (np.asarray(t_ns, dtype=np.int64) - self.start_ns).astype(np.float64) * 1e-9
        return _true_angle(self.session, self._traj, self.body, joint, t)

    def imu_window(self, unit: str, t0_s: float, t1_s: float) -> list[ImuSample]:
        """``unit``'s samples in [t0_s, t1_s) (s from the start)."""
        return _between(self.imu[unit], self.start_ns, t0_s, t1_s, lambda s: s.t_ns)

    def camera_window(self, t0_s: float, t1_s: float) -> list[tuple[int, SkeletonFrame]]:
        """``(arrival_ns, frame)`` of the frames captured in [t0_s, t1_s)."""
        return _between(self.camera, self.start_ns, t0_s, t1_s, lambda af: af[1].t_ns)

    def truth_window(self, joint: str, t0_s: float, t1_s: float) -> list[JointAngle]:
        """The truth of ``joint`` in [t0_s, t1_s)."""
        return _between(self.truth[joint], self.start_ns, t0_s, t1_s, lambda a: a.t_ns)

    def events(self) -> list[tuple[int, str, ImuSample | SkeletonFrame]]:
        """Every message as ``(arrival_ns, kind, msg)`` in arrival order, kind
        ``imu`` or ``skeleton``; an IMU sample arrives 1 ms after its ``t_ns``."""
        ev: list[tuple[int, int, str, ImuSample | SkeletonFrame]] = []
        for samples in self.imu.values():
            ev += [(s.t_ns + 1_000_000, 0, "imu", s) for s in samples]
        ev += [(a, 1, "skeleton", f) for a, f in self.camera]
        ev.sort(key=lambda e: (e[0], e[1]))
        return [(a, k, m) for a, _, k, m in ev]

    def messages(
        self, batch_ms: float = 0.0, *, truth: bool = False
    ) -> list[tuple[int, str, SimMessage]]:
        """Every message as the bus carries it, ``(arrival_ns, key, msg)`` in
        arrival order (ties: IMU, skeleton, truth): what a recording of the
        session holds. ``batch_ms`` 0: ImuSample on ``imu/{unit}`` 1 ms after
        its ``t_ns``, as ``events()``. ``batch_ms`` > 0: each unit's samples as
        ImuBatch on ``imu/{unit}/batch``, cut as the IMU driver cuts them
        (drivers.imu.Batcher: less than ``batch_ms`` of sample time from a
        batch's first sample, at most MAX_BATCH); a batch arrives when the
        driver would publish it, ``batch_ms`` + 1 ms after its first sample.
        ``truth``: the truth too, JointAngle on ``truth/{joint}`` (1 ms after
        its time) or with ``batch_ms`` > 0 JointAngleBatch on
        ``truth/{joint}/batch`` cut the same way."""
        if not (0.0 <= batch_ms <= 1000.0):
            raise ValueError(f"batch_ms must be in 0..1000, got {batch_ms!r}")
        site, subject = self.session.site, self.session.subject
        late = 1_000_000
        window = max(1, round(batch_ms * 1e6))
        ev: list[tuple[int, int, str, SimMessage]] = []
        for unit, samples in self.imu.items():
            key = keys.imu(site, subject, unit)
            if batch_ms <= 0:
                ev += [(s.t_ns + late, 0, key, s) for s in samples]
                continue
            bkey = keys.batch(key)
            batcher = Batcher(unit, window)
            batches = [b for s in samples if (b := batcher.add(s, 0)) is not None]
            last = batcher.flush()
            if last is not None:
                batches.append(last)
            ev += [(int(b.ts_ns[0]) + window + late, 0, bkey, b) for b in batches]
        skel = keys.skeleton(site, subject, self.camera_name)
        ev += [(a, 1, skel, f) for a, f in self.camera]
        if truth:
            for joint, series in self.truth.items():
                key = keys.truth(site, subject, joint)
                if batch_ms <= 0:
                    ev += [(a.t_ns + late, 2, key, a) for a in series]
                    continue
                bkey = keys.batch(key)
                for run in _windows([a.t_ns for a in series], window):
                    first, part = series[run.start].t_ns, series[run]
                    ts = [a.t_ns for a in part]
                    tb = JointAngleBatch.of(joint, "truth", ts, [a.angle_rad for a in part])
                    ev.append((first + window + late, 2, bkey, tb))
        ev.sort(key=lambda e: (e[0], e[1]))
        return [(a, k, m) for a, _, k, m in ev]


class SessionPlan(Protocol):
    """A simulated session whose messages come in time windows: a Plan or a
    walk.WalkPlan (evaluated on demand) or a Simulation (everything evaluated
    ahead)."""

    @property
    def task(self) -> Task: ...
    @property
    def duration_s(self) -> float: ...
    @property
    def start_ns(self) -> int: ...
    @property
    def session(self) -> Session: ...
    @property
    def camera_name(self) -> str: ...

    def truth_at(self, joint: str, t_ns: int | NDArray[np.int64]) -> Arr: ...
    def imu_window(self, unit: str, t0_s: float, t1_s: float) -> list[ImuSample]: ...
    def camera_window(self, t0_s: float, t1_s: float) -> list[tuple[int, SkeletonFrame]]: ...
    def truth_window(self, joint: str, t0_s: float, t1_s: float) -> list[JointAngle]: ...


def _between(
    items: list[_T], start_ns: int, t0_s: float, t1_s: float, t_ns: Callable[[_T], int]
) -> list[_T]:
    """The items (in time order) whose time is in [t0_s, t1_s) from ``start_ns``."""
    lo = bisect.bisect_left(items, _ns(start_ns, t0_s), key=t_ns)
    return items[lo : bisect.bisect_left(items, _ns(start_ns, t1_s), key=t_ns)]


def _windows(t_ns: list[int], window_ns: int) -> list[slice]:
    """Runs of increasing times less than ``window_ns`` after their first, at
    most MAX_BATCH long (the IMU driver's batches, drivers.imu.Batcher)."""
    out: list[slice] = []
    start = 0
    for k in range(1, len(t_ns)):
        if t_ns[k] <= t_ns[k - 1] or t_ns[k] - t_ns[start] >= window_ns or k - start >= MAX_BATCH:
            out.append(slice(start, k))
            start = k
    if t_ns:
        out.append(slice(start, len(t_ns)))
    return out


# --- trajectories -----------------------------------------------------------


class _Trajectory:
    """φ(t) of one segment: minimum-jerk moves between key poses (rad, s)."""

    def __init__(self, t: list[float], phi: list[float]) -> None:
        self.t = np.asarray(t, dtype=np.float64)
        self.phi = np.asarray(phi, dtype=np.float64)

    def eval(self, t: Arr) -> tuple[Arr, Arr, Arr]:
        tk, pk = self.t, self.phi
        i = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, len(tk) - 2)
        d = tk[i + 1] - tk[i]
        tau = np.clip((t - tk[i]) / d, 0.0, 1.0)
        dp = pk[i + 1] - pk[i]
        s = tau**3 * (10 - 15 * tau + 6 * tau**2)
        s1 = 30 * tau**2 * (1 - tau) ** 2
        s2 = 60 * tau * (1 - tau) * (1 - 2 * tau)
        inside = (t >= tk[0]) & (t <= tk[-1])
        phi = pk[i] + dp * s
        return phi, np.where(inside, dp * s1 / d, 0.0), np.where(inside, dp * s2 / d**2, 0.0)


class _Keys:
    """Key poses of several segments, appended move by move."""

    def __init__(self, segs: list[str], pose: dict[str, float]) -> None:
        self.k: dict[str, tuple[list[float], list[float]]] = {s: ([0.0], [pose[s]]) for s in segs}
        self.now = 0.0

    def hold(self, dt: float) -> None:
        self.now += dt

    def move(
        self, dur: float, target: dict[str, float], via: dict[str, tuple[float, float]]
    ) -> None:
        """Move every segment to ``target`` in ``dur`` s; ``via[s] = (fraction, φ)``
        adds one intermediate extremum (zero velocity there: an extremum)."""
        for s, (ts, ps) in self.k.items():
            if ts[-1] < self.now:
                ts.append(self.now)
                ps.append(ps[-1])
            if s in via:
                frac, phi = via[s]
                ts.append(self.now + frac * dur)
                ps.append(phi)
            ts.append(self.now + dur)
            ps.append(target.get(s, ps[-1]))
        self.now += dur

    def build(self, end: float) -> dict[str, _Trajectory]:
        out = {}
        for s, (ts, ps) in self.k.items():
            if ts[-1] < end:
                ts, ps = [*ts, end + 1.0], [*ps, ps[-1]]
            out[s] = _Trajectory(ts, ps)
        return out


def _task_trajectories(
    task: Task, rng: np.random.Generator, duration_s: float, side: str
) -> tuple[dict[str, _Trajectory], dict[str, float]]:
    u = rng.uniform
    if task == "shoulder_abduction":
        arm = f"upper_arm_{side}"
        rest = {arm: 0.0}
        k = _Keys([arm], rest)
        k.hold(2.0)
        while k.now < duration_s:
            top = u(70, 110) * DEG
            k.move(u(1.5, 2.5), {arm: top}, {})
            k.hold(u(0.3, 1.0))
            k.move(u(1.5, 2.5), {arm: 0.0}, {})
            k.hold(u(1.0, 2.0))
        return k.build(duration_s), rest
    thigh, shank, foot = f"thigh_{side}", f"shank_{side}", f"foot_{side}"
    segs = [thigh, shank, foot, "trunk_lean"]
    if task == "sit_to_stand":
        rest = {thigh: 90 * DEG, shank: 0.0, foot: 90 * DEG, "trunk_lean": 0.0}
        k = _Keys(segs, rest)
        k.hold(2.0)
        while k.now < duration_s:
            stand_thigh = u(0, 3) * DEG
            k.move(
                u(1.6, 2.6),
                {thigh: stand_thigh, shank: 0.0, "trunk_lean": 0.0},
                {shank: (u(0.35, 0.45), -u(10, 18) * DEG), "trunk_lean": (0.4, u(30, 40) * DEG)},
            )
            k.hold(u(1.5, 3.0))
            k.move(
                u(1.8, 3.0),
                {thigh: 90 * DEG, shank: 0.0, "trunk_lean": 0.0},
                {shank: (u(0.5, 0.6), -u(8, 15) * DEG), "trunk_lean": (0.6, u(25, 35) * DEG)},
            )
            k.hold(u(1.5, 3.0))
        return k.build(duration_s), rest
    rest = {thigh: 0.0, shank: 0.0, foot: 90 * DEG, "trunk_lean": 0.0}
    k = _Keys(segs, rest)
    k.hold(2.0)
    while k.now < duration_s:
        knee = u(70, 100) * DEG
        sh = -u(25, 35) * DEG
        k.move(u(1.2, 2.2), {thigh: knee + sh, shank: sh, "trunk_lean": u(20, 30) * DEG}, {})
        k.hold(u(0.3, 1.0))
        k.move(u(1.2, 2.0), {thigh: 0.0, shank: 0.0, "trunk_lean": 0.0}, {})
        k.hold(u(1.0, 2.5))
    return k.build(duration_s), rest


def _joint_angle(j: Joint, s: Session, traj: dict[str, _Trajectory], t: Arr) -> Arr:
    cp, cd, c0 = JOINT_FORM[j.kind]
    out = np.full_like(t, c0)
    for coef, ref in ((cp, j.proximal), (cd, j.distal)):
        if coef == 0.0 or not ref:
            continue
        seg = s.units[ref].segment if ref in s.units else ref
        if seg in traj:
            out = out + coef * traj[seg].eval(t)[0]
    return out


def _true_angle(
    session: Session, traj: dict[str, _Trajectory], body: Body | None, joint: str, t: Arr
) -> Arr:
    """The true angle (rad) of ``joint`` at times t (s from the start): the
    planar trajectories' ``traj``, or walking's ``body``."""
    if body is not None:
        return body.joint_angle(joint, np.atleast_1d(t)).reshape(t.shape)
    return _joint_angle(session.joints[joint], session, traj, t)


def _d(phi: Arr) -> Arr:
    return np.stack([np.sin(phi), -np.cos(phi)])


def _n(phi: Arr) -> Arr:
    return np.stack([np.cos(phi), np.sin(phi)])


def _point_accel(c: float, h: float, phi: Arr, w: Arr, a: Arr) -> Arr:
    """d²/dt² of c·d(φ) + h·n(φ) (d' = φ'·n, n' = −φ'·d)."""
    d, n = _d(phi), _n(phi)
    return c * (a * n - w**2 * d) + h * (-a * d - w**2 * n)


# --- drawn ahead, evaluated in windows ----------------------------------------

#: draws between two kept states of the generator: a window is drawn again from
#: the kept state before it, at most this many draws early
EVERY = 1024


class _Run:
    """``n`` draws in a row from the session's generator, ``draw(generator,
    m)`` at a time. Planning draws them all once, keeping the generator's state
    every EVERY draws (and calling ``each(first, values)`` on every EVERY, for
    what must be carried across them); any part is then drawn again alone, bit
    for bit: numpy's generators fill an array element by element, so m draws
    and then k more are the m + k draws of one call."""

    def __init__(
        self,
        rng: np.random.Generator,
        n: int,
        draw: Callable[[np.random.Generator, int], Arr],
        each: Callable[[int, Arr], None] | None = None,
    ) -> None:
        bits = rng.bit_generator.state
        if bits["bit_generator"] != "PCG64":
            raise ValueError(f"a plan needs numpy's PCG64, not {bits['bit_generator']}")
        self.n = n
        self.draw = draw
        self._inc: int = bits["state"]["inc"]
        kept: list[tuple[int, int, int, int]] = []  # the 128-bit state in two halves
        for first in range(0, n, EVERY):
            s = rng.bit_generator.state
            state = s["state"]["state"]
            kept.append((state >> 64, state & (2**64 - 1), s["has_uint32"], s["uinteger"]))
            values = draw(rng, min(EVERY, n - first))
            if each is not None:
                each(first, values)
        self._states = np.array(kept, dtype=np.uint64).reshape(-1, 4)

    def values(self, a: int, b: int) -> Arr:
        """Draws ``a`` to ``b`` (not included)."""
        a, b = max(0, a), min(b, self.n)
        g = _scratch()
        if b <= a:
            return self.draw(g, 0)
        high, low, has_uint32, uinteger = self._states[a // EVERY].tolist()
        g.bit_generator.state = {
            "bit_generator": "PCG64",
            "state": {"state": high << 64 | low, "inc": self._inc},
            "has_uint32": has_uint32,
            "uinteger": uinteger,
        }
        if a % EVERY:
            self.draw(g, a % EVERY)
        return self.draw(g, b - a)


_local = threading.local()


def _scratch() -> np.random.Generator:
    """This thread's generator to draw runs again in (its state is set each
    time; making one costs more than drawing a window)."""
    g: np.random.Generator | None = getattr(_local, "generator", None)
    if g is None:
        g = _local.generator = np.random.Generator(np.random.PCG64(0))
    return g


def _carried(values: Arr, carry: float | None) -> Arr:
    """The running sum of ``values`` after ``carry`` (the sum before them;
    None at the start), added in the order of one running sum of all."""
    if carry is None:
        return np.cumsum(values)
    return np.cumsum(np.concatenate(([carry], values)))[1:]


def _ns(start_ns: int, t_s: float) -> int:
    """A window's bound in ns (``math.inf``: the end)."""
    return 2**63 - 1 if math.isinf(t_s) else start_ns + round(t_s * 1e9)


def windows(duration_s: float, step_s: float) -> Iterator[tuple[float, float]]:
    """Consecutive windows ``(t0_s, t1_s)`` of a session, the last one open."""
    if not step_s > 0:
        raise ValueError(f"step_s must be > 0, got {step_s!r}")
    k = 0
    while (k + 1) * step_s < duration_s:
        yield k * step_s, (k + 1) * step_s
        k += 1
    yield k * step_s, math.inf


# --- the inertial units -----------------------------------------------------


class _Times:
    """A unit's rate and its jittered sample times: sample intervals drawn
    ahead, summed on demand from the sum kept every EVERY samples."""

    def __init__(
        self, rng: np.random.Generator, ie: ImuErrors, t_end: float, start_ns: int
    ) -> None:
        self.rate = rate = float(rng.uniform(*ie.rate_hz))
        self.start_ns = start_ns
        period = 1.0 / rate
        sigma = ie.jitter_ms * 1e-3
        sums: list[float | None] = []

        def keep_sum(first: int, dts: Arr) -> None:
            sums.append(_carried(dts, sums[-1] if sums else None)[-1])

        self._dts = _Run(
            rng,
            int(t_end * rate * 1.05) + 10,
            lambda g, m: np.clip(period + g.normal(0.0, sigma, m), 0.5 * period, 1.5 * period),
            keep_sum,
        )
        #: the running sum before each kept state
        self._sums: list[float | None] = [None, *sums[:-1]]
        self._d0 = float(self._dts.values(0, 1)[0])
        self._offset = float(rng.uniform(0, period))
        # the last sample time of every EVERY (s, then ns): which samples a window holds
        last = np.array(sums, dtype=np.float64) - self._d0 + self._offset
        self._last_ns = self._to_ns(last)
        self.n = self._dts.n
        k = int(np.searchsorted(last, t_end, side="left"))  # the first EVERY reaching t_end
        if k * EVERY < self.n:  # only the samples before t_end
            self.n = k * EVERY + int(np.searchsorted(self._raw(k * EVERY), t_end, side="left"))

    def _raw(self, first: int, b: int | None = None) -> Arr:
        """Times (s) of samples ``first`` (a multiple of EVERY) to ``b``, unrounded."""
        dts = self._dts.values(first, first + EVERY if b is None else b)
        return _carried(dts, self._sums[first // EVERY]) - self._d0 + self._offset

    def _to_ns(self, t: Arr) -> NDArray[np.int64]:
        return self.start_ns + np.round(t * 1e9).astype(np.int64)

    def at(self, a: int, b: int) -> tuple[NDArray[np.int64], Arr]:
        """Samples ``a`` to ``b``: their times (ns, and s from the start)."""
        a, b = max(0, a), min(b, self.n)
        if b <= a:
            return np.empty(0, dtype=np.int64), np.empty(0)
        first = (a // EVERY) * EVERY
        t_ns = self._to_ns(self._raw(first, b))[a - first :]
        return t_ns, (t_ns - self.start_ns).astype(np.float64) * 1e-9

    def seconds(self, a: int, b: int) -> Arr:
        return self.at(a, b)[1]

    def index(self, t_ns: int) -> int:
        """The number of samples at or before ``t_ns``."""
        k = int(np.searchsorted(self._last_ns, t_ns, side="right"))
        if k * EVERY >= self.n:
            return self.n
        times, _ = self.at(k * EVERY, (k + 1) * EVERY)
        return k * EVERY + int(np.searchsorted(times, t_ns, side="right"))

    def between(self, t0_ns: int, t1_ns: int) -> tuple[int, int]:
        """The samples in [t0_ns, t1_ns)."""
        return self.index(t0_ns - 1), self.index(t1_ns - 1)


class _Errors:
    """The MEMS error model of one unit (scale errors; a gyro bias: initial,
    random walk, and a jump on every axis; white noise), drawn ahead for its
    ``n`` samples and applied to any run of them. ``seconds(a, b)``: the
    times of samples a to b (s)."""

    def __init__(
        self,
        rng: np.random.Generator,
        ie: ImuErrors,
        rate: float,
        n: int,
        seconds: Callable[[int, int], Arr],
    ) -> None:
        self.seconds = seconds
        self._rw_sigma = ie.gyro_bias_rw_deg_s_sqrt_s
        self.accel_scale = 1.0 + rng.uniform(-ie.scale_error, ie.scale_error, 3)
        self.gyro_scale = 1.0 + rng.uniform(-ie.scale_error, ie.scale_error, 3)
        self.bias0 = rng.choice([-1, 1], 3) * rng.uniform(*ie.gyro_bias_deg_s, 3) * DEG
        #: the random walk's value before each kept state, per axis
        self._walked: list[list[float | None]] = []
        self._walk: list[_Run] = []
        for _ in range(3):
            walked: list[float | None] = [None]

            def keep_walk(first: int, z: Arr, walked: list[float | None] = walked) -> None:
                walked.append(float(self._walked_from(first, z, walked[-1])[-1]))

            self._walk.append(_Run(rng, n, lambda g, m: g.normal(0.0, 1.0, m), keep_walk))
            self._walked.append(walked)
        gyro_sigma = ie.gyro_noise_deg_s_sqrt_hz * DEG * math.sqrt(rate / 2)
        acc_sigma = ie.accel_noise_ug_sqrt_hz * 1e-6 * G * math.sqrt(rate / 2)
        self._gyro_noise = [
            _Run(rng, n, lambda g, m: g.normal(0.0, gyro_sigma, m)) for _ in range(3)
        ]
        self._acc_noise = [_Run(rng, n, lambda g, m: g.normal(0.0, acc_sigma, m)) for _ in range(3)]

    def _walked_from(self, first: int, z: Arr, carry: float | None) -> Arr:
        """The bias random walk over samples ``first`` on (``z`` their draws)."""
        if first == 0:
            t = self.seconds(0, z.size)
            dt = np.diff(t, prepend=t[0])
        else:
            dt = np.diff(self.seconds(first - 1, first + z.size))
        return _carried(z * np.sqrt(dt) * self._rw_sigma * DEG, carry)

    def measure(self, a: int, acc_s: Arr, gyr_s: Arr, bias_jump: Arr) -> tuple[Arr, Arr]:
        """Readings (3, m) of samples ``a`` on from their exact specific force
        and rate (3, m), sensor frame, and ``bias_jump`` (m)."""
        b = a + acc_s.shape[1]
        first = (a // EVERY) * EVERY
        rw = np.stack(
            [
                self._walked_from(first, run.values(first, b), walked[a // EVERY])[a - first :]
                for run, walked in zip(self._walk, self._walked, strict=True)
            ]
        )
        bias = self.bias0[:, None] + rw + bias_jump[None, :]
        gyro_noise = np.stack([run.values(a, b) for run in self._gyro_noise])
        acc_noise = np.stack([run.values(a, b) for run in self._acc_noise])
        gyr = self.gyro_scale[:, None] * gyr_s + bias + gyro_noise
        acc = self.accel_scale[:, None] * acc_s + acc_noise
        return acc, gyr


def _drawn(
    errors: _Errors,
) -> tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]:
    """The scale errors and initial bias drawn: accelerometer, gyroscope, bias."""
    a3, g3, b3 = errors.accel_scale.tolist(), errors.gyro_scale.tolist(), errors.bias0.tolist()
    return (a3[0], a3[1], a3[2]), (g3[0], g3[1], g3[2]), (b3[0], b3[1], b3[2])


def _samples(
    unit: str, t_ns: NDArray[np.int64], acc: Arr, gyr: Arr, first: int = 0
) -> list[ImuSample]:
    gl, al = gyr.T.tolist(), acc.T.tolist()
    tl = t_ns.tolist()
    return [
        ImuSample(t_ns=tl[k], seq=first + k, unit=unit, acc_m_s2=(*al[k],), gyr_rad_s=(*gl[k],))
        for k in range(len(tl))
    ]


# --- the simulation ---------------------------------------------------------


def default_session(task: Task, *, site: str = "sim", subject: str = "s01") -> Session:
    """The SessionConfig the simulator's units and joints match."""
    side = "right"
    units: dict[str, Unit]
    joints: dict[str, Joint]
    if task == "walk":
        units = {}
        joints = {}
        for leg in ("right", "left"):
            for seg in ("thigh", "shank", "foot"):
                units[f"{seg}_{leg}"] = Unit(segment=f"{seg}_{leg}")  # type: ignore[arg-type]
            joints[f"knee_{leg}"] = Joint(
                kind="knee", proximal=f"thigh_{leg}", distal=f"shank_{leg}"
            )
            joints[f"ankle_{leg}"] = Joint(
                kind="ankle", proximal=f"shank_{leg}", distal=f"foot_{leg}"
            )
    elif task == "shoulder_abduction":
        units = {f"upper_arm_{side}": Unit(segment="upper_arm_right")}
        joints = {
            f"shoulder_abduction_{side}": Joint(
                kind="shoulder_abduction", proximal="trunk", distal=f"upper_arm_{side}"
            )
        }
    else:
        units = {
            "thigh_right": Unit(segment="thigh_right"),
            "shank_right": Unit(segment="shank_right"),
            "foot_right": Unit(segment="foot_right"),
        }
        knee_rest = 90.0 if task == "sit_to_stand" else 0.0
        joints = {
            "knee_right": Joint(
                kind="knee", proximal="thigh_right", distal="shank_right", rest_deg=knee_rest
            ),
            "ankle_right": Joint(
                kind="ankle", proximal="shank_right", distal="foot_right", rest_deg=0.0
            ),
        }
    return Session(
        site=site,
        subject=subject,
        task=task,
        units=units,
        joints=joints,
        filter=Filter(),
        supervisor=Supervisor(camera="kinect0", camera_operator="camera"),
    )


class _Unit:
    """One unit of a planar session: its mounting, times and errors drawn; its
    readings on demand."""

    def __init__(
        self,
        rng: np.random.Generator,
        name: str,
        segment: str,
        ie: ImuErrors,
        t_end: float,
        start_ns: int,
    ) -> None:
        self.name, self.segment = name, segment
        self.times = _Times(rng, ie, t_end, start_ns)
        self.frac = float(rng.uniform(*ie.mount_fraction))
        self.h = float(rng.uniform(*ie.skin_offset_m))
        self.errors = _Errors(rng, ie, self.times.rate, self.times.n, self.times.seconds)


class _Timed(Protocol):
    """A unit of a Planned session: its sample times."""

    @property
    def times(self) -> _Times: ...


_U = TypeVar("_U", bound=_Timed)


class Planned(ABC, Generic[_U]):
    """What a session drawn ahead and evaluated in windows has (a Plan, a
    walk.WalkPlan): its units' times (``_units[name].times``), its camera,
    and ``_readings``: the messages of any window, bit for bit those of the
    whole session (``whole()``, what ``simulate`` returns)."""

    task: Task
    seed: int
    duration_s: float
    start_ns: int
    camera_name: str
    session: Session
    units: dict[str, UnitTruth]
    net_offset_rad: dict[str, float]
    gross_errors: list[GrossError]
    segment_lengths_m: dict[str, float]
    _units: dict[str, _U]
    _camera: _Camera
    traj: dict[str, _Trajectory]
    body: Body | None = None

    @abstractmethod
    def _readings(self, unit: str, a: int, b: int) -> list[ImuSample]:
        """Samples ``a`` to ``b`` of ``unit`` (each plan computes its own)."""

    def _truth(self, joint: str, a: int, b: int) -> list[JointAngle]:
        """The truth of ``joint`` at its distal unit's samples ``a`` to ``b``."""
        t_ns, t = self._units[self.session.joints[joint].distal].times.at(a, b)
        vals = _true_angle(self.session, self.traj, self.body, joint, t)
        return [
            JointAngle(t_ns=x, joint=joint, source="truth", angle_rad=y)
            for x, y in zip(t_ns.tolist(), vals.tolist(), strict=True)
        ]

    def imu_window(self, unit: str, t0_s: float, t1_s: float) -> list[ImuSample]:
        """``unit``'s samples in [t0_s, t1_s) (s from the start)."""
        times = self._units[unit].times
        return self._readings(unit, *times.between(self._ns(t0_s), self._ns(t1_s)))

    def camera_window(self, t0_s: float, t1_s: float) -> list[tuple[int, SkeletonFrame]]:
        """``(arrival_ns, frame)`` of the frames captured in [t0_s, t1_s), in
        arrival order."""
        return self._camera.frames(self._ns(t0_s), self._ns(t1_s))

    def truth_window(self, joint: str, t0_s: float, t1_s: float) -> list[JointAngle]:
        """The truth of ``joint`` in [t0_s, t1_s), at its distal unit's sample times."""
        times = self._units[self.session.joints[joint].distal].times
        return self._truth(joint, *times.between(self._ns(t0_s), self._ns(t1_s)))

    def _ns(self, t_s: float) -> int:
        return _ns(self.start_ns, t_s)

    def truth_at(self, joint: str, t_ns: int | NDArray[np.int64]) -> Arr:
        """The true joint angle (rad) at any time(s)."""
        t = (np.asarray(t_ns, dtype=np.int64) - self.start_ns).astype(np.float64) * 1e-9
        return _true_angle(self.session, self.traj, self.body, joint, t)

    def whole(self) -> Simulation:
        """The whole session, every message evaluated."""
        return Simulation(
            task=self.task,
            seed=self.seed,
            duration_s=self.duration_s,
            start_ns=self.start_ns,
            session=self.session,
            camera_name=self.camera_name,
            imu={name: self._readings(name, 0, u.times.n) for name, u in self._units.items()},
            camera=self._camera.frames(self.start_ns, _ns(self.start_ns, math.inf)),
            truth={
                joint: self._truth(joint, 0, self._units[j.distal].times.n)
                for joint, j in self.session.joints.items()
            },
            units=self.units,
            net_offset_rad=self.net_offset_rad,
            gross_errors=self.gross_errors,
            segment_lengths_m=self.segment_lengths_m,
            _traj=self.traj,
            body=self.body,
        )


class Plan(Planned[_Unit]):
    """A planar session drawn ahead (the motion's key poses, the subject, every
    unit's mounting, rate and errors, the camera's pose and gross errors, and
    the generator's state every EVERY draws of each noise), its messages
    evaluated on demand in any time window: memory grows with the window, not
    with the session. Windows give the same samples, bit for bit, as the whole
    session (``whole()``, what ``simulate`` returns)."""

    def __init__(self, task: Task, seed: int, duration_s: float, options: Options) -> None:
        if task not in PLANAR_TASKS:
            raise ValueError(f"task {task!r} is not one of {PLANAR_TASKS}")
        if duration_s <= 0:
            raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
        ie, ce = options.imu_errors, options.camera_errors
        self.task, self.seed, self.duration_s = task, seed, duration_s
        self.start_ns, self.camera_name = options.start_ns, options.camera_name
        self.displace = options.displace
        rng = np.random.default_rng(seed)
        self.session = default_session(task, site=options.site, subject=options.subject)
        self.side = side = "right"
        self.traj, _rest = _task_trajectories(task, rng, duration_s, side)
        height = rng.uniform(1.55, 1.90)
        self.lengths = lengths = {
            "thigh": 0.245 * height,
            "shank": 0.246 * height,
            "foot": 0.11 * height,
            "upper_arm": 0.186 * height,
            "forearm": 0.146 * height,
            "hand": 0.06 * height,
            "trunk": 0.30 * height,
            "ankle_h": 0.039 * height,
            "hip_w": 0.191 * height,
            "shoulder_w": 0.259 * height,
        }
        # mounting misalignments: every joint's net offset (distal − proximal) 3-10°
        mis: dict[str, float] = {}
        if task == "shoulder_abduction":
            mis["upper_arm_right"] = rng.choice([-1, 1]) * rng.uniform(*ie.net_offset_deg) * DEG
        else:
            mis["shank_right"] = rng.uniform(-5, 5) * DEG
            mis["thigh_right"] = (
                mis["shank_right"] + rng.choice([-1, 1]) * rng.uniform(*ie.net_offset_deg) * DEG
            )
            mis["foot_right"] = (
                mis["shank_right"] + rng.choice([-1, 1]) * rng.uniform(*ie.net_offset_deg) * DEG
            )
        self.misalignment = mis
        self._units = {}
        self.units: dict[str, UnitTruth] = {}
        for uname, unit in self.session.units.items():
            u = _Unit(rng, uname, unit.segment, ie, duration_s, self.start_ns)
            self._units[uname] = u
            accel_scale, gyro_scale, bias0 = _drawn(u.errors)
            self.units[uname] = UnitTruth(
                segment=unit.segment,
                rate_hz=u.times.rate,
                misalignment_rad=mis[uname],
                gyro_bias_rad_s=bias0,
                accel_scale=accel_scale,
                gyro_scale=gyro_scale,
                mount_fraction=u.frac,
                skin_offset_m=u.h,
            )
        # e_θ = θ − θ_a per joint
        self.net_offset_rad: dict[str, float] = {}
        for jname, j in self.session.joints.items():
            cp, cd, _ = JOINT_FORM[j.kind]
            self.net_offset_rad[jname] = -cd * mis[j.distal] - (
                cp * mis[j.proximal] if j.proximal in mis else 0.0
            )
        candidates = (
            [f"elbow_{side}", f"wrist_{side}", f"shoulder_{side}"]
            if task == "shoulder_abduction"
            else [f"knee_{side}", f"ankle_{side}", f"foot_{side}", f"hip_{side}"]
        )

        def in_front(rng: np.random.Generator) -> ToCamera:
            depth = rng.uniform(2.2, 3.0)
            # camera frame (Kinect): x = subject's right, y up, z depth away from the camera
            return lambda x, y, z: (float(z), float(y), float(depth - x))

        self._camera = _Camera(
            rng,
            ce,
            duration_s,
            options.camera_until_s,
            self.start_ns,
            self.camera_name,
            candidates,
            lambda t: (_skeleton(task, self.traj, lengths, t, side), {}),
            in_front,
        )
        self.gross_errors = self._camera.gross
        self.segment_lengths_m = {
            f"thigh_{side}": lengths["thigh"],
            f"shank_{side}": lengths["shank"],
            f"foot_{side}": lengths["foot"],
            f"upper_arm_{side}": lengths["upper_arm"],
        }

    def _readings(self, unit: str, a: int, b: int) -> list[ImuSample]:
        u = self._units[unit]
        t_ns, t = u.times.at(a, b)
        side, lengths, frac, h = self.side, self.lengths, u.frac, u.h
        seg_kind = u.segment.rsplit("_", 1)[0]
        phi, w, acc_angular = self.traj[u.segment].eval(t)
        # linear acceleration of the mounting point (world plane), chain from the
        # fixed ankle (legs) or shoulder (arm)
        if seg_kind == "shank":
            acc = _point_accel(-(1 - frac) * lengths["shank"], h, phi, w, acc_angular)
        elif seg_kind == "thigh":
            sphi, sw, sa = self.traj[f"shank_{side}"].eval(t)
            acc = _point_accel(-lengths["shank"], 0.0, sphi, sw, sa)
            acc = acc + _point_accel(-(1 - frac) * lengths["thigh"], h, phi, w, acc_angular)
        elif seg_kind == "foot":
            acc = _point_accel(0.0, 0.0, phi, w, acc_angular)  # the foot stays flat on the floor
        else:  # upper arm about a fixed shoulder
            acc = _point_accel(frac * lengths["upper_arm"], h, phi, w, acc_angular)
        f_world = acc + np.array([[0.0], [G]])
        # misalignment about the joint axis, and a displacement mid-session
        delta = np.full_like(t, self.misalignment[u.name])
        bias_jump = np.zeros_like(t)
        d = self.displace
        if d is not None and d.unit == u.name:
            after = t >= d.start_s(self.duration_s)
            delta = delta + np.where(after, d.delta_deg * DEG, 0.0)
            bias_jump = np.where(after, d.bias_change_deg_s * DEG, 0.0)
        ps = phi + delta
        f_along = f_world[0] * -np.sin(ps) + f_world[1] * np.cos(ps)
        f_normal = f_world[0] * np.cos(ps) + f_world[1] * np.sin(ps)
        # sensor frame: x along (proximal), z normal, y the joint axis (+dφ/dt)
        acc_s = np.stack([f_along, np.zeros_like(t), f_normal])
        gyr_s = np.stack([np.zeros_like(t), w, np.zeros_like(t)])
        accm, gyr = u.errors.measure(a, acc_s, gyr_s, bias_jump)
        return _samples(u.name, t_ns, accm, gyr, a)


def _skeleton(
    task: Task, traj: dict[str, _Trajectory], L: dict[str, float], t: Arr, side: str
) -> dict[str, Arr]:
    """World positions (3, n) of the 20 Kinect joints at times t."""
    n = t.size
    z = np.zeros(n)
    one = np.ones(n)

    def v(x: Arr, y: Arr, zz: Arr) -> Arr:
        return np.stack([x, y, zz])

    hw, sw = L["hip_w"] / 2, L["shoulder_w"] / 2
    if task == "shoulder_abduction":
        ankle_y = L["ankle_h"]
        knee_y = ankle_y + L["shank"]
        hip_y = knee_y + L["thigh"]
        out: dict[str, Arr] = {}
        for s, sz in (("right", 1.0), ("left", -1.0)):
            out[f"ankle_{s}"] = v(z, ankle_y * one, sz * hw * one)
            out[f"knee_{s}"] = v(z, knee_y * one, sz * hw * one)
            out[f"hip_{s}"] = v(z, hip_y * one, sz * hw * one)
            out[f"foot_{s}"] = v(L["foot"] * one, ankle_y * one, sz * hw * one)
        hip_c = v(z, hip_y * one, z)
        lean = z
    else:
        out = {}
        sphi = traj[f"shank_{side}"].eval(t)[0]
        tphi = traj[f"thigh_{side}"].eval(t)[0]
        lean = traj["trunk_lean"].eval(t)[0]
        for s, sz in (("right", 1.0), ("left", -1.0)):
            ankle = v(z, L["ankle_h"] * one, sz * hw * one)
            ds, dt = _d(sphi), _d(tphi)
            knee = ankle - L["shank"] * v(ds[0], ds[1], z)
            hip = knee - L["thigh"] * v(dt[0], dt[1], z)
            out[f"ankle_{s}"], out[f"knee_{s}"], out[f"hip_{s}"] = ankle, knee, hip
            out[f"foot_{s}"] = ankle + v(L["foot"] * one, z, z)
        hip_c = (out["hip_right"] + out["hip_left"]) / 2
    up = v(np.sin(lean), np.cos(lean), z)
    out["hip_center"] = hip_c
    out["spine"] = hip_c + 0.35 * L["trunk"] * up
    sc = hip_c + L["trunk"] * up
    out["shoulder_center"] = sc
    out["head"] = sc + 0.16 * L["trunk"] / 0.3 * up
    for s, sz in (("right", 1.0), ("left", -1.0)):
        sh = sc + v(z, z, sz * sw * one)
        if task == "shoulder_abduction" and s == side:
            phi = traj[f"upper_arm_{side}"].eval(t)[0]
            d = v(z, -np.cos(phi), sz * np.sin(phi))
        else:
            d = v(z, -one, z)
        out[f"shoulder_{s}"] = sh
        out[f"elbow_{s}"] = sh + L["upper_arm"] * d
        out[f"wrist_{s}"] = out[f"elbow_{s}"] + L["forearm"] * d
        out[f"hand_{s}"] = out[f"wrist_{s}"] + L["hand"] * d
    return out


class _Camera:
    """The camera's frames (capture times, drops, latency, gross errors on one
    of ``candidates``, noise), drawn ahead, any run of them on demand.
    ``world(t)``: the skeleton's world positions (3, n) at capture times t and,
    per joint, the frames in which the camera does not track it (absent:
    tracked all along); ``place(rng)``: the camera's pose, a map from world to
    camera coordinates."""

    def __init__(
        self,
        rng: np.random.Generator,
        ce: CameraErrors,
        duration_s: float,
        until_s: float | None,
        start_ns: int,
        name: str,
        candidates: list[str],
        world: Callable[[Arr], tuple[dict[str, Arr], dict[str, NDArray[np.bool_]]]],
        place: Callable[[np.random.Generator], ToCamera],
    ) -> None:
        self.ce, self.until_s, self.start_ns, self.name, self.world = (
            ce,
            until_s,
            start_ns,
            name,
            world,
        )
        self.period = period = 1.0 / ce.rate_hz
        self.n = n = int(duration_s / period)
        self._jitter = _Run(rng, n, lambda g, m: g.uniform(-ce.jitter_ms, ce.jitter_ms, m))
        self._keep = _Run(rng, n, lambda g, m: g.uniform(0, 1, m))
        # latency: a slow random walk inside its range, kept every EVERY frames
        lo, hi = ce.latency_ms
        self._latency0: list[float] = [float(rng.uniform(lo, hi))]

        def keep_latency(first: int, steps: Arr) -> None:
            self._latency0.append(float(self._latency_from(self._latency0[-1], steps)[-1]))

        self._steps = _Run(rng, n, lambda g, m: g.normal(0.0, 3.0, m), keep_latency)
        # gross errors: a Poisson process, one skeleton joint moved for 3-10 frames
        self.gross: list[GrossError] = []
        tg = rng.exponential(60.0 / ce.gross_per_min) if ce.gross_per_min > 0 else math.inf
        while tg < duration_s:
            nf = int(rng.integers(ce.gross_frames[0], ce.gross_frames[1] + 1))
            direc = rng.normal(0.0, 1.0, 3)
            direc /= np.linalg.norm(direc)
            off = direc * rng.uniform(*ce.gross_m)
            self.gross.append(
                GrossError(
                    t0_ns=start_ns + int(tg * 1e9),
                    t1_ns=start_ns + int((tg + nf * period) * 1e9),
                    joint=str(rng.choice(candidates)),
                    offset_m=(float(off[0]), float(off[1]), float(off[2])),
                )
            )
            tg += nf * period + rng.exponential(60.0 / ce.gross_per_min)
        self.to_camera = place(rng)
        joints = list(world(np.zeros(1))[0])
        self._noise = {
            j: [_Run(rng, n, lambda g, m: g.normal(0.0, ce.noise_m, m)) for _ in range(3)]
            for j in joints
        }
        # frames arrive in order, at least 1 ms apart: the last arrival before
        # every EVERY frames
        self._arrived: list[int] = [0]
        for first in range(0, n, EVERY):
            _, _, arrival = self._arrivals(first, min(n, first + EVERY))
            self._arrived.append(max(self._arrived[-1], int(arrival.max(initial=-1))))

    def _latency_from(self, x: float, steps: Arr) -> Arr:
        """Latencies (ms) after ``x``, one per step (ms)."""
        lo, hi = self.ce.latency_ms
        out = []
        for z in steps.tolist():
            x = min(max(x + z, lo), hi)
            out.append(x)
        return np.array(out)

    def _arrivals(self, first: int, b: int) -> tuple[Arr, NDArray[np.int64], NDArray[np.int64]]:
        """Frames ``first`` (a multiple of EVERY) to ``b``: capture times (s
        from the start, and ns), and arrival times of the frames kept (-1:
        dropped)."""
        ce = self.ce
        t = np.arange(first, b) * self.period + self._jitter.values(first, b) * 1e-3
        t = np.clip(t, 0.0, None)
        keep = self._keep.values(first, b) >= ce.drop
        if self.until_s is not None:
            keep &= t < self.until_s
        lat = (
            self._latency_from(self._latency0[first // EVERY], self._steps.values(first, b)) * 1e-3
        )
        t_ns = self.start_ns + np.round(t * 1e9).astype(np.int64)
        arrival = np.full(t_ns.size, -1, dtype=np.int64)
        last = self._arrived[first // EVERY]
        for k in np.flatnonzero(keep).tolist():
            last = max(int(t_ns[k]) + int(lat[k] * 1e9), last + 1_000_000)
            arrival[k] = last
        return t, t_ns, arrival

    def frames(self, t0_ns: int, t1_ns: int) -> list[tuple[int, SkeletonFrame]]:
        """``(arrival_ns, frame)`` of the frames captured in [t0_ns, t1_ns),
        in arrival order."""
        reach = self.ce.jitter_ms * 1e-3 + self.period
        lo = max(0, int(((t0_ns - self.start_ns) * 1e-9 - reach) / self.period))
        hi = min(self.n, int(((t1_ns - self.start_ns) * 1e-9 + reach) / self.period) + 1)
        if hi <= lo:
            return []
        first = (lo // EVERY) * EVERY
        t, t_ns, arrival = self._arrivals(first, hi)
        ks = [
            k
            for k in range(lo, hi)
            if arrival[k - first] >= 0 and t0_ns <= int(t_ns[k - first]) < t1_ns
        ]
        if not ks:
            return []
        a, b = ks[0], ks[-1] + 1
        pos, untracked = self.world(t[a - first : b - first])
        # seen: where the camera puts each joint, noise included (3 lists)
        seen = {
            j: (p + np.stack([run.values(a, b) for run in self._noise[j]])).tolist()
            for j, p in pos.items()
        }
        lost_in = {j: lost.tolist() for j, lost in untracked.items()}
        t_a, t_b = int(t_ns[a - first]), int(t_ns[b - 1 - first])
        gross = [g for g in self.gross if g.t0_ns <= t_b and g.t1_ns > t_a]
        frames: list[tuple[int, SkeletonFrame]] = []
        for k in ks:
            i = k - a
            t_k = int(t_ns[k - first])
            joints: dict[str, tuple[float, float, float]] = {}
            confidence: dict[str, float] = {}
            for j, (xs, ys, zs) in seen.items():
                lost = j in lost_in and bool(lost_in[j][i])
                if lost and self.ce.untracked == "missing":
                    continue
                x, y, zz = xs[i], ys[i], zs[i]
                for g in gross:
                    if g.joint == j and g.t0_ns <= t_k < g.t1_ns:
                        x, y, zz = x + g.offset_m[0], y + g.offset_m[1], zz + g.offset_m[2]
                joints[j] = self.to_camera(x, y, zz)
                confidence[j] = 0.0 if lost else 1.0
            frame = SkeletonFrame(
                t_ns=t_k, seq=k, camera=self.name, joints=joints, confidence=confidence
            )
            frames.append((int(arrival[k - first]), frame))
        return frames
