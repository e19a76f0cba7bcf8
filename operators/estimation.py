"""estimation: the paper's method for every joint of a session, one core.

Composes accel-angle (Eq. 3-5), gyro-integrator (Eq. 2), kinect-angle (Eq. 1),
the adaptive Kalman filter (Eq. 4, Eq. 6; operators/kalman.py) and the
calibration supervisor (operators/supervisor.py), so that the live pipeline and
``jointflow process`` (which calls ``step`` in log-time order) make the same
decisions from the same inputs. No wall clock: time is the messages' ``t_ns``.

Inputs:
- ``jf/{site}/{subject}/imu/*`` — ImuSample (m/s², rad/s), fifo, monotonic per key, and
  ``imu/*/batch`` — ImuBatch (the same samples, several per message); a unit's
  samples are stepped once in time order whichever key brings them (a time not
  after the unit's last is refused, counted);
- ``jf/{site}/{subject}/skeleton/{camera|*}`` — SkeletonFrame (m; ``t_ns`` = capture), fifo;
- ``jf/{site}/{subject}/alive/{camera_operator}`` — liveliness (Presence), if configured;
- a queryable on ``jf/{site}/{subject}/calib/**`` (the last CalibState per joint), and a
  startup query ``jf/*/{subject}/calib/**`` (a hub starts from the last calibration).

Outputs, per joint (rad, rad², rad/s):
- ``angle/{joint}/gyro`` JointAngle (Eq. 2), ``angle/{joint}/accel`` JointAngle
  (Eq. 3, ``var_rad2`` = r(f) of Eq. 4) and ``angle/{joint}/fused`` JointAngle
  (``var_rad2`` = P_θθ), on each sample of the joint's distal unit, the proximal
  unit's latest sample held (docs/contract.md §1), in ``t_ns`` order;
- ``angle/{joint}/camera`` JointAngle (Eq. 1, at the frame's capture time);
- ``calib/{joint}`` CalibState (on mode changes and every ``publish_period_ms``);
- ``diag/{name}/filter/{joint}`` FilterDiag (each accelerometer and camera correction).

An ImuBatch is answered with batches on the same keys + ``/batch``
(JointAngleBatch of gyro, accel and fused, FilterDiagBatch of the accelerometer
corrections, one per run of one mode): the same values as the per-sample
messages its samples would have given, one message per joint and stream.

Initialisation (``supervisor.init``): ``rest`` — θ = the joint's ``rest_deg`` at
the first sample; ``camera`` — θ from the first trusted camera frame, at its
capture time (samples before it are re-run); ``auto`` — the camera when it is
there at the first sample, the resting pose otherwise. b_ω and e_θ start from
the last calibration (disk store or startup query), else 0 with their priors;
with ``supervisor.init_offset = "camera"`` a camera initialisation also sets
e_θ = θ_camera − θ_a (the accelerometer angle of the last sample at or before the
frame's capture time), variance r_camera + r(f). ``supervisor.calibration =
"none"`` (uncalibrated): b_ω and e_θ are held from the start (never estimated)
and the camera only initialises.

The hot path (one IMU sample) does no dictionary work beyond the unit's
lookup: the filter's mode is cached per joint and recomputed only when a frame
or a liveliness change arrives or the camera's timeout passes; the
supervisor's bookkeeping (calib/{joint}, recalibration tests) runs when due
(``publish_period_ms``) or on a mode change. While ``swap_check`` is on, each
unit's gyro rate about its axis is integrated (a short ring of (t, ∫ω dt)), so
the supervisor can compare it with the camera's segment rotations at the
frames' capture times.
"""

from __future__ import annotations

import bisect
import math
import os
from collections import deque
from collections.abc import Callable, Sequence
from operator import itemgetter
from typing import Any

import msgspec

from operators.accel_angle import EXP_CAP, SegmentAngle, load_session, segment_angles
from operators.gyro_integrator import Integrator
from operators.joints import JointSpec, joint_specs, unit_axes
from operators.kalman import (
    CALIBRATING,
    HELD,
    INERTIAL,
    INERTIAL_UNCALIBRATED,
    JointFilter,
    kernel,
)
from operators.supervisor import SupervisorCore
from pipeline import keys
from pipeline.core import Context, Core, Input, Output, Outputs, Presence
from pipeline.messages import (
    CalibState,
    FilterDiag,
    FilterDiagBatch,
    ImuBatch,
    ImuSample,
    JointAngle,
    JointAngleBatch,
    Mode,
    SkeletonFrame,
    Vec3,
)
from pipeline.session import Session

PUBLISH = ("gyro", "accel", "camera", "fused", "diag", "calib")
_SOURCES = ("gyro", "accel", "camera", "fused")
_MODES: tuple[Mode, Mode, Mode, Mode] = ("calibrating", "inertial", "inertial", "inertial")
#: samples of ∫ω dt kept per unit for the swap check (≥ the camera's latency)
_RING = 96
_NEVER = 1 << 62
#: samples a unit integrates for the swap check in one go (``_Unit.integrate``)
_PENDING = 64

_atan2 = math.atan2
_bisect_left, _bisect_right = bisect.bisect_left, bisect.bisect_right
_first = itemgetter(0)
_sqrt = math.sqrt
_exp = math.exp


class _Joint:
    """Per joint: its spec, filter, integrator, precomputed keys and cached mode."""

    __slots__ = (
        "bkeys",
        "c_0",
        "c_d",
        "c_p",
        "calibrated",
        "diag_key",
        "due_ns",
        "filt",
        "gyro",
        "keys",
        "mode",
        "name",
        "proximal",
        "spec",
    )

    def __init__(self, spec: JointSpec, filt: JointFilter, k: dict[str, str], dk: str) -> None:
        self.name = spec.name
        self.spec = spec
        self.filt = filt
        self.gyro = Integrator(spec.rest_rad)
        self.keys = k
        self.diag_key = dk
        #: the batch keys of the streams answered to an ImuBatch
        self.bkeys = {src: keys.batch(k[src]) for src in ("gyro", "accel", "fused")}
        self.bkeys["diag"] = keys.batch(dk)
        self.mode = INERTIAL
        self.calibrated = False
        self.proximal = spec.proximal
        self.c_p, self.c_d, self.c_0 = spec.c_p, spec.c_d, spec.c_0
        self.due_ns = -1  # next supervisor bookkeeping (-1: at the first step)


class _Unit:
    """Per unit: Eq. 3-5, its rotation axis, its joints, the swap-check ring."""

    __slots__ = (
        "i_rot",
        "joints",
        "pending",
        "ring",
        "s_rot",
        "seg",
        "t_last",
        "t_prev",
        "th_int",
        "v_rot",
        "w_prev",
    )

    def __init__(self, seg: SegmentAngle, i_rot: int, s_rot: float, v_rot: Any) -> None:
        self.seg = seg
        self.i_rot, self.s_rot, self.v_rot = i_rot, s_rot, v_rot
        self.joints: list[_Joint] = []
        self.ring: deque[tuple[int, float]] | None = None
        #: times and rates of the samples not yet integrated into the ring (``integrate``)
        self.pending: tuple[list[int], list[float]] = ([], [])
        self.t_prev = -1
        self.t_last = -1  # the newest sample time stepped (either key: no sample twice)
        self.w_prev = 0.0
        self.th_int = 0.0

    def integrate(self) -> None:
        """Move the pending samples into the ring: ∫ω dt (the rate held from
        each sample to the next), in sample order, as if done one by one."""
        ring, (ts, ws) = self.ring, self.pending
        if ring is None or not ts:
            return
        if kernel is not None:
            ths, self.th_int, self.t_prev, self.w_prev = kernel.integrate(
                ts, ws, self.th_int, self.t_prev, self.w_prev
            )
            ring.extend(zip(ts, ths, strict=True))
        else:
            tp, wp, th = self.t_prev, self.w_prev, self.th_int
            append = ring.append
            for t, w in zip(ts, ws, strict=True):
                if tp >= 0:
                    th += wp * (t - tp) * 1e-9
                tp, wp = t, w
                append((t, th))
            self.t_prev, self.w_prev, self.th_int = tp, wp, th
        ts.clear()
        ws.clear()

    def theta_at(self, t_ns: int) -> float | None:
        """∫ω dt about the unit's axis at ``t_ns`` (exact: the rate is held between
        samples; None: older than the ring)."""
        self.integrate()
        ring = self.ring
        if not ring or t_ns < ring[0][0]:
            return None
        i = _bisect_right(ring, t_ns, key=_first)  # the first sample after t_ns
        t, th = ring[i - 1]
        if i == len(ring):  # after the newest sample: its rate held
            return th + self.w_prev * (t_ns - t) * 1e-9
        nxt = ring[i]
        return th + (nxt[1] - th) * (t_ns - t) / (nxt[0] - t)


class _Rows:
    """One joint's results over a batch, column by column: per joint-sample the
    time, θ_g, θ_a, r, then θ, P_θθ, y, NIS (θ None while the filter is not
    ready) and the mode."""

    __slots__ = ("mode", "nis", "p", "rj", "ta", "tg", "th", "ts", "y")

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        # new lists, not emptied ones: the messages built from them keep them
        self.ts: list[int] = []
        self.tg: list[float] = []
        self.ta: list[float] = []
        self.rj: list[float] = []
        self.th: list[float | None] = []
        self.p: list[float] = []
        self.y: list[float] = []
        self.nis: list[float] = []
        self.mode: list[int] = []

    def filtered(self) -> tuple[list[float], list[float], list[float], list[float]]:
        """The lists ``JointFilter.steps`` appends θ, P_θθ, y and NIS to."""
        return self.th, self.p, self.y, self.nis  # type: ignore[return-value]


def _batches(j: _Joint, c: _Rows, gyro: bool, accel: bool, fused: bool, diag: bool) -> list[Output]:
    """One joint's rows of a batch as batch messages: gyro and accel of every
    row, fused and the accelerometer corrections of the rows where the filter
    was ready (FilterDiagBatch per run of one mode)."""
    ts, rs, k, n, t = c.ts, c.rj, j.bkeys, j.name, c.ts[-1]
    th, p00, ys, nis, modes = c.th, c.p, c.y, c.nis, c.mode
    out: list[Output] = []
    if gyro:
        out.append((k["gyro"], JointAngleBatch(t, n, "gyro", ts, c.tg)))
    if accel:
        out.append((k["accel"], JointAngleBatch(t, n, "accel", ts, c.ta, rs)))
    if None in th:  # the filter became ready within the batch
        keep = [i for i, x in enumerate(th) if x is not None]
        if not keep:
            return out
        ts, th, modes = [ts[i] for i in keep], [th[i] for i in keep], [modes[i] for i in keep]
        p00, ys, nis, rs = ([col[i] for i in keep] for col in (p00, ys, nis, rs))
    if fused:
        out.append((k["fused"], JointAngleBatch(ts[-1], n, "fused", ts, th, p00)))  # type: ignore[arg-type]
    if diag:
        if modes.count(modes[0]) == len(modes):  # one mode: one message
            out.append((k["diag"], FilterDiagBatch(ts[-1], n, "accel", _MODES[modes[0]], ts, ys,
                                                   nis, rs)))  # fmt: skip
            return out
        lo = 0
        for hi in range(1, len(ts) + 1):
            if hi == len(ts) or modes[hi] != modes[lo]:
                out.append(
                    (
                        k["diag"],
                        FilterDiagBatch(
                            ts[hi - 1], n, "accel", _MODES[modes[lo]], ts[lo:hi], ys[lo:hi],
                            nis[lo:hi], rs[lo:hi],
                        ),
                    )
                )  # fmt: skip
                lo = hi
    return out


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
        s, f, v = session, session.filter, session.supervisor
        self.sup = SupervisorCore(
            f"{name}.supervisor", session, store_dir=store_dir, persist=persist
        )
        self._seg: dict[str, SegmentAngle] = segment_angles(session)
        ax = unit_axes(session)
        self._units: dict[str, _Unit] = {
            u: _Unit(self._seg[u], a.i_rot, a.s_rot, a.v_rot) for u, a in ax.items()
        }
        if v.swap_check:
            for un in self._units.values():
                un.ring = deque(maxlen=_RING)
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
            j = _Joint(spec, filt, k, keys.diag(s.site, s.subject, name, "filter", jn))
            self.joints[jn] = j
            self._units[spec.distal].joints.append(j)
        # latest per unit: (φ_a, r(f), ω about the joint axis)
        self.latest: dict[str, tuple[float, float, float]] = {}
        self.now_ns = 0
        self.init = v.init
        self.held = v.calibration == "none"
        self.offset_from_camera = v.init_offset == "camera"
        self._p0 = (f.p0_theta_rest, f.p0_b, f.p0_e)
        self._period_ns = int(v.publish_period_ms * 1e6)
        self._timeout_ns = math.floor(v.frame_timeout_ms * 1e6)
        self._present_until = -1  # camera present while now_ns <= this
        self._present = False
        self._switch_ns = _NEVER  # now_ns beyond this: presence may change (refresh)
        self._refresh_modes()
        self._steps = {un: self._unit_step(un, u) for un, u in self._units.items()}

    # --- interface ----------------------------------------------------------

    def inputs(self) -> Sequence[Input]:
        s, v = self.session, self.session.supervisor
        ins = [
            Input(keys.imu(s.site, s.subject, "*"), ImuSample, monotonic=True),
            Input(
                keys.batch(keys.imu(s.site, s.subject, "*")),
                ImuBatch,
                monotonic=True,
                optional=True,
            ),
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
            out += [j.bkeys[k] for k in ("gyro", "accel", "fused", "diag") if k in self.pub]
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
        if type(msg) is ImuSample or type(msg) is ImuBatch:
            fn = self._steps.get(msg.unit)
            if fn is not None:
                return fn(msg)
            self.rejected["unknown_unit"] += 1
            return ()
        if type(msg) is SkeletonFrame:
            return self._frame(msg)
        if isinstance(msg, Presence):
            self.sup.presence(msg)
            self._refresh_modes()
            return ()
        if isinstance(msg, CalibState):
            self.sup.adopt(msg)
            self._refresh_modes()
            return ()
        self.rejected["unexpected_message"] += 1
        return ()

    def close(self) -> Outputs:
        out: list[Output] = []
        for j in self.joints.values():
            if j.filt.ready:
                c = self._bookkeep(j, j.filt.t_ns, force=True)
                if c is not None and "calib" in self.pub:
                    out.append((j.keys["calib"], c))
        return out

    def notes(self) -> dict[str, str]:
        out: dict[str, str] = {j.name: _MODES[j.mode] for j in self.joints.values()}
        for u, seg in self.sup.swapped.items():
            out[f"swap/{u}"] = f"seems to be on {seg}, not {self.session.units[u].segment}"
        for jn, w in self.sup.watch.items():
            if w.recal:
                out[f"recal/{jn}"] = w.reason
        return out

    # --- modes --------------------------------------------------------------

    def _refresh_modes(self) -> None:
        """Recompute every joint's mode (after a frame, a liveliness change, an
        adopted calibration, or when the camera's timeout passes)."""
        sup = self.sup
        last = sup.last_frame_ns
        if sup.alive is False or last is None:
            self._present_until = -1
        else:
            self._present_until = last + self._timeout_ns
        present = self._present = self.now_ns <= self._present_until
        # present: it ends once now_ns passes present_until; absent: only a frame,
        # a liveliness change or an adopted calibration (all refresh) changes it
        self._switch_ns = self._present_until if present else _NEVER
        for j in self.joints.values():
            if self.held:
                mode = HELD
            elif present and sup.mode_for(j.name, self.now_ns) == "calibrating":
                mode = CALIBRATING
            elif j.calibrated or sup.watch[j.name].calib is not None:
                mode = INERTIAL
            else:
                mode = INERTIAL_UNCALIBRATED
            if mode != j.mode:
                j.mode = mode
                j.filt.set_mode(mode)
                j.due_ns = -1  # calib/{joint} at the next step: the mode changed

    def _bookkeep(self, j: _Joint, t: int, *, force: bool = False) -> CalibState | None:
        f = j.filt
        c = self.sup.update(
            j.name, t, _MODES[j.mode], (f.th, f.b, f.e), f.p11, f.p22, force=force, pull=f.pull
        )
        j.due_ns = self.sup.watch[j.name].last_publish_ns + self._period_ns
        return c

    # --- IMU ----------------------------------------------------------------

    def _initialise(
        self, j: _Joint, t_ns: int, theta: float, p_theta: float, *, camera: bool = False
    ) -> None:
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
        if camera and self.offset_from_camera:
            acc = j.filt.accel_at(t_ns)
            if acc is None:
                acc = self._accel_now(j)
            if acc is not None:
                e, p_e = theta - acc[0], p_theta + acc[1]
        j.filt.initialise(t_ns, theta=theta, p_theta=p_theta, b=b, p_b=p_b, e=e, p_e=p_e)
        self._refresh_modes()

    def _accel_now(self, j: _Joint) -> tuple[float, float] | None:
        d = self.latest.get(j.spec.distal)
        if d is None:
            return None
        phi_p, r_p = 0.0, 0.0
        if j.proximal:
            p = self.latest.get(j.proximal)
            if p is None:
                return None
            phi_p, r_p = p[0], p[1]
        return j.c_p * phi_p + j.c_d * d[0] + j.c_0, d[1] + r_p

    def _unit_step(self, unit_name: str, u: _Unit) -> Callable[[Any], Outputs]:
        """One unit's IMU step, precomputed (the hot path, docs/contract.md §1 in one
        closure): per sample, Eq. 3-5 of the unit, its rate about its axis, the
        swap check's ring, then for each joint it is the distal unit of: the
        joint's θ_a, rate and r (the proximal unit's latest held), the filter
        step (Eq. 6, the correction, the history), one row of results. An
        ImuSample gets per-sample messages from its rows, an ImuBatch one batch
        message per joint and stream. Everything constant (axes, coefficients,
        keys, what is published) is bound here once; the arithmetic is that of
        ``SegmentAngle.__call__`` and ``_Joint``'s combination, in the same
        order (bit-identical results)."""
        core = self
        latest = self.latest
        rejected = self.rejected
        seg = u.seg
        fast = seg.atan2_axes()  # the signed-axes atan2 case, written out below
        ia, sa, i_n, sn = fast if fast is not None else (0, 1.0, 0, 1.0)
        g, r0, eb, beta = seg.variance_constants()
        i_rot, s_rot, v_rot = u.i_rot, u.s_rot, u.v_rot
        pend = u.pending if u.ring is not None else None
        pub = self.pub
        p_gyro, p_accel, p_fused, p_diag = ("gyro" in pub, "accel" in pub, "fused" in pub,
                                            "diag" in pub)  # fmt: skip
        p_calib = "calib" in pub
        init_rest, init_auto = self.init == "rest", self.init == "auto"
        rest_p0 = self._p0[0]
        #: per joint, its results over the batch (``_Rows``)
        rows = [_Rows() for _ in u.joints]
        joints = [
            (j, j.filt, j.proximal, j.c_p, j.c_d, j.c_0, j.gyro, rows[k])
            for k, j in enumerate(u.joints)
        ]
        calibs: list[Output] = []
        bookkeep = self._bookkeep
        initialise = self._initialise
        refresh = self._refresh_modes

        #: the unit's constants for the kernel (kernel.unit, kernel.batch)
        k_unit = (ia, sa, i_n, sn, g, r0, eb, beta, EXP_CAP, i_rot, s_rot, v_rot)

        def unit(accs: Sequence[Vec3], gys: Sequence[Vec3]) -> tuple[list[float], ...]:
            """Eq. 3-5 (φ, r(f)) and the rate about the unit's axis, per sample."""
            if fast is not None and kernel is not None:
                phis, rs, ws = kernel.unit(accs, gys, k_unit)
                return phis, rs, ws
            if fast is not None:
                phis = [_atan2(sn * a[i_n], sa * a[ia]) for a in accs]
                rs = []
                for a in accs:
                    ri = (g - _sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])) / g
                    x = beta * (ri if ri > 0.0 else -ri)
                    rs.append(r0 + eb * (_exp(x if x < EXP_CAP else EXP_CAP) - 1.0))  # Eq. 4
            else:
                both = [seg(a) for a in accs]
                phis, rs = [p for p, _ in both], [r for _, r in both]
            if i_rot >= 0:
                ws = [s_rot * gy[i_rot] for gy in gys]
            else:
                ws = [v_rot[0] * gy[0] + v_rot[1] * gy[1] + v_rot[2] * gy[2] for gy in gys]
            return phis, rs, ws

        def joint(jt: tuple[Any, ...], ts: Sequence[int], phis: list[float], rs: list[float],
                  ws: list[float]) -> None:  # fmt: skip
            """One joint over consecutive samples of its distal unit in one mode:
            θ_a, rate and r with the proximal unit's latest held, the filter, Eq. 2."""
            j, f, prox_u, c_p, c_d, c_0, gyro, out = jt
            if prox_u:
                prox = latest.get(prox_u)
                if prox is None:
                    rejected["no_proximal_yet"] += len(ts)
                    return
                pp, pr, pw = prox
                if kernel is not None:
                    tas, rates, rjs = kernel.combine(phis, ws, rs, c_p, c_d, c_0, pp, pw, pr)
                else:
                    tas = [c_p * pp + c_d * phi + c_0 for phi in phis]
                    rates = [c_p * pw + c_d * w for w in ws]
                    rjs = [r + pr for r in rs]
            else:
                tas = [c_d * phi + c_0 for phi in phis]
                rates = [c_d * w for w in ws]
                rjs = rs
            n, m = len(ts), 0
            while m < n and not f.ready:  # before the initialisation: one by one
                t, rate = ts[m], rates[m]
                if init_rest or (init_auto and not core._present):
                    initialise(j, t, j.spec.rest_rad, rest_p0)
                    f.w = rate
                f.step(t, rate, tas[m], rjs[m])
                out.ts.append(t)
                out.tg.append(gyro.step(t, rate))
                out.ta.append(tas[m])
                out.rj.append(rjs[m])
                out.mode.append(j.mode)
                if f.ready:
                    out.th.append(f.th)
                    out.p.append(f.p00)
                    out.y.append(f.last_y)
                    out.nis.append(f.last_nis)
                    if t >= j.due_ns:
                        due(j, t)
                else:
                    out.th.append(None)
                    out.p.append(0.0)
                    out.y.append(0.0)
                    out.nis.append(0.0)
                m += 1
            while m < n:  # ready: in runs that end at the supervisor's next bookkeeping
                # up to the first sample at or after the bookkeeping (or the last)
                e = _bisect_left(ts, j.due_ns, m, n - 1) + 1
                if m == 0 and e == n:
                    tsr, rr, tr, rjr = ts, rates, tas, rjs
                else:
                    tsr, rr, tr, rjr = ts[m:e], rates[m:e], tas[m:e], rjs[m:e]
                f.steps(tsr, rr, tr, rjr, out.filtered())
                out.ts += tsr
                out.tg += gyro.run(tsr, rr)
                out.ta += tr
                out.rj += rjr
                out.mode += [j.mode] * (e - m)
                if ts[e - 1] >= j.due_ns:
                    due(j, ts[e - 1])
                m = e

        def due(j: _Joint, t: int) -> None:
            c = bookkeep(j, t)
            if c is not None and p_calib:
                calibs.append((j.keys["calib"], c))

        #: the batch's common case in one C call (kernel.batch): these bound once
        k_joints = tuple(
            (j, f, gyro, out, prox_u or None, c_p, c_d, c_0)
            for j, f, prox_u, c_p, c_d, c_0, gyro, out in joints
        )
        k_batch = None if kernel is None or fast is None else kernel.batch

        def run(ts: Sequence[int], accs: Sequence[Vec3], gys: Sequence[Vec3]) -> None:
            # nothing but the steps in this batch (no camera timeout, every filter
            # ready, no bookkeeping due: kernel.batch checks the last two)?
            done = None
            if k_batch is not None and core.now_ns <= core._switch_ns >= ts[-1]:
                done = k_batch(ts, accs, gys, k_unit, latest, k_joints)
            if done is not None:
                latest[unit_name], ws = done
            else:
                phis, rs, ws = unit(accs, gys)
                latest[unit_name] = (phis[-1], rs[-1], ws[-1])
            if pend is not None:
                pend[0].extend(ts)
                pend[1].extend(ws)
                if len(pend[0]) >= _PENDING:
                    u.integrate()
            if done is not None:  # stepped, rows and all
                if ts[-1] > core.now_ns:
                    core.now_ns = ts[-1]
                return
            n = len(ts)
            if not joints:
                if ts[-1] > core.now_ns:
                    core.now_ns = ts[-1]
                return
            i = 0
            while i < n:  # in runs of one mode: the camera's timeout may pass within
                if ts[i] > core.now_ns:
                    core.now_ns = ts[i]
                if core.now_ns > core._switch_ns:
                    refresh()
                k = _bisect_right(ts, core._switch_ns, i + 1, n)  # up to the mode's switch
                if ts[k - 1] > core.now_ns:
                    core.now_ns = ts[k - 1]
                if i == 0 and k == n:
                    for jt in joints:
                        joint(jt, ts, phis, rs, ws)
                else:
                    for jt in joints:
                        joint(jt, ts[i:k], phis[i:k], rs[i:k], ws[i:k])
                i = k

        modes = _MODES
        JA = JointAngle
        FD = FilterDiag

        def sample(m: ImuSample) -> Outputs:
            """``run`` of one sample written out (the per-sample hot path: ``run``'s
            lists and calls cost more than the arithmetic for one sample; the
            batch tests keep the two equal)."""
            t = m.t_ns
            if t > core.now_ns:
                core.now_ns = t
            acc = m.acc_m_s2
            if fast is not None:
                phi = _atan2(sn * acc[i_n], sa * acc[ia])
                ri = (g - _sqrt(acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2])) / g
                x = beta * (ri if ri > 0.0 else -ri)
                r = r0 + eb * (_exp(x if x < EXP_CAP else EXP_CAP) - 1.0)  # Eq. 4
            else:
                phi, r = seg(acc)
            gy = m.gyr_rad_s
            if i_rot >= 0:
                w = s_rot * gy[i_rot]
            else:
                w = v_rot[0] * gy[0] + v_rot[1] * gy[1] + v_rot[2] * gy[2]
            latest[unit_name] = (phi, r, w)
            if pend is not None:
                pend[0].append(t)
                pend[1].append(w)
                if len(pend[0]) >= _PENDING:
                    u.integrate()
            if not joints:
                return ()
            if core.now_ns > core._switch_ns:
                refresh()
            out: list[Output] = []
            for j, f, prox_u, c_p, c_d, c_0, gyro, _ in joints:
                if prox_u:
                    prox = latest.get(prox_u)
                    if prox is None:
                        rejected["no_proximal_yet"] += 1
                        continue
                    theta_a = c_p * prox[0] + c_d * phi + c_0
                    rate = c_p * prox[2] + c_d * w
                    rj = r + prox[1]
                else:
                    theta_a = c_d * phi + c_0
                    rate = c_d * w
                    rj = r
                if f.ready:
                    f.step_accel(t, rate, theta_a, rj)
                else:
                    if init_rest or (init_auto and not core._present):
                        initialise(j, t, j.spec.rest_rad, rest_p0)
                        f.w = rate
                    f.step(t, rate, theta_a, rj)
                name = j.name
                if p_gyro:
                    out.append((j.keys["gyro"], JA(t, name, "gyro", gyro.step(t, rate))))
                else:
                    gyro.step(t, rate)
                if p_accel:
                    out.append((j.keys["accel"], JA(t, name, "accel", theta_a, rj)))
                if f.ready:
                    if p_fused:
                        out.append((j.keys["fused"], JA(t, name, "fused", f.th, f.p00)))
                    if p_diag:
                        out.append(
                            (j.diag_key,
                             FD(t, name, "accel", modes[j.mode], f.last_y, f.last_nis, rj))
                        )  # fmt: skip
                    if t >= j.due_ns:
                        c = bookkeep(j, t)
                        if c is not None and p_calib:
                            out.append((j.keys["calib"], c))
            return out

        def batch(b: ImuBatch) -> Outputs:
            ts = b.ts_ns
            lo = 0
            last = u.t_last
            if ts[0] <= last:  # overlaps what this unit already gave: the rest only
                while lo < len(ts) and ts[lo] <= last:
                    lo += 1
                rejected["time went backwards"] += lo
            if lo == len(ts):
                return ()
            u.t_last = ts[-1]
            if lo:
                run(ts[lo:], b.acc_m_s2[lo:], b.gyr_rad_s[lo:])
            else:
                run(ts, b.acc_m_s2, b.gyr_rad_s)
            out = calibs[:]
            calibs.clear()
            for j, _, _, _, _, _, _, jr in joints:
                if jr.ts:
                    out += _batches(j, jr, p_gyro, p_accel, p_fused, p_diag)
                    jr.clear()
            return out

        def step(m: Any) -> Outputs:
            if type(m) is ImuBatch:
                return batch(m)
            if m.t_ns <= u.t_last:  # the batch key gave this time already
                rejected["time went backwards"] += 1
                return ()
            u.t_last = m.t_ns
            return sample(m)

        return step

    # --- camera -------------------------------------------------------------

    def _frame(self, fr: SkeletonFrame) -> Outputs:
        t = fr.t_ns
        thetas: dict[str, float] = {}
        for un, u in self._units.items():
            if u.ring is not None:
                th = u.theta_at(t)
                if th is not None:
                    thetas[un] = th
        verdicts = self.sup.frame(fr, thetas)
        self._refresh_modes()
        out: list[Output] = []
        pub = self.pub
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
            if self.held:
                if not f.ready:  # uncalibrated: the camera only initialises
                    self._initialise(j, t, v.theta, v.r, camera=True)
                    w.camera_inited = True
                continue
            j.calibrated = True
            if j.mode != CALIBRATING:
                j.mode = CALIBRATING
                f.set_mode(CALIBRATING)
                j.due_ns = -1
            if not f.ready:
                self._initialise(j, t, v.theta, v.r, camera=True)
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
        for u in self._units.values():
            u.integrate()
        d = {
            "now_ns": self.now_ns,
            "latest": self.latest,
            "joints": {
                n: {
                    "mode": j.mode,
                    "calibrated": j.calibrated,
                    "due": j.due_ns,
                    "filt": j.filt.snapshot(),
                    "gyro": [j.gyro.theta, j.gyro.t_ns, j.gyro.rate],
                }
                for n, j in self.joints.items()
            },
            "units": {
                n: [u.t_prev, u.w_prev, u.th_int, [list(e) for e in (u.ring or ())], u.t_last]
                for n, u in self._units.items()
            },
            "sup": self.sup.snapshot().decode(),
            "rejected": dict(self.rejected),
        }
        return msgspec.json.encode(d)

    def restore(self, state: bytes) -> None:
        d = msgspec.json.decode(state)
        self.now_ns = int(d["now_ns"])
        self.latest.clear()  # in place: the units' steps hold it
        self.latest.update(
            {u: (float(a), float(b), float(c)) for u, (a, b, c) in d["latest"].items()}
        )
        for n, jd in d["joints"].items():
            j = self.joints[n]
            j.mode = int(jd["mode"])
            j.calibrated = bool(jd["calibrated"])
            j.due_ns = int(jd.get("due", -1))
            j.filt.restore(jd["filt"])
            th, tn, rate = jd["gyro"]
            j.gyro.theta, j.gyro.t_ns, j.gyro.rate = float(th), int(tn), float(rate)
        for n, (tp, wp, ti, ring, *tl) in d.get("units", {}).items():
            u = self._units[n]
            u.t_prev, u.w_prev, u.th_int = int(tp), float(wp), float(ti)
            u.t_last = int(tl[0]) if tl else -1
            u.pending[0].clear()
            u.pending[1].clear()
            if u.ring is not None:
                u.ring.clear()
                u.ring.extend((int(a), float(b)) for a, b in ring)
        self.sup.restore(d["sup"].encode())
        self.rejected.clear()
        self.rejected.update(d["rejected"])
        self._refresh_modes()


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
