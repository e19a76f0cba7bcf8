"""SESSION.toml: the shipped examples load; bad values are refused with the value."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.session import SessionError, load, loads

ROOT = Path(__file__).resolve().parent.parent

BASE = """
site = "clinic-a"
subject = "p0412"
[units.u1]
segment = "thigh_right"
[units.u2]
segment = "shank_right"
along = "+x"
normal = "-z"
rotation = "-y"
[joints.knee_right]
kind = "knee"
proximal = "u1"
distal = "u2"
"""


@pytest.mark.parametrize("name", ["sit_to_stand", "squat", "shoulder_abduction"])
def test_examples_load(name: str) -> None:
    s = load(ROOT / "deploy" / "sessions" / f"{name}.toml")
    assert s.joints and s.units


def test_defaults_and_lambda_name() -> None:
    s = loads(BASE + "[filter]\nlambda = 3.5\n")
    assert s.filter.lambda_ == 3.5
    assert s.filter.accel_form == "atan2"


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        ("[filter]\nalpha = 1.5\n", "1.5"),
        ("[filter]\nr_accel = -1.0\n", "-1.0"),
        ("[filter]\nbogus = 1\n", "bogus"),
        ("[supervisor]\nframe_timeout_ms = 0\n", "frame_timeout_ms"),
    ],
)
def test_bad_values_are_refused_with_the_value(extra: str, needle: str) -> None:
    with pytest.raises(SessionError, match=needle):
        loads(BASE + extra)


def test_bad_axes_and_references() -> None:
    with pytest.raises(SessionError, match="'\\+q'"):
        loads(BASE.replace('along = "+x"', 'along = "+q"'))
    with pytest.raises(SessionError, match="three different axes"):
        loads(BASE.replace('normal = "-z"', 'normal = "-x"'))
    with pytest.raises(SessionError, match="u9"):
        loads(BASE.replace('distal = "u2"', 'distal = "u9"'))
    with pytest.raises(SessionError, match="wants a shank"):
        loads(BASE.replace('distal = "u2"', 'distal = "u1"'))
