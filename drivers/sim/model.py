"""The simulator of the paper's three tasks (docs/simulator.md); walking in 3D
is drivers/sim/walk.py, which shares the error model and the camera below.

Planar segment kinematics (minimum-jerk movements between poses, Flash & Hogan
1985) give every unit its specific force (gravity plus the linear acceleration
of its mounting point on the skin: tangential and centripetal) and its angular
rate; a low-cost MEMS error model corrupts them; a Kinect-like camera sees the
skeleton at 30 Hz, late, noisy, with dropped frames and gross errors. Every
random number comes from one ``numpy.random.Generator`` seeded by ``seed``.

World frame: X anterior, Y up, Z to the subject's right (metres). A segment's
inclination φ (docs/contract.md §1) is the angle of its distal direction
d = (sin φ, −cos φ) from the downward vertical in its plane of motion.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal, Protocol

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
        if self.body is not None:
            return self.body.joint_angle(joint, np.atleast_1d(t)).reshape(t.shape)
        j = self.session.joints[joint]
        return _joint_angle(j, self.session, self._traj, t)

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
            ev += [(b.ts_ns[0] + window + late, 0, bkey, b) for b in batches]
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
                    tb = JointAngleBatch(ts[-1], joint, "truth", ts, [a.angle_rad for a in part])
                    ev.append((first + window + late, 2, bkey, tb))
        ev.sort(key=lambda e: (e[0], e[1]))
        return [(a, k, m) for a, _, k, m in ev]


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


def _d(phi: Arr) -> Arr:
    return np.stack([np.sin(phi), -np.cos(phi)])


def _n(phi: Arr) -> Arr:
    return np.stack([np.cos(phi), np.sin(phi)])


def _point_accel(c: float, h: float, phi: Arr, w: Arr, a: Arr) -> Arr:
    """d²/dt² of c·d(φ) + h·n(φ) (d' = φ'·n, n' = −φ'·d)."""
    d, n = _d(phi), _n(phi)
    return c * (a * n - w**2 * d) + h * (-a * d - w**2 * n)


# --- the inertial units -----------------------------------------------------


def _sample_times(
    rng: np.random.Generator, ie: ImuErrors, t_end: float, start_ns: int
) -> tuple[float, NDArray[np.int64], Arr]:
    """A unit's rate and its jittered sample times (ns, and s from the start)."""
    rate = rng.uniform(*ie.rate_hz)
    period = 1.0 / rate
    n = int(t_end * rate * 1.05) + 10
    dts = period + rng.normal(0.0, ie.jitter_ms * 1e-3, n)
    dts = np.clip(dts, 0.5 * period, 1.5 * period)
    t = np.cumsum(dts) - dts[0] + rng.uniform(0, period)
    t = t[t < t_end]
    t_ns = start_ns + np.round(t * 1e9).astype(np.int64)
    return rate, t_ns, (t_ns - start_ns).astype(np.float64) * 1e-9


@dataclass(frozen=True)
class _Measured:
    """A unit's readings and the errors drawn for them."""

    acc: Arr
    gyr: Arr
    accel_scale: tuple[float, float, float]
    gyro_scale: tuple[float, float, float]
    bias0: tuple[float, float, float]


def _measure(
    rng: np.random.Generator,
    ie: ImuErrors,
    rate: float,
    t: Arr,
    acc_s: Arr,
    gyr_s: Arr,
    bias_jump: Arr,
) -> _Measured:
    """The MEMS error model on a unit's exact specific force and rate (3, n),
    sensor frame: scale errors, a gyro bias (initial, random walk, and
    ``bias_jump`` on every axis), white noise."""
    a_scale = 1.0 + rng.uniform(-ie.scale_error, ie.scale_error, 3)
    g_scale = 1.0 + rng.uniform(-ie.scale_error, ie.scale_error, 3)
    bias0 = rng.choice([-1, 1], 3) * rng.uniform(*ie.gyro_bias_deg_s, 3) * DEG
    dt = np.diff(t, prepend=t[0])
    rw = np.cumsum(
        rng.normal(0.0, 1.0, (3, t.size)) * np.sqrt(dt) * ie.gyro_bias_rw_deg_s_sqrt_s * DEG,
        axis=1,
    )
    bias = bias0[:, None] + rw + bias_jump[None, :]
    gyro_sigma = ie.gyro_noise_deg_s_sqrt_hz * DEG * math.sqrt(rate / 2)
    acc_sigma = ie.accel_noise_ug_sqrt_hz * 1e-6 * G * math.sqrt(rate / 2)
    gyr = g_scale[:, None] * gyr_s + bias + rng.normal(0.0, gyro_sigma, (3, t.size))
    accm = a_scale[:, None] * acc_s + rng.normal(0.0, acc_sigma, (3, t.size))
    a3, g3, b3 = a_scale.tolist(), g_scale.tolist(), bias0.tolist()
    return _Measured(accm, gyr, (a3[0], a3[1], a3[2]), (g3[0], g3[1], g3[2]), (b3[0], b3[1], b3[2]))


def _samples(unit: str, t_ns: NDArray[np.int64], acc: Arr, gyr: Arr) -> list[ImuSample]:
    gl, al = gyr.T.tolist(), acc.T.tolist()
    tl = t_ns.tolist()
    return [
        ImuSample(t_ns=tl[k], seq=k, unit=unit, acc_m_s2=(*al[k],), gyr_rad_s=(*gl[k],))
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


def simulate_planar(
    task: Task,
    seed: int,
    duration_s: float = 120.0,
    *,
    camera_until_s: float | None = None,
    displace: Displacement | None = None,
    imu_errors: ImuErrors | None = None,
    camera_errors: CameraErrors | None = None,
    start_ns: int = 1_700_000_000_000_000_000,
    site: str = "sim",
    subject: str = "s01",
    camera_name: str = "kinect0",
) -> Simulation:
    """Simulate one session of a planar ``task`` (``drivers.sim.simulate``
    dispatches walking to drivers/sim/walk.py)."""
    if task not in PLANAR_TASKS:
        raise ValueError(f"task {task!r} is not one of {PLANAR_TASKS}")
    if duration_s <= 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    ie = imu_errors or ImuErrors()
    ce = camera_errors or CameraErrors()
    rng = np.random.default_rng(seed)
    session = default_session(task, site=site, subject=subject)
    side = "right"
    traj, _rest = _task_trajectories(task, rng, duration_s, side)
    height = rng.uniform(1.55, 1.90)
    lengths = {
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

    t_end = duration_s
    imu: dict[str, list[ImuSample]] = {}
    unit_truth: dict[str, UnitTruth] = {}
    sample_times: dict[str, NDArray[np.int64]] = {}
    for uname, unit in session.units.items():
        seg = unit.segment
        seg_kind = seg.rsplit("_", 1)[0]
        rate, t_ns, t = _sample_times(rng, ie, t_end, start_ns)
        sample_times[uname] = t_ns
        phi, w, a = traj[seg].eval(t)
        frac = rng.uniform(*ie.mount_fraction)
        h = rng.uniform(*ie.skin_offset_m)
        # linear acceleration of the mounting point (world plane), chain from the
        # fixed ankle (legs) or shoulder (arm)
        if seg_kind == "shank":
            acc = _point_accel(-(1 - frac) * lengths["shank"], h, phi, w, a)
        elif seg_kind == "thigh":
            sphi, sw, sa = traj[f"shank_{side}"].eval(t)
            acc = _point_accel(-lengths["shank"], 0.0, sphi, sw, sa)
            acc = acc + _point_accel(-(1 - frac) * lengths["thigh"], h, phi, w, a)
        elif seg_kind == "foot":
            acc = _point_accel(0.0, 0.0, phi, w, a)  # the foot stays flat on the floor
        else:  # upper arm about a fixed shoulder
            acc = _point_accel(frac * lengths["upper_arm"], h, phi, w, a)
        f_world = acc + np.array([[0.0], [G]])
        # misalignment about the joint axis, and a displacement mid-session
        delta = np.full_like(t, mis[uname])
        bias_jump = np.zeros_like(t)
        if displace is not None and displace.unit == uname:
            after = t >= displace.start_s(duration_s)
            delta = delta + np.where(after, displace.delta_deg * DEG, 0.0)
            bias_jump = np.where(after, displace.bias_change_deg_s * DEG, 0.0)
        ps = phi + delta
        f_along = f_world[0] * -np.sin(ps) + f_world[1] * np.cos(ps)
        f_normal = f_world[0] * np.cos(ps) + f_world[1] * np.sin(ps)
        # sensor frame: x along (proximal), z normal, y the joint axis (+dφ/dt)
        acc_s = np.stack([f_along, np.zeros_like(t), f_normal])
        gyr_s = np.stack([np.zeros_like(t), w, np.zeros_like(t)])
        drawn = _measure(rng, ie, rate, t, acc_s, gyr_s, bias_jump)
        imu[uname] = _samples(uname, t_ns, drawn.acc, drawn.gyr)
        unit_truth[uname] = UnitTruth(
            segment=seg,
            rate_hz=rate,
            misalignment_rad=mis[uname],
            gyro_bias_rad_s=drawn.bias0,
            accel_scale=drawn.accel_scale,
            gyro_scale=drawn.gyro_scale,
            mount_fraction=frac,
            skin_offset_m=h,
        )

    # truth per joint at its distal unit's sample times; e_θ = θ − θ_a
    truth: dict[str, list[JointAngle]] = {}
    net: dict[str, float] = {}
    for jname, j in session.joints.items():
        tn = sample_times[j.distal]
        vals = _joint_angle(j, session, traj, (tn - start_ns).astype(np.float64) * 1e-9)
        truth[jname] = [
            JointAngle(t_ns=a, joint=jname, source="truth", angle_rad=b)
            for a, b in zip(tn.tolist(), vals.tolist(), strict=True)
        ]
        cp, cd, _ = JOINT_FORM[j.kind]
        e = -cd * mis[j.distal] - (cp * mis[j.proximal] if j.proximal in mis else 0.0)
        net[jname] = e

    candidates = (
        [f"elbow_{side}", f"wrist_{side}", f"shoulder_{side}"]
        if task == "shoulder_abduction"
        else [f"knee_{side}", f"ankle_{side}", f"foot_{side}", f"hip_{side}"]
    )

    def in_front(rng: np.random.Generator) -> ToCamera:
        depth = rng.uniform(2.2, 3.0)
        # camera frame (Kinect): x = subject's right, y up, z depth away from the camera
        return lambda x, y, z: (float(z), float(y), float(depth - x))

    camera, gross = _camera(
        rng,
        ce,
        duration_s,
        camera_until_s,
        start_ns,
        camera_name,
        candidates,
        lambda t: (_skeleton(task, traj, lengths, t, side), {}),
        in_front,
    )
    seg_len = {
        f"thigh_{side}": lengths["thigh"],
        f"shank_{side}": lengths["shank"],
        f"foot_{side}": lengths["foot"],
        f"upper_arm_{side}": lengths["upper_arm"],
    }
    return Simulation(
        task=task,
        seed=seed,
        duration_s=duration_s,
        start_ns=start_ns,
        session=session,
        camera_name=camera_name,
        imu=imu,
        camera=camera,
        truth=truth,
        units=unit_truth,
        net_offset_rad=net,
        gross_errors=gross,
        segment_lengths_m=seg_len,
        _traj=traj,
    )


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


def _camera(
    rng: np.random.Generator,
    ce: CameraErrors,
    duration_s: float,
    until_s: float | None,
    start_ns: int,
    name: str,
    candidates: list[str],
    world: Callable[[Arr], tuple[dict[str, Arr], dict[str, NDArray[np.bool_]]]],
    place: Callable[[np.random.Generator], ToCamera],
) -> tuple[list[tuple[int, SkeletonFrame]], list[GrossError]]:
    """The camera's frames: capture times, drops, latency, gross errors on one of
    ``candidates``, noise. ``world(t)``: the skeleton's world positions (3, n) at
    the capture times and, per joint, the frames in which the camera does not
    track it (absent: tracked all along); ``place(rng)``: the camera's pose, a
    map from world to camera coordinates."""
    period = 1.0 / ce.rate_hz
    n = int(duration_s / period)
    t = np.arange(n) * period + rng.uniform(-ce.jitter_ms, ce.jitter_ms, n) * 1e-3
    t = np.clip(t, 0.0, None)
    keep = rng.uniform(0, 1, n) >= ce.drop
    if until_s is not None:
        keep &= t < until_s
    # latency: a slow random walk inside its range; frames arrive in order
    lo, hi = ce.latency_ms
    lat = np.empty(n)
    x = rng.uniform(lo, hi)
    for k in range(n):
        x = float(np.clip(x + rng.normal(0.0, 3.0), lo, hi))
        lat[k] = x * 1e-3
    # gross errors: a Poisson process, one skeleton joint moved for 3-10 frames
    gross: list[GrossError] = []
    tg = rng.exponential(60.0 / ce.gross_per_min) if ce.gross_per_min > 0 else math.inf
    while tg < duration_s:
        nf = int(rng.integers(ce.gross_frames[0], ce.gross_frames[1] + 1))
        direc = rng.normal(0.0, 1.0, 3)
        direc /= np.linalg.norm(direc)
        off = direc * rng.uniform(*ce.gross_m)
        gross.append(
            GrossError(
                t0_ns=start_ns + int(tg * 1e9),
                t1_ns=start_ns + int((tg + nf * period) * 1e9),
                joint=str(rng.choice(candidates)),
                offset_m=(float(off[0]), float(off[1]), float(off[2])),
            )
        )
        tg += nf * period + rng.exponential(60.0 / ce.gross_per_min)
    pos, untracked = world(t)
    to_camera = place(rng)
    frames: list[tuple[int, SkeletonFrame]] = []
    noise = {j: rng.normal(0.0, ce.noise_m, (3, n)) for j in pos}
    last_arrival = 0
    for k in range(n):
        if not keep[k]:
            continue
        t_ns = start_ns + round(float(t[k]) * 1e9)
        joints: dict[str, tuple[float, float, float]] = {}
        confidence: dict[str, float] = {}
        for j, p in pos.items():
            lost = j in untracked and bool(untracked[j][k])
            if lost and ce.untracked == "missing":
                continue
            x, y, zz = p[0, k] + noise[j][0, k], p[1, k] + noise[j][1, k], p[2, k] + noise[j][2, k]
            for g in gross:
                if g.joint == j and g.t0_ns <= t_ns < g.t1_ns:
                    x, y, zz = x + g.offset_m[0], y + g.offset_m[1], zz + g.offset_m[2]
            joints[j] = to_camera(x, y, zz)
            confidence[j] = 0.0 if lost else 1.0
        arrival = max(t_ns + int(lat[k] * 1e9), last_arrival + 1_000_000)
        last_arrival = arrival
        frames.append(
            (
                arrival,
                SkeletonFrame(t_ns=t_ns, seq=k, camera=name, joints=joints, confidence=confidence),
            )
        )
    return frames, gross
