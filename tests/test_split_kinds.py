"""The estimation's parts as kinds: their wiring and their bad inputs (issue 17 item 3).

Cores stepped directly (no bus): what each takes and publishes, what it
refuses, and that a refused input loses nothing else. That their outputs
are the estimation's: tests/test_split_bus.py.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from operators.split import FusionCore
from pipeline import keys
from pipeline.core import Context, Core
from pipeline.mcap_io import iter_messages, message_type
from pipeline.messages import (
    ImuBatch,
    ImuSample,
    JointAngle,
    JointAngleBatch,
    SkeletonFrame,
    decode,
)
from pipeline.registry import factory
from tests.golden.compare import GOLDEN

SESSION = GOLDEN / "session.toml"
P = "jf/golden/g01"


def build(kind: str, tmp: Path, **params: object) -> Core:
    ctx = Context("golden", "g01", str(SESSION), str(GOLDEN), str(tmp))
    return factory(kind)(kind, dict(params), ctx)


def recording(kind: str, n: int) -> list[tuple[str, Any]]:
    """The first ``n`` messages of the golden session on keys of ``kind``."""
    out: list[tuple[str, Any]] = []
    for m in iter_messages(GOLDEN / "session.mcap"):
        t = message_type(m.topic)
        if t is not None and keys.parse(m.topic).kind == kind:
            out.append((m.topic, decode(t, m.data)))
            if len(out) == n:
                break
    return out


def test_the_fusion_takes_angles_not_skeletons(tmp_path: Path) -> None:
    core = build("fusion", tmp_path, persist=False)
    exprs = [i.keyexpr for i in core.inputs()]
    assert not [e for e in exprs if keys.intersects(e, "jf/*/*/skeleton/**")]
    assert f"{P}/angle/*/camera" in exprs and f"{P}/imu/*" in exprs
    outs = core.outputs()
    assert f"{P}/angle/knee_right/fused" in outs and f"{P}/calib/knee_right" in outs
    assert not [o for o in outs if o.endswith(("/camera", "/accel", "/gyro"))]
    assert "swap_check" in core.notes()  # the golden session asks for it; the split cannot


@pytest.mark.parametrize(
    ("params", "needle"),
    [
        ({"publish": ["fused", "camera"]}, "'camera' is the fusion's input"),
        ({"publish": ["bogus"]}, "bogus"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_the_fusion_refuses_bad_params(
    tmp_path: Path, params: dict[str, object], needle: str
) -> None:
    with pytest.raises(ValueError, match=needle):
        build("fusion", tmp_path, **params)


def test_a_camera_angle_of_an_unknown_joint_is_counted_and_loses_nothing(tmp_path: Path) -> None:
    frames = recording("skeleton", 40)  # past the 30 frames of learning the segment lengths
    camera = build("kinect-angle", tmp_path)
    angles = [a for k, f in frames for a in camera.step(k, f, 0)]
    key, good = angles[-1]
    assert isinstance(good, JointAngle)
    assert isinstance(good.var_rad2, float) and good.var_rad2 > 0.0  # checked, and passed
    fusion = build("fusion", tmp_path, persist=False)
    for key, msg in recording("imu", 400):
        fusion.step(key, msg, 0)
    bad = JointAngle(good.t_ns, "elbow_left", "camera", 0.3, 0.01)
    assert list(fusion.step(f"{P}/angle/elbow_left/camera", bad, 0)) == []
    assert fusion.rejected["unknown_joint"] == 1
    assert isinstance(fusion, FusionCore)
    assert fusion.sup.last_frame_ns is None  # the unknown joint's frame was not taken as seen
    fusion.step(key, good, 0)
    assert fusion.sup.last_frame_ns == good.t_ns


def test_kinect_angle_refuses_another_camera_and_counts_the_checks(tmp_path: Path) -> None:
    camera = build("kinect-angle", tmp_path)
    (key, frame), *_ = recording("skeleton", 1)
    assert isinstance(frame, SkeletonFrame)
    other = SkeletonFrame(frame.t_ns, frame.seq, "kinect9", frame.joints, frame.confidence)
    assert list(camera.step(key, other, 0)) == []
    assert camera.rejected["other_camera"] == 1
    out = list(camera.step(key, frame, 0))
    # the first frame: no segment length learned yet, so refused, var 0, counted
    assert [getattr(m, "var_rad2", None) for _, m in out] == [0.0, 0.0]
    assert camera.rejected["camera_learning_lengths"] == 2


@pytest.mark.parametrize("kind", ["accel-angle", "gyro-integrator"])
def test_a_sample_comes_once_whichever_key_brings_it(tmp_path: Path, kind: str) -> None:
    """A batch that repeats samples the per-sample key gave is stepped from the
    first new one (the rest counted), and answered with a batch. The thigh's
    samples of their times came first: nothing waits for them."""
    core = build(kind, tmp_path)
    thigh = [m for k, m in recording("imu", 40) if "/thigh_right" in k]
    shank = [m for k, m in recording("imu", 40) if "/shank_right" in k]
    assert all(isinstance(m, ImuSample) for m in thigh) and shank[2].t_ns < thigh[-1].t_ns
    for m in thigh:
        core.step("", m, 0)
    first = list(core.step("", shank[0], 0))
    assert len(first) == 1 and isinstance(first[0][1], JointAngle)
    batch = ImuBatch.of(
        shank[0].seq,
        "shank_right",
        [m.t_ns for m in shank[:3]],
        [m.acc_m_s2 for m in shank[:3]],
        [m.gyr_rad_s for m in shank[:3]],
    )
    ((key, out),) = core.step("", batch, 0)
    assert key.endswith("/batch") and isinstance(out, JointAngleBatch)
    assert out.ts_ns.tolist() == batch.ts_ns[1:].tolist()
    assert core.rejected["time went backwards"] == 1
    assert list(core.step("", shank[1], 0)) == []  # already stepped, by the batch
    assert core.rejected["time went backwards"] == 2
