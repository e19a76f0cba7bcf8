"""operators/hinge.py: a hinge's relative sign (j_d's against j_p's) without a
camera. The data tells it where the fit with j_d flipped leaves several times
the accelerometer residual (``HingeFit.sign_ratio`` >= ``SIGN_RATIO_MIN``),
however little acceleration lies along the axis; a planar motion does not
(with j_d flipped the fit is as good), and there the session's rotation axes
decide (docs/contract.md §1.7)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import msgspec
import numpy as np
import pytest

from drivers.sim import Options, Simulation, WalkPlan, simulate
from drivers.sim.walk import Gait
from operators import hinge
from operators.estimation import EstimationCore
from pipeline import keys
from pipeline import session as session_mod
from pipeline.messages import ImuSample, JointAngle

Z = np.array([0.0, 0.0, 1.0])  # the knee's axis in the walking segments' frames
FIRST_FIT_NS = 10_000_000_000  # the first fit's samples: hinge_learn_s


@functools.cache
def slow_walk(seed: int) -> Simulation:
    """Walking at 70-85 steps/min (the simulator's default: 100-120)."""
    return WalkPlan(seed, 25.0, Options(), gait=Gait(cadence_steps_min=(70.0, 85.0))).whole()


def rows(sim: Simulation, unit: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ms = sim.imu[unit]
    t = np.array([m.t_ns for m in ms], dtype=np.int64)
    return t, np.array([m.acc_m_s2 for m in ms]), np.array([m.gyr_rad_s for m in ms])


def first_fit(sim: Simulation, prox: str, dist: str) -> hinge.Hinge:
    """A fit over the first FIRST_FIT_NS of both units (the proximal's rows at
    the distal's times)."""
    tp, ap, gp = rows(sim, prox)
    td, ad, gd = rows(sim, dist)
    keep = (td > tp[0]) & (td < sim.start_ns + FIRST_FIT_NS)
    td, ad, gd = td[keep], ad[keep], gd[keep]

    def at(x: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(td, tp, x[:, k]) for k in range(3)], axis=1)

    return hinge.fit_hinge(td, at(gp), at(ap), gd, ad)


def no_camera(s: session_mod.Session, **units: session_mod.Unit) -> session_mod.Session:
    """``s`` with the front end, started from the resting pose, no camera."""
    return msgspec.structs.replace(
        s,
        units={**s.units, **units},
        filter=msgspec.structs.replace(s.filter, method="vqf"),
        supervisor=msgspec.structs.replace(s.supervisor, init="rest", camera_operator=""),
    )


def rmse_deg(sim: Simulation, s: session_mod.Session, joint: str) -> float:
    """``joint``'s fused angle against the truth over the session, no camera."""
    core = EstimationCore("estimation", s, publish=("fused",), persist=False)
    t: list[int] = []
    v: list[float] = []
    for arrival, _, msg in sim.events():
        if not isinstance(msg, ImuSample):
            continue
        for _, m in core.step(keys.imu(s.site, s.subject, msg.unit), msg, arrival):
            if type(m) is JointAngle and m.joint == joint:
                t.append(m.t_ns)
                v.append(m.angle_rad)
    assert t, f"{joint}: no angle"
    err = np.degrees(np.asarray(v) - sim.truth_at(joint, np.asarray(t, dtype=np.int64)))
    return float(np.sqrt(np.mean(err**2)))


@pytest.mark.slow  # 3.5-4.5 s: the fast tier stays under a minute
def test_a_slow_walk_tells_the_sign_with_little_acceleration_along_the_axis() -> None:
    """At 70-85 steps/min a knee has less than 1 m/s² along its axis, yet with
    j_d flipped the fit leaves many times the accelerometer residual: the sign
    is the data's. (A floor of 1 m/s² left it to the session's axes, which a
    unit strapped on at random gets right half the time: 26° RMSE here.)"""
    sim = slow_walk(33)
    fit = first_fit(sim, "thigh_right", "shank_right")
    assert fit.axes.along_axis_m_s2 < 1.0
    assert fit.axes.sign_ratio >= 2 * hinge.SIGN_RATIO_MIN
    j_p, j_d = (np.array(sim.units[u].mounting).T @ Z for u in ("thigh_right", "shank_right"))
    assert (float(fit.axes.axis_p @ j_p) > 0) == (float(fit.axes.axis_d @ j_d) > 0)
    s = no_camera(sim.session)
    hints = [(s.units[u].rotation, float(np.array(sim.units[u].mounting).T[:, 1] @ Z)) for u in
             ("thigh_right", "shank_right")]  # fmt: skip
    # the session's axes (+y both) would give the wrong relative sign here
    assert (hints[0][1] > 0) != (hints[1][1] > 0)
    for joint in ("knee_right", "knee_left"):
        assert rmse_deg(sim, s, joint) < 3.0, joint


def upside_down(sim: Simulation, unit: str) -> Simulation:
    """``unit`` strapped on turned half about its along axis (x): its y and z
    read negated."""

    def turned(m: ImuSample) -> ImuSample:
        a, g = m.acc_m_s2, m.gyr_rad_s
        return msgspec.structs.replace(
            m, acc_m_s2=(a[0], -a[1], -a[2]), gyr_rad_s=(g[0], -g[1], -g[2])
        )

    imu: dict[str, Any] = {**sim.imu, unit: [turned(m) for m in sim.imu[unit]]}
    return dataclasses.replace(sim, imu=imu)


def test_a_planar_motion_leaves_the_sign_to_the_session() -> None:
    """A squat moves in one plane: with j_d flipped the fit is as good (ratio
    about 1), so the data does not tell the relative sign. The shank's unit
    turned upside down: said so in the session (rotation -y), the knee follows
    the truth; not said, it takes the session's word and is wrong."""
    sim = upside_down(simulate("squat", 3, 30.0), "shank_right")
    fit = first_fit(sim, "thigh_right", "shank_right")
    assert fit.axes.sign_ratio < 1.5 < hinge.SIGN_RATIO_MIN
    told = session_mod.Unit(segment="shank_right", normal="-z", rotation="-y")
    assert rmse_deg(sim, no_camera(sim.session, shank_right=told), "knee_right") < 2.0
    assert rmse_deg(sim, no_camera(sim.session), "knee_right") > 10.0
