"""The report as a physiotherapist reads it (issue 19, item 1), on the
default demos' sessions (``jointflow demo`` and ``jointflow demo --task
squat``: seed 1, 60 s, the camera gone at 30 s), simulated and run through the
estimation as the demo records them: the exercise, side, date and sign
convention first; repetitions counted from the movement; the standard
outcome; cited references; a data-quality section that is always there; the
curves scaled to the measured angle; within the tolerance of the reference.
And the page in a real browser: headless Chromium (Debian's ``chromium``,
driven by Playwright), no console error, figures that are not blank, a first
printed page that holds what is read first.
"""

from __future__ import annotations

import dataclasses
import html
import math
import re
from pathlib import Path

import msgspec
import numpy as np
import pytest

from apps.report import Report, build_report, time_figure
from drivers.sim import Simulation, simulate
from pipeline import cli
from pipeline import session as session_file
from tests.support.sim import demo_recording, sim_records
from tests.support.squat import write_mcap

pytestmark = pytest.mark.slow  # two 60 s demo sessions simulated and estimated

CHROMIUM = Path("/usr/bin/chromium")
NO_NETWORK = ["--host-resolver-rules=MAP * ~NOTFOUND", "--no-sandbox"]
TASKS = ("sit_to_stand", "squat")


@pytest.fixture(scope="module")
def reports(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Simulation, Report]]:
    out = {}
    for task in TASKS:
        d = tmp_path_factory.mktemp(task)
        sim, rec = demo_recording(task, d / "session.mcap")
        out[task] = (sim, build_report(rec, d / "report"))
    return out


def visible_text(page: str) -> str:
    body = re.sub(r"<style>.*?</style>|<img[^>]*>", " ", page, flags=re.S)
    return html.unescape(re.sub(r"<[^>]+>", " ", body))


@pytest.mark.parametrize("task", TASKS)
def test_the_default_demos_are_within_their_tolerance(
    task: str, reports: dict[str, tuple[Simulation, Report]]
) -> None:
    _, report = reports[task]
    assert report.truth_failures() == []
    for entry in report.summary["joints"].values():
        assert entry["truth"]["ok"] is True
        assert entry["repetitions"] == entry["truth"]["repetitions"] >= 5


@pytest.mark.parametrize("task", TASKS)
def test_what_is_read_first_comes_first(
    task: str, reports: dict[str, tuple[Simulation, Report]]
) -> None:
    _, report = reports[task]
    page = report.html_path.read_text()
    text = visible_text(page)
    name = {"sit_to_stand": "Sit-to-stand", "squat": "Squat"}[task]
    assert re.search(rf"<h1>{name} — right side</h1>", page)
    started = report.analysis.started
    assert started is not None and started.strftime("%d %B %Y") in text
    assert "knee: 0° straight, flexion +" in text.lower()
    assert "dorsiflexion (toes up) +" in text
    order = [text.index(w) for w in (name, "Repetitions", "The movement", "Data quality")]
    assert order == sorted(order)
    for source in ("Roaas & Andersson 1982", "Soucie et al. 2011"):
        assert source in text
    # plain words: none of the researcher's, none of the old slips
    for word in ("Eq. 2", "(KF)", "b_ω", "e_θ", "truth", "calibrating (camera)", "1 repetitions"):
        assert word not in text, word
    assert not re.search(r"(?<![\w.])-0(?![.\d])", text)


def test_stands_are_counted_from_the_knee(reports: dict[str, tuple[Simulation, Report]]) -> None:
    """A sit-to-stand's ankle moves twice a stand (rising, sitting): counted
    on its own it gave 12 for 7 stands. The exercise is counted once."""
    _, report = reports["sit_to_stand"]
    joints = report.summary["joints"]
    assert joints["knee_right"]["counted_on"] == joints["ankle_right"]["counted_on"] == "knee_right"
    assert joints["ankle_right"]["repetitions"] == joints["knee_right"]["repetitions"]
    side = report.summary["exercise"]["sides"]["right"]
    assert side["repetitions"] == joints["knee_right"]["repetitions"]
    # a stand extends the knee from seated: its far position is standing, near 0°
    assert all(lo < 10 and hi > 80 for lo, hi in joints["knee_right"]["rom_deg"])


def test_the_standard_outcomes_against_the_simulation(
    reports: dict[str, tuple[Simulation, Report]],
) -> None:
    """Five-times sit-to-stand and 30 s chair stand, from the simulation's
    exact knee angle by the thresholds the report states (10 % of a stand's
    excursion: leaving the seat, reaching standing)."""
    sim, report = reports["sit_to_stand"]
    side = report.summary["exercise"]["sides"]["right"]
    fused = report.analysis.session.angles["knee_right"]["fused"].t_ns
    left_out_ns = round(report.analysis.joints["knee_right"].left_out_s * 1e9)
    t = np.arange(int(fused[0]) + left_out_ns, int(fused[-1]), 1_000_000)
    x = np.degrees(sim.truth_at("knee_right", t))
    seated, standing = float(np.percentile(x, 99)), float(np.percentile(x, 1))
    exc = seated - standing
    up = np.flatnonzero((x[:-1] > seated - exc / 2) & (x[1:] <= seated - exc / 2))
    leave, reach = [], []
    for u in up:
        before = np.flatnonzero(x[:u] >= seated - 0.1 * exc)
        after = np.flatnonzero(x[u:] <= standing + 0.1 * exc)
        if before.size and after.size:
            leave.append(t[before[-1]])
            reach.append(t[u + after[0]])
    assert len(reach) >= 5
    five = (reach[4] - leave[0]) / 1e9
    assert side["five_sit_to_stand_s"] == pytest.approx(five, abs=0.3)
    in_30 = sum(1 for r in reach if r <= leave[0] + 30_000_000_000)
    assert side["chair_stand_30s"] == in_30
    text = visible_text(report.html_path.read_text())
    assert "stands in 30 s" in text and "for five stands" in text
    assert "Jones et al. 1999" in text and "Bohannon 2006" in text


def test_the_curve_is_scaled_to_the_measured_angle(tmp_path: Path) -> None:
    """The gyroscopes alone drift the ankle to −250°: the figure shows the
    measured 0–18° full height, not squashed to a few pixels. The default
    demo's sit-to-stand with ``[filter] method = "paper"`` pinned: its gyro
    angle is Eq. 2 of the raw rates; with ``vqf`` it is the hinge's rate less
    VQF's bias, which drifts to −7° only (no premise to test)."""
    sim = simulate("sit_to_stand", 1, 60.0, camera_until_s=30.0)
    s = sim.session
    paper = msgspec.structs.replace(s, filter=msgspec.structs.replace(s.filter, method="paper"))
    sim = dataclasses.replace(sim, session=paper)
    report = build_report(write_mcap(tmp_path / "s.mcap", sim_records(sim)), tmp_path / "r")
    a = report.analysis
    gyro = a.session.angles["ankle_right"]["gyro"].deg
    fused = a.session.angles["ankle_right"]["fused"].deg
    assert gyro.min() < -100  # what the old figure was scaled to
    lo, hi = time_figure(a, "ankle_right").axes[0].get_ylim()
    assert fused.min() - 8 < lo < fused.min() and fused.max() < hi < fused.max() + 8


def test_device_drops_are_not_loss(reports: dict[str, tuple[Simulation, Report]]) -> None:
    """The simulated camera drops 5 % of its frames: the report says how many
    it did not send, and the sensors lost nothing."""
    sim, report = reports["squat"]
    seqs = sorted(f.seq for _, f in sim.camera)
    not_sent = seqs[-1] - seqs[0] + 1 - len(seqs)
    q = report.summary["quality"]
    assert not_sent > 10
    assert q["cameras"]["kinect0"]["not_sent"] == not_sent
    assert all(u["lost"] == 0 for u in q["imu"].values())
    assert "not sent by the camera" in visible_text(report.html_path.read_text())


def test_loss_unknown_says_why(tmp_path: Path) -> None:
    """A ``process`` output made without --copy-inputs holds no sensor
    samples: the data-quality section says so, and how to do better."""
    from apps.process import process_file

    sim, rec = demo_recording("squat", tmp_path / "in.mcap", duration_s=12.0)
    cfg = tmp_path / "session.toml"
    cfg.write_text(session_file.dumps(sim.session))
    process_file(rec, cfg, tmp_path / "out.mcap")
    report = build_report(tmp_path / "out.mcap", tmp_path / "r")
    text = visible_text(report.html_path.read_text())
    assert "Data quality" in text
    assert "Samples lost: unknown" in text and "--copy-inputs" in text


def test_a_recording_without_angles_says_to_process_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sim = simulate("squat", 2, 4.0)
    rec = write_mcap(tmp_path / "raw.mcap", sim.messages())
    assert cli.main(["report", str(rec), "-o", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "holds no joint angles" in err and "jointflow process" in err and "imu (" in err
    assert not (tmp_path / "r").exists()


def test_the_report_in_a_real_browser(
    reports: dict[str, tuple[Simulation, Report]], tmp_path: Path
) -> None:
    if not CHROMIUM.is_file():
        pytest.skip(f"no {CHROMIUM} (Debian: apt-get install chromium)")
    from matplotlib.image import imread
    from playwright.sync_api import sync_playwright

    _, report = reports["sit_to_stand"]
    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=NO_NETWORK)
        page = browser.new_page(viewport={"width": 900, "height": 1200})
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(report.html_path.as_uri(), wait_until="load")
        images = page.eval_on_selector_all(
            "figure img",
            "els => els.map(e => {const r = e.getBoundingClientRect();"
            " return [e.complete, e.naturalWidth, r.left, r.top + window.scrollY, r.width,"
            " r.height]})",
        )
        shot = tmp_path / "report.png"
        page.screenshot(path=str(shot), full_page=True)
        # printed: an A4 page inside 14 mm margins is 182 × 269 mm (96 px to the inch)
        page.emulate_media(media="print")
        page.set_viewport_size({"width": round(182 / 25.4 * 96), "height": 1200})
        first_page_px = 269 / 25.4 * 96
        ends = page.evaluate(
            "() => [document.querySelector('table').getBoundingClientRect().bottom,"
            " document.querySelector('h2.pagebreak').getBoundingClientRect().top,"
            " getComputedStyle(document.querySelector('h2.pagebreak')).breakBefore]"
        )
        pdf = page.pdf(format="A4", print_background=True)
        browser.close()
    assert errors == []
    assert len(images) == len(report.figure_paths) >= 4
    img = imread(shot)[..., :3]
    for done, natural_w, left, top, w, h in images:
        assert done and natural_w >= 1000 and w > 600, (natural_w, w)
        box = img[int(top) : int(top + h), int(left) : int(left + w)]
        ink = float(np.mean(box.mean(axis=2) < 0.85))
        colours = {tuple(c) for c in (box[::5, ::5] * 8).astype(int).reshape(-1, 3)}
        assert ink > 0.02 and len(colours) > 8, (top, ink, len(colours))
    pages = len(re.findall(rb"/Type\s*/Page[^s]", pdf))
    assert pdf.startswith(b"%PDF") and 2 <= pages <= 12, pages
    table_bottom, movement_top, break_before = ends
    assert break_before == "page"
    assert table_bottom < first_page_px, "the repetitions do not start on the first page"
    assert not math.isnan(movement_top)
