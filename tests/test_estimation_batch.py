"""An ImuBatch gives exactly what its samples give one by one (issue 9: batches
on the wire), and a batch that overlaps what a unit already gave is trimmed."""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from typing import Any, Literal

import msgspec
import numpy as np
import pytest

from drivers.sim import simulate
from drivers.sim.model import Simulation
from operators.estimation import EstimationCore
from pipeline import keys
from pipeline.messages import ImuBatch, ImuSample, items


def _batched(events: list[tuple[int, str, Any]], per: int) -> list[tuple[int, str, Any]]:
    """The IMU samples of ``events`` grouped per unit into batches of ``per``
    samples, each batch at the arrival of its last sample; the rest unchanged."""
    out: list[tuple[int, str, Any]] = []
    pending: dict[str, list[ImuSample]] = defaultdict(list)
    for arrival, kind, msg in events:
        if kind != "imu":
            out.append((arrival, kind, msg))
            continue
        p = pending[msg.unit]
        p.append(msg)
        if len(p) == per:
            out.append((arrival, kind, _batch(p)))
            p.clear()
    return out


def _batch(s: list[ImuSample]) -> ImuBatch:
    return ImuBatch.of(
        s[0].seq,
        s[0].unit,
        [m.t_ns for m in s],
        [m.acc_m_s2 for m in s],
        [m.gyr_rad_s for m in s],
    )


def _run(events: list[tuple[int, str, Any]], sim: Any = None) -> dict[tuple[str, str], list[Any]]:
    """Every output of a fresh core over ``events``, per stream, per sample."""
    sim_core = EstimationCore("est", (sim or SIM).session, persist=False)
    got: dict[tuple[str, str], list[Any]] = defaultdict(list)
    ends = [(0, "", None)]  # the end of the stream: what waits for a proximal unit steps
    for arrival, _kind, msg in [*events, *ends]:
        outs = sim_core.close() if msg is None else sim_core.step("", msg, arrival)
        for key, out in outs:
            p = keys.parse(key)
            stream = (p.kind, "/".join(p.rest))
            got[stream] += items(out)
    return got


def _with_method(sim: Simulation, method: Literal["paper", "vqf"]) -> Simulation:
    s = sim.session
    f = msgspec.structs.replace(s.filter, method=method)
    return dataclasses.replace(sim, session=msgspec.structs.replace(s, filter=f))


_SQUAT = simulate("squat", 3, 12.0, camera_until_s=6.0)
#: The equality holds for the paper's method (the reference mode) and for any
#: method once its inputs are known. A hinge learned online (vqf with no hinge
#: in SESSION.toml) is fitted at its fit time's sample and fed from VQF's first
#: rest on, in batches as one by one (the estimation cuts a batch there), but
#: its rates are taken less VQF's bias as it was at the message's start:
#: ``test_a_hinge_learned_online_is_close_in_batches`` bounds that
#: (docs/deviations.md item 9).
SIM = _with_method(_SQUAT, "paper")
VQF_SIM = _with_method(_SQUAT, "vqf")


@pytest.mark.slow
@pytest.mark.parametrize("per", [1, 7, 10])
def test_a_batch_gives_what_its_samples_give(per: int) -> None:
    batched = _batched(SIM.events(), per)
    # the same samples one by one, in the order the batches bring them
    one_by_one = [(a, k, m) for a, k, b in batched for m in items(b)]
    got, want = _run(batched), _run(one_by_one)
    assert set(got) == set(want)
    assert {s for s in got if s[0] == "angle"} >= {
        ("angle", f"{j}/{src}") for j in SIM.session.joints for src in ("gyro", "accel", "fused")
    }
    for stream, msgs in want.items():
        assert got[stream] == msgs, stream


@pytest.mark.slow
@pytest.mark.parametrize("per", [7, 10])
def test_a_hinge_learned_online_is_close_in_batches(per: int) -> None:
    """The vqf front end, its hinges learned online: the same streams and samples,
    fused angles within 0.5° of the same samples one by one, 0.15° once the
    camera has gone (6 s). Measured at 306d7ed: 0.02-0.25°, 0.005-0.066° after
    6 s (the knee's largest from the hinge's first sample, the first seconds
    run when it is found: e_θ 0.2° apart); at 70970fb, before that run,
    0.0002-0.0003° (a batch's rates less VQF's bias as at its start); before
    the batches were cut at the fits and at VQF's first rest, 1.9-6.2° while
    the first fits were taken, 0.08-0.34° after 6 s."""
    batched = _batched(VQF_SIM.events(), per)
    one_by_one = [(a, k, m) for a, k, b in batched for m in items(b)]
    got, want = _run(batched, VQF_SIM), _run(one_by_one, VQF_SIM)
    assert set(got) == set(want)
    t_gone = VQF_SIM.events()[0][2].t_ns + 6_000_000_000
    for joint in VQF_SIM.session.joints:
        stream = ("angle", f"{joint}/fused")
        g = {m.t_ns: m.angle_rad for m in got[stream]}
        w = {m.t_ns: m.angle_rad for m in want[stream]}
        assert len(g) > 1000 and g.keys() == w.keys(), stream
        worst = max(abs(g[t] - w[t]) for t in g)
        gone = max(abs(g[t] - w[t]) for t in g if t > t_gone)
        assert np.degrees(worst) < 0.5 and np.degrees(gone) < 0.15, (stream, np.degrees(gone))


def test_overlapping_samples_are_stepped_once() -> None:
    core = EstimationCore("est", SIM.session, persist=False)
    imu = [m for _, k, m in SIM.events() if k == "imu" and m.unit == "thigh_right"][:30]
    assert list(core.step("", _batch(imu[:20]), 0)) == []  # the thigh has no joint of its own
    core.step("", _batch(imu[10:30]), 0)  # 10 again, 10 new
    core.step("", imu[25], 0)  # already given by the batch
    assert core.rejected["time went backwards"] == 11


@pytest.mark.parametrize("mode", [0, 1, 2, 3])
def test_the_filter_over_a_batch_equals_it_step_by_step(mode: int) -> None:
    """``JointFilter.steps`` over batches and ``step`` (a batch of one) give
    the same numbers, in every mode."""
    import math
    import random

    from operators.kalman import JointFilter

    rnd = random.Random(mode)
    a, b = (JointFilter(q_theta=1e-4, q_b=1e-6, q_e=1e-7, q_b_inertial=1e-8) for _ in range(2))
    for f in (a, b):
        f.set_mode(mode)
        f.initialise(0, theta=0.1, p_theta=1e-2, b=0.01, p_b=1e-4, e=0.02, p_e=1e-3, w=0.0)
    t, rows = 0, []
    for _ in range(300):
        t += rnd.randint(800_000, 1_200_000)
        rows.append((t, rnd.gauss(0, 1), math.sin(t * 1e-9), 1e-3 * rnd.random()))
    got = []
    for lo in range(0, 300, 37):
        chunk = rows[lo : lo + 37]
        got += a.steps(*zip(*chunk, strict=True)).tolist()
    want = []
    for row in rows:
        b.step(*row)
        want.append([b.th, b.p00, b.last_y, b.last_nis])
    assert got == want
    assert a.state() == b.state()
    assert a.snapshot() == b.snapshot()
