"""The skeleton camera driver: file replay with its timing, the simulator's
camera in real time, the person lost (no skeleton, a diag note, liveliness
kept), and the optional Azure Kinect backend failing in one line when absent."""

from __future__ import annotations

import importlib.util
import itertools
import threading
import time
import tracemalloc
from collections import Counter
from pathlib import Path

import msgspec
import pytest
import zenoh

from drivers.camera import CameraDriver, CameraParams, make, sim_events
from drivers.sim import simulate
from pipeline import cli, keys
from pipeline.adapter import Node
from pipeline.core import Context, Fatal, SourceIO
from pipeline.messages import OperatorDiag, SkeletonFrame, decode, encode
from tests.support import wait_for

SITE, SUBJECT = "lab", "p01"
KEY = keys.skeleton(SITE, SUBJECT, "kinect0")


def _frame(k: int, t_ns: int, person: bool = True) -> SkeletonFrame:
    joints = {"hip_right": (0.1, 0.9, 2.0), "knee_right": (0.1, 0.5, 2.0 + 0.01 * k)}
    return SkeletonFrame(t_ns=t_ns, seq=k, camera="cam", joints=joints if person else {})


class Collect:
    def __init__(self) -> None:
        self.items: list[tuple[float, SkeletonFrame]] = []
        self.stop = threading.Event()
        self.bad: Counter[str] = Counter()
        self.io = SourceIO(self._publish, self.stop, self.bad)

    def _publish(self, key: str, msg: object) -> None:
        assert key == KEY and isinstance(msg, SkeletonFrame)
        self.items.append((time.monotonic(), msg))


def test_file_replay_keeps_the_timing_and_skips_bad_lines(tmp_path: Path) -> None:
    f = tmp_path / "skel.jsonl"
    t0 = 5_000_000_000
    lines = [encode(_frame(k, t0 + k * 50_000_000, person=k != 4)) for k in range(10)]
    lines.insert(3, b'{"t_ns": "nope"}')
    lines.insert(6, b'{"t_ns": 1, "seq": 1, "camera": "c", "joints": {"knee": [NaN, 0, 0]}}')
    f.write_bytes(b"\n".join(lines) + b"\n")
    core = CameraDriver(
        "camera", CameraParams(source="file", file=str(f)), site=SITE, subject=SUBJECT
    )
    out = Collect()
    runner = threading.Thread(target=core.run, args=(out.io,))
    start = time.time_ns()
    runner.start()
    assert wait_for(lambda: len(out.items) == 9, 3.0)
    out.stop.set()
    runner.join(2.0)
    frames = [m for _, m in out.items]
    assert [m.seq for m in frames] == [0, 1, 2, 3, 5, 6, 7, 8, 9]  # 4 had no person
    assert all(m.camera == "kinect0" for m in frames)
    # restamped to now, original intervals
    assert abs(frames[0].t_ns - start) < 50_000_000
    assert [b.t_ns - a.t_ns for a, b in itertools.pairwise(frames)][:3] == [50_000_000] * 3
    gaps = [b - a for (a, _), (b, _) in zip(out.items, out.items[1:], strict=False)]
    assert all(0.03 < g < 0.08 for g in gaps if g < 0.09)  # 50 ms apart, 100 ms around 4
    assert out.bad["bad_line"] == 2
    assert core.losses == 1 and core.notes()["person_losses"] == "1"


def test_sim_camera_loses_the_person_and_keeps_liveliness(session: zenoh.Session) -> None:
    params = CameraParams(source="sim", duration_s=3.0, camera_until_s=1.0, lost_after_s=0.3)
    core = CameraDriver("camera", params, site=SITE, subject=SUBJECT)
    got: list[SkeletonFrame] = []
    sub = session.declare_subscriber(
        KEY, lambda s: got.append(decode(SkeletonFrame, s.payload.to_bytes()))
    )
    node = Node(session)
    host = node.add(core, site=SITE, subject=SUBJECT)
    node.start()
    try:
        assert wait_for(lambda: len(got) >= 10, 5.0)
        assert wait_for(lambda: core.person == "lost", 5.0)
        n = len(got)
        time.sleep(0.3)  # on purpose: an absence (no condition to wait for)
        assert len(got) == n  # no skeleton while the person is away
        tokens = session.liveliness().get(keys.alive(SITE, SUBJECT, "camera"), timeout=1.0)
        assert [str(r.ok.key_expr) for r in tokens if r.ok is not None] == [
            keys.alive(SITE, SUBJECT, "camera")
        ]
        diag = host.diagnostics()
        assert isinstance(diag, OperatorDiag) and diag.notes["person"] == "lost"
    finally:
        node.stop()
        sub.undeclare()  # type: ignore[no-untyped-call]
    # capture times precede arrival (latency 60-120 ms) and increase
    assert all(b.t_ns > a.t_ns for a, b in itertools.pairwise(got))
    assert 9 <= len(got) <= 40


def test_sim_frames_are_the_simulators_evaluated_a_window_at_a_time() -> None:
    p = CameraParams(source="sim", task="sit_to_stand", seed=3, duration_s=31.3, camera_until_s=12)
    whole = simulate("sit_to_stand", 3, 31.3, camera_until_s=12, site="s", subject="x")
    assert list(sim_events(p, site="s", subject="x")) == whole.camera
    # a long session's first frames come without the whole session evaluated
    tracemalloc.start()
    first = list(
        itertools.islice(
            sim_events(msgspec.structs.replace(p, duration_s=1200.0), site="s", subject="x"), 5
        )
    )
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert len(first) == 5 and peak < 40e6, f"{peak / 1e6:.1f} MB traced for 5 frames"


def test_factory_and_params(tmp_path: Path) -> None:
    ctx = Context(site=SITE, subject=SUBJECT, base_dir=str(tmp_path))
    core = make("cam", {"source": "file", "file": "x.jsonl"}, ctx)
    assert core.params.file == str(tmp_path / "x.jsonl") and core.outputs() == [KEY]
    with pytest.raises(ValueError, match="needs a file"):
        CameraParams(source="file")
    with pytest.raises(ValueError, match="unknown field"):
        make("cam", {"source": "sim", "fps": 30}, ctx)


@pytest.mark.skipif(
    importlib.util.find_spec("pykinect_azure") is not None, reason="pykinect-azure is installed"
)
def test_azure_kinect_missing_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["camera", "--source", "azure-kinect", "--site", SITE, "--subject", SUBJECT])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "pykinect-azure" in err
    # from a dataflow the core fails in run() with one line, too
    core = CameraDriver("c", CameraParams(source="azure-kinect"), site=SITE, subject=SUBJECT)
    with pytest.raises(Fatal, match="pykinect-azure"):
        core.run(Collect().io)
