"""The estimation split across machines: kinect-angle on the camera PC, the fusion elsewhere.

Skeletons are biometric data. The composed ``estimation`` takes them where it
runs; split, they never leave the camera PC, and the machine that fuses
receives angles only (docs/deployment.md, deploy/split.toml):

- ``kinect-angle`` (the camera PC): ``skeleton/{camera or *}`` SkeletonFrame in,
  ``angle/{joint}/camera`` JointAngle out, at the frame's capture time. Eq. 1
  and the supervisor's frame checks (camera name, confidence, the segment
  lengths against the subject's learned ones, r_k from them):
  ``SupervisorCore.frame``, the estimation's own, published as the estimation
  publishes them (``estimation.camera_angle``): ``var_rad2`` = r_k, or 0 where
  the checks refused the angle (the reason is counted in its diagnostics).
- ``fusion`` (the clinic server, or the wearable hub): the estimation core,
  the adaptive Kalman filter with the calibration supervisor, whose camera
  input is those angles instead of the skeletons: ``imu/*``, ``imu/*/batch``,
  ``angle/*/camera``, ``alive/{camera_operator}``, the ``calib/**`` queryable and
  the startup query. It publishes ``fused``, ``diag`` and ``calib`` by default,
  since accel-angle and gyro-integrator publish the other angles (``publish``
  may add ``gyro`` and ``accel`` where they do not run; never ``camera``, its input).

Each camera angle is one verdict of ``EstimationCore._verdicts``, the code the
estimation runs on a frame's verdicts, so the same recording gives the same
fused angles split as composed when the fusion receives each frame's angles
where the estimation would have received the frame (tests/test_split_bus.py).
What the split does not do:

- the swap check (``supervisor.swap_check``) compares each unit's gyro
  rotation with the camera's rotation of every segment of its limb; those
  segment directions stay on the camera PC, so the fusion runs without it
  (its diagnostics' notes say so when the session asks for it);
- a frame that gives no angle at all (none of the joints' skeleton points
  seen) keeps the composed estimation's camera present; the fusion hears of
  a frame only through its angles.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import msgspec

from operators.accel_angle import operator_session
from operators.estimation import EstimationCore, Params, camera_angle
from operators.supervisor import SupervisorCore, Verdict
from pipeline import keys
from pipeline.core import Context, Core, Input, Outputs
from pipeline.messages import JointAngle, SkeletonFrame
from pipeline.session import Session

#: what the fusion publishes unless told otherwise
FUSION_PUBLISH = ("fused", "diag", "calib")


class CameraAngleCore(Core):
    """kinect-angle: a frame's joint angles, checked as the estimation checks them."""

    def __init__(self, name: str, session: Session) -> None:
        super().__init__(name)
        self.session = session
        # the supervisor's frame checks only: no calibration here, no gyro for the swap check
        self.checks = SupervisorCore(f"{name}.checks", session, persist=False)
        self.rejected = self.checks.rejected  # a frame of another camera is counted there
        s = session
        self._keys = {j: keys.angle(s.site, s.subject, j, "camera") for j in self.checks.specs}

    def inputs(self) -> Sequence[Input]:
        s, v = self.session, self.session.supervisor
        key = keys.skeleton(s.site, s.subject, v.camera or "*")
        return [Input(key, SkeletonFrame, rate_check=True)]

    def outputs(self) -> Sequence[str]:
        return list(self._keys.values())

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if type(msg) is not SkeletonFrame:
            self.rejected["unexpected_message"] += 1
            return ()
        out = []
        for v in self.checks.frame(msg, {}):
            if not v.ok:
                self.rejected[f"camera_{v.reason}"] += 1
            a = camera_angle(msg.t_ns, v)
            if a is not None:
                out.append((self._keys[v.joint], a))
        return out

    def snapshot(self) -> bytes:
        return self.checks.snapshot()

    def restore(self, state: bytes) -> None:
        self.checks.restore(state)


class FusionCore(EstimationCore):
    """fusion: the estimation with the camera PC's camera angles for its frames."""

    def __init__(
        self,
        name: str,
        session: Session,
        *,
        publish: Sequence[str] = FUSION_PUBLISH,
        **options: Any,
    ) -> None:
        """``options``: the estimation's (``store_dir``, ``persist``, …)."""
        if "camera" in publish:
            raise ValueError(
                "publish: 'camera' is the fusion's input (kinect-angle publishes it), not an output"
            )
        self._swap_asked = session.supervisor.swap_check
        sup = msgspec.structs.replace(session.supervisor, swap_check=False)
        super().__init__(
            name, msgspec.structs.replace(session, supervisor=sup), publish=publish, **options
        )

    def inputs(self) -> Sequence[Input]:
        s = self.session
        angles = Input(keys.angle(s.site, s.subject, "*", "camera"), JointAngle, rate_check=True)
        return [angles if i.msg_type is SkeletonFrame else i for i in super().inputs()]

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if type(msg) is JointAngle:
            return self._camera_angle(msg)
        return super().step(key, msg, recv_ns)

    def _camera_angle(self, a: JointAngle) -> Outputs:
        """One joint's angle of a frame: the frame seen, and its verdict."""
        if a.joint not in self.joints or a.source != "camera":
            self.rejected["unknown_joint"] += 1
            return ()
        sup = self.sup
        # a frame captured at t_ns: the camera's presence, as the supervisor's frame() keeps it
        if sup.last_frame_ns is None or a.t_ns > sup.last_frame_ns:
            sup.last_frame_ns = a.t_ns
        r = a.var_rad2
        if isinstance(r, float) and r > 0.0:
            v = Verdict(a.joint, True, "", a.angle_rad, r)
        else:  # refused by the camera PC's checks (their reason is counted there)
            v = Verdict(a.joint, False, "refused", a.angle_rad)
        return self._verdicts(a.t_ns, [v])

    def notes(self) -> dict[str, str]:
        out = super().notes()
        if self._swap_asked:
            out["swap_check"] = "off: it needs the skeleton, which stays on the camera PC"
        return out


class FusionParams(Params, forbid_unknown_fields=True):
    publish: list[str] = msgspec.field(default_factory=lambda: list(FUSION_PUBLISH))


def kinect_angle(name: str, params: dict[str, Any], ctx: Context) -> Core:
    """``params``: ``session`` (as the estimation's)."""
    extra = set(params) - {"session"}
    if extra:
        raise ValueError(f"kinect-angle: unknown parameter(s) {sorted(extra)!r}")
    return CameraAngleCore(name, operator_session(params, ctx))


def fusion(name: str, params: dict[str, Any], ctx: Context) -> Core:
    """``params``: the estimation's, but ``publish``: a subset of
    gyro/accel/fused/diag/calib, default fused/diag/calib."""
    try:
        p = msgspec.convert(params, FusionParams)
    except msgspec.ValidationError as e:
        raise ValueError(f"fusion {name}: {e}") from None
    s = operator_session({"session": p.session}, ctx)
    options = {f: getattr(p, f) for f in p.__struct_fields__ if f not in ("session", "publish")}
    options["store_dir"] = s.supervisor.store_dir or os.path.join(ctx.state_dir, "calib")
    try:
        return FusionCore(name, s, publish=p.publish, **options)
    except ValueError as e:
        raise ValueError(f"fusion {name}: {e}") from None
