"""The synthetic squat of tests/support/squat.py: its truth has the repetitions
asked for, and its skeleton model gives back the knee angle (Eq. 1)."""

from __future__ import annotations

import math

import numpy as np

from tests.support.squat import Squat, skeleton_joints, truth_deg

# -- tests of the fixture itself ------------------------------------------------------


def test_truth_has_the_repetitions_asked_for() -> None:
    sq = Squat()
    t = np.arange(0, sq.duration_s, 0.01)
    knee = truth_deg(sq, t, "knee_left")
    assert knee.max() == pytest_approx(max(sq.depths_knee_deg), 0.1)
    assert knee[0] == 0.0 and knee[-1] == 0.0


def test_skeleton_model_gives_back_the_knee_angle() -> None:
    knee, ankle = math.radians(80), math.radians(25)
    j = skeleton_joints({"left": knee, "right": knee}, {"left": ankle, "right": ankle})
    p1 = np.subtract(j["knee_left"], j["hip_left"])
    p2 = np.subtract(j["ankle_left"], j["knee_left"])
    eq1 = math.acos(np.dot(p1, p2) / np.linalg.norm(p1) / np.linalg.norm(p2))  # Eq. 1
    assert abs(eq1 - knee) < 1e-9


def pytest_approx(x: float, tol: float) -> object:
    import pytest

    return pytest.approx(x, abs=tol)
