"""The supervisor's situations (issue 18 item 5) as simulator options.

A supervisor must tell these apart (docs/simulator.md, "Situations"):

- ``drift``: a gyro bias that drifts (random walk, 0.05 °/s/√s by default: ten
  times issue 3's), nothing displaced: no recalibration flag is right;
- ``displaced``: the same, and one unit turned by ``delta_deg`` (6°) about the
  joint axis at ``at_fraction`` (0.7) of the session: a flag is right;
- ``foot_flat``: a squat, whose foot stays flat on the floor: a segment of the
  limb stands still while the others move (no swap to report);
- ``large_bias``: a large constant gyro bias on every unit, 15-20 °/s per axis
  (the MPU-6050's zero-rate tolerance is ±20 °/s): a unit that does not move
  integrates 6-8° in 0.4 s (no swap to report either).

``Situation(...).simulate(seed, ...)`` gives the session; ``displaced()``
makes any situation a displaced one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from drivers.sim import simulate
from drivers.sim.model import Displacement, ImuErrors, Simulation, Task, default_session

DRIFT_DEG_S_SQRT_S = 0.05
LARGE_BIAS_DEG_S = (15.0, 20.0)


@dataclass(frozen=True)
class Situation:
    name: str
    task: Task
    imu_errors: ImuErrors
    #: the displacement's size and time; the unit is drawn per seed
    delta_deg: float = 0.0
    at_fraction: float = 0.7

    def displaced(self, delta_deg: float = 6.0, at_fraction: float = 0.7) -> Situation:
        return replace(self, delta_deg=delta_deg, at_fraction=at_fraction)

    def unit(self, seed: int) -> str | None:
        """The unit displaced in session ``seed`` (None: none), drawn apart from
        the simulator's own random numbers."""
        if self.delta_deg == 0.0:
            return None
        units = sorted(default_session(self.task).units)
        return units[int(np.random.default_rng([seed, 18]).integers(len(units)))]

    def simulate(
        self, seed: int, duration_s: float = 120.0, *, camera_until_s: float | None = None
    ) -> Simulation:
        unit = self.unit(seed)
        displace = (
            None
            if unit is None
            else Displacement(unit, delta_deg=self.delta_deg, at_fraction=self.at_fraction)
        )
        return simulate(
            self.task,
            seed,
            duration_s,
            camera_until_s=camera_until_s,
            displace=displace,
            imu_errors=self.imu_errors,
        )


def drift(task: Task = "sit_to_stand", rw_deg_s_sqrt_s: float = DRIFT_DEG_S_SQRT_S) -> Situation:
    return Situation("drift", task, ImuErrors(gyro_bias_rw_deg_s_sqrt_s=rw_deg_s_sqrt_s))


def foot_flat(rw_deg_s_sqrt_s: float = DRIFT_DEG_S_SQRT_S) -> Situation:
    return Situation("foot_flat", "squat", ImuErrors(gyro_bias_rw_deg_s_sqrt_s=rw_deg_s_sqrt_s))


def large_bias(
    task: Task = "squat",
    bias_deg_s: tuple[float, float] = LARGE_BIAS_DEG_S,
    rw_deg_s_sqrt_s: float = DRIFT_DEG_S_SQRT_S,
) -> Situation:
    errors = ImuErrors(gyro_bias_deg_s=bias_deg_s, gyro_bias_rw_deg_s_sqrt_s=rw_deg_s_sqrt_s)
    return Situation("large_bias", task, errors)
