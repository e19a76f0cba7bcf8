"""operators/method.py compiled (numba) gives what its Python source gives run
as Python (NUMBA_DISABLE_JIT=1, in a subprocess): the filter over random
operations in every mode with late and gated frames and re-initialisations,
and the whole estimation over the golden recording."""

from __future__ import annotations

import math
import os
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import msgspec

from apps.process import process_file
from operators import kalman
from operators.kalman import JointFilter
from tests.golden.compare import GOLDEN, differences

REPO = Path(__file__).resolve().parents[1]


def _uncompiled(code: str, timeout: float = 300.0) -> str:
    """``code``'s stdout, run with every numba function as plain Python."""
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True,
        timeout=timeout, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def filter_script(seed: int) -> list[tuple[str, tuple[Any, ...]]]:
    """Random operations on a filter: batches of samples (some without a
    correction), camera frames on time, late (a replay) and far off (gated),
    mode switches and re-initialisations."""
    rnd = random.Random(seed)
    ops: list[tuple[str, tuple[Any, ...]]] = [
        ("initialise", (0, 0.2, 1e-2, 0.01, 1e-4, 0.02, 1e-3, 0.0))
    ]
    t = 0
    for _ in range(120):
        ts, ws, zs, rs = [], [], [], []
        for _ in range(rnd.randint(1, 14)):
            t += rnd.randint(700_000, 1_300_000)
            ts.append(t)
            ws.append(rnd.gauss(0.0, 1.5))
            zs.append(math.nan if rnd.random() < 0.1 else math.sin(t * 2e-9) + rnd.gauss(0, 0.02))
            rs.append(1e-4 + 1e-3 * rnd.random())
        ops.append(("steps", (ts, ws, zs, rs)))
        u = rnd.random()
        if u < 0.3:  # a camera frame, captured up to 150 ms ago
            ops.append(("camera", (t - rnd.randint(0, 150_000_000), math.sin(t * 2e-9), 4e-4)))
        elif u < 0.35:  # far off: refused by the gate
            ops.append(("camera", (t - 20_000_000, 2.5, 1e-6)))
        elif u < 0.4:  # older than the history
            ops.append(("camera", (t - 900_000_000, 0.1, 1e-3)))
        elif u < 0.5:
            ops.append(("mode", (rnd.randint(0, 3),)))
        elif u < 0.52:
            ops.append(("initialise", (t - 50_000_000, 0.1, 1e-2, 0.0, 1e-4, 0.0, 1e-3, None)))
    return ops


def play(seed: int) -> bytes:
    """The filter's answers and state after each of ``filter_script(seed)``."""
    f = JointFilter(q_theta=1e-4, q_b=1e-6, q_e=1e-7, q_b_inertial=1e-8, history_ns=300_000_000)
    f.set_mode(kalman.CALIBRATING)
    trace: list[Any] = []
    for op, a in filter_script(seed):
        if op == "initialise":
            t, th, pth, b, pb, e, pe, w = a
            f.initialise(t, theta=th, p_theta=pth, b=b, p_b=pb, e=e, p_e=pe, w=w)
        elif op == "steps":
            trace.append(f.steps(*a).tolist())
        elif op == "camera":
            trace.append([f.camera(*a), *f.camera_innovation])
        else:
            f.set_mode(a[0])
        trace.append([*f.state(), f.last_y, f.last_nis, f.last_r, f.last_rejected])
    trace.append(f.snapshot())
    return msgspec.json.encode(trace)


def test_the_filter_compiled_equals_its_python() -> None:
    seeds = range(4)
    got = [play(s) for s in seeds]
    for g in got:  # each kind of answer met
        assert b'"fused"' in g and b'"rejected"' in g and b'"too_late"' in g
    code = (
        "import sys\nfrom tests.test_estimation_method import play\n"
        f"for s in {list(seeds)!r}:\n    sys.stdout.write(play(s).decode() + '\\n')\n"
    )
    want = _uncompiled(code).splitlines()
    assert [g.decode() for g in got] == want


def test_the_golden_recording_uncompiled(tmp_path: Path) -> None:
    """``process`` with the method run as Python gives the golden output too."""
    out = tmp_path / "uncompiled.mcap"
    _uncompiled(
        "from apps.process import process_file\n"
        f"process_file({str(GOLDEN / 'session.mcap')!r}, {str(GOLDEN / 'session.toml')!r}, "
        f"{str(out)!r})\n"
    )
    diffs = differences(GOLDEN / "output.mcap", out)
    assert not diffs, f"{len(diffs)} differences, the first: " + "; ".join(diffs[:8])
    compiled = tmp_path / "compiled.mcap"
    process_file(GOLDEN / "session.mcap", GOLDEN / "session.toml", compiled)
    assert not differences(compiled, out)
