"""estimation: the paper's method for every joint of a session, one core.

Composes accel-angle (Eq. 3-5), gyro-integrator (Eq. 2), kinect-angle (Eq. 1),
the adaptive Kalman filter (Eq. 4, Eq. 6; operators/kalman.py) and the
calibration supervisor (operators/supervisor.py), so that the live pipeline and
``jointflow process`` (which calls ``step`` in log-time order) make the same
decisions from the same inputs. No wall clock: time is the messages' ``t_ns``.

Inputs:
- ``jf/{site}/{subject}/imu/*`` — ImuSample (m/s², rad/s), fifo, monotonic per key;
- ``jf/{site}/{subject}/skeleton/{camera|*}`` — SkeletonFrame (m; ``t_ns`` = capture), fifo;
- ``jf/{site}/{subject}/alive/{camera_operator}`` — liveliness (Presence), if configured;
- a queryable on ``jf/{site}/{subject}/calib/**`` (the last CalibState per joint), and a
  startup query ``jf/*/{subject}/calib/**`` (a hub starts from the last calibration).

Outputs, per joint (rad, rad², rad/s):
- ``angle/{joint}/gyro`` JointAngle (Eq. 2), ``angle/{joint}/accel`` JointAngle
  (Eq. 3, ``var_rad2`` = r(f) of Eq. 4) and ``angle/{joint}/fused`` JointAngle
  (``var_rad2`` = P_θθ), on each sample of the joint's distal unit, the proximal
  unit's latest sample held (DESIGN.md §1), in ``t_ns`` order;
- ``angle/{joint}/camera`` JointAngle (Eq. 1, at the frame's capture time);
- ``calib/{joint}`` CalibState (on mode changes and every ``publish_period_ms``);
- ``diag/{name}/filter/{joint}`` FilterDiag (each accelerometer and camera correction).

Initialisation (``supervisor.init``): ``rest`` — θ = the joint's ``rest_deg`` at
the first sample; ``camera`` — θ from the first trusted camera frame, at its
capture time (samples before it are re-run); ``auto`` — the camera when it is
there at the first sample, the resting pose otherwise. b_ω and e_θ start from
the last calibration (disk store or startup query), else 0 with their priors.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import msgspec

from operators.accel_angle import SegmentAngle, load_session, segment_angles
from operators.gyro_integrator import Integrator
from operators.joints import JointSpec, joint_specs, unit_axes
from operators.kalman import CALIBRATING, INERTIAL, INERTIAL_UNCALIBRATED, JointFilter
from operators.supervisor import SupervisorCore
from pipeline import keys
from pipeline.core import Context, Core, Input, Output, Outputs, Presence
from pipeline.messages import CalibState, FilterDiag, ImuSample, JointAngle, Mode, SkeletonFrame
from pipeline.session import Session

PUBLISH = ("gyro", "accel", "camera", "fused", "diag", "calib")
_SOURCES = ("gyro", "accel", "camera", "fused")
_MODES: tuple[Mode, Mode, Mode] = ("calibrating", "inertial", "inertial")


class _Joint:
    """Per joint: its spec, filter, integrator and precomputed keys."""

    __slots__ = ("calibrated", "diag_key", "filt", "gyro", "keys", "mode", "name", "spec")

    def __init__(self, spec: JointSpec, filt: JointFilter, k: dict[str, str], dk: str) -> None:
        self.name = spec.name
        self.spec = spec
        self.filt = filt
        self.gyro = Integrator(spec.rest_rad)
        self.keys = k
        self.diag_key = dk
        self.mode = INERTIAL
        self.calibrated = False


class EstimationCore(Core):
    def __init__(
        self,
        name: str,
        session: Session,
        *,
        publish: Sequence[str] = PUBLISH,
        store_dir: str | None = None,
        persist: bool = True,
    ) -> None:
        super().__init__(name)
        bad = set(publish) - set(PUBLISH)
        if bad:
            raise ValueError(f"publish: unknown output(s) {sorted(bad)!r} (of {PUBLISH})")
        self.session = session
        self.pub = frozenset(publish)
        s, f = session, session.filter
        self.sup = SupervisorCore(
            f"{name}.supervisor", session, store_dir=store_dir, persist=persist
        )
        self._seg: dict[str, SegmentAngle] = segment_angles(session)
        self._rot = {u: (a.i_rot, a.s_rot) for u, a in unit_axes(session).items()}
        self.joints: dict[str, _Joint] = {}
        for jn, spec in joint_specs(session).items():
            filt = JointFilter(
                q_theta=f.q_theta,
                q_b=f.q_b,
                q_e=f.q_e,
                q_b_inertial=f.q_b_inertial,
                gate_nis=f.gate_nis,
                history_ns=int(f.history_ms * 1e6),
            )
            k = {
                src: keys.angle(s.site, s.subject, jn, src)
                for src in ("gyro", "accel", "camera", "fused")
            }
            k["calib"] = keys.calib(s.site, s.subject, jn)
            self.joints[jn] = _Joint(
                spec, filt, k, keys.diag(s.site, s.subject, name, "filter", jn)
            )
        self._by_distal: dict[str, list[_Joint]] = {}
        for j in self.joints.values():
            self._by_distal.setdefault(j.spec.distal, []).append(j)
        # latest per unit: (φ_a, r(f), ω about the joint axis)
        self.latest: dict[str, tuple[float, float, float]] = {}
        self.now_ns = 0
        self.init = session.supervisor.init
        self._p0 = (f.p0_theta_rest, f.p0_b, f.p0_e)

    # --- interface ----------------------------------------------------------

    def inputs(self) -> Sequence[Input]:
        s, v = self.session, self.session.supervisor
        ins = [
            Input(keys.imu(s.site, s.subject, "*"), ImuSample, monotonic=True),
            Input(keys.skeleton(s.site, s.subject, v.camera or "*"), SkeletonFrame),
        ]
        if v.camera_operator:
            ins.append(Input(keys.alive(s.site, s.subject, v.camera_operator), kind="liveliness"))
        ins.append(Input(keys.prefix(s.site, s.subject) + "/calib/**", kind="query"))
        return ins

    def outputs(self) -> Sequence[str]:
        out = []
        for j in self.joints.values():
            out += [
                j.keys[k] for k in ("gyro", "accel", "camera", "fused", "calib") if k in self.pub
            ]
            if "diag" in self.pub:
                out.append(j.diag_key)
        return out

    def startup_queries(self) -> Sequence[str]:
        return [f"{keys.ROOT}/*/{keys.chunk(self.session.subject, 'subject')}/calib/**"]

    def startup_query_type(self) -> type[msgspec.Struct] | None:
        return CalibState

    def answer(self, selector: str) -> Outputs:
        return self.sup.answer(selector)

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if type(msg) is ImuSample:
            return self._imu(msg)
        if type(msg) is SkeletonFrame:
            return self._frame(msg)
        if isinstance(msg, Presence):
            self.sup.presence(msg)
            return ()
        if isinstance(msg, CalibState):
            self.sup.adopt(msg)
            return ()
        self.rejected["unexpected_message"] += 1
        return ()

    def close(self) -> Outputs:
        out: list[Output] = []
        for j in self.joints.values():
            if j.filt.ready:
                f = j.filt
                c = self.sup.update(j.name, f.t_ns, _MODES[j.mode], f.x, f.p11, f.p22, force=True)
                if c is not None and "calib" in self.pub:
                    out.append((j.keys["calib"], c))
        return out

    def notes(self) -> dict[str, str]:
        return {j.name: _MODES[j.mode] for j in self.joints.values()}

    # --- IMU ----------------------------------------------------------------

    def _initialise(self, j: _Joint, t_ns: int, theta: float, p_theta: float) -> None:
        c = self.sup.initial_calibration(j.name)
        _, p_b, p_e = self._p0
        if c is not None:
            b, e, p_b, p_e = (
                c.gyro_bias_rad_s,
                c.accel_offset_rad,
                c.gyro_bias_var,
                c.accel_offset_var,
            )
        elif j.filt.ready:
            b, e, p_b, p_e = j.filt.b, j.filt.e, j.filt.p11, j.filt.p22
        else:
            b = e = 0.0
        j.filt.initialise(t_ns, theta=theta, p_theta=p_theta, b=b, p_b=p_b, e=e, p_e=p_e)

    def _imu(self, m: ImuSample) -> Outputs:
        unit = m.unit
        seg = self._seg.get(unit)
        if seg is None:
            self.rejected["unknown_unit"] += 1
            return ()
        t = m.t_ns
        if t > self.now_ns:
            self.now_ns = t
        phi, r = seg(m.acc_m_s2)
        i, sgn = self._rot[unit]
        w = sgn * m.gyr_rad_s[i]
        self.latest[unit] = (phi, r, w)
        joints = self._by_distal.get(unit)
        if not joints:
            return ()
        out: list[Output] = []
        pub = self.pub
        present = self.sup.camera_present(self.now_ns)
        for j in joints:
            sp = j.spec
            if sp.proximal:
                prox = self.latest.get(sp.proximal)
                if prox is None:
                    self.rejected["no_proximal_yet"] += 1
                    continue
                phi_p, r_p, w_p = prox
            else:
                phi_p = r_p = w_p = 0.0
            theta_a = sp.c_p * phi_p + sp.c_d * phi + sp.c_0
            rate = sp.c_p * w_p + sp.c_d * w
            rj = r + r_p
            f = j.filt
            if present and self.sup.mode_for(j.name, self.now_ns) == "calibrating":
                mode = CALIBRATING
            elif j.calibrated or self.sup.watch[j.name].calib is not None:
                mode = INERTIAL
            else:
                mode = INERTIAL_UNCALIBRATED
            if mode != j.mode:
                j.mode = mode
                f.set_mode(mode)
            if not f.ready and (self.init == "rest" or (self.init == "auto" and not present)):
                self._initialise(j, t, sp.rest_rad, self._p0[0])
                f.w = rate
            f.step(t, rate, theta_a, rj)
            th_g = j.gyro.step(t, rate)
            if "gyro" in pub:
                out.append((j.keys["gyro"], JointAngle(t, j.name, "gyro", th_g)))
            if "accel" in pub:
                out.append((j.keys["accel"], JointAngle(t, j.name, "accel", theta_a, rj)))
            if not f.ready:
                continue
            if "fused" in pub:
                out.append((j.keys["fused"], JointAngle(t, j.name, "fused", f.th, f.p00)))
            if "diag" in pub:
                out.append(
                    (
                        j.diag_key,
                        FilterDiag(t, j.name, "accel", _MODES[mode], f.last_y, f.last_nis, rj),
                    )
                )
            c = self.sup.update(j.name, t, _MODES[mode], (f.th, f.b, f.e), f.p11, f.p22)
            if c is not None and "calib" in pub:
                out.append((j.keys["calib"], c))
        return out

    # --- camera -------------------------------------------------------------

    def _frame(self, fr: SkeletonFrame) -> Outputs:
        phis = {u: v[0] for u, v in self.latest.items()}
        verdicts = self.sup.frame(fr, phis)
        out: list[Output] = []
        pub = self.pub
        t = fr.t_ns
        for v in verdicts:
            j = self.joints[v.joint]
            if v.reason not in ("missing_joint", "zero_length") and "camera" in pub:
                out.append((j.keys["camera"], JointAngle(t, j.name, "camera", v.theta, v.r or 0.0)))
            if not v.ok:
                self.rejected[f"camera_{v.reason}"] += 1
                continue
            if self.sup.mode_for(j.name, max(self.now_ns, t)) != "calibrating":
                continue
            f = j.filt
            w = self.sup.watch[j.name]
            j.calibrated = True
            if j.mode != CALIBRATING:
                j.mode = CALIBRATING
                f.set_mode(CALIBRATING)
            if not f.ready:
                self._initialise(j, t, v.theta, v.r)
                w.camera_inited = True
                res = "init"
            else:
                res = f.camera(t, v.theta, v.r)
                if res == "too_late":
                    self.rejected["camera_too_late"] += 1
                    continue
                if self.sup.camera_result(j.name, res):
                    self.rejected["camera_reinit"] += 1
                    self._initialise(j, t, v.theta, v.r)
            if "diag" in pub:
                nis = f.last_nis if res != "init" else 0.0
                y = f.last_y if res != "init" else 0.0
                out.append(
                    (
                        j.diag_key,
                        FilterDiag(
                            t, j.name, "camera", "calibrating", y, nis, v.r, res == "rejected"
                        ),
                    )
                )
        return out

    # --- state --------------------------------------------------------------

    def snapshot(self) -> bytes:
        d = {
            "now_ns": self.now_ns,
            "latest": self.latest,
            "joints": {
                n: {
                    "mode": j.mode,
                    "calibrated": j.calibrated,
                    "filt": j.filt.snapshot(),
                    "gyro": [j.gyro.theta, j.gyro.t_ns, j.gyro.rate],
                }
                for n, j in self.joints.items()
            },
            "sup": self.sup.snapshot().decode(),
            "rejected": dict(self.rejected),
        }
        return msgspec.json.encode(d)

    def restore(self, state: bytes) -> None:
        d = msgspec.json.decode(state)
        self.now_ns = int(d["now_ns"])
        self.latest = {u: (float(a), float(b), float(c)) for u, (a, b, c) in d["latest"].items()}
        for n, jd in d["joints"].items():
            j = self.joints[n]
            j.mode = int(jd["mode"])
            j.calibrated = bool(jd["calibrated"])
            j.filt.restore(jd["filt"])
            th, tn, rate = jd["gyro"]
            j.gyro.theta, j.gyro.t_ns, j.gyro.rate = float(th), int(tn), float(rate)
        self.sup.restore(d["sup"].encode())
        self.rejected.clear()
        self.rejected.update(d["rejected"])


class Params(msgspec.Struct, forbid_unknown_fields=True):
    session: str | dict[str, Any] = ""
    publish: list[str] = msgspec.field(default_factory=lambda: list(PUBLISH))
    persist: bool = True


def make(name: str, params: dict[str, Any], ctx: Context) -> Core:
    """``params``: ``session`` (a SESSION.toml path, relative to the dataflow, or
    an inline table; default the dataflow's), ``publish`` (subset of
    gyro/accel/camera/fused/diag/calib), ``persist`` (the calibration store)."""
    try:
        p = msgspec.convert(params, Params)
    except msgspec.ValidationError as e:
        raise ValueError(f"estimation {name}: {e}") from None
    s = load_session({"session": p.session}, ctx)
    if ctx.site and ctx.subject and (ctx.site, ctx.subject) != (s.site, s.subject):
        s = msgspec.structs.replace(s, site=ctx.site, subject=ctx.subject)
    store = s.supervisor.store_dir or os.path.join(ctx.state_dir, "calib")
    return EstimationCore(name, s, publish=p.publish, store_dir=store, persist=p.persist)


__all__ = ["PUBLISH", "EstimationCore", "Params", "make"]
