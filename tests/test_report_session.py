"""``jointflow report`` on a simulated squat session: repetitions, ranges of
motion against the truth, figures, summary.json, data quality, command line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from apps.report import (
    DetectParams,
    build_report,
    detect_repetitions,
    load_session,
    session_from_messages,
    write_report,
)
from pipeline import cli
from pipeline.messages import encode
from tests.support.squat import JOINTS, Squat, squat_messages, squat_recording, truth_deg

pytestmark = pytest.mark.slow  # a squat session's report, its figures

SQ = Squat(rate_hz=100.0)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return squat_recording(tmp_path_factory.mktemp("rec") / "session.mcap", SQ, seed=3)


@pytest.fixture(scope="module")
def report_dir(recording: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report")
    build_report(recording, out)
    return out


def _expected_rom(joint: str) -> list[tuple[float, float]]:
    scale = SQ.ankle_ratio if joint.startswith("ankle") else 1.0
    scale *= SQ.right_scale if joint.endswith("right") else 1.0
    return [(0.0, d * scale) for d in SQ.depths_knee_deg]


def test_counts_the_true_repetitions_with_rom_within_tolerance(report_dir: Path) -> None:
    summary = json.loads((report_dir / "summary.json").read_text())
    assert set(summary["joints"]) == set(JOINTS)
    for joint in JOINTS:
        entry = summary["joints"][joint]
        expected = _expected_rom(joint)
        assert entry["repetitions"] == len(expected), joint
        rmse = entry["truth"]["fused_rmse_deg"]
        assert 0.3 < rmse < 1.0  # the fixture's fused noise (0.6°)
        tol = max(2.0, 1.5 * rmse)
        for (lo, hi), (tlo, thi) in zip(entry["rom_deg"], expected, strict=True):
            assert abs(lo - tlo) <= tol and abs(hi - thi) <= tol, (joint, lo, hi, tlo, thi)
        assert entry["truth"]["ok"] is True


def test_summary_has_the_contract_shape(report_dir: Path) -> None:
    summary = json.loads((report_dir / "summary.json").read_text())
    for entry in summary["joints"].values():
        assert isinstance(entry["repetitions"], int)
        assert all(len(pair) == 2 and pair[0] < pair[1] for pair in entry["rom_deg"])
        assert len(entry["rom_deg"]) == entry["repetitions"]


def test_figures_exist_and_are_not_blank(report_dir: Path) -> None:
    pngs = sorted(report_dir.glob("fig_*.png"))
    expected = {f"fig_time_{j}.png" for j in JOINTS} | {"fig_rom.png"}
    assert {p.name for p in pngs} == expected | {"fig_overlay_left.png", "fig_overlay_right.png"}
    for png in pngs:
        img = imread(png)[..., :3]
        assert img.shape[0] > 300 and img.shape[1] > 1000  # printed sharp on A4
        ink = np.mean(img.mean(axis=2) < 0.9)  # fraction of non-white pixels
        assert img.var() > 0.005 and ink > 0.03, (png.name, img.var(), ink)
        # several colours: the curves are drawn, not only axes
        colours = {tuple(c) for c in (img[::7, ::7] * 8).astype(int).reshape(-1, 3)}
        assert len(colours) > 8, png.name


def test_html_is_self_contained(report_dir: Path) -> None:
    page = (report_dir / "report.html").read_text()
    assert page.count("data:image/png;base64,") == len(JOINTS) + 3  # + overlays and ROM
    assert "http://" not in page.replace("http://www.w3.org", "")
    assert "https://" not in page
    for words in ("left knee", "right knee", "left ankle", "right ankle"):
        assert words in page
    assert "symmetry index" in page  # both sides measured


def test_data_quality(report_dir: Path) -> None:
    q = json.loads((report_dir / "summary.json").read_text())["quality"]
    assert q["imu"]["shank_left"]["lost"] == SQ.lost_samples
    assert q["imu"]["thigh_left"]["lost"] == 0
    gap = SQ.camera_gap[1] - SQ.camera_gap[0]
    coverage = 100 * (1 - gap / SQ.duration_s)
    assert abs(q["cameras"]["kinect0"]["coverage_pct"] - coverage) < 2.0
    assert q["cameras"]["kinect0"]["late_p50_ms"] > SQ.camera_late_ms
    modes = q["modes_s"]["knee_left"]
    assert abs(modes["calibrating"] - SQ.calibrating_until_s) < 0.2
    assert abs(modes["inertial"] - (SQ.duration_s - SQ.calibrating_until_s)) < 0.2
    assert sum(q["rejected"]["knee_left"].values()) > 0


def test_a_wrong_estimate_fails_the_truth_check(tmp_path: Path) -> None:
    # The fused angle far noisier than the tolerance allows must not pass.
    records = squat_messages(Squat(rate_hz=50.0, fused_noise_deg=6.0), with_imu=False)
    session = session_from_messages((t, k, encode(m)) for t, k, m in records)
    report = write_report(session, tmp_path / "out", params=DetectParams(smooth_s=0.0))
    assert report.truth_failures()


def test_small_wiggles_at_rest_are_not_repetitions() -> None:
    t = np.arange(0, 30, 0.01)
    x = 3.0 * np.sin(2 * math.pi * 0.7 * t)  # ±3°: fidgeting, not an exercise
    x[1000:1300] += 60 * np.sin(np.linspace(0, math.pi, 300))  # one real repetition
    reps = detect_repetitions((t * 1e9).astype(np.int64), x)
    assert len(reps) == 1
    assert abs(reps[0].max_deg - 60) < 3


def test_repetitions_from_a_high_resting_posture() -> None:
    # Sit-to-stand: the knee rests flexed (90°) and extends in each repetition.
    t = np.arange(0, 40, 0.01)
    sq = Squat(depths_knee_deg=(80.0, 85.0, 90.0), rest_s=3.0, pause_s=6.0)
    x = 90.0 - truth_deg(sq, t, "knee_left")
    reps = detect_repetitions((t * 1e9).astype(np.int64), x)
    assert len(reps) == 3
    assert [round(r.min_deg) for r in reps] == [10, 5, 0]


def test_command_line(recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["report", str(recording), "-o", str(tmp_path / "r")]) == 0
    out = capsys.readouterr().out
    assert "knee_left: 5 repetitions" in out
    assert (tmp_path / "r" / "report.html").is_file()
    assert cli.main(["report", str(tmp_path / "missing.mcap"), "-o", str(tmp_path)]) == 2
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file")
    assert cli.main(["report", str(tmp_path / "junk.mcap"), "-o", str(tmp_path)]) == 2
    assert "not an MCAP recording" in capsys.readouterr().err


def test_load_session_reads_every_topic_kind(recording: Path) -> None:
    s = load_session(recording)
    assert (s.site, s.subject) == ("clinic-a", "s01")
    assert set(s.angles["knee_left"]) == {"gyro", "accel", "camera", "fused"}
    assert s.angles["knee_left"]["fused"].var_rad2 is not None
    assert s.angles["knee_left"]["gyro"].var_rad2 is None
    assert set(s.imu) == {"thigh_left", "shank_left", "foot_left"}
    assert "kinect0" in s.cameras and set(s.calib) == set(JOINTS)


def test_a_squat_cut_by_the_settling_second_is_reported_partial(tmp_path: Path) -> None:
    """The estimate's first second is left out while its filter settles (the
    fixture's joints have no hinge): a squat begun 0.3 s in is cut by it, not
    counted, and reported as cut, on the page and in summary.json."""
    sq = Squat(depths_knee_deg=(70.0, 85.0, 92.0), rest_s=0.3, rate_hz=100.0)
    report = build_report(squat_recording(tmp_path / "s.mcap", sq, seed=4), tmp_path / "r")
    for side, entry in report.summary["exercise"]["sides"].items():
        assert entry["partial"] == {"start": 1, "end": 0}, side
        assert entry["repetitions"] == len(sq.depths_knee_deg) - 1, side
    for joint, entry in report.summary["joints"].items():
        assert entry["truth"]["ok"] is True, joint  # the reference counted over the same time
    page = report.html_path.read_text()
    for side in ("left", "right"):
        assert (
            f"1 repetition not counted ({side}): cut short because the measurement began, or "
            "was still settling, during it." in page
        )
