"""An operator process crashes (kill -9) and the restart policy brings it back
from the persisted calibration (issue 8, item 1).

``jointflow up`` of one machine: a simulated IMU and a probe in the main
process, the estimation ``isolate = true`` in a child process of its own. The
estimation's calibration store (``state/calib/{subject}/{joint}.json``) holds
a calibration, as the operator's previous life persisted it (the supervisor
writes it when a joint leaves calibrating, every 10 s while calibrating and at
close). The test replaces the stored calibration while the child runs (what
the running operator would have persisted), kills the child with SIGKILL,
and checks that ``up`` starts it again with back-off, that the new process
starts from the stored calibration (b_ω and e_θ of its first CalibState are
the file's, not the old process's memory nor the priors), that the fused
angle resumes, and that the main process's own operators never stopped.
"""

from __future__ import annotations

import functools
import os
import re
import signal
import sys
import time
from pathlib import Path

import msgspec
import pytest

from pipeline import keys
from pipeline.messages import CalibState, encode
from tests.support import stop_within, wait_for
from tests.support.faults import (
    ISOLATED_ESTIMATION,
    JOINT,
    PROBE_OPERATOR,
    SWING_OPERATOR,
    children,
    hub_flow,
    read_probe,
    recorder_operator,
    start_up,
)

SITE, SUBJECT = "lab", "p01"


def store_calib(path: Path, bias: float, offset: float, t_ns: int) -> None:
    c = CalibState(
        t_ns=t_ns,
        subject=SUBJECT,
        joint=JOINT,
        mode="inertial",
        gyro_bias_rad_s=bias,
        gyro_bias_var=1e-6,
        accel_offset_rad=offset,
        accel_offset_var=1e-5,
        last_calibrated_ns=t_ns,
        site=SITE,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(encode(c))
    os.replace(tmp, path)


def active_child(pid: int, log: Path) -> int:
    """The operator's process under ``up`` (``pid``): the first child, or the
    one ``up`` last restarted (a spare that took over keeps its argv)."""
    restarted = re.findall(r"restarted: pid (\d+)", log.read_text())
    if restarted:
        return int(restarted[-1])
    [child] = children(pid, spares=False)
    return child


def test_an_isolated_operator_killed_restarts_from_the_persisted_calibration(
    tmp_path: Path,
) -> None:
    flow = hub_flow(tmp_path, SWING_OPERATOR, PROBE_OPERATOR, ISOLATED_ESTIMATION)
    store = tmp_path / "state" / "calib" / SUBJECT / f"{JOINT}.json"
    store_calib(store, 0.0123, 0.050, 1_000)
    probe = tmp_path / "probe.jsonl"
    up = start_up(flow)
    try:

        def calibs(after_ns: int = 0) -> list[dict[str, object]]:
            return [
                r["msg"]
                for r in read_probe(probe)
                if r["kind"] == "calib" and r["recv_ns"] > after_ns
            ]

        assert wait_for(lambda: calibs(), timeout=30), (tmp_path / "up.log").read_text()
        first = calibs()[0]
        assert (first["gyro_bias_rad_s"], first["accel_offset_rad"]) == (0.0123, 0.050)
        [child] = children(up.pid, spares=False)

        store_calib(store, 0.0456, -0.020, 2_000)  # what this life would have persisted
        time.sleep(0.5)  # on purpose: the kill comes a while after the store changed
        t_kill = time.time_ns()
        os.kill(child, signal.SIGKILL)
        assert wait_for(lambda: calibs(t_kill + 20_000_000), timeout=30), (
            tmp_path / "up.log"
        ).read_text()
        assert wait_for(
            lambda: [
                r
                for r in read_probe(probe)
                if r["kind"] == "fused" and r["recv_ns"] > t_kill + 20_000_000
            ],
            timeout=10,
        )
        rows = read_probe(probe)
        [new_child] = children(up.pid, spares=False)
        assert up.poll() is None, "the main process must go on"
    finally:
        code, _ = stop_within(up, timeout=10)
    assert code == 0
    assert new_child != child
    after = [r for r in rows if r["recv_ns"] > t_kill + 20_000_000]
    restarted = next(r["msg"] for r in after if r["kind"] == "calib")
    assert (restarted["gyro_bias_rad_s"], restarted["accel_offset_rad"]) == (0.0456, -0.020)
    assert restarted["last_calibrated_ns"] == 2_000
    back_s = (next(r["recv_ns"] for r in after if r["kind"] == "fused") - t_kill) / 1e9
    before = [r for r in rows if r["kind"] == "fused" and r["recv_ns"] <= t_kill]
    assert before and after
    assert "restarting in" in (tmp_path / "up.log").read_text()
    print(
        f"kill -9 of the estimation child: restarted, first fused angle {back_s:.2f} s after "
        f"the kill (0.5 s back-off + process start + the 2 s startup query), from the stored "
        f"calibration "
        f"b={restarted['gyro_bias_rad_s']} e={restarted['accel_offset_rad']}"
    )


def test_the_restart_back_off_resets_after_a_healthy_run() -> None:
    """Issue 21, item 5: five kills 12 s apart used to bring the operator back
    after 0.5, 1, 2, 4 and 5 s of back-off alone. A child that ran HEALTHY_S
    was healthy: it restarts at once; only crashes soon after a start back
    off, from BACKOFF_S. Real child processes, killed for real; the clock
    handed to ``poll`` is the test's, so that 12 s pass at once."""
    from pipeline.up import BACKOFF_MAX_S, BACKOFF_S, HEALTHY_S, Child

    child = Child("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"])  # idle
    now = 1000.0
    child.poll(now)
    waits = []
    try:
        for _ in range(5):  # healthy for 12 s, then killed
            assert child.proc is not None
            child.proc.kill()
            child.proc.wait()
            now += 12.0
            child.poll(now)
            waits.append(child.next_start - now)
            now = child.next_start
            child.poll(now)  # started again
        assert waits == [0.0] * 5  # healthy each time: back at once
        assert HEALTHY_S < 12.0
        crash_loop = []
        for _ in range(8):  # dies at once, again and again
            assert child.proc is not None
            child.proc.kill()
            child.proc.wait()
            child.poll(now)
            crash_loop.append(child.next_start - now)
            now = child.next_start
            child.poll(now)
        # each crash right after a start doubles the wait, up to the cap
        assert crash_loop == pytest.approx([min(BACKOFF_MAX_S, BACKOFF_S * 2**k) for k in range(8)])
    finally:
        child.stop()
        child.wait(2.0)


def test_a_restarted_estimation_keeps_recalibration_needed(tmp_path: Path) -> None:
    """Issue 21, item 4: the stored calibration says a sensor needs
    recalibrating; a new process (a restart) loads it and goes on saying so,
    in its calib/{joint} and its notes, until the camera recalibrates."""
    from operators.estimation import EstimationCore
    from pipeline.messages import ImuSample
    from tests.support.faults import one_leg_session

    store = tmp_path / "calib" / SUBJECT / f"{JOINT}.json"
    store_calib(store, 0.01, 0.05, 1_000)
    flagged = msgspec.structs.replace(
        msgspec.json.decode(store.read_bytes(), type=CalibState),
        recalibration_needed=True,
        reason="accelerometer offset moved +9.0 deg (limit 5.0): a displaced sensor?",
    )
    store.write_bytes(encode(flagged))
    core = EstimationCore(
        "estimation", one_leg_session(SITE, SUBJECT), store_dir=str(tmp_path / "calib")
    )
    out = []
    for k in range(300):  # 3 s at 100 Hz, no camera: inertial, from the stored calibration
        s = ImuSample(10**12 + k * 10_000_000, k, "u1", (9.80665, 0.0, 0.0), (0.0, 0.0, 0.0))
        out += list(core.step(keys.imu(SITE, SUBJECT, "u1"), s, 0))
    calibs = [m for _, m in out if isinstance(m, CalibState)]
    assert calibs and all(c.recalibration_needed for c in calibs)
    assert calibs[-1].reason == flagged.reason
    assert core.notes()[f"recal/{JOINT}"] == flagged.reason


def test_a_flag_raised_in_inertial_mode_is_in_the_file_at_once(tmp_path: Path) -> None:
    """The flag raised while the camera is away (the inertial test) is written
    to the calibration file when raised, not only at a clean close: a kill -9
    right after must not lose it."""
    from operators.supervisor import SupervisorCore
    from tests.support.faults import one_leg_session

    store = tmp_path / "calib" / SUBJECT / f"{JOINT}.json"
    store_calib(store, 0.01, 0.05, 1_000)
    sup = SupervisorCore("sup", one_leg_session(SITE, SUBJECT), store_dir=str(tmp_path / "calib"))
    assert sup.initial_calibration(JOINT) is not None
    sup.update(JOINT, 2_000, "inertial", (0.0, 0.01, 0.05), 1e-6, 1e-5)
    assert not msgspec.json.decode(store.read_bytes(), type=CalibState).recalibration_needed
    w = sup.watch[JOINT]
    w.recal, w.reason = True, "inertial mode: a displaced sensor?"  # what _inertial_test sets
    sup.update(JOINT, 3_000, "inertial", (0.0, 0.01, 0.05), 1e-6, 1e-5)
    saved = msgspec.json.decode(store.read_bytes(), type=CalibState)
    assert saved.recalibration_needed and saved.reason == w.reason
    assert saved.last_calibrated_ns == 1_000  # still the calibration it was
    again = SupervisorCore("sup", one_leg_session(SITE, SUBJECT), store_dir=str(tmp_path / "calib"))
    again.initial_calibration(JOINT)
    assert again.watch[JOINT].recal and again.watch[JOINT].reason == w.reason


def test_an_isolated_recorder_killed_loses_at_most_a_second(tmp_path: Path) -> None:
    """Issue 21, item 6: an isolated recorder under ``up`` lost 1.39 s to one
    kill -9 (0.54 s not flushed, 0.84 s of restart). Now it flushes every
    0.25 s, and the restart waits 0.1 s and builds only its own core: the
    samples of a 200 Hz unit missing between the killed recorder's file
    (recovered) and the new one's are at most a second's."""
    from apps.recover import recover
    from pipeline.mcap_io import iter_messages

    flow = hub_flow(tmp_path, SWING_OPERATOR, recorder_operator(isolate=True))
    up = start_up(flow)
    first, second = tmp_path / "rec.mcap", tmp_path / "rec-1.mcap"
    try:
        assert wait_for(lambda: first.exists() and first.stat().st_size > 20_000, timeout=60), (
            tmp_path / "up.log"
        ).read_text()
        [child] = children(up.pid, spares=False)
        assert wait_for(lambda: children(up.pid, spares=True), timeout=30)
        time.sleep(1.13)  # on purpose: the spare ready; anywhere between two flushes
        os.kill(child, signal.SIGKILL)
        assert wait_for(lambda: second.exists() and second.stat().st_size > 20_000, timeout=30)
    finally:
        stop_within(up, timeout=10)
    recovered = recover(first).output
    imu = keys.imu(SITE, SUBJECT, "u1")

    def seqs(path: Path) -> list[int]:
        return [msgspec.json.decode(m.data)["seq"] for m in iter_messages(path) if m.topic == imu]

    before, after = seqs(recovered), seqs(second)
    missing = after[0] - before[-1] - 1
    lost_s = missing / 200
    assert before == list(range(before[0], before[-1] + 1))  # whole up to the kill
    assert 0 <= lost_s <= 1.0, lost_s
    print(f"recorder kill -9: {missing} samples ({lost_s:.2f} s at 200 Hz) not recorded")


@pytest.mark.skipif(not os.environ.get("JF_FAULTS_LONG"), reason="70 s: JF_FAULTS_LONG=1 to run it")
def test_five_kills_12_s_apart_each_back_within_a_second(tmp_path: Path) -> None:
    """Issue 21, item 5, as it was measured: the isolated estimation killed
    five times, 12 s apart; each time its fused angles are back within 1 s
    (the back-off resets, and a spare that has imported everything takes
    over)."""
    flow = hub_flow(tmp_path, SWING_OPERATOR, PROBE_OPERATOR, ISOLATED_ESTIMATION)
    probe = tmp_path / "probe.jsonl"
    up = start_up(flow)

    def fused_after(t_ns: int) -> list[int]:
        return [
            r["recv_ns"] for r in read_probe(probe) if r["kind"] == "fused" and r["recv_ns"] > t_ns
        ]

    back: list[float] = []
    try:
        assert wait_for(lambda: fused_after(0), timeout=90), (tmp_path / "up.log").read_text()
        for _ in range(5):
            time.sleep(12.0)  # on purpose: the kills 12 s apart
            child = active_child(up.pid, tmp_path / "up.log")
            t_kill = time.time_ns()
            os.kill(child, signal.SIGKILL)
            after = t_kill + 20_000_000
            assert wait_for(functools.partial(fused_after, after), timeout=60)
            back.append((min(fused_after(after)) - t_kill) / 1e9)
    finally:
        _, stop_s = stop_within(up, timeout=10)
    print(
        "five kills 12 s apart, fused angles back after "
        + ", ".join(f"{b:.2f}" for b in back)
        + " s"
    )
    print(f"up stopped {stop_s:.2f} s after SIGTERM")
    assert all(b <= 1.0 for b in back), back
