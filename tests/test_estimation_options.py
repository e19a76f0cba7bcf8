"""Session options for real data (issue 10): vector axes, the forearm, the
camera-measured offset at initialisation and the uncalibrated mode."""

from __future__ import annotations

import math
from typing import Any

import msgspec
import numpy as np
import pytest

from drivers.sim import simulate
from operators.estimation import EstimationCore
from operators.kalman import HELD
from pipeline.messages import ImuSample, JointAngle
from pipeline.session import Session, SessionError, Unit, dumps, loads

BASE = """
site = "clinic-a"
subject = "p0412"
[units.u1]
segment = "forearm_right"
{axes}
[joints.forearm_right_incl]
kind = "inclination"
distal = "u1"
"""


def test_vector_axes_are_normalised_and_checked() -> None:
    s = loads(
        BASE.format(axes="along = [2.0, 0.0, 0.0]\nnormal = [0, 0, 0.5]\nrotation = [0, 3, 0]")
    )
    u = s.units["u1"]
    assert u.along == (1.0, 0.0, 0.0) and u.normal == (0.0, 0.0, 1.0) and u.rotation == (0, 1, 0)
    assert loads(dumps(s)) == s
    # mixed: a signed axis and vectors; a tilted but orthogonal frame
    c, sn = math.cos(0.3), math.sin(0.3)
    s2 = loads(
        BASE.format(axes=f'along = [{c}, {sn}, 0.0]\nnormal = "+z"\nrotation = [{-sn}, {c}, 0]')
    )
    assert s2.units["u1"].normal == "+z"
    with pytest.raises(SessionError, match=r"units\.u1: along and normal are .* perpendicular"):
        loads(BASE.format(axes="along = [1.0, 0.0, 0.0]\nnormal = [0.3, 0.0, 1.0]"))
    with pytest.raises(SessionError, match=r"units\.u1\.rotation"):
        loads(BASE.format(axes="rotation = [0.0, 0.0, 0.0]"))


def test_vector_axes_give_the_same_angles_as_signed_axes() -> None:
    sim = simulate("shoulder_abduction", 2, 8.0)
    # the paper's Eq. 3 reads the axes as given (VQF's bias clip and rest
    # thresholds are per sensor axis: a turned frame differs by 1e-5 rad)
    s = _paper(sim.session)
    u = s.units["upper_arm_right"]
    vec = msgspec.structs.replace(
        u, along=(1.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), rotation=(0.0, 1.0, 0.0)
    )
    s_vec = loads(dumps(msgspec.structs.replace(s, units={"upper_arm_right": vec})))
    # the unit turned by 40° about z: the same motion seen through rotated axes
    a = math.radians(40)
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
    rot = msgspec.structs.replace(
        u,
        along=tuple(R[:, 0].tolist()),
        normal=tuple(R[:, 2].tolist()),
        rotation=tuple(R[:, 1].tolist()),
    )
    s_rot = loads(dumps(msgspec.structs.replace(s, units={"upper_arm_right": rot})))
    ev = sim.events()
    ev_rot = [
        (
            t,
            k,
            msgspec.structs.replace(
                m,
                acc_m_s2=tuple((R @ m.acc_m_s2).tolist()),
                gyr_rad_s=tuple((R @ m.gyr_rad_s).tolist()),
            ),
        )
        if isinstance(m, ImuSample)
        else (t, k, m)
        for t, k, m in ev
    ]

    def fused(sess: Session, events: list[Any]) -> Any:
        core = EstimationCore("e", sess, publish=("fused",), persist=False)
        out = []
        for t, _k, m in events:
            out += [x.angle_rad for _, x in core.step("", m, t) if isinstance(x, JointAngle)]
        return np.array(out)

    ref = fused(s, ev)
    np.testing.assert_allclose(fused(s_vec, ev), ref, atol=1e-12)
    np.testing.assert_allclose(fused(s_rot, ev_rot), ref, atol=1e-9)


def test_forearm_inclination_joint() -> None:
    s = loads(BASE.format(axes=""))
    assert s.joints["forearm_right_incl"].kind == "inclination"
    assert s.units["u1"] == Unit(segment="forearm_right")


def _sup(s: Session, **kw: object) -> Session:
    return msgspec.structs.replace(
        s, supervisor=msgspec.structs.replace(s.supervisor, camera_operator="", **kw)
    )


def _paper(s: Session) -> Session:
    """The paper's method (docs/contract.md §1.7): its e_θ is the simulator's."""
    return msgspec.structs.replace(s, filter=msgspec.structs.replace(s.filter, method="paper"))


def test_camera_offset_initialisation_and_uncalibrated_mode() -> None:
    sim = simulate("squat", 3, 30.0, camera_until_s=15.0)
    sim.session = _paper(sim.session)
    ev = sim.events()
    e_true = sim.net_offset_rad["knee_right"]
    # e_θ = θ_camera − θ_a at the first trusted frame (one frame: the camera's and
    # the accelerometer's noise in its variance), instead of the prior's 0
    for opt in ("camera", "calibration"):
        core = EstimationCore("e", _sup(sim.session, init="camera", init_offset=opt), persist=False)
        for t, _k, m in ev:
            core.step("", m, t)
            if core.joints["knee_right"].filt.ready:
                break
        f = core.joints["knee_right"].filt
        if opt == "camera":
            assert 0.0 < f.p22 < sim.session.filter.p0_e
            assert abs(f.e - e_true) < 3.0 * math.sqrt(f.p22)
        else:
            assert abs(f.e) < 0.01  # the prior (0), barely moved by the re-run samples
    # uncalibrated: b_ω and e_θ never move; the camera only initialises
    un = EstimationCore(
        "e",
        _sup(sim.session, init="camera", init_offset="camera", calibration="none"),
        publish=("fused",),
        persist=False,
    )
    b0 = e0 = None
    for t, _k, m in ev:
        un.step("", m, t)
        jf = un.joints["knee_right"].filt
        if jf.ready and b0 is None:
            b0, e0 = jf.b, jf.e
    jf = un.joints["knee_right"].filt
    assert un.joints["knee_right"].mode == HELD
    assert (jf.b, jf.e) == (b0, e0) == (0.0, e0)
    assert (
        un.sup.watch["knee_right"].calib is None
        or un.sup.watch["knee_right"].calib.last_calibrated_ns == 0
    )
