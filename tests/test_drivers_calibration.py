"""Per-unit calibration: TOML in, counts to SI; bad files refused with the bad value named."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.calibration import (
    ACC_SCALE_DEFAULT,
    Calibration,
    CalibrationFile,
    SensorCalibration,
)

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "deploy" / "imu-calibration.example.toml"


def test_example_file_loads_and_applies() -> None:
    cal = Calibration.load(EXAMPLE)
    assert cal.unit == "thigh_right" and cal.input == "raw"
    acc, gyr = cal.to_si((12.0, -3.0, 40.0 + 2048.0), (-4.0, 2.5, 100.0))
    # output x = sensor z, y = -sensor y, z = sensor x (offsets removed first)
    assert acc == pytest.approx((2048 * 0.0047967, 0.0, 0.0))
    assert gyr == pytest.approx((100 * 0.00106526443603169, 0.0, 0.0))


def test_defaults() -> None:
    cal = Calibration()
    acc, gyr = cal.to_si((0.0, 0.0, 2048.0), (0.0, 16384.0, 0.0))
    assert acc == pytest.approx((0.0, 0.0, 2048 * ACC_SCALE_DEFAULT))
    assert acc[2] == pytest.approx(9.80665)  # 1 g at ±16 g full scale
    assert gyr[1] == pytest.approx(math.radians(1000.0))
    si = Calibration(fmt="csv")  # CSV lines are SI unless the file says raw
    assert si.to_si((0.1, 0.2, 9.8), (1.0, 2.0, 3.0)) == ((0.1, 0.2, 9.8), (1.0, 2.0, 3.0))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("scal = 1.0", "unknown field `scal`"),
        ("[accelerometer]\nscale = [1.0, 0.0, 1.0]", r"accelerometer.scale\[1\] = 0.0"),
        ("[gyroscope]\nscale = -2.0", "gyroscope.scale = -2.0"),
        ('[accelerometer]\naxes = ["x", "x", "z"]', "exactly once"),
        ('[gyroscope]\naxes = ["x", "q", "z"]', r"gyroscope.axes\[1\] = 'q'"),
        ("[gyroscope]\noffset = [1.0, 2.0]", "gyroscope.offset"),
        ('input = "volts"', "input"),
        ("[accelerometer]\nscale = nan", "accelerometer.scale = nan"),
        ("[accelerometer\n", "calibration"),
    ],
)
def test_bad_files_are_refused_naming_the_value(tmp_path: Path, text: str, message: str) -> None:
    f = tmp_path / "cal.toml"
    f.write_text(text)
    with pytest.raises(ValueError, match=message):
        Calibration.load(f)


def test_si_input_is_for_csv_only() -> None:
    with pytest.raises(ValueError, match="binary frames are raw"):
        Calibration(CalibrationFile(input="si"), fmt="binary")
    raw_csv = Calibration(CalibrationFile(input="raw"), fmt="csv")
    assert raw_csv.to_si((0.0, 0.0, 2048.0), (0.0, 0.0, 0.0))[0][2] == pytest.approx(9.80665)


def test_missing_file() -> None:
    with pytest.raises(FileNotFoundError):
        Calibration.load("/nonexistent/cal.toml")


axis_perm = st.permutations(["x", "y", "z"]).flatmap(
    lambda p: st.tuples(*(st.sampled_from([a, "-" + a]) for a in p))
)
pos = st.floats(1e-6, 10.0)
vec = st.tuples(st.floats(-1000, 1000), st.floats(-1000, 1000), st.floats(-1000, 1000))


@given(axis_perm, st.tuples(pos, pos, pos), vec, vec)
def test_inverse_round_trips(
    axes: tuple[str, str, str],
    scale: tuple[float, float, float],
    offset: tuple[float, float, float],
    si: tuple[float, float, float],
) -> None:
    spec = SensorCalibration(scale=list(scale), offset=list(offset), axes=list(axes))
    cal = Calibration(CalibrationFile(accelerometer=spec, gyroscope=spec))
    back = cal.acc.to_si(cal.acc.from_si(si))
    assert back == pytest.approx(si, rel=1e-9, abs=1e-6)
