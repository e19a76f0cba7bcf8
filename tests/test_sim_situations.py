"""The supervisor's situations as simulator options (drivers/sim/situations.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray

from drivers.sim import Simulation, situations


def _gyro(sim: Simulation, unit: str) -> NDArray[np.float64]:
    return np.array([s.gyr_rad_s for s in sim.imu[unit]])


@pytest.mark.slow
def test_drift_is_a_random_walk_of_the_bias() -> None:
    """A still unit (the squat's foot) reads its bias: over 100 s it moves by
    0.05 °/s/√s × √100 = 0.5 °/s (σ per axis) in ``drift``, ten times the default's."""
    moves = {}
    for rw in (0.05, 0.005):
        d = []
        for seed in range(1, 6):
            sim = situations.foot_flat(rw).simulate(seed, 110.0)
            g = _gyro(sim, "foot_right")
            t = np.array([s.t_ns for s in sim.imu["foot_right"]]) - sim.start_ns
            first, last = g[t < 5e9].mean(axis=0), g[t > 105e9].mean(axis=0)
            d.extend(np.degrees(last - first))
        moves[rw] = float(np.sqrt(np.mean(np.square(d))))
    assert 0.3 < moves[0.05] < 0.8
    assert moves[0.005] < 0.15


def test_displaced_turns_one_unit_at_the_fraction() -> None:
    base = situations.drift("sit_to_stand")
    moved = base.displaced(6.0, 0.7)
    assert base.unit(3) is None and moved.unit(3) in ("thigh_right", "shank_right", "foot_right")
    assert len({moved.unit(s) for s in range(1, 30)}) == 3  # drawn per seed
    a, b = base.simulate(3, 40.0), moved.simulate(3, 40.0)
    unit = moved.unit(3)
    assert unit is not None
    at = a.start_ns + 28 * 10**9
    for name in a.imu:
        pairs = list(zip(a.imu[name], b.imu[name], strict=True))
        if name != unit:
            assert all(x == y for x, y in pairs)
            continue
        assert all(x == y for x, y in pairs if x.t_ns < at)
        # the accelerometer turned by 6° about the joint axis (sensor y)
        ang = [
            math.degrees(
                math.atan2(y.acc_m_s2[2], y.acc_m_s2[0]) - math.atan2(x.acc_m_s2[2], x.acc_m_s2[0])
            )
            for x, y in pairs
            if x.t_ns >= at
        ]
        assert abs(float(np.median(ang)) - 6.0) < 0.5


def test_foot_flat_squat_has_a_still_segment() -> None:
    sim = situations.foot_flat().simulate(1, 30.0)
    foot = _gyro(sim, "foot_right")
    shank = _gyro(sim, "shank_right")
    assert np.degrees(np.std(foot[:, 1])) < 0.5  # bias drift and noise only
    assert np.degrees(np.std(shank[:, 1])) > 10.0  # the shank squats


def test_large_bias_on_every_axis_of_every_unit() -> None:
    for task in ("squat", "walk"):
        sim = situations.large_bias(task).simulate(2, 5.0)
        for u in sim.units.values():
            b = np.degrees(np.abs(u.gyro_bias_rad_s))
            assert np.all((b >= 15.0) & (b <= 20.0))
