"""Simulated sessions of the paper's three tasks (docs/simulator.md).

Usage::

    from drivers.sim import simulate, Displacement

    sim = simulate("squat", seed=1, duration_s=120.0, camera_until_s=60.0)
    sim.session                      # pipeline.session.Session: units, axes, joints
    sim.imu["shank_right"]           # list[ImuSample], t_ns in sensor (shared) time
    sim.camera                       # list[(arrival_ns, SkeletonFrame)], arrival order;
                                     # frame.t_ns is the capture time (60-120 ms earlier)
    sim.truth["knee_right"]          # list[JointAngle] (source "truth") at the joint's
                                     # distal unit's sample times
    sim.truth_at("knee_right", t_ns) # exact truth (rad) at any time(s)
    sim.events()                     # [(arrival_ns, "imu"|"skeleton", msg)] merged
    sim.messages(batch_ms=10, truth=True)
                                     # [(arrival_ns, key, msg)] as on the bus: ImuBatch on
                                     # imu/{unit}/batch, SkeletonFrame, JointAngleBatch on
                                     # truth/{joint}/batch (batch_ms 0: per-sample keys)
    sim.net_offset_rad, sim.units    # what the error model drew (for tests)

    session = plan("squat", 1, 1200.0, Options(camera_until_s=600.0))
    for t0, t1 in windows(session.duration_s, 10.0):
        session.imu_window("shank_right", t0, t1)   # what ``sim.imu`` holds in [t0, t1)
        session.camera_window(t0, t1)               # frames captured in [t0, t1)
        session.truth_window("knee_right", t0, t1)

``simulate`` evaluates every message of the session at once; ``plan`` draws
what must be fixed up front (the motion, the subject, every random draw's
generator state every EVERY draws) and evaluates any window on demand, the
same samples bit for bit: a long session's memory is its window's.

Tasks: ``sit_to_stand`` and ``squat`` (units thigh_right, shank_right,
foot_right; joints knee_right, ankle_right) and ``shoulder_abduction`` (unit
upper_arm_right; joint shoulder_abduction_right), planar (PLANAR_TASKS); and
``walk`` in 3D (drivers/sim/walk.py: units on the thigh, shank and foot of both
legs; joints knee_* and ankle_*; the units' mountings in ``units[...]``, not in
the session). Each starts from its resting pose (seated for sit-to-stand,
standing otherwise) held 2 s. ``displace=Displacement(unit, at_s, delta_deg)``
(or ``at_fraction=``) slips a unit mid-session; drivers/sim/situations.py names
the supervisor's situations. Everything is deterministic in ``seed``.
"""

from __future__ import annotations

from typing import Any

from drivers.sim.model import (
    PLANAR_TASKS,
    TASKS,
    CameraErrors,
    Displacement,
    GrossError,
    ImuErrors,
    Options,
    Plan,
    Planned,
    SessionPlan,
    SimMessage,
    Simulation,
    Task,
    UnitTruth,
    default_session,
    windows,
)
from drivers.sim.walk import WalkPlan


def plan(
    task: Task, seed: int, duration_s: float = 120.0, options: Options | None = None
) -> Planned[Any]:
    """One session of ``task`` drawn ahead, its messages evaluated on demand
    in any time window (memory grows with the window, not the session)."""
    options = options or Options()
    if task == "walk":
        return WalkPlan(seed, duration_s, options)
    return Plan(task, seed, duration_s, options)


def simulate(task: Task, seed: int, duration_s: float = 120.0, **options: Any) -> Simulation:
    """Simulate one session of ``task``, every message evaluated (see the
    module docstring); ``options``: the fields of ``Options``."""
    return plan(task, seed, duration_s, Options(**options)).whole()


__all__ = [
    "PLANAR_TASKS",
    "TASKS",
    "CameraErrors",
    "Displacement",
    "GrossError",
    "ImuErrors",
    "Options",
    "Plan",
    "Planned",
    "SessionPlan",
    "SimMessage",
    "Simulation",
    "Task",
    "UnitTruth",
    "WalkPlan",
    "default_session",
    "plan",
    "simulate",
    "windows",
]
