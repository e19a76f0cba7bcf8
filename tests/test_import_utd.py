"""jointflow import utd-mhad: a real trial into the message contract."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from apps import importers
from pipeline import keys
from pipeline.cli import main as cli_main
from pipeline.mcap_io import read_info
from pipeline.messages import json_schema

TRIAL = "a27_s1_t1"


@pytest.fixture
def utd(shared_data: Path) -> tuple[Path, Path]:
    root = shared_data / "utd-mhad"
    return root / "Inertial" / f"{TRIAL}_inertial.mat", root / "Skeleton" / f"{TRIAL}_skeleton.mat"


def test_import_utd_contract_units_and_span(utd: tuple[Path, Path], tmp_path: Path) -> None:
    inertial, skeleton = utd
    out = tmp_path / "a27.mcap"
    assert cli_main(["import", "utd-mhad", str(inertial), str(skeleton), "-o", str(out)]) == 0
    rec = importers.load_recording(out)
    raw = scipy.io.loadmat(str(inertial))["d_iner"]
    skel = scipy.io.loadmat(str(skeleton))["d_skel"]
    imu = rec.imu["thigh_right"]
    assert len(imu.t_ns) == len(raw) and len(rec.frames) == skel.shape[2]
    np.testing.assert_allclose(imu.acc, raw[:, :3] * 9.80665)
    np.testing.assert_allclose(imu.gyr, np.radians(raw[:, 3:]))
    assert np.all(np.diff(imu.t_ns) == 20_000_000)  # nominal 50 Hz
    # span alignment: first frame at the first sample, last frame at the last
    assert rec.frame_t_ns[0] == imu.t_ns[0] and rec.frame_t_ns[-1] == imu.t_ns[-1]
    assert set(rec.frames[0]) == set(importers.UTD_JOINTS) and len(importers.UTD_JOINTS) == 20
    np.testing.assert_allclose(rec.frames[5]["knee_right"], skel[17, :, 5])
    np.testing.assert_allclose(rec.frames[5]["head"], skel[0, :, 5])
    info = read_info(out)
    meta = info.metadata["jointflow.import"]
    assert "span" in meta["alignment"] and "9.80665" in meta["units"]
    assert "none in the source" in meta["timestamps"]
    topics = {c.topic for c in info.channels.values()}
    assert topics == {
        keys.imu("utd-mhad", "s1", "thigh_right"),
        keys.skeleton("utd-mhad", "s1", "kinect"),
    }
    for c in info.channels.values():
        schema = info.schemas[c.schema_id]
        assert schema.encoding == "jsonschema" and c.message_encoding == "json"
        assert "$ref" not in schema.data.decode()
    assert json.loads(info.schemas[1].data)["title"] in ("ImuSample", "SkeletonFrame")
    assert callable(json_schema)  # the schemas come from the contract types


def test_import_utd_refuses_mismatched_pair(shared_data: Path, tmp_path: Path) -> None:
    root = shared_data / "utd-mhad"
    with pytest.raises(importers.ImportError_, match="not the same trial"):
        importers.import_utd(
            root / "Inertial" / "a27_s1_t1_inertial.mat",
            root / "Skeleton" / "a24_s1_t1_skeleton.mat",
            tmp_path / "x.mcap",
        )


def test_span_times() -> None:
    assert importers.span_times(3, t0_ns=10, span_ns=100) == [10, 60, 110]
    assert importers.span_times(1, t0_ns=5, span_ns=100) == [5]


def test_estimate_alignment_recovers_offset_and_rate() -> None:
    """A camera 8 % slower than the span says, starting 0.15 s early: found again."""
    t = np.arange(200) * 0.02
    phi = 0.6 * np.sin(2 * np.pi * 0.5 * t) ** 2
    gyr = np.zeros((200, 3))
    gyr[:, 2] = np.gradient(phi, t)
    frames = 60
    true_tc = -0.15 + 1.08 * np.linspace(0.0, t[-1], frames)
    cam_phi = 0.8 * np.interp(true_tc, t, phi) + 0.1  # the camera's own scale and zero
    a = importers.estimate_alignment((t * 1e9).astype(np.int64), gyr, cam_phi)
    assert a.scale == pytest.approx(1.08, abs=0.011)
    assert a.offset_s == pytest.approx(-0.15, abs=0.011)
    assert a.slope == pytest.approx(0.8, abs=0.05)


def test_import_utd_estimated_alignment(utd: tuple[Path, Path], tmp_path: Path) -> None:
    inertial, skeleton = utd
    out = tmp_path / "a27e.mcap"
    meta = importers.import_utd(inertial, skeleton, out, align="estimate")
    assert meta["alignment"].startswith("estimate:")
    rec = importers.load_recording(out)
    imu = rec.imu["thigh_right"]
    span = imu.t_ns[-1] - imu.t_ns[0]
    cam = rec.frame_t_ns[-1] - rec.frame_t_ns[0]
    assert 0.85 * span <= cam <= 1.15 * span and np.all(np.diff(rec.frame_t_ns) > 0)
