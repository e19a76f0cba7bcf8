"""The viewer: a recording becomes a .rrd that rerun's own tools load, with the
time series, calibration, modes, presence and the 3D skeleton in it."""

from __future__ import annotations

import math
import subprocess
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader

from operators.viewer import (
    ViewerCore,
    ViewerParams,
    inertial_limbs,
    recording_to_rrd,
    stream_factory,
)
from pipeline import cli
from pipeline.messages import JointAngle
from tests.support.squat import (
    JOINTS,
    L_SHANK,
    Squat,
    skeleton_joints,
    squat_recording,
)

SQ = Squat(rate_hz=100.0, depths_knee_deg=(70.0, 92.0, 80.0), camera_gap=(8.0, 11.0))
PREFIX = "/jf/clinic-a/s01"
RERUN = str(Path(sys.executable).parent / "rerun")


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return squat_recording(tmp_path_factory.mktemp("rec") / "s.mcap", SQ, seed=1, with_imu=False)


@pytest.fixture(scope="module")
def rrd(recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rrd") / "s.rrd"
    n = recording_to_rrd(recording, out)
    assert n > 10_000
    return out


@pytest.fixture(scope="module")
def chunks(rrd: Path) -> list[Any]:
    return list(RrdReader(rrd).store().stream())


def _column(chunks: list[Any], entity: str, name: str) -> list[Any]:
    values: list[Any] = []
    for c in chunks:
        if c.entity_path == entity and not c.is_static:
            rb = c.to_record_batch()
            if name in rb.schema.names:
                values += rb.column(rb.schema.names.index(name)).to_pylist()
    return values


def test_rerun_verifies_the_file(rrd: Path) -> None:
    done = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    printed = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True)
    assert printed.returncode == 0 and "jointflow" in printed.stdout


def test_rerun_verifies_a_file_made_from_batches(tmp_path: Path) -> None:
    """The same session recorded as batches (docs/deviations.md item 9): the
    file loads with rerun's tools and has every sample of every series."""
    from tests.support.mcap import batched
    from tests.support.squat import squat_messages, write_mcap

    sq = Squat(rate_hz=100.0, depths_knee_deg=(70.0, 90.0), camera_gap=(4.0, 6.0))
    records = squat_messages(sq, seed=3, with_imu=False)
    mcap = write_mcap(tmp_path / "b.mcap", batched(records, 10))
    rrd = tmp_path / "b.rrd"
    recording_to_rrd(mcap, rrd)
    done = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    chunks = list(RrdReader(rrd).store().stream())
    for joint in JOINTS:
        for source in ("gyro", "accel", "camera", "fused"):
            key = f"jf/clinic-a/s01/angle/{joint}/{source}"
            want = sum(1 for _, k, _ in records if k == key)
            assert len(_column(chunks, f"/{key}", "Scalars:scalars")) == want > 50, key
        truth = f"jf/clinic-a/s01/truth/{joint}"
        want = sum(1 for _, k, _ in records if k == truth)
        assert len(_column(chunks, f"/{truth}", "Scalars:scalars")) == want > 500


def test_time_series_in_degrees_for_every_source_and_truth(chunks: list[Any]) -> None:
    for joint in JOINTS:
        for source in ("gyro", "accel", "camera", "fused"):
            values = _column(chunks, f"{PREFIX}/angle/{joint}/{source}", "Scalars:scalars")
            assert len(values) > 100, (joint, source)
        truth = [v[0] for v in _column(chunks, f"{PREFIX}/truth/{joint}", "Scalars:scalars")]
        scale = (SQ.ankle_ratio if "ankle" in joint else 1.0) * (
            SQ.right_scale if "right" in joint else 1.0
        )
        assert max(truth) == pytest.approx(92.0 * scale, abs=0.5)  # degrees, not radians
    fused = f"{PREFIX}/angle/knee_left/fused"
    hi = [v[0] for v in _column(chunks, f"{fused}/plus_2sigma", "Scalars:scalars")]
    lo = [v[0] for v in _column(chunks, f"{fused}/minus_2sigma", "Scalars:scalars")]
    mid = [v[0] for v in _column(chunks, fused, "Scalars:scalars")]
    assert len(hi) == len(lo) == len(mid)
    assert np.allclose(np.subtract(hi, mid), 2 * 0.9, atol=1e-6)  # 2σ, σ = 0.9°


def test_logging_is_batched(chunks: list[Any], recording: Path) -> None:
    data = [c for c in chunks if not c.is_static]
    rows = sum(c.num_rows for c in data)
    assert rows > 20_000
    assert len(data) < rows / 50  # columns of many rows, not one call per sample


def test_calibration_mode_and_presence_on_the_timeline(chunks: list[Any]) -> None:
    calib = f"{PREFIX}/calib/knee_left"
    mode = [v[0] for v in _column(chunks, f"{calib}/calibrating", "Scalars:scalars")]
    assert mode[0] == 1.0 and mode[-1] == 0.0
    bias = [v[0] for v in _column(chunks, f"{calib}/gyro_bias_deg_s", "Scalars:scalars")]
    assert bias[-1] == pytest.approx(0.8, abs=1e-6)  # deg/s
    offset = [v[0] for v in _column(chunks, f"{calib}/accel_offset_deg", "Scalars:scalars")]
    assert offset[-1] == pytest.approx(2.0, abs=1e-6)
    events = [v[0] for v in _column(chunks, f"{calib}/events", "TextLog:text")]
    assert "mode: calibrating" in events and "mode: inertial" in events
    assert any("rejected" in e for e in events)
    cam = f"{PREFIX}/skeleton/kinect0"
    present = [v[0] for v in _column(chunks, f"{cam}/present", "Scalars:scalars")]
    assert present == [1.0, 0.0, 1.0]  # there, lost during the gap, back
    assert [v[0] for v in _column(chunks, f"{cam}/events", "TextLog:text")] == [
        "camera present",
        "camera lost",
        "camera present",
    ]


def test_skeleton_keypoints_bones_static_and_inertial_limbs(chunks: list[Any]) -> None:
    cam = f"{PREFIX}/skeleton/kinect0"
    static = [c for c in chunks if c.entity_path == cam and c.is_static]
    assert len(static) == 1
    assert any("AnnotationContext" in n for n in static[0].to_record_batch().schema.names)
    positions = _column(chunks, cam, "Points3D:positions")
    assert len(positions) > 300 and all(len(p) == 20 for p in positions)
    strips = _column(chunks, f"{cam}/inertial", "LineStrips3D:strips")
    assert len(strips) == len(positions)
    assert all(len(s) == 2 for s in strips)  # left and right leg per frame


def test_inertial_limbs_match_the_camera_when_the_estimate_is_right() -> None:
    knee, ankle = math.radians(75), math.radians(22)
    cam = skeleton_joints({"left": knee, "right": knee}, {"left": ankle, "right": ankle})
    xyz = {n: np.array(p) for n, p in cam.items()}
    good = inertial_limbs(xyz, {"knee_left": knee, "ankle_left": ankle})
    assert len(good) == 1
    _hip, knee_p, ankle_p, foot_p = good[0]
    for est, name in ((knee_p, "knee_left"), (ankle_p, "ankle_left"), (foot_p, "foot_left")):
        assert np.linalg.norm(est - xyz[name]) < 1e-9, name
    # A knee estimate 20° off puts the ankle 2·L·sin(10°) away from the camera's.
    bad = inertial_limbs(xyz, {"knee_left": knee + math.radians(20)})
    miss = float(np.linalg.norm(bad[0][2] - xyz["ankle_left"]))
    assert miss == pytest.approx(2 * L_SHANK * math.sin(math.radians(10)), rel=1e-6)
    arm = inertial_limbs(xyz, {"shoulder_abduction_right": math.radians(90)})
    shoulder, elbow = arm[0]
    assert elbow[0] - shoulder[0] == pytest.approx(0.28)  # straight out to the right (+x)


def test_the_buffer_is_bounded(tmp_path: Path) -> None:
    params = ViewerParams(flush_ms=10_000.0, max_pending_rows=500)
    core = ViewerCore(
        "v", params, stream_factory(save=str(tmp_path / "b.rrd"), connect=None, spawn=False)
    )
    key = "jf/x/y/angle/knee_left/fused"
    for i in range(20_000):
        core.step(key, JointAngle(i * 1_000_000, "knee_left", "fused", 0.1, var_rad2=1e-4), 0)
    notes = core.notes()
    # each fused message adds 3 rows (value and the ±2σ band)
    assert int(notes["pending_high_water"]) <= 500 + 3
    assert int(notes["rows_sent"]) + int(notes["pending_rows"]) == 60_000
    assert int(notes["flushes"]) >= 60_000 // 503
    core.close()


def test_params_are_checked() -> None:
    with pytest.raises(ValueError, match="flush_ms"):
        ViewerParams(flush_ms=0.0)
    with pytest.raises(ValueError, match="not both"):
        ViewerParams(save="a.rrd", connect="rerun+http://127.0.0.1:9876/proxy")


def test_command_line(
    recording: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    out = tmp_path / "cli.rrd"
    assert cli.main(["view", str(recording), "--save", str(out)]) == 0
    assert out.stat().st_size > 10_000
    kinds = Counter(
        c.entity_path.split("/")[4]
        for c in RrdReader(out).store().stream()
        if c.entity_path.startswith("/jf/")
    )
    assert set(kinds) >= {"angle", "truth", "calib", "skeleton"}
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli.main(["view", str(recording)]) == 2
    assert "--save FILE.rrd" in capsys.readouterr().err
    assert cli.main(["view", str(tmp_path / "missing.mcap"), "--save", str(out)]) == 2
