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

from drivers.sim.model import (
    PLANAR_TASKS,
    TASKS,
    CameraErrors,
    Displacement,
    GrossError,
    ImuErrors,
    SimMessage,
    Simulation,
    Task,
    UnitTruth,
    default_session,
    simulate_planar,
)
from drivers.sim.walk import simulate_walk


def simulate(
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
    """Simulate one session of ``task`` (see the module docstring)."""
    if task != "walk":
        return simulate_planar(
            task,
            seed,
            duration_s,
            camera_until_s=camera_until_s,
            displace=displace,
            imu_errors=imu_errors,
            camera_errors=camera_errors,
            start_ns=start_ns,
            site=site,
            subject=subject,
            camera_name=camera_name,
        )
    if duration_s <= 0:
        raise ValueError(f"duration_s must be > 0, got {duration_s!r}")
    return simulate_walk(
        seed,
        duration_s,
        camera_until_s=camera_until_s,
        displace=displace,
        imu_errors=imu_errors or ImuErrors(),
        camera_errors=camera_errors or CameraErrors(),
        start_ns=start_ns,
        site=site,
        subject=subject,
        camera_name=camera_name,
    )


__all__ = [
    "PLANAR_TASKS",
    "TASKS",
    "CameraErrors",
    "Displacement",
    "GrossError",
    "ImuErrors",
    "SimMessage",
    "Simulation",
    "Task",
    "UnitTruth",
    "default_session",
    "simulate",
]
