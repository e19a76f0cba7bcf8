"""The camera driver in a process of its own dies or freezes: inertial mode, fast.

Issue 5 (Done when) and issue 8 (fault tests): after ``kill -9`` of the camera
process its liveliness token goes and the filter is in ``inertial`` mode
within 100 ms; after ``SIGSTOP`` frames stop flowing and it is within 3 frame
periods plus the camera's maximum latency; after ``SIGCONT`` calibration
resumes; the estimate never jumps by more than 0.5° at a switch.
"""

from __future__ import annotations

import itertools
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest
import zenoh

from apps.demo import Scheduled
from drivers.sim import simulate
from operators.estimation import EstimationCore
from pipeline import keys
from pipeline.adapter import Node
from pipeline.bus import BusOptions, build_config
from pipeline.messages import CalibState, JointAngle, SkeletonFrame, decode
from tests.support import REPO, free_port, wait_for

TASK, SEED, DURATION = "squat", 3, 40.0
SITE, SUBJECT = "sim", "s01"
FRAME_PERIOD_S, MAX_LATENCY_S = 1 / 30, 0.120


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[dict[str, object]]:
    port = free_port()
    session = zenoh.open(build_config(BusOptions(listen=(f"tcp/127.0.0.1:{port}",))))
    frames: list[SkeletonFrame] = []
    calib: list[tuple[int, CalibState]] = []
    fused: list[JointAngle] = []
    subs = [
        session.declare_subscriber(
            keys.skeleton(SITE, SUBJECT, "*"),
            lambda s: frames.append(decode(SkeletonFrame, s.payload.to_bytes())),
        ),
        session.declare_subscriber(
            keys.calib(SITE, SUBJECT, "*"),
            lambda s: calib.append((time.time_ns(), decode(CalibState, s.payload.to_bytes()))),
        ),
        session.declare_subscriber(
            keys.angle(SITE, SUBJECT, "knee_right", "fused"),
            lambda s: fused.append(decode(JointAngle, s.payload.to_bytes())),
        ),
    ]
    # The simulated session starts at t0 on the shared clock: the camera process
    # and this process's simulated units play the same session, and a restarted
    # camera joins it where it is, as a real one would see the person.
    t0 = time.time_ns() + 2_000_000_000
    argv = [
        *(sys.executable, "-m", "pipeline.cli", "camera", "--source", "sim"),
        *("--task", TASK, "--seed", str(SEED), "--duration", str(DURATION)),
        *("--site", SITE, "--subject", SUBJECT, "--start-ns", str(t0)),
        *("--connect", f"tcp/127.0.0.1:{port}"),
    ]
    log = open(tmp_path / "camera.log", "wb")  # noqa: SIM115 - closed below
    cameras: list[subprocess.Popen[bytes]] = []

    def start_camera() -> subprocess.Popen[bytes]:
        cameras.append(subprocess.Popen(argv, cwd=REPO, stdout=log, stderr=subprocess.STDOUT))
        return cameras[-1]

    node = Node(session)
    try:
        sim = simulate(TASK, SEED, DURATION, site=SITE, subject=SUBJECT, start_ns=t0)
        sess = msgspec.structs.replace(
            sim.session,
            supervisor=msgspec.structs.replace(sim.session.supervisor, camera_operator="camera"),
        )
        node.add(
            EstimationCore("estimation", sess, store_dir=str(tmp_path / "calib")),
            site=SITE,
            subject=SUBJECT,
        )
        imu = [
            (s.t_ns, keys.imu(SITE, SUBJECT, unit), s)
            for unit, samples in sim.imu.items()
            for s in samples
        ]
        node.add(Scheduled("imu", imu), site=SITE, subject=SUBJECT)
        node.start()
        camera = start_camera()
        assert wait_for(lambda: frames, timeout=20), (tmp_path / "camera.log").read_text()
        yield {
            "camera": camera,
            "restart": start_camera,
            "calib": calib,
            "fused": fused,
            "sim": sim,
        }
    finally:
        node.stop()
        for camera in cameras:
            if camera.poll() is None:
                camera.send_signal(signal.SIGCONT)
                camera.kill()
            camera.wait()
        log.close()
        for sub in subs:
            sub.undeclare()
        session.close()


def mode_after(
    calib: list[tuple[int, CalibState]], t_ns: int, mode: str, *, wall: bool = False
) -> int | None:
    """When the knee's filter entered ``mode`` after ``t_ns``: on the shared clock
    (the CalibState's ``t_ns``, the instant of data from which the filter runs in
    that mode), or with ``wall`` the time this test received the news. The first
    is what the filter does; the second adds this loaded machine's lag."""
    for recv, c in calib:
        if recv >= t_ns and c.joint == "knee_right" and c.mode == mode:
            return recv if wall else c.t_ns
    return None


def jump_deg(fused: list[JointAngle], sim: object, at_ns: int) -> float:
    """Largest step of (fused − truth) between consecutive samples within ±0.5 s."""
    errors = [
        math.degrees(a.angle_rad - float(sim.truth_at("knee_right", a.t_ns)))  # type: ignore[attr-defined]
        for a in fused
        if abs(a.t_ns - at_ns) < 500_000_000
    ]
    return max((abs(b - a) for a, b in itertools.pairwise(errors)), default=0.0)


def test_camera_freeze_and_death_switch_to_inertial_in_time(rig: dict[str, object]) -> None:
    camera: subprocess.Popen[bytes] = rig["camera"]  # type: ignore[assignment]
    calib: list[tuple[int, CalibState]] = rig["calib"]  # type: ignore[assignment]
    fused: list[JointAngle] = rig["fused"]  # type: ignore[assignment]
    assert wait_for(lambda: mode_after(calib, 0, "calibrating"), timeout=10)
    time.sleep(5.0)  # on purpose: calibrating, through a squat or two

    # Freeze: frames stop flowing; the token stays.
    t_stop = time.time_ns()
    os.kill(camera.pid, signal.SIGSTOP)
    assert wait_for(lambda: mode_after(calib, t_stop, "inertial"), timeout=3)
    freeze_s = (mode_after(calib, t_stop, "inertial") - t_stop) * 1e-9  # type: ignore[operator]
    freeze_wall_s = (mode_after(calib, t_stop, "inertial", wall=True) - t_stop) * 1e-9  # type: ignore[operator]
    limit = 3 * FRAME_PERIOD_S + MAX_LATENCY_S
    assert freeze_s <= limit, f"inertial {freeze_s * 1e3:.0f} ms after SIGSTOP (> {limit:.3f} s)"
    time.sleep(1.0)  # on purpose: frozen for a second

    # Thaw: calibration resumes.
    t_cont = time.time_ns()
    os.kill(camera.pid, signal.SIGCONT)
    assert wait_for(lambda: mode_after(calib, t_cont, "calibrating"), timeout=3)
    time.sleep(3.0)  # on purpose: calibrating again for 3 s

    # Death: the liveliness token goes with the process.
    t_kill = time.time_ns()
    camera.kill()
    assert wait_for(lambda: mode_after(calib, t_kill, "inertial"), timeout=3)
    death_s = (mode_after(calib, t_kill, "inertial") - t_kill) * 1e-9  # type: ignore[operator]
    death_wall_s = (mode_after(calib, t_kill, "inertial", wall=True) - t_kill) * 1e-9  # type: ignore[operator]
    assert death_s <= 0.100, f"inertial {death_s * 1e3:.0f} ms after kill -9 (limit 100)"
    time.sleep(1.0)  # on purpose: no camera for a second

    # A new camera process joins the session where it is: calibration resumes.
    t_back = time.time_ns()
    rig["restart"]()  # type: ignore[operator]
    assert wait_for(lambda: mode_after(calib, t_back, "calibrating"), timeout=10)
    back_s = (mode_after(calib, t_back, "calibrating") - t_back) * 1e-9  # type: ignore[operator]
    time.sleep(0.6)  # on purpose: fused angles after the return, for the jump

    sim = rig["sim"]
    jumps = [jump_deg(fused, sim, at) for at in (t_stop, t_cont, t_kill)]  # type: ignore[arg-type]
    assert max(jumps) <= 0.5, f"the estimate jumped by {max(jumps):.2f} deg at a switch"
    print(
        f"freeze -> inertial {freeze_s * 1e3:.0f} ms (news after {freeze_wall_s * 1e3:.0f} ms), "
        f"death -> inertial {death_s * 1e3:.0f} ms (news after {death_wall_s * 1e3:.0f} ms), "
        f"restarted camera -> calibrating {back_s:.2f} s, "
        f"largest step of the error at a switch {max(jumps):.3f} deg"
    )
