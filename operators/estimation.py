"""estimation: the paper's method for every joint of a session, one core.

Composes accel-angle (Eq. 3-5), gyro-integrator (Eq. 2), kinect-angle (Eq. 1),
the adaptive Kalman filter (Eq. 4, Eq. 6; operators/kalman.py) and the
calibration supervisor (operators/supervisor.py), so that the live pipeline and
``jointflow process`` (which calls ``step`` in log-time order) make the same
decisions from the same inputs. The arithmetic is operators/method.py's, once
per equation. No wall clock: time is the messages' ``t_ns``.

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
  (``var_rad2`` = P_θθ), on each sample of the joint's distal unit, with the
  proximal unit's sample of its time (at or just before it: a distal sample
  beyond the proximal's latest waits for it, at most ``PROXIMAL_WAIT_NS``;
  docs/contract.md §1.3), in ``t_ns`` order;
- ``angle/{joint}/camera`` JointAngle (Eq. 1, at the frame's capture time);
- ``calib/{joint}`` CalibState (on mode changes and every ``publish_period_ms``);
- ``diag/{name}/filter/{joint}`` FilterDiag (each accelerometer and camera correction).

An ImuBatch is answered with batches on the same keys + ``/batch``
(JointAngleBatch of gyro, accel and fused, FilterDiagBatch of the accelerometer
corrections, one per run of one mode): the same values as the per-sample
messages its samples would have given, one message per joint and stream. An
ImuSample is a batch of one: both go through ``_imu``, the same compiled scans.

A unit's inputs to the fusion are columns per sample: its segment's
inclination φ, the variance r of φ, and its rate ω about its rotation axis
(the unit's ``source``, accel_angle.SegmentAngle: Eq. 3-5). Another source of
inclination (an orientation filter) plugs in there with the same columns.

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

The filter's mode is kept per joint and recomputed only when a frame or a
liveliness change arrives or the camera's timeout passes; a unit's samples are
stepped in runs of one mode. The supervisor's bookkeeping (calib/{joint},
recalibration tests) runs when due (``publish_period_ms``) or on a mode
change. While ``swap_check`` is on, each unit's gyro rate about its axis is
integrated (Eq. 2, a short ring of (t, ∫ω dt)), so the supervisor can compare
it with the camera's segment rotations at the frames' capture times.
"""

from __future__ import annotations

import bisect
import math
import os
from collections import deque
from collections.abc import Sequence
from operator import itemgetter
from typing import Any

import msgspec
import numpy as np
from numpy.typing import NDArray

from operators import method as m
from operators.accel_angle import InclinationSource, SegmentAngle, load_session, segment_angles
from operators.hinge import CentreFit, Hinge, HingeFit, HingeJoint, HingeParams
from operators.joints import JointSpec, joint_specs, unit_axes
from operators.kalman import CALIBRATING, MODES, Bank, JointFilter
from operators.orientation import P_PULL, FrontParams, FrontSource
from operators.pairing import NEXT_FRACTION as NEXT_FRACTION  # (re-exported: where it was)
from operators.pairing import PROXIMAL_WAIT_NS as PROXIMAL_WAIT_NS
from operators.pairing import STOPPED_WAIT_NS, Paced, order, release
from operators.supervisor import SupervisorCore, Verdict
from pipeline import keys
from pipeline.core import Context, Core, Input, Output, Outputs, Presence
from pipeline.messages import (
    F64,
    I64,
    MAX_BATCH,
    CalibState,
    FilterDiag,
    FilterDiagBatch,
    HingeMounting,
    ImuBatch,
    ImuSample,
    JointAngle,
    JointAngleBatch,
    SkeletonFrame,
)
from pipeline.session import Session, axis_vector

PUBLISH = ("gyro", "accel", "camera", "fused", "diag", "calib")
_NEVER = 1 << 62
#: a joint without a fused angle for this long (receive clock) is reported stopped
_STOPPED_NS = 500_000_000
Rows = NDArray[np.float64]
_first = itemgetter(0)
#: the proximal inputs of a joint whose proximal segment has no unit
_NO_UNIT = np.zeros(3)
#: a hinge's coefficients: its inputs are the joint's angle, variance and rate
_HINGE_COEF = (0.0, 1.0, 0.0)
#: acc and gyr of a unit whose inputs are given (not read: method.unit_inputs)
_GIVEN = np.zeros((1, 3))
#: the runs of a message stepped in one mode throughout, from its first row, per mode
_RUN0 = tuple([(0, mode)] for mode in range(4))


class _Pending:
    """A joint's batch rows not answered yet (EstimationCore.batch_out_ns): the
    first ``n`` of ``rows``, their times' column ``ts``, the first row with the
    filter ready, the runs of one mode (first row, mode), the first time."""

    __slots__ = ("n", "ready_from", "rows", "runs", "t_first", "ts")

    def __init__(self, width: int) -> None:
        self.rows: Rows = np.empty((1024, width))
        self.ts = bytearray()
        self.n = self.ready_from = self.t_first = 0
        self.runs: list[tuple[int, int]] = []


class _Joint:
    """Per joint: its spec, filter (slot ``ix`` of the core's bank, which also
    holds its coefficients, Eq. 2's state, its next bookkeeping and its rows
    of the message being stepped), precomputed keys and cached mode."""

    __slots__ = (
        "ahead",
        "backlog",
        "bank",
        "bkeys",
        "calib_out",
        "calibrated",
        "diag_key",
        "filt",
        "front_pull",
        "hinge",
        "hinge_fits",
        "hinge_rows",
        "hinge_told",
        "ix",
        "keys",
        "learning_frames",
        "mode",
        "name",
        "proximal",
        "ready_from",
        "rows",
        "runs",
        "spec",
        "unit_ix",
    )

    def __init__(self, spec: JointSpec, filt: JointFilter, k: dict[str, str], dk: str) -> None:
        self.name = spec.name
        self.spec = spec
        self.filt = filt
        self.bank, self.ix = filt.bank, filt.j
        #: the bank's unit whose samples step it (its distal unit; a hinge: its own)
        self.unit_ix = -1
        jf = self.bank.jf[self.ix]
        jf[m.JF_COEF : m.JF_COEF + 3] = (spec.c_p, spec.c_d, spec.c_0)  # joint_combination
        jf[m.JF_G] = spec.rest_rad  # Eq. 2 of the joint's rate starts at rest
        self.keys = k
        self.diag_key = dk
        #: the batch keys of the streams answered to an ImuBatch
        self.bkeys = {src: keys.batch(k[src]) for src in ("gyro", "accel", "fused")}
        self.bkeys["diag"] = keys.batch(dk)
        self.mode = m.INERTIAL
        self.calibrated = False
        self.proximal: _Unit | None = None  # the proximal segment's unit (None: it has none)
        # the message being stepped: its rows (method.ROW_*), the first row with
        # the filter ready, the runs of one mode (first row, mode) and the
        # CalibState the supervisor gave
        self.rows = self.bank.out[self.ix, :1]
        self.ready_from = 0
        self.runs: list[tuple[int, int]] = []
        self.calib_out: list[CalibState] = []
        #: ``[filter] method = "vqf"``, a knee or an ankle: its hinge, and the
        #: hinge's inputs (θ_a, r, rate) of the message being stepped
        self.hinge: HingeJoint | None = None
        #: while the hinge is learned: the trusted camera angles (t, θ_k, r_k), and
        #: once it is found, the fused angles (t, θ, P_θθ) of the samples since the
        #: rest pose the filter ran over then (``_replay``), to be published
        self.learning_frames: list[tuple[int, float, float]] = []
        #: trusted camera angles (t, θ_k, r_k) captured after its latest sample,
        #: waiting for the samples to pass them (``_caught_up``)
        self.ahead: list[tuple[int, float, float]] = []
        self.backlog: tuple[NDArray[np.int64], Rows] | None = None
        self.hinge_rows = _NO_UNIT.reshape(1, 3)
        self.hinge_fits = 0  # the hinge's fits the supervisor was told of
        self.hinge_told = ""  # why its stored hinge was refused, as the supervisor was told
        #: ``vqf``, not a hinge: the inertial test's input, each unit's raw pull
        #: (orientation.UnitFront.pull) with its coefficient (None: the filter's)
        self.front_pull: list[tuple[float, NDArray[np.float64]]] | None = None

    @property
    def due_ns(self) -> int:
        """The next supervisor bookkeeping (−1: at the first step)."""
        return int(self.bank.ji[self.ix, m.JI_DUE])

    @due_ns.setter
    def due_ns(self, t: int) -> None:
        self.bank.ji[self.ix, m.JI_DUE] = t

    @property
    def coef(self) -> tuple[float, float, float]:
        c = self.bank.jf[self.ix, m.JF_COEF : m.JF_COEF + 3].tolist()
        return c[0], c[1], c[2]

    def gyro_state(self) -> list[float]:
        """Eq. 2 of its rate: [θ_g, ω̃ held, the last sample's time]."""
        return [*self.bank.jf[self.ix, m.JF_G : m.JF_G + 2].tolist(),
                int(self.bank.ji[self.ix, m.JI_G_T])]  # fmt: skip

    def set_gyro_state(self, theta: float, rate: float, t: int) -> None:
        self.bank.jf[self.ix, m.JF_G : m.JF_G + 2] = (theta, rate)
        self.bank.ji[self.ix, m.JI_G_T] = t


class _HeldVerdict:
    """The camera's verdict on a joint (captured at ``t``), waiting behind the
    joint's samples that came before it (``EstimationCore._release``), with
    the estimation's time when it came."""

    __slots__ = ("j", "now_ns", "t", "v")

    def __init__(self, j: _Joint, t: int, v: Verdict, now_ns: int) -> None:
        self.j, self.t, self.v, self.now_ns = j, t, v, now_ns


class _Unit(Paced):
    """Per unit: its inputs' source (Eq. 3-5; the paper's are computed in the
    bank), its slot ``ix`` of the core's bank (its parameters, latest inputs
    and the swap check's ring of (t, ∫ω dt)), its joints; its place in the wait
    for its proximal units (operators/pairing.py: its ``held`` messages, with
    the camera's verdicts on its joints that came after them)."""

    __slots__ = (
        "axes_fits", "axes_from", "bank", "eq35", "hinges", "ix", "joints", "mode_at", "one",
        "settled", "source", "swap", "switch_ns",
    )  # fmt: skip

    def __init__(self, source: InclinationSource, bank: Bank, ix: int, swap_check: bool) -> None:
        super().__init__()
        self.source = source
        self.bank, self.ix = bank, ix
        self.joints: list[_Joint] = []
        #: the hinges this unit is the proximal unit of
        self.hinges: list[HingeJoint] = []
        #: the hinge (and the unit's role in it) its axes come from when they are
        #: found from data (``[filter] method = "vqf"``), and that hinge's fits
        self.axes_from: tuple[HingeJoint, str] | None = None
        self.axes_fits = -1
        #: its joints' modes were decided at its sample time ``mode_at`` (-1: not
        #: yet), and hold for its samples up to ``switch_ns`` (the camera's timeout
        #: passes there; -1: decide again, ``EstimationCore._refresh_modes``)
        self.mode_at = self.switch_ns = -1
        #: an ImuSample's time as a batch of one
        self.one = np.zeros(1, dtype=np.int64)
        #: every joint it steps does so with each sample (its proximal unit has
        #: samples, no hinge): nothing to decide per message
        self.settled = False
        self.swap = swap_check  # the swap check's ring kept
        ui = bank.ui[ix]
        #: its inputs are the paper's Eq. 3-5, computed in the bank
        self.eq35 = isinstance(source, SegmentAngle)
        if self.eq35:
            assert isinstance(source, SegmentAngle)
            bank.uf[ix, m.UF_UP : m.UF_UP + m.NUP] = source.params
            ui[m.UI_EQ35] = 1
        ui[m.UI_RING] = int(swap_check)

    @property
    def latest(self) -> Rows:
        """The last sample's φ, r, ω (method.PHI, VAR, RATE): what its joints hold."""
        return self.bank.uf[self.ix, m.UF_LATEST : m.UF_LATEST + 3]  # type: ignore[no-any-return]

    def ring(self) -> list[tuple[int, float]]:
        """The swap check's (t, ∫ω dt about the unit's axis), oldest first."""
        ui = self.bank.ui[self.ix]
        n, nxt = int(ui[m.UI_RING_N]), int(ui[m.UI_RING_NEXT])
        order = [*range(nxt, m.RING), *range(nxt)] if n == m.RING else list(range(n))
        t = self.bank.region(m.B_RT, self.bank.ui.shape[0], m.RING)[self.ix]
        th = self.bank.region(m.B_RTH, self.bank.ui.shape[0], m.RING)[self.ix]
        return [(int(t[k]), float(th[k])) for k in order]

    def set_ring(self, ring: Sequence[tuple[int, float]], integral: Sequence[float]) -> None:
        """The ring (oldest first) and Eq. 2's state [∫ω dt, ω held, t]."""
        bank, u = self.bank, self.ix
        t = bank.region(m.B_RT, bank.ui.shape[0], m.RING)[u]
        th = bank.region(m.B_RTH, bank.ui.shape[0], m.RING)[u]
        kept = list(ring)[-m.RING :]
        for k, (a, b) in enumerate(kept):
            t[k], th[k] = int(a), float(b)
        ui = bank.ui[u]
        ui[m.UI_RING_N], ui[m.UI_RING_NEXT] = len(kept), len(kept) % m.RING
        bank.uf[u, m.UF_G : m.UF_G + 2] = integral[:2]
        ui[m.UI_G_T] = int(integral[2])

    def integral(self) -> list[float]:
        """Eq. 2 of its rate: [∫ω dt, ω held, the last sample's time]."""
        return [*self.bank.uf[self.ix, m.UF_G : m.UF_G + 2].tolist(),
                int(self.bank.ui[self.ix, m.UI_G_T])]  # fmt: skip

    def theta_at(self, t_ns: int) -> float | None:
        """∫ω dt about the unit's axis at ``t_ns`` (exact: the rate is held between
        samples; None: older than the ring)."""
        ring = self.ring()
        if not ring or t_ns < ring[0][0]:
            return None
        i = bisect.bisect_right(ring, t_ns, key=_first)  # the first sample after t_ns
        t, th = ring[i - 1]
        if i == len(ring):  # after the newest sample: its rate held
            w = float(self.bank.uf[self.ix, m.UF_G + 1])
            return float(m.eq2_step(th, w, (t_ns - t) * 1e-9))
        nxt = ring[i]
        return th + (nxt[1] - th) * (t_ns - t) / (nxt[0] - t)


class EstimationCore(Core):
    def __init__(
        self,
        name: str,
        session: Session,
        *,
        publish: Sequence[str] = PUBLISH,
        store_dir: str | None = None,
        persist: bool = True,
        rate_hz: float | None = None,
        batch_out_s: float = 0.0,
    ) -> None:
        super().__init__(name)
        #: > 0: a joint's batch rows are answered once they span this long, as one
        #: batch per stream (``process``: fewer, longer messages); 0: each ImuBatch's
        self.batch_out_ns = round(batch_out_s * 1e9)
        #: by joint index: its rows not answered yet (``batch_out_ns``)
        self._pending: dict[int, _Pending] = {}
        #: each IMU key's nominal message rate (the adapter's rate check; None: learned)
        self.rate_hz = rate_hz
        #: joints that produced fused angles and then stopped (``tick``), and why
        self.stopped: dict[str, str] = {}
        self._seen: dict[str, tuple[int, int]] = {}
        self._tell = False
        bad = set(publish) - set(PUBLISH)
        if bad:
            raise ValueError(f"publish: unknown output(s) {sorted(bad)!r} (of {PUBLISH})")
        self.session = session
        self.pub = frozenset(publish)
        self._p_gyro, self._p_accel, self._p_fused = (src in self.pub for src in
                                                      ("gyro", "accel", "fused"))  # fmt: skip
        self._p_diag, self._p_calib = "diag" in self.pub, "calib" in self.pub
        s, f, v = session, session.filter, session.supervisor
        self.sup = SupervisorCore(
            f"{name}.supervisor", session, store_dir=store_dir, persist=persist
        )
        sources: dict[str, InclinationSource] = dict(segment_angles(session))
        vqf = f.method == "vqf"
        if vqf:
            params = FrontParams(tau_acc_s=f.front_tau_acc_s, r_rad2=f.r_front)
            sources = {
                u: FrontSource(ax.v_along, ax.v_normal, ax.v_rot, params)
                for u, ax in unit_axes(session).items()
            }
        specs = joint_specs(session)
        names = list(unit_axes(session))
        # every filter and unit in one bank (with vqf, a unit of its own per
        # joint, for a hinge's inputs)
        self._bank = bank = Bank(len(specs), len(names) + (len(specs) if vqf else 0))
        self._units = {u: _Unit(sources[u], bank, ix, v.swap_check) for ix, u in enumerate(names)}
        self.joints: dict[str, _Joint] = {}
        self._by_ix: list[_Joint] = []
        for jn, spec in specs.items():
            filt = JointFilter(
                q_theta=f.q_theta,
                q_b=f.q_b,
                q_e=f.q_e,
                q_b_inertial=f.q_b_inertial,
                gate_nis=f.gate_nis,
                history_ns=int(f.history_ms * 1e6),
                bank=bank,
                index=len(self._by_ix),
            )
            k = {
                src: keys.angle(s.site, s.subject, jn, src)
                for src in ("gyro", "accel", "camera", "fused")
            }
            k["calib"] = keys.calib(s.site, s.subject, jn)
            j = _Joint(spec, filt, k, keys.diag(s.site, s.subject, name, "filter", jn))
            j.proximal = self._units[spec.proximal] if spec.proximal else None
            j.unit_ix = self._units[spec.distal].ix
            ji = bank.ji[j.ix]
            ji[m.JI_UNIT], ji[m.JI_PROXIMAL] = (
                j.unit_ix,
                -1 if j.proximal is None else j.proximal.ix,
            )
            self.joints[jn] = j
            self._by_ix.append(j)
            self._units[spec.distal].joints.append(j)
        if vqf:
            self._hinges(session)
            for j in self._by_ix:
                if j.hinge is not None:  # steps on its hinge's inputs, a unit of its own
                    j.unit_ix = len(names) + j.ix
                    ji = bank.ji[j.ix]
                    ji[m.JI_UNIT], ji[m.JI_PROXIMAL] = j.unit_ix, -1
                    bank.jf[j.ix, m.JF_COEF : m.JF_COEF + 3] = _HINGE_COEF
                else:  # VQF's angle lags a displacement: the test reads Eq. 3's own
                    j.front_pull = [
                        (c, self._units[u].source.front.pull)  # type: ignore[attr-defined]
                        for c, u in ((j.spec.c_d, j.spec.distal), (j.spec.c_p, j.spec.proximal))
                        if u and c
                    ]
        for j in self._by_ix:
            p = bank.ji[j.ix, m.JI_PROXIMAL]
            if p >= 0:  # its rows kept, each distal sample meets the one of its time
                bank.ui[p, m.UI_PAST] = 1
        for u in self._units.values():
            u.needs = tuple({j.proximal.ix: j.proximal for j in u.joints if j.proximal}.values())
            for p in u.needs:
                p.paces = True
        #: the units, each after the proximal units its samples wait for
        self._order = order(list(self._units.values()))
        self._now_in = -1  # the newest sample time received, of any unit (stepped or waiting)
        self._n_held = 0  # messages waiting (``_release``)
        self.now_ns = 0
        self._adopt_due = vqf  # the stored hinges, at the first sample (``_adopt_stored``)
        self.init = v.init
        self.held = v.calibration == "none"
        self.offset_from_camera = v.init_offset == "camera"
        self._p0 = (f.p0_theta_rest, f.p0_b, f.p0_e)
        self._period_ns = int(v.publish_period_ms * 1e6)
        self._timeout_ns = math.floor(v.frame_timeout_ms * 1e6)
        self._present = False
        self._refresh_modes()

    # --- interface ----------------------------------------------------------

    def inputs(self) -> Sequence[Input]:
        s, v = self.session, self.session.supervisor
        ins = [
            Input(
                keys.imu(s.site, s.subject, "*"),
                ImuSample,
                monotonic=True,
                rate_check=True,
                rate_hz=self.rate_hz,
            ),
            Input(
                keys.batch(keys.imu(s.site, s.subject, "*")),
                ImuBatch,
                monotonic=True,
                optional=True,
                rate_check=True,
                rate_hz=self.rate_hz,
            ),
            Input(
                keys.skeleton(s.site, s.subject, v.camera or "*"), SkeletonFrame, rate_check=True
            ),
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
        kind = type(msg)
        if kind is ImuSample or kind is ImuBatch:
            u = self._units.get(msg.unit)
            if u is None:
                self.rejected["unknown_unit"] += 1
                return ()
            t = msg.t_ns
            if u.waits(t):  # its proximal's sample of its time is still to come
                if t > self._now_in:
                    self._now_in = t
                u.held.append(msg)
                u.held_recv.append(recv_ns)
                self._n_held += 1
                out: list[Output] = []
                self._release(out)
                return out
            got = self._sample(u, msg) if kind is ImuSample else self._batch(u, msg)
            if not self._n_held:
                return got
            out = list(got)
            self._release(out)
            return out
        if kind is SkeletonFrame:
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
        self._release(out, closing=True)  # what waits for a proximal that said no more
        for j in self.joints.values():
            self._flush(j, out)
        for j in self.joints.values():
            if j.filt.ready:
                c = self._bookkeep(j, j.filt.t_ns, force=True)
                if c is not None and self._p_calib:
                    out.append((j.keys["calib"], c))
        return out

    #: the adapter's clock, for ``tick``: a joint silent for _STOPPED_NS says so
    tick_period_s = 0.1

    def tick(self, now_ns: int) -> Outputs:
        """Which joints stopped producing fused angles (by ``now_ns``, the
        receive clock: in message time a joint whose unit is silent does not
        stop, time does); a change is told at once (``diag_due``)."""
        for jn, j in self.joints.items():
            t = j.filt.t_ns if j.filt.ready else -1
            seen = self._seen.get(jn)
            if seen is None or seen[0] != t:
                self._seen[jn] = (t, now_ns)
                if self.stopped.pop(jn, None) is not None:
                    self._tell = True
            elif t >= 0 and jn not in self.stopped and now_ns - seen[1] >= _STOPPED_NS:
                self.stopped[jn] = (
                    f"no fused angle for {(now_ns - seen[1]) * 1e-9:.1f} s (the last at t_ns "
                    f"{t}): unit {j.spec.distal}'s samples stopped or are refused (bad, dropped)"
                )
                self._tell = True
        out: list[Output] = []
        if self._n_held:  # what waits, once the receive clock says it waited too long
            self._release(out, came_by=now_ns - STOPPED_WAIT_NS)
        return out

    def diag_due(self) -> bool:
        tell, self._tell = self._tell, False
        return tell

    def notes(self) -> dict[str, str]:
        out: dict[str, str] = {j.name: MODES[j.mode] for j in self.joints.values()}
        for jn, why in self.stopped.items():
            out[f"stopped/{jn}"] = why
        for u, seg in self.sup.swapped.items():
            out[f"swap/{u}"] = f"seems to be on {seg}, not {self.session.units[u].segment}"
        for jn, w in self.sup.watch.items():
            if w.recal:
                out[f"recal/{jn}"] = w.reason
        for j in self.joints.values():
            learning = None if j.hinge is None else j.hinge.learning()
            if learning is not None:
                out[f"hinge/{j.name}"] = learning
        for un, unit in self._units.items():
            src = unit.source
            if isinstance(src, FrontSource) and src.front.implausible:
                n = src.front.implausible
                out[f"accel/{un}"] = f"{n} samples beyond 6 g (an impact, clipped): gyro alone"
        return out

    def _release(self, out: list[Output], *, closing: bool = False, came_by: int = -1) -> None:
        """The waiting messages that may go now (operators/pairing.py's
        ``release``), the camera's verdicts that waited behind them after them."""

        def go(u: _Unit, msg: ImuSample | ImuBatch | _HeldVerdict) -> None:
            if isinstance(msg, _HeldVerdict):
                self._apply_verdict(msg.j, msg.t, msg.v, msg.now_ns, out)
                return
            self._n_held -= 1
            out.extend(self._sample(u, msg) if isinstance(msg, ImuSample) else self._batch(u, msg))

        release(self._order, lambda: max(self._now_in, self.now_ns), go, self.rejected,
                closing=closing, came_by=came_by)  # fmt: skip

    # --- modes --------------------------------------------------------------

    def _refresh_modes(self, unit: _Unit | None = None, at: int = -1) -> None:
        """Recompute the joints' modes: every joint's (after a frame, a liveliness
        change, an adopted calibration), each at its unit's time of its last
        decision; or ``unit``'s joints at its sample time ``at`` (its samples
        reach the camera's timeout, or a decision is due). The camera is present
        for a sample within the timeout of the last frame at the sample's own
        time, so a unit's samples that waited (``_release``) are decided as
        they would have been on time."""
        sup = self.sup
        until = m.present_until(sup.last_frame_ns, sup.alive, self._timeout_ns)
        self._present = self.now_ns <= until
        for u in self._units.values() if unit is None else (unit,):
            if unit is not None:
                u.mode_at = at
            t = u.mode_at if u.mode_at >= 0 else self.now_ns
            present = t <= until
            # present: it ends once its samples pass ``until``; absent: only a frame, a
            # liveliness change or an adopted calibration (all refresh) changes it
            u.switch_ns = until if present else _NEVER
            self._joint_modes(u.joints, present)

    def _joint_modes(self, joints: list[_Joint], present: bool) -> None:
        sup = self.sup
        for j in joints:
            # a stored calibration whose hinge was refused: b_ω learned again too
            stored = sup.watch[j.name].calib is not None and not (j.hinge and j.hinge.refused)
            mode = m.filter_mode(
                held=self.held,
                calibrate=present and sup.trusted(j.name),
                calibrated=j.calibrated or stored,
            )
            if mode != j.mode:
                j.mode = mode
                j.filt.set_mode(mode)
                j.due_ns = -1  # calib/{joint} at the next step: the mode changed

    def _bookkeep(self, j: _Joint, t: int, *, force: bool = False) -> CalibState | None:
        f = j.filt
        fp = j.front_pull
        pull = f.pull if fp is None else sum(c * float(p[P_PULL]) for c, p in fp)
        along = math.nan if j.hinge is None else j.hinge.along
        c = self.sup.update(
            j.name, t, MODES[j.mode], (f.th, f.b, f.e), f.p11, f.p22, force=force, pull=pull,
            along=along, hinge=None if j.hinge is None else _mounting(j.hinge),
        )  # fmt: skip
        j.due_ns = self.sup.watch[j.name].last_publish_ns + self._period_ns
        return c

    # --- IMU ----------------------------------------------------------------

    def _initialise(
        self,
        j: _Joint,
        t_ns: int,
        theta: float,
        p_theta: float,
        *,
        camera: bool = False,
        accel: tuple[float, float] | None = None,
    ) -> None:
        c = self.sup.initial_calibration(j.name)
        _, p_b, p_e = self._p0
        if j.hinge is not None:
            a = j.filt.accel_at(t_ns) if accel is None else accel
            if a is None:
                a = self._accel_now(j)
            if j.hinge.refused:  # the stored calibration refused: as if there were none
                c = None
            b = c.gyro_bias_rad_s if c is not None else 0.0
            p_b = c.gyro_bias_var if c is not None else p_b
            if c is not None and j.hinge.zero_kept and not j.filt.ready:
                # the stored hinge's zero: its e_θ holds, and gives the angle at rest
                e, p_e = c.accel_offset_rad, c.accel_offset_var
                if not camera and a is not None:
                    theta, p_theta = a[0] + e, p_e + a[1]
                j.filt.initialise(t_ns, theta=theta, p_theta=p_theta, b=b, p_b=p_b, e=e, p_e=p_e)
                self._refresh_modes()
                return
            # the hinge's zero is this session's data's: e_θ from θ_a
            e, p_e = (theta - a[0], p_theta + a[1]) if a is not None else (0.0, p_e)
            j.filt.initialise(t_ns, theta=theta, p_theta=p_theta, b=b, p_b=p_b, e=e, p_e=p_e)
            self.sup.new_zero(j.name)
            self._refresh_modes()
            return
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
        """(θ_a, r) of the joint from its units' latest samples."""
        if j.hinge is not None:
            return j.hinge.last
        d = self._units[j.spec.distal]
        p = j.proximal
        if d.t_last < 0 or (p is not None and p.t_last < 0):
            return None
        dl, pl = d.latest, _NO_UNIT if p is None else p.latest
        c_p, c_d, c_0 = j.coef
        return (
            m.joint_combination(c_p, float(pl[m.PHI]), c_d, float(dl[m.PHI]), c_0),
            m.joint_variance(c_p, float(pl[m.VAR]), c_d, float(dl[m.VAR])),
        )

    def _sample(self, u: _Unit, msg: ImuSample) -> Outputs:
        """One sample, answered per sample: a batch of one through ``_imu``,
        or, in the common case (the paper's Eq. 3-5, every joint of the unit
        ready, no mode change due), one call (method.unit_sample)."""
        t = msg.t_ns
        if t <= u.t_last:  # the batch key gave this time already
            self.rejected["time went backwards"] += 1
            return ()
        u.stepped(t, 1)  # its interval (units sample on their own clocks), its next sample due
        if t > self.now_ns:
            self.now_ns = t
        out: list[Output] = []
        for j in u.joints:
            if j.ahead:
                self._caught_up(j, t, out)
        stepped = u.joints
        one_call = u.settled and u.eq35 and u.mode_at >= 0 and t <= u.switch_ns
        for j in stepped if one_call else ():
            if not j.filt.ready:
                one_call = False
                break
            j.ready_from = 0
        if one_call:
            bank = self._bank
            f, w = msg.acc_m_s2, msg.gyr_rad_s
            status = m.unit_sample(bank.F, bank.Z, u.ix, t, f[0], f[1], f[2], w[0], w[1], w[2])
            if status != m.DONE:
                u.one[0] = t
                self._resume(u.ix, u.one, [t], 0, 1, status)
        else:
            u.one[0] = t
            stepped = self._imu(u, u.one, [t], (msg.acc_m_s2,), (msg.gyr_rad_s,))
        rows = self._bank.out0  # after the step: a history that grew in it is a new bank
        for j in stepped:
            if j.backlog is not None:
                self._backlog_messages(j, out, batch=False)
            self._sample_messages(j, t, rows[j.ix].tolist(), out)
        return out

    def _sample_messages(self, j: _Joint, t: int, row: list[float], out: list[Output]) -> None:
        name = j.name
        theta_g, theta_a, r, theta, p_theta, y, nis = row  # method.ROW_* in order
        if self._p_gyro:
            out.append((j.keys["gyro"], JointAngle(t, name, "gyro", theta_g)))
        if self._p_accel:
            out.append((j.keys["accel"], JointAngle(t, name, "accel", theta_a, r)))
        if j.ready_from == 0:
            if self._p_fused:
                out.append((j.keys["fused"], JointAngle(t, name, "fused", theta, p_theta)))
            if self._p_diag:
                out.append((j.diag_key, FilterDiag(t, name, "accel", MODES[j.mode], y, nis, r)))
        if j.calib_out:
            if self._p_calib:
                out += [(j.keys["calib"], c) for c in j.calib_out]
            j.calib_out.clear()

    def _batch(self, u: _Unit, b: ImuBatch, *, whole: bool = False) -> Outputs:
        """A unit's batch (the samples after its last only), answered in batches."""
        ts_raw, acc_raw, gyr_raw = b.ts_ns_le, b.acc_m_s2_le, b.gyr_rad_s_le
        if int.from_bytes(ts_raw[:8], "little", signed=True) <= u.t_last:  # overlaps: the rest only
            lo = int(np.searchsorted(b.ts_ns, u.t_last, side="right"))
            self.rejected["time went backwards"] += lo
            if lo == len(b):
                return ()
            ts_raw, acc_raw, gyr_raw = ts_raw[8 * lo :], acc_raw[24 * lo :], gyr_raw[24 * lo :]
        if not whole and (cut := self._fit_cut(u, ts_raw)):
            # a hinge's fit within (or VQF's first rest not over): answered in
            # parts cut at those samples, as the samples one by one give it
            out_parts: list[Output] = []
            lo, n = 0, len(ts_raw) // 8
            while lo < n:
                hi = min(n, lo + cut) if cut else n
                part = ImuBatch(int.from_bytes(ts_raw[8 * hi - 8 : 8 * hi], "little", signed=True),
                                b.seq + lo, b.unit, ts_raw[8 * lo : 8 * hi],
                                acc_raw[24 * lo : 24 * hi], gyr_raw[24 * lo : 24 * hi])  # fmt: skip
                out_parts += self._batch(u, part, whole=True)
                lo = hi
                cut = self._fit_cut(u, ts_raw[8 * lo :]) if lo < n else 0
            return out_parts
        # the columns copied into writable arrays (numba compiles a read-only
        # array as a type of its own), acc's rows then gyr's in one
        t = np.frombuffer(bytearray(ts_raw), I64)
        rows = bytearray(acc_raw)
        rows += gyr_raw
        n = len(t)
        both = np.frombuffer(rows, F64).reshape(2 * n, 3)
        times = t.tolist()
        t_last = times[-1]
        u.stepped(t_last, n)  # its interval: the batch's mean, with the gap before it
        out: list[Output] = []
        for j in u.joints:
            if j.ahead:
                self._caught_up(j, times[0], out)
        bank = self._bank
        stepped = u.joints
        one_call = (
            u.settled and u.eq35 and u.axes_from is None and n <= bank.rows
            and u.mode_at >= 0 and t_last <= u.switch_ns
        )  # fmt: skip
        for j in stepped if one_call else ():
            if not j.filt.ready:
                one_call = False
                break
        if one_call:  # the common case of ``_imu``, in short (as ``_sample``'s)
            if times[0] > self.now_ns:
                self.now_ns = times[0]
            for j in stepped:
                j.ready_from = 0
                j.runs[:] = _RUN0[j.mode]
            m.unit_inputs(bank.F, bank.Z, u.ix, t, both[:n], both[n:])
            if stepped:  # (a unit only proximal: its inputs, nothing to step)
                status = m.unit_joints(bank.F, bank.Z, u.ix, t, 0, n, 0, 0)
                self._resume(u.ix, t, times, 0, n, status)
            if t_last > self.now_ns:
                self.now_ns = t_last
            rows_out = bank.out
            for j in stepped:
                j.rows = rows_out[j.ix, :n]
        else:
            stepped = self._imu(u, t, times, both[:n], both[n:])
        for j in stepped:
            if j.calib_out:
                if self._p_calib:
                    out += [(j.keys["calib"], c) for c in j.calib_out]
                j.calib_out.clear()
        for j in stepped:
            if j.backlog is not None:
                self._backlog_messages(j, out, batch=True)
            self._batch_messages(j, ts_raw, times, out)
        return out

    def _fit_cut(self, u: _Unit, ts: bytes) -> int:
        """Where to cut a unit's batch (its times' column; 0: nowhere) so that
        what is decided at a message's start is decided at the sample one by one
        would decide it (docs/deviations.md item 9): at a hinge's next fit
        (``HingeJoint.next_fit_ns``), after the first sample where a fit is due
        there, and after each sample until VQF's first rest is over (from which
        on the unit's hinges are fed). The cost: those samples one at a time, in
        a session's first seconds and once per fit."""
        if u.settled:
            return 0
        t = np.frombuffer(ts, I64)
        front = u.source.front if isinstance(u.source, FrontSource) else None
        if (
            len(t) > 1
            and front is not None
            and (
                not (front.rested or front.scaled)
                or (u.axes_from is not None and t[0] < front.scaled_from_ns)
            )
        ):
            # its hinges are fed from the sample after VQF's first rest on, and until
            # scaled_from_ns its bias estimate still moves (0.65 °/s from a batch's
            # start to its samples, test_estimation_batch's squat): the first
            # seconds the filter runs over when the hinge is found (``_replay``)
            return 1
        cut = 0
        for j in u.joints:
            h = j.hinge
            if h is None or h.given:
                continue
            if h.due(int(t[0])):
                return 1  # at the first sample: the next fit's time known after it
            if t[0] < h.next_fit_ns <= t[-1]:
                k = int(np.searchsorted(t, h.next_fit_ns))
                cut = k if not cut else min(cut, k)
            if j.ahead and 0 < (k := int(np.searchsorted(t, j.ahead[0][0], side="right"))) < len(t):
                cut = k if not cut else min(cut, k)  # a frame that waits: fused there
        return cut

    def _pend(self, j: _Joint, ts: bytes, times: list[int], out: list[Output]) -> None:
        """A joint's rows of a batch kept with its rows before (``batch_out_ns``),
        answered as one batch per stream once they span ``batch_out_ns`` (a
        sample's interval included); the rows before answered first where they
        would span more with this batch, or exceed MAX_BATCH, or where rows of a
        filter not ready would follow ready ones."""
        p = self._pending.get(j.ix)
        if p is None:
            p = self._pending[j.ix] = _Pending(j.rows.shape[1])
        n = len(times)
        interval = (times[-1] - times[0]) // (n - 1) if n > 1 else 0
        if p.n and (
            times[-1] - p.t_first + interval > self.batch_out_ns
            or p.n + n > MAX_BATCH
            or (j.ready_from and p.ready_from < p.n)
        ):
            self._flush(j, out)
        k = p.n
        if not k:
            p.t_first, p.ready_from = times[0], 0
        if k + n > len(p.rows):
            p.rows = np.concatenate((p.rows[:k], np.empty((max(n, k), p.rows.shape[1]))))
        p.rows[k : k + n] = j.rows
        p.ts += ts
        if p.ready_from == k:  # none ready before: from this batch's first ready row
            p.ready_from = k + j.ready_from
        for lo, mode in j.runs:
            if not p.runs or p.runs[-1][1] != mode:
                p.runs.append((k + lo, mode))
        p.n = k + n
        if times[-1] - p.t_first + interval >= self.batch_out_ns:
            self._flush(j, out)

    def _flush(self, j: _Joint, out: list[Output]) -> None:
        """A joint's kept rows (``_pend``) as batch messages."""
        p = self._pending.get(j.ix)
        if p is not None and p.n:
            self._messages(j, p.rows[: p.n], bytes(p.ts), p.ready_from, p.runs, out)
            p.n, p.ts, p.runs = 0, bytearray(), []

    def _imu(
        self, u: _Unit, ts: NDArray[np.int64], times: list[int], acc: m.Rows3, gyr: m.Rows3
    ) -> list[_Joint]:
        """A unit's samples (their times ``ts``, as ints ``times``; ``acc``,
        ``gyr``: n × 3 arrays, or a 1-tuple of a sample's 3-tuple): the unit's
        inputs (φ, r, ω per sample: method.unit_inputs), then, in runs of one
        mode (the camera's timeout may pass within), each joint it steps
        (method.unit_joints). Returns the joints stepped (their rows:
        ``_Joint.rows``)."""
        bank = self._bank
        n = len(times)
        if n > bank.rows:
            bank.resize(rows=max(n, 2 * bank.rows))
        axes_known = True if u.axes_from is None else self._unit_axes(u)
        stepped = u.joints if u.settled else self._stepped(u, ts, acc, gyr, n)
        t_first, t_last = times[0], times[n - 1]
        if t_first > self.now_ns:
            self.now_ns = t_first
        if u.mode_at < 0 or t_first > u.switch_ns:
            self._refresh_modes(u, t_first)
        one_run = t_last <= u.switch_ns  # one mode throughout (always for a batch of one)
        if one_run:
            for j in stepped:
                if j.filt.ready:  # the common case, in short
                    j.ready_from = 0
                    j.runs[:] = _RUN0[j.mode]
                else:
                    self._prepare(j, times, 0, n)
        self._inputs(u, ts, acc, gyr, n, not u.eq35, axes_known)
        calls = [u.ix] if u.settled else sorted({j.unit_ix for j in stepped})
        if one_run:
            for ix in calls:
                self._resume(ix, ts, times, 0, n, m.unit_joints(bank.F, bank.Z, ix, ts, 0, n, 0, 0))
        else:
            i = 0
            while i < n:  # the camera's timeout passes within: up to it, then the rest
                self.now_ns = max(self.now_ns, times[i])
                if times[i] > u.switch_ns:
                    self._refresh_modes(u, times[i])
                k = max(i + 1, bisect.bisect_right(times, u.switch_ns))
                self.now_ns = max(self.now_ns, times[k - 1])
                for j in stepped:
                    self._prepare(j, times, i, n)
                for ix in calls:
                    status = m.unit_joints(bank.F, bank.Z, ix, ts, i, k, 0, i)
                    self._resume(ix, ts, times, i, k, status)
                i = k
        self.now_ns = max(self.now_ns, t_last)
        out = bank.out
        for j in stepped:
            j.rows = out[j.ix, :n]
        return stepped

    def _stepped(
        self, u: _Unit, ts: NDArray[np.int64], acc: m.Rows3, gyr: m.Rows3, n: int
    ) -> list[_Joint]:
        """The joints a unit's samples step (a joint whose proximal unit has
        no sample yet, or whose hinge is not found yet, waits: counted), its
        hinges fed; ``u.settled`` once nothing of this is left to decide."""
        if self._adopt_due:
            self._adopt_stored()
        known = True  # a hinge takes rates less VQF's bias once VQF has it (its first rest)
        if isinstance(u.source, FrontSource):
            known, gyr = u.source.front.rested or u.source.front.scaled, u.source.unbiased(gyr)
        for h in u.hinges if known else ():
            h.proximal(ts, acc, gyr)
        bank = self._bank
        stepped: list[_Joint] = []
        settled = not u.hinges
        for j in u.joints:
            waits = j.proximal is not None and j.proximal.t_last < 0
            bank.ji[j.ix, m.JI_STEP] = int(not waits)  # (a restored core decides again)
            if waits:
                self.rejected["no_proximal_yet"] += n  # it steps once its proximal unit has
                settled = False
                continue
            if j.hinge is not None:
                settled = False
                if not known:
                    self.rejected["hinge_not_found_yet"] += n
                    continue
                # calibrated by a camera that is gone, or by a stored calibration
                # whose zero it keeps: its hinge held as calibrated
                h = j.hinge
                h.hold = (j.calibrated or h.zero_kept) and j.mode != CALIBRATING
                rows = h.distal(ts, acc, gyr, bank.inp[j.unit_ix, :n])
                if h.fits != j.hinge_fits:  # a new zero of θ_a: e_θ learned again
                    j.hinge_fits = h.fits
                    self.sup.new_zero(j.name)
                if h.refused != j.hinge_told:
                    self._refused(j, int(ts[0]), rows)
                if rows is None:
                    self.rejected["hinge_not_found_yet"] += n
                    continue
                j.hinge_rows = rows
                if not j.filt.ready:
                    self._replay(j, int(ts[0]))
            stepped.append(j)
        u.settled = settled
        return stepped

    def _inputs(
        self, u: _Unit, ts: NDArray[np.int64], acc: m.Rows3, gyr: m.Rows3, n: int, given: bool,
        axes_known: bool,
    ) -> None:  # fmt: skip
        """The unit's inputs to the fusion into the bank (method.unit_inputs:
        Eq. 3-5 there, or ``given`` by its source), with its latest row and the
        swap check's ring."""
        bank = self._bank
        if u.axes_from is not None:  # the ring waits for the axes found from data
            bank.ui[u.ix, m.UI_RING] = int(u.swap and axes_known)
        if given:
            bank.inp[u.ix, :n] = u.source.inputs(ts, acc, gyr)
            acc = gyr = _GIVEN
        elif isinstance(acc, tuple) or isinstance(gyr, tuple):
            acc, gyr = np.array(acc, dtype=np.float64), np.array(gyr, dtype=np.float64)
        m.unit_inputs(bank.F, bank.Z, u.ix, ts, acc, gyr)

    def _resume(
        self, ix: int, ts: NDArray[np.int64], times: list[int], lo: int, hi: int, status: int
    ) -> None:
        """Where method.unit_joints (or unit_sample) stopped: the supervisor's
        bookkeeping of a joint, or a longer history; then on from there."""
        bank = self._bank
        while status != m.DONE:
            j, i = self._by_ix[int(bank.Z[m.B_STOP_J])], int(bank.Z[m.B_STOP_I])
            if status == m.HISTORY_FULL:
                j.filt.grow(hi - i)
            else:
                c = self._bookkeep(j, times[i - 1])
                if c is not None:
                    j.calib_out.append(c)
            status = m.unit_joints(bank.F, bank.Z, ix, ts, lo, hi, j.ix, i)

    def _replay(self, j: _Joint, until_ns: int) -> None:
        """The hinge just found, the filter not ready: initialised at the rest
        pose (the hinge's first samples) as it would have been had the hinge been
        known (e_θ from the camera's trusted angles of the while, else from the
        resting pose as ``_prepare`` does), and run over the samples since, up
        to ``until_ns``, fusing those angles (calibrating while they came): the
        joint's first seconds are fused as the rest are, and the state at the
        switch is a fused one. Their angles go out with this message
        (``j.backlog``)."""
        assert j.hinge is not None
        frames, j.learning_frames = j.learning_frames, []
        got = j.hinge.backlog(until_ns)
        if got is None:
            return
        ts, rows = got
        j.ahead += [c for c in frames if c[0] >= until_ns]  # fused once the samples pass
        frames = [c for c in frames if int(ts[0]) <= c[0] < until_ns]
        f = j.filt
        a = (float(rows[0, 0]), float(rows[0, 1]))
        if frames and self.init != "rest":
            # e_θ from all the while's frames against θ_a at once (one frame's
            # error is the camera's, 5-9° on the simulator's ankle)
            e, p_e = _offset(frames, ts, rows[:, 0])
            self._initialise(j, int(ts[0]), a[0] + e, p_e, camera=True, accel=a)
            self.sup.watch[j.name].camera_inited = True
        elif self.init == "camera":
            return  # the next trusted frame initialises it (``_verdicts``)
        else:  # the resting pose, θ_a = c_0 there (``_prepare``)
            e = j.spec.rest_rad - j.spec.c_0
            self._initialise(j, int(ts[0]), a[0] + e, self._p0[0] + a[1], accel=a)
        # calibrating up to the camera's timeout after its last frame, as live
        fuse = bool(frames) and not self.held
        seen_until = frames[-1][0] + self._timeout_ns if fuse else -1
        mode = j.mode
        if fuse:
            j.mode = CALIBRATING
            f.set_mode(CALIBRATING)
        done: list[Rows] = []
        i = 1

        def step_to(k: int) -> None:  # samples i:k, the supervisor's bookkeeping as live
            nonlocal i
            while i < k:
                due = j.due_ns
                e = k if k - i <= 1 else int(np.searchsorted(ts[i : k - 1], due)) + i + 1
                w, z, r = rows[i:e, 2].tolist(), rows[i:e, 0].tolist(), rows[i:e, 1].tolist()
                done.append(f.steps(ts[i:e].tolist(), w, z, r)[:, :2])
                if ts[e - 1] >= due:
                    c = self._bookkeep(j, int(ts[e - 1]))
                    if c is not None:
                        j.calib_out.append(c)
                i = e

        marks = [(c[0], c) for c in frames if fuse] + [(seen_until, None), (until_ns, None)]
        for t_k, c in sorted(marks, key=_first):
            step_to(int(np.searchsorted(ts, min(t_k, until_ns), side="right")))
            if c is not None:
                f.camera(c[0], c[1], c[2])
                j.calibrated = True
            elif t_k == seen_until:
                j.mode = mode
                f.set_mode(mode)
        j.mode = mode
        f.set_mode(mode)
        self._refresh_modes()
        if done:
            j.backlog = ts[len(ts) - sum(len(d) for d in done) :], np.concatenate(done)

    def _backlog_messages(self, j: _Joint, out: list[Output], *, batch: bool) -> None:
        """The fused angles ``_replay`` gave (earlier than the message's)."""
        got, j.backlog = j.backlog, None
        if got is None or not self._p_fused:
            return
        ts, x = got
        if batch:
            col = np.ascontiguousarray(x.T)
            out.append((j.bkeys["fused"], JointAngleBatch(int(ts[-1]), j.name, "fused",
                        ts.tobytes(), col[0].tobytes(), col[1].tobytes())))  # fmt: skip
        else:
            key, name = j.keys["fused"], j.name
            out += [(key, JointAngle(t, name, "fused", th, p))
                    for t, (th, p) in zip(ts.tolist(), x.tolist(), strict=True)]  # fmt: skip

    def _prepare(self, j: _Joint, times: list[int], lo: int, n: int) -> None:
        """A joint before its samples ``lo:`` in one mode: its initialisation
        from the resting pose if due, the first row it is ready from, its run
        of one mode (the first message of a run: its rows start afresh)."""
        f = j.filt
        if lo == 0:
            j.ready_from = n
            j.runs.clear()
        if not f.ready and (self.init == "rest" or (self.init == "auto" and not self._present)):
            if j.hinge is not None:
                # the rest pose is the hinge's first samples, where θ_a = c_0 (each
                # unit's along axis is its gravity there): e_θ = rest − c_0, θ from θ_a now
                a = (float(j.hinge_rows[lo, m.PHI]), float(j.hinge_rows[lo, m.VAR]))
                e = j.spec.rest_rad - j.spec.c_0
                self._initialise(j, times[lo], a[0] + e, self._p0[0] + a[1], accel=a)
            else:
                self._initialise(j, times[lo], j.spec.rest_rad, self._p0[0])
        if j.ready_from > lo and f.ready:
            j.ready_from = lo
        if not j.runs or j.runs[-1][1] != j.mode:
            j.runs.append((lo, j.mode))

    def _adopt_stored(self) -> None:
        """Before the first sample: each hinge found from data takes the one of
        its stored calibration (the store, or the startup query), where it has
        one (CalibState.hinge; docs/contract.md §1.7)."""
        self._adopt_due = False
        tol = self.session.supervisor.recal_offset_min_deg * math.pi / 180.0
        for j in self._by_ix:
            c = self.sup.initial_calibration(j.name)
            if j.hinge is None or c is None or isinstance(c.hinge, msgspec.UnsetType):
                continue
            mh = c.hinge
            fit = Hinge(
                axes=HingeFit(np.array(mh.hinge_proximal), np.array(mh.hinge_distal), 0.0, 0.0, 0),
                centres=CentreFit(
                    np.array(mh.centre_proximal_m), np.array(mh.centre_distal_m), 0.0, 0
                ),
            )
            expect = j.spec.rest_rad - c.accel_offset_rad  # θ_a at rest, as stored
            j.hinge.adopt(fit, np.array(mh.along_proximal), np.array(mh.along_distal),
                          expect=expect, tol=tol)  # fmt: skip

    def _refused(self, j: _Joint, t_ns: int, rows: Rows | None) -> None:
        """A stored hinge refused (``HingeJoint._check_zero``, ``_check``): the
        supervisor flags it, and the joint goes on as if never calibrated (b_ω
        estimated against the accelerometer); a filter running on the stored zero
        takes this session's, e_θ from the angle it has where the camera
        calibrates, else from the rest pose (where θ_a is c_0 with this zero)."""
        assert j.hinge is not None
        j.hinge_told = j.hinge.refused
        self.sup.flag(j.name, j.hinge.refused)
        f = j.filt
        if not f.ready or rows is None:
            return
        a = (float(rows[0, m.PHI]), float(rows[0, m.VAR]))
        if j.mode == CALIBRATING:
            e, theta = f.th - a[0], f.th
        else:
            e = j.spec.rest_rad - j.spec.c_0
            theta = a[0] + e
        f.initialise(t_ns, theta=theta, p_theta=self._p0[0] + a[1], b=f.b,
                     p_b=max(f.p11, self._p0[1]), e=e, p_e=self._p0[0] + a[1])  # fmt: skip
        self.sup.new_zero(j.name)
        self._refresh_modes()  # b_ω learned again too (never calibrated)

    def _hinges(self, s: Session) -> None:
        """Each knee's and ankle's hinge (knees first: an ankle's sign may come
        from its knee), and which hinge gives each unit its axes: the one it is
        the distal unit of, else the one it is the proximal unit of."""
        order = sorted(self.joints.values(), key=lambda j: j.spec.kind != "knee")
        knees: dict[str, HingeJoint] = {}  # by the knee's distal unit
        for j in order:
            spec = j.spec
            if spec.kind not in ("knee", "ankle") or not spec.proximal:
                continue
            j.hinge = _hinge(spec, s, knees.get(spec.proximal) if spec.kind == "ankle" else None)
            if spec.kind == "knee":
                knees[spec.distal] = j.hinge
            self._units[spec.proximal].hinges.append(j.hinge)
        for j in order:
            if j.hinge is not None:
                self._units[j.spec.distal].axes_from = (j.hinge, "distal")
        for j in order:
            u = self._units[j.spec.proximal] if j.hinge is not None else None
            if u is not None and u.axes_from is None and j.hinge is not None:
                u.axes_from = (j.hinge, "proximal")

    def _unit_axes(self, u: _Unit) -> bool:
        """A unit whose axes come from a hinge takes them when it is found or
        refined (its swap-check integral starts again); False while unknown."""
        if u.axes_from is None:
            return True
        h, role = u.axes_from
        if h.fits != u.axes_fits:
            axes = h.unit_axes(role)
            if axes is None:
                return False
            assert isinstance(u.source, FrontSource)
            u.source.set_axes(*axes)
            u.axes_fits = h.fits
            if u.swap:
                u.set_ring([], [0.0, 0.0, -1])
        return True

    def _batch_messages(self, j: _Joint, ts: bytes, times: list[int], out: list[Output]) -> None:
        """A joint's rows of a batch (``ts``: the samples' times as a column) as
        batch messages, or kept to be (``batch_out_ns``)."""
        if self.batch_out_ns:
            self._pend(j, ts, times, out)
        else:
            self._messages(j, j.rows, ts, j.ready_from, j.runs, out)

    def _messages(
        self, j: _Joint, rows: Rows, ts: bytes, first: int, runs: list[tuple[int, int]],
        out: list[Output],
    ) -> None:  # fmt: skip
        """One joint's rows (method.ROW_*) as batch messages, their columns the
        rows' bytes (``ts``: the samples' times as a column): gyro and accel of
        every row, fused and the accelerometer corrections of the rows from
        ``first``, where the filter was ready (FilterDiagBatch per run of one
        mode: ``runs``, their first rows)."""
        k, name, n = j.bkeys, j.name, len(rows)
        t_last = int.from_bytes(ts[-8:], "little", signed=True)
        raw: bytes = rows.T.tobytes()  # the columns ROW_* one after another, in one copy

        def col(c: int, lo: int = 0, hi: int = n) -> bytes:  # column c's rows lo:hi
            return raw[8 * (c * n + lo) : 8 * (c * n + hi)]

        if self._p_gyro:
            out.append((k["gyro"], JointAngleBatch(t_last, name, "gyro", ts, col(m.ROW_GYRO))))
        if self._p_accel:
            out.append((k["accel"], JointAngleBatch(t_last, name, "accel", ts, col(m.ROW_ACCEL),
                                                    col(m.ROW_R))))  # fmt: skip
        if first == n:
            return  # the filter is not ready yet
        tr = ts
        if first:  # it became ready within the batch
            ts = ts[8 * first :]
        if self._p_fused:
            out.append((k["fused"], JointAngleBatch(t_last, name, "fused", ts,
                                                    col(m.ROW_THETA, first),
                                                    col(m.ROW_P, first))))  # fmt: skip
        if self._p_diag:
            runs = [(max(lo, first), mode) for lo, mode in runs]
            for i, (lo, mode) in enumerate(runs):  # one message per run of one mode
                hi = runs[i + 1][0] if i + 1 < len(runs) else n
                if lo < hi:
                    t = int.from_bytes(tr[8 * hi - 8 : 8 * hi], "little", signed=True)
                    diag = FilterDiagBatch(t, name, "accel", MODES[mode],
                                           ts[8 * (lo - first) : 8 * (hi - first)],
                                           col(m.ROW_Y, lo, hi), col(m.ROW_NIS, lo, hi),
                                           col(m.ROW_R, lo, hi))  # fmt: skip
                    out.append((k["diag"], diag))

    # --- camera -------------------------------------------------------------

    def _frame(self, fr: SkeletonFrame) -> Outputs:
        t = fr.t_ns
        thetas: dict[str, float] = {}
        for un, u in self._units.items():
            if u.swap:
                th = u.theta_at(t)
                if th is not None:
                    thetas[un] = th
        return self._verdicts(t, self.sup.frame(fr, thetas))

    def _verdicts(self, t: int, verdicts: Sequence[Verdict]) -> Outputs:
        """The supervisor's verdicts on a frame captured at ``t`` (or the camera
        PC's, from its camera angles: operators/split.py): each joint's camera
        angle, the trusted ones fused, θ initialised where due."""
        self._refresh_modes()
        out: list[Output] = []
        pub = self.pub
        for v in verdicts:
            j = self.joints[v.joint]
            if "camera" in pub:
                a = camera_angle(t, v)
                if a is not None:
                    out.append((j.keys["camera"], a))
            if not v.ok:
                self.rejected[f"camera_{v.reason}"] += 1
                continue
            d = self._units[j.spec.distal]
            if d.held:  # after the joint's samples that came before it
                d.held.append(_HeldVerdict(j, t, v, self.now_ns))
                continue
            self._apply_verdict(j, t, v, self.now_ns, out)
        return out

    def _apply_verdict(self, j: _Joint, t: int, v: Verdict, now_ns: int, out: list[Output]) -> None:
        """A trusted camera angle of joint ``j`` captured at ``t`` (the
        estimation's time ``now_ns`` when it came): fused, initialising θ where
        due, or kept (its hinge not found yet, or its samples not there yet)."""
        if j.hinge is not None:  # the signs of its axes from the camera where it sees
            j.hinge.camera(t, v.theta)
        if self.sup.mode_for(j.name, max(now_ns, t)) != "calibrating":
            # older than the camera's timeout, or its token gone: counted
            late = now_ns - t > self._timeout_ns
            self.rejected["camera_too_old" if late else "camera_absent"] += 1
            return
        if j.hinge is not None and not j.hinge.ready:
            # nothing to calibrate yet, nor an angle of its own: kept for the
            # filter that runs over the while once the hinge is found (``_replay``)
            self.rejected["hinge_not_found_yet"] += 1
            kept = j.learning_frames
            kept.append((t, v.theta, v.r))
            while kept[0][0] < t - int(j.hinge.params.window_s * 1e9):
                kept.pop(0)
            return
        f = j.filt
        if j.hinge is not None and f.ready and t > f.t_ns and not self.held:
            # a hinge's, captured after its latest sample: fused now, it would move
            # the filter's time past the samples still to come, taken then as at
            # the frame's. After a hinge's fit (50-150 ms) the bus hands on what
            # queued meanwhile input by input, the frames up to 0.2 s ahead: the
            # demo's knee then 3-46° RMSE, b_ω 3°/s off. It waits for them.
            j.ahead.append((t, v.theta, v.r))
            return
        self._fuse(j, t, v.theta, v.r, out)

    def _caught_up(self, j: _Joint, before_ns: int, out: list[Output]) -> None:
        """The frames that waited for the joint's samples (``_verdicts``), before
        its sample at ``before_ns`` is stepped: fused on time, in time order with
        the samples (a batch is cut after them: ``_fit_cut``)."""
        ahead = j.ahead
        while ahead and ahead[0][0] < before_ns:
            t, theta, r = ahead.pop(0)
            self._fuse(j, t, theta, r, out)

    def _fuse(self, j: _Joint, t: int, theta: float, r: float, out: list[Output]) -> None:
        """A trusted camera angle of a joint in calibrating mode: θ initialised
        where due, else fused (Eq. 1)."""
        f = j.filt
        w = self.sup.watch[j.name]
        if self.held:
            if not f.ready:  # uncalibrated: the camera only initialises
                self._initialise(j, t, theta, r, camera=True)
                w.camera_inited = True
            return
        j.calibrated = True
        if j.mode != CALIBRATING:
            j.mode = CALIBRATING
            f.set_mode(CALIBRATING)
            j.due_ns = -1
        if not f.ready:
            self._initialise(j, t, theta, r, camera=True)
            w.camera_inited = True
            res = "init"
        else:
            res = f.camera(t, theta, r)
            if res == "too_late":
                self.rejected["camera_too_late"] += 1
                return
            if self.sup.camera_result(j.name, res):
                self.rejected["camera_reinit"] += 1
                self._initialise(j, t, theta, r)
        if "diag" in self.pub:  # the frame's own innovation (0: it initialised)
            y, nis = f.camera_innovation if res != "init" else (0.0, 0.0)
            out.append(
                (
                    j.diag_key,
                    FilterDiag(t, j.name, "camera", "calibrating", y, nis, r, res == "rejected"),
                )
            )

    # --- state --------------------------------------------------------------

    def snapshot(self) -> bytes:
        d = {
            "now_ns": self.now_ns,
            "adopt_due": self._adopt_due,
            "latest": {n: u.latest.tolist() for n, u in self._units.items() if u.t_last >= 0},
            "joints": {
                n: {
                    "mode": j.mode,
                    "calibrated": j.calibrated,
                    "due": j.due_ns,
                    "filt": j.filt.snapshot(),
                    "gyro": j.gyro_state(),
                    "hinge": None if j.hinge is None else j.hinge.snapshot(),
                    "told": j.hinge_told,
                }
                for n, j in self.joints.items()
            },
            "units": {
                n: {
                    "integral": u.integral(),
                    "ring": [list(e) for e in u.ring()] if u.swap else [],
                    "t_last": u.t_last,
                    "front": u.source.front.snapshot()
                    if isinstance(u.source, FrontSource)
                    else None,
                    "axes_fits": u.axes_fits,
                    "mode_at": u.mode_at,
                    "interval": u.interval,
                    "held": [_held_item(x) for x in u.held],
                    "held_recv": list(u.held_recv),
                }
                for n, u in self._units.items()
            },
            "sup": self.sup.snapshot(),
            "rejected": dict(self.rejected),
        }
        # msgpack: the filters' histories are bytes (JointFilter.snapshot)
        return msgspec.msgpack.encode(d)

    def _held_from(self, x: list[Any]) -> ImuSample | ImuBatch | _HeldVerdict:
        if x[0] == "verdict":
            v = msgspec.json.decode(x[4], type=Verdict)
            return _HeldVerdict(self.joints[x[1]], int(x[2]), v, int(x[3]))
        return msgspec.json.decode(x[1], type=ImuSample if x[0] == "sample" else ImuBatch)

    def restore(self, state: bytes) -> None:
        d = msgspec.msgpack.decode(state)
        self.now_ns = self._now_in = int(d["now_ns"])
        self._adopt_due = bool(d.get("adopt_due", False))
        for n, latest in d["latest"].items():
            self._units[n].latest[:] = latest
        for n, jd in d["joints"].items():
            j = self.joints[n]
            j.mode = int(jd["mode"])
            j.calibrated = bool(jd["calibrated"])
            j.due_ns = int(jd["due"])
            j.filt.restore(jd["filt"])
            if j.hinge is not None and jd.get("hinge") is not None:
                j.hinge.restore(jd["hinge"])
            j.hinge_told = str(jd.get("told", ""))
            j.set_gyro_state(*jd["gyro"])
        for n, ud in d["units"].items():
            u = self._units[n]
            u.set_ring([(int(a), float(b)) for a, b in ud["ring"]], ud["integral"])
            u.restored(int(ud["t_last"]), float(ud.get("interval", 0.0)))
            u.settled = False  # its joints' steps decided again
            ui = self._bank.ui[u.ix]
            if ui[m.UI_PAST] and u.t_last >= 0:  # its past rows: from its latest on
                ui[m.UI_PAST_N], ui[m.UI_PAST_T] = 1, u.t_last
                self._bank.uf[u.ix, m.UF_PAST : m.UF_PAST + 3] = u.latest
            if isinstance(u.source, FrontSource) and ud.get("front") is not None:
                u.source.front.restore(ud["front"])
                u.axes_fits = -1  # the axes again from the restored hinge
            u.mode_at = int(ud.get("mode_at", -1))
            u.held = deque(self._held_from(x) for x in ud.get("held", []))
            u.held_recv = deque(int(x) for x in ud.get("held_recv", []))
        self._n_held = sum(
            type(x) is not _HeldVerdict for u in self._units.values() for x in u.held
        )
        self.sup.restore(d["sup"])
        self.rejected.clear()
        self.rejected.update(d["rejected"])
        self._refresh_modes()


def _held_item(x: ImuSample | ImuBatch | _HeldVerdict) -> list[Any]:
    """A waiting message (or verdict) as snapshot data."""
    if type(x) is _HeldVerdict:
        return ["verdict", x.j.name, x.t, x.now_ns, msgspec.json.encode(x.v)]
    return ["sample" if type(x) is ImuSample else "batch", msgspec.json.encode(x)]


def _mounting(h: HingeJoint) -> HingeMounting | None:
    """A hinge as θ_a is measured now, as CalibState carries it (None: not known)."""
    got = h.mounting()
    if got is None:
        return None
    fit, along_p, along_d = got

    def v(x: NDArray[np.float64]) -> tuple[float, float, float]:
        return float(x[0]), float(x[1]), float(x[2])

    return HingeMounting(
        v(fit.axes.axis_p), v(fit.axes.axis_d), v(fit.centres.centre_p),
        v(fit.centres.centre_d), v(along_p), v(along_d),
    )  # fmt: skip


def camera_angle(t_ns: int, v: Verdict) -> JointAngle | None:
    """A joint's camera angle (Eq. 1) of a frame captured at ``t_ns`` as
    ``angle/{joint}/camera`` carries it: ``var_rad2`` = r_k, or 0 where the
    supervisor's frame checks refused it; None where the frame gave no angle
    (a skeleton joint missing, a segment without length)."""
    if v.reason in ("missing_joint", "zero_length"):
        return None
    return JointAngle(t_ns, v.joint, "camera", v.theta, v.r or 0.0)


def _offset(
    frames: Sequence[tuple[int, float, float]], ts: NDArray[np.int64], theta_a: Rows
) -> tuple[float, float]:
    """e_θ = θ_k − θ_a (1.5) from camera angles (t, θ_k, r_k) against θ_a at the
    sample before each, and its variance: their mean weighted by 1/r_k (about
    their median, a turn taken off), as a filter that saw them all would have it
    (the supervisor trusted each)."""
    tk = np.array([c[0] for c in frames], dtype=np.int64)
    w = 1.0 / np.maximum(np.array([c[2] for c in frames]), 1e-12)
    k = np.maximum(np.searchsorted(ts, tk, side="right") - 1, 0)
    d = np.array([c[1] for c in frames]) - theta_a[k]
    mid = float(np.median(np.remainder(d + math.pi, 2 * math.pi) - math.pi))
    d = np.remainder(d - mid + math.pi, 2 * math.pi) - math.pi
    return mid + float(np.sum(w * d) / np.sum(w)), float(1.0 / np.sum(w))


def _hinge(spec: JointSpec, s: Session, link: HingeJoint | None) -> HingeJoint:
    """A knee's or an ankle's hinge: the session's, else found from the data
    (``link``: an ankle's knee, for the sign of its axes)."""
    f, j = s.filter, s.joints[spec.name]
    fit = None
    if j.hinge_proximal is not None and j.hinge_distal is not None:
        assert j.centre_proximal_m is not None and j.centre_distal_m is not None
        fit = Hinge(
            axes=HingeFit(np.array(j.hinge_proximal), np.array(j.hinge_distal), 0.0, 0.0, 0),
            centres=CentreFit(np.array(j.centre_proximal_m), np.array(j.centre_distal_m), 0.0, 0),
        )
    params = HingeParams(
        learn_s=f.hinge_learn_s, refit_s=f.hinge_refit_s, g=f.gravity_m_s2, r=f.r_accel,
        lam=f.lambda_, beta=f.beta,
    )  # fmt: skip
    # the session's rotation axes: the relative sign where a planar motion cannot tell it
    hint = tuple(np.array(axis_vector(s.units[u].rotation)) for u in (spec.proximal, spec.distal))
    h = HingeJoint(
        spec.kind, spec.c_p, spec.c_d, spec.c_0, params, fit, link=link, hint=(hint[0], hint[1])
    )
    h.rest_rad = spec.rest_rad
    return h


class Params(msgspec.Struct, forbid_unknown_fields=True):
    session: str | dict[str, Any] = ""
    publish: list[str] = msgspec.field(default_factory=lambda: list(PUBLISH))
    persist: bool = True
    #: messages per second of each IMU key (None: learned), for the rate check
    rate_hz: float | None = None
    #: > 0: batch outputs of this many seconds of samples (EstimationCore.batch_out_ns)
    batch_out_s: float = 0.0

    def __post_init__(self) -> None:
        if self.rate_hz is not None and not self.rate_hz > 0:
            raise ValueError(f"rate_hz = {self.rate_hz!r}: must be > 0")
        if not 0.0 <= self.batch_out_s <= 4.0:
            raise ValueError(f"batch_out_s = {self.batch_out_s!r}: must be within 0..4")


def make(name: str, params: dict[str, Any], ctx: Context) -> Core:
    """``params``: ``session`` (a SESSION.toml path, relative to the dataflow, or
    an inline table; default the dataflow's), ``publish`` (subset of
    gyro/accel/camera/fused/diag/calib), ``persist`` (the calibration store),
    ``rate_hz`` (each IMU key's nominal message rate; default: learned),
    ``batch_out_s`` (batch outputs of that many seconds; default 0: one per ImuBatch)."""
    try:
        p = msgspec.convert(params, Params)
    except msgspec.ValidationError as e:
        raise ValueError(f"estimation {name}: {e}") from None
    s = load_session({"session": p.session}, ctx)
    if ctx.site and ctx.subject and (ctx.site, ctx.subject) != (s.site, s.subject):
        s = msgspec.structs.replace(s, site=ctx.site, subject=ctx.subject)
    store = s.supervisor.store_dir or os.path.join(ctx.state_dir, "calib")
    return EstimationCore(
        name,
        s,
        publish=p.publish,
        store_dir=store,
        persist=p.persist,
        rate_hz=p.rate_hz,
        batch_out_s=p.batch_out_s,
    )


__all__ = ["PUBLISH", "EstimationCore", "Params", "camera_angle", "make"]
