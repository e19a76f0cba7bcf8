"""The compiled hot loops (operators/_kernel.c, pipeline/_columns.c) give what
their Python reference gives, bit for bit (pipeline/native.py): the filter
over random inputs in every mode with late camera frames and mode switches,
the gyro integral, the whole estimation over a simulated session, and the
batch messages' checks on good and bad batches."""

from __future__ import annotations

import math
import random
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

from drivers.sim import simulate
from operators import estimation, gyro_integrator, kalman
from operators.estimation import EstimationCore
from operators.gyro_integrator import Integrator
from operators.kalman import JointFilter
from pipeline import messages, native
from pipeline.messages import FilterDiagBatch, ImuBatch, JointAngleBatch
from tests.test_estimation_batch import _batched

pytestmark = pytest.mark.skipif(
    native.PURE_PYTHON, reason="JOINTFLOW_PURE_PYTHON=1: the compiled code is not loaded"
)

_MODULES = (kalman, gyro_integrator, estimation)


@contextmanager
def pure_python() -> Iterator[None]:
    """The Python reference, in this process (what JOINTFLOW_PURE_PYTHON=1 runs)."""
    saved = [m.kernel for m in _MODULES], messages._valid
    for m in _MODULES:
        m.kernel = None
    messages._valid = None
    try:
        yield
    finally:
        for m, k in zip(_MODULES, saved[0], strict=True):
            m.kernel = k
        messages._valid = saved[1]


def test_the_kernel_is_built() -> None:
    # the install builds it (pyproject.toml): without it everything is slower
    assert kalman.kernel is not None and messages._valid is not None


def _filter_script(seed: int) -> list[tuple[str, tuple[Any, ...]]]:
    """Random operations on a filter: batches of IMU steps (some without a
    correction), camera frames on time and late (a replay), mode switches
    and a re-initialisation."""
    rnd = random.Random(seed)
    ops: list[tuple[str, tuple[Any, ...]]] = [
        ("initialise", (0, 0.2, 1e-2, 0.01, 1e-4, 0.02, 1e-3, 0.0))
    ]
    t = 0
    for _ in range(120):
        n = rnd.randint(1, 14)
        ts, ws, zs, rs = [], [], [], []
        for _ in range(n):
            t += rnd.randint(700_000, 1_300_000)
            ts.append(t)
            ws.append(rnd.gauss(0.0, 1.5))
            zs.append(math.sin(t * 2e-9) + rnd.gauss(0.0, 0.02))
            rs.append(-1.0 if rnd.random() < 0.1 else 1e-4 + 1e-3 * rnd.random())
        ops.append(("steps", (ts, ws, zs, rs)))
        u = rnd.random()
        if u < 0.3:  # a camera frame, captured up to 150 ms ago
            ops.append(("camera", (t - rnd.randint(0, 150_000_000), math.sin(t * 2e-9), 4e-4)))
        elif u < 0.35:  # far off: refused by the gate
            ops.append(("camera", (t - 20_000_000, 2.5, 1e-6)))
        elif u < 0.45:
            ops.append(("mode", (rnd.randint(0, 3),)))
        elif u < 0.47:
            ops.append(("initialise", (t - 50_000_000, 0.1, 1e-2, 0.0, 1e-4, 0.0, 1e-3, None)))
    return ops


def _play(ops: list[tuple[str, tuple[Any, ...]]]) -> list[Any]:
    f = JointFilter(q_theta=1e-4, q_b=1e-6, q_e=1e-7, q_b_inertial=1e-8, history_ns=300_000_000)
    f.set_mode(kalman.CALIBRATING)
    trace: list[Any] = []
    for op, a in ops:
        if op == "initialise":
            t, th, pth, b, pb, e, pe, w = a
            f.initialise(t, theta=th, p_theta=pth, b=b, p_b=pb, e=e, p_e=pe, w=w)
        elif op == "steps":
            out: kalman.Columns = ([], [], [], [])
            f.steps(*a, out)
            trace.append(out)
        elif op == "camera":
            trace.append(f.camera(*a))
        else:
            f.set_mode(a[0])
        trace.append((f.state(), f.last_y, f.last_nis, f.last_r, f.last_rejected))
    trace.append(f.snapshot())
    return trace


@pytest.mark.parametrize("seed", range(6))
def test_the_filter_kernel_equals_the_python(seed: int) -> None:
    ops = _filter_script(seed)
    got = _play(ops)
    with pure_python():
        want = _play(ops)
    assert "fused" in got and any(x == "rejected" for x in got)  # both kinds of frame met
    assert got == want


def test_the_gyro_integral_kernel_equals_the_python() -> None:
    rnd = random.Random(1)
    ts = sorted(rnd.sample(range(10**9, 2 * 10**9), 500))
    ws = [rnd.gauss(0.0, 2.0) for _ in ts]
    a, b = Integrator(0.3), Integrator(0.3)
    got = a.run(ts[:1], ws[:1]) + a.run(ts[1:250], ws[1:250]) + a.run(ts[250:], ws[250:])
    with pure_python():
        want = b.run(ts[:1], ws[:1]) + b.run(ts[1:250], ws[1:250]) + b.run(ts[250:], ws[250:])
    assert got == want
    assert (a.theta, a.t_ns, a.rate) == (b.theta, b.t_ns, b.rate)


def _estimate(events: list[tuple[int, str, Any]]) -> tuple[list[Any], bytes]:
    core = EstimationCore("est", SIM.session, persist=False)
    outs = [(key, msg) for arrival, _, m in events for key, msg in core.step("", m, arrival)]
    return outs, core.snapshot()


SIM = simulate("squat", 5, 10.0, camera_until_s=6.0)


@pytest.mark.parametrize("per", [1, 10])
def test_the_estimation_with_the_kernel_equals_the_python(per: int) -> None:
    events = _batched(SIM.events(), per) if per > 1 else SIM.events()
    got = _estimate(events)
    with pure_python():
        want = _estimate(events)
    assert len(got[0]) > 1000
    assert got == want


_GOOD: dict[str, Any] = {
    "imu": dict(t_ns=30, seq=0, unit="u", ts_ns=[10, 20, 30], acc_m_s2=[(0.0, 0.0, 9.8)] * 3,
                gyr_rad_s=[(0.1, 0.0, 0.0)] * 3),
    "angle": dict(t_ns=30, joint="knee", source="fused", ts_ns=[10, 20, 30],
                  angle_rad=[0.1, 0.2, 0.3], var_rad2=[1e-4, 1e-4, 1e-4]),
    "diag": dict(t_ns=30, joint="knee", source="accel", mode="inertial", ts_ns=[10, 20, 30],
                 innovation_rad=[0.0, 0.1, -0.1], nis=[0.0, 1.0, 2.0], r_rad2=[1e-3] * 3),
}  # fmt: skip
_TYPES: dict[str, type[Any]] = {"imu": ImuBatch, "angle": JointAngleBatch, "diag": FilterDiagBatch}
_BAD: list[tuple[str, str, Any]] = [
    ("imu", "ts_ns", [10, 30, 30]),
    ("imu", "ts_ns", [30, 20, 30]),
    ("imu", "t_ns", 31),
    ("imu", "ts_ns", []),
    ("imu", "acc_m_s2", [(0.0, 0.0, 9.8), (math.nan, 0.0, 0.0), (0.0, 0.0, 9.8)]),
    ("imu", "gyr_rad_s", [(0.1, 0.0, 0.0)] * 2),
    ("imu", "gyr_rad_s", [(0.1, 0.0, math.inf)] * 3),
    ("imu", "acc_m_s2", [(1e305, 0.0, 9.8)] * 3),  # passed to Python: its sum is finite
    ("imu", "acc_m_s2", [(1e308, 1e308, 9.8)] * 3),  # and this one's is not
    ("angle", "angle_rad", [0.1, -math.inf, 0.3]),
    ("angle", "var_rad2", [1e-4, -1e-4, 1e-4]),
    ("angle", "var_rad2", []),  # optional: fine empty
    ("angle", "var_rad2", [1e-4]),
    ("angle", "ts_ns", [10, 20, 30.0]),  # not an int: Python decides
    ("diag", "nis", [0.0, math.nan, 1.0]),
    ("diag", "rejected", [True]),
    ("diag", "rejected", [False, True, False]),
    ("diag", "r_rad2", [1e-3] * 4),
]


def _build(kind: str, field: str | None, value: Any) -> Any:
    kw = dict(_GOOD[kind])
    if field is not None:
        kw[field] = value
    try:
        return _TYPES[kind](**kw)
    except ValueError as e:
        return f"ValueError: {e}"


@pytest.mark.parametrize(("kind", "field", "value"), [(k, None, None) for k in _GOOD] + _BAD)
def test_the_batch_checks_refuse_what_the_python_refuses(kind: str, field: str, value: Any) -> None:
    got = _build(kind, field, value)
    with pure_python():
        want = _build(kind, field, value)
    assert got == want
    if field is None:
        assert not isinstance(got, str)


def test_the_batch_checks_refuse_bad_batches_at_all() -> None:
    refused = [b for b in _BAD if isinstance(_build(*b), str)]
    assert len(refused) == len(_BAD) - 4  # 1e305, an empty var_rad2, ts as floats, rejected
