"""accel-angle: joint angles from the accelerometers alone (Eq. 3, Eq. 5, Eq. 4).

Inputs:  ``jf/{site}/{subject}/imu/{unit}`` — ImuSample (acc_m_s2 m/s², fifo), and
         ``imu/{unit}/batch`` — ImuBatch (the same samples, several per message).
Outputs: ``jf/{site}/{subject}/angle/{joint}/accel`` — JointAngle (rad), with
         ``var_rad2`` = the adaptive variance r(f) of Eq. 4 (rad²), published on
         each sample of the joint's distal unit, with the proximal unit's sample at or
         before its time (docs/contract.md §1.3); an ImuBatch is answered with a
         JointAngleBatch on ``angle/{joint}/accel/batch``.

These are the estimation's ``accel`` angles, value for value: the same
functions, the same stepping (``PairedCore``: a unit's sample whose time is
not after its last, from either key, is refused and counted; a joint steps
once its proximal unit has given a sample; a distal message whose proximal's
sample of its time is still to come waits for it, operators/pairing.py, at
most PROXIMAL_WAIT_NS, beyond which its latest is held and the samples
counted, ``proximal_late_held``; ``close`` and ``tick`` step what waits as
the estimation's do). It runs where the units are (the wearable hub) when
only angles are to leave it.

Per segment, from the unit's two in-plane axes (pipeline/session.py): f_along
reads |g|·cos φ and f_normal reads |g|·sin φ at rest. Eq. 3 (the paper's form)
θ_a = α·arccos(f_x/|g|) + (1−α)·arcsin(f_z/|g|), with both arguments clipped to
[−1, 1] so that a ±2 % scale error never gives NaN, and the arccos term signed
by f_normal (arccos alone cannot tell +φ from −φ; the shank's φ is negative in
a squat). The atan2 form φ = atan2(f_normal, f_along) is exact for any φ when
only gravity acts. Eq. 5: r_i(f) = (|g| − |f|)/|g|. Eq. 4: r(f) = r +
λ·(exp(β·|r_i(f)|) − 1)/exp(β). A joint's angle combines its two segments by
docs/contract.md §1; its variance is the sum of the two units' r(f).

The accelerometer measures θ − e_θ: e_θ (the mounting offset) is the Kalman
filter's, not this operator's. The equations are operators/method.py's.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import Counter, deque
from collections.abc import Sequence
from typing import Any, Protocol

import msgspec
import numpy as np
from numpy.typing import NDArray

from operators import method as m
from operators.joints import Axes, JointSpec, joint_specs, unit_axes
from operators.pairing import STOPPED_WAIT_NS, Paced, order, release
from pipeline import keys
from pipeline.core import Context, Core, Input, Output, Outputs
from pipeline.messages import ImuBatch, ImuSample, JointAngle, JointAngleBatch
from pipeline.session import Session

Columns = NDArray[np.float64]
Times = NDArray[np.int64]


class InclinationSource(Protocol):
    """A unit's inputs to the fusion: per sample (a row), its segment's
    inclination φ (rad), the variance of φ (rad²) and the rate ω about the
    unit's rotation axis (rad/s), the columns method.PHI, VAR, RATE.
    ``SegmentAngle`` (Eq. 3-5) is the paper's; an orientation filter can give
    φ and its variance instead. ``acc``, ``gyr``: n × 3 arrays, or for one
    sample a 1-tuple of its 3-tuple (as the message holds it). The array
    returned is valid until the next call."""

    def inputs(self, ts: NDArray[np.int64], acc: m.Rows3, gyr: m.Rows3) -> Columns: ...


class SegmentAngle:
    """φ and r(f) of one unit's segment (Eq. 3-5, method.unit_row), and its
    rate about the rotation axis: the paper's inclination source."""

    __slots__ = ("_out", "_row", "params")

    def __init__(self, ax: Axes, *, form: str, g: float, r: float, lam: float, beta: float):
        p = np.zeros(6)
        p[[m.U_ALPHA, m.U_ATAN2, m.U_G, m.U_R, m.U_LAMBDA, m.U_BETA]] = (
            ax.alpha, float(form == "atan2"), g, r, lam, beta
        )  # fmt: skip
        #: the unit's axes and Eq. 3-5's parameters (method.unit_params)
        self.params = m.unit_params(ax.v_along, ax.v_normal, ax.v_rot, p)
        # the rows out, reused, and one sample's
        self._out, self._row = np.empty((64, 3)), np.empty(3)

    def inputs(self, ts: NDArray[np.int64], acc: m.Rows3, gyr: m.Rows3) -> Columns:
        """φ, r(f), ω of each sample (a row each; the rows of ``acc`` and ``gyr``)."""
        n = len(acc)
        if len(self._out) < n:  # the rows are reused: valid until the next call
            self._out = np.empty((max(n, 2 * len(self._out)), 3))
        out = self._out[:n]
        if isinstance(acc, tuple) or isinstance(gyr, tuple):  # as a message holds them
            for i, (f, w) in enumerate(zip(acc, gyr, strict=True)):
                m.unit_one(self.params, f[0], f[1], f[2], w[0], w[1], w[2], out[i])
        else:
            m.unit_columns(acc, gyr, self.params, out)
        return out

    def columns(
        self, ts: NDArray[np.int64], acc: Columns, gyr: Columns
    ) -> tuple[Columns, Columns, Columns]:
        """``inputs`` as three columns: φ, r(f), ω."""
        phi, r, w = self.inputs(ts, acc, gyr).T
        return phi, r, w

    def __call__(self, acc: Sequence[float]) -> tuple[float, float]:
        """(φ, r(f)) of one sample (a batch of one)."""
        row = self._row
        m.unit_one(self.params, acc[0], acc[1], acc[2], 0.0, 0.0, 0.0, row)
        return float(row[m.PHI]), float(row[m.VAR])

    def rate(self, gyr: Sequence[float]) -> float:
        """ω about the rotation axis of one sample (a batch of one)."""
        row = self._row
        m.unit_one(self.params, 0.0, 0.0, 1.0, gyr[0], gyr[1], gyr[2], row)
        return float(row[m.RATE])


def segment_angles(session: Session, *, form: str | None = None) -> dict[str, SegmentAngle]:
    f = session.filter
    return {
        u: SegmentAngle(
            ax,
            form=form or f.accel_form,
            g=f.gravity_m_s2,
            r=f.r_accel,
            lam=f.lambda_,
            beta=f.beta,
        )
        for u, ax in unit_axes(session).items()
    }


def imu_inputs(session: Session) -> list[Input]:
    """Every unit's samples: ``imu/*`` and (optional: a driver may batch or
    not) ``imu/*/batch``."""
    key = keys.imu(session.site, session.subject, "*")
    return [
        Input(key, ImuSample, monotonic=True),
        Input(keys.batch(key), ImuBatch, monotonic=True, optional=True),
    ]


def new_samples(
    msg: ImuSample | ImuBatch, last: int, rejected: Counter[str]
) -> tuple[Times, Columns, Columns] | None:
    """A unit's message as columns (t, f, ω), an ImuSample a batch of one: the
    samples after the unit's last (at ``last``) only (either key brings each
    sample once, as the estimation steps them; the others are counted); None:
    none new."""
    if type(msg) is ImuSample:
        if msg.t_ns <= last:
            rejected["time went backwards"] += 1
            return None
        t = np.array([msg.t_ns], dtype=np.int64)
        acc = np.array([msg.acc_m_s2], dtype=np.float64)
        return t, acc, np.array([msg.gyr_rad_s], dtype=np.float64)
    assert isinstance(msg, ImuBatch)
    ts = msg.ts_ns
    lo = int(np.searchsorted(ts, last, side="right"))
    if lo:
        rejected["time went backwards"] += lo
    if lo == len(ts):
        return None
    # writable copies (numba compiles a read-only array as a type of its own)
    return np.array(ts[lo:]), np.array(msg.acc_m_s2[lo:]), np.array(msg.gyr_rad_s[lo:])


def angle_keys(session: Session, joints: Sequence[str], source: str) -> dict[str, tuple[str, str]]:
    """Per joint, its ``angle/{joint}/{source}`` key and that key's batch form."""
    s = session
    out = {}
    for j in joints:
        key = keys.angle(s.site, s.subject, j, source)
        out[j] = (key, keys.batch(key))
    return out


def angles_output(
    key: tuple[str, str],
    joint: str,
    source: str,
    ts: Times,
    angles: list[float],
    var: list[float] | None,
    batch: bool,
) -> Output:
    """A joint's angles of one message: a JointAngle on ``key[0]`` for a
    sample, a JointAngleBatch on ``key[1]`` (the batch key) for a batch
    (``var`` None: unknown)."""
    if batch:
        return key[1], JointAngleBatch.of(joint, source, ts, angles, () if var is None else var)
    if var is None:
        return key[0], JointAngle(int(ts[0]), joint, source, angles[0])
    return key[0], JointAngle(int(ts[0]), joint, source, angles[0], var[0])


class _Unit(Paced):
    """A unit of ``PairedCore``: its source, the joints it is the distal unit
    of, and where it is a joint's proximal its latest rows (φ, r, ω:
    method.PHI, VAR, RATE) and their times, as the estimation keeps them."""

    __slots__ = ("joints", "past", "past_n", "past_t", "seg")

    def __init__(self, seg: SegmentAngle) -> None:
        super().__init__()
        self.seg = seg
        self.joints: list[JointSpec] = []
        self.past = np.zeros((m.PAST, 3))
        self.past_t = np.zeros(m.PAST, dtype=np.int64)
        self.past_n = np.zeros(1, dtype=np.int64)

    def rows_at(self, ts: Times) -> Columns:
        """Its past row at or before each of the times ``ts`` (method.past_row)."""
        k, n, idx = -1, int(self.past_n[0]), []
        for t in ts.tolist():
            k = m.past_row(self.past_t, n, t, k)
            idx.append(k)
        return self.past[idx]


class PairedCore(Core, ABC):
    """Each joint on each sample of its distal unit, with its proximal unit's
    sample at or before that sample's time: the estimation's stepping
    (operators/pairing.py: a distal message waits for the proximal's sample
    of its time, at most PROXIMAL_WAIT_NS, counted ``proximal_late_held``
    beyond it). ``answer_joint`` gives a joint's output of one message."""

    #: the receive clock lets go what waited STOPPED_WAIT_NS (``tick``), as the estimation
    tick_period_s = 0.1

    def __init__(self, name: str, session: Session, source: str) -> None:
        super().__init__(name)
        self.session = session
        self._units = {u: _Unit(seg) for u, seg in segment_angles(session).items()}
        for j in joint_specs(session).values():
            self._units[j.distal].joints.append(j)
        for u in self._units.values():
            u.needs = tuple({j.proximal: self._units[j.proximal] for j in u.joints
                             if j.proximal}.values())  # fmt: skip
            for p in u.needs:
                p.paces = True
        self._order = order(list(self._units.values()))
        self._newest = -1  # the newest sample time received, of any unit (stepped or waiting)
        self._n_held = 0
        names = [j.name for u in self._units.values() for j in u.joints]
        self._keys = angle_keys(session, names, source)

    def inputs(self) -> Sequence[Input]:
        return imu_inputs(self.session)

    def outputs(self) -> Sequence[str]:
        return [k for pair in self._keys.values() for k in pair]

    @abstractmethod
    def answer_joint(
        self, j: JointSpec, ts: Times, distal: Columns, proximal: Columns, batch: bool
    ) -> Output:
        """Joint ``j``'s output of a message: its distal unit's rows and the
        proximal unit's at the same times (φ, r, ω each; zeros without one)."""

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if type(msg) is not ImuSample and type(msg) is not ImuBatch:
            self.rejected["unexpected_message"] += 1
            return ()
        u = self._units.get(msg.unit)
        if u is None:
            self.rejected["unknown_unit"] += 1
            return ()
        out: list[Output] = []
        if u.waits(msg.t_ns):  # its proximal's sample of its time is still to come
            self._newest = max(self._newest, msg.t_ns)
            u.held.append(msg)
            u.held_recv.append(recv_ns)
            self._n_held += 1
        else:
            self._unit(u, msg, out)
        if self._n_held:
            self._release(out)
        return out

    def close(self) -> Outputs:
        out: list[Output] = []
        self._release(out, closing=True)  # what waits for a proximal that said no more
        return out

    def tick(self, now_ns: int) -> Outputs:
        out: list[Output] = []
        if self._n_held:  # what waits, once the receive clock says it waited too long
            self._release(out, came_by=now_ns - STOPPED_WAIT_NS)
        return out

    def _release(self, out: list[Output], *, closing: bool = False, came_by: int = -1) -> None:
        def go(u: _Unit, msg: ImuSample | ImuBatch) -> None:
            self._n_held -= 1
            self._unit(u, msg, out)

        release(self._order, lambda: self._newest, go, self.rejected,
                closing=closing, came_by=came_by)  # fmt: skip

    def _unit(self, u: _Unit, msg: ImuSample | ImuBatch, out: list[Output]) -> None:
        """A unit's message stepped: its rows kept where it is a proximal, its joints answered."""
        new = new_samples(msg, u.t_last, self.rejected)
        if new is None:
            return
        ts, acc, gyr = new
        n = len(ts)
        u.stepped(int(ts[-1]), n)
        self._newest = max(self._newest, u.t_last)
        rows = u.seg.inputs(ts, acc, gyr)
        if u.paces:
            m.past_append(u.past, u.past_t, u.past_n, ts, rows, n)
        batch = type(msg) is ImuBatch
        for j in u.joints:
            p = self._units[j.proximal] if j.proximal else None
            if p is not None and p.t_last < 0:
                self.rejected["no_proximal_yet"] += n
                continue
            proximal = np.zeros((n, 3)) if p is None else p.rows_at(ts)
            out.append(self.answer_joint(j, ts, rows, proximal, batch))

    def snapshot(self) -> bytes:
        return msgspec.json.encode(self._state())

    def restore(self, state: bytes) -> None:
        self._set_state(msgspec.json.decode(state))

    def _state(self) -> dict[str, Any]:
        """The core's state as JSON data (a subclass adds its own)."""
        units = {
            name: {
                "t_last": u.t_last,
                "interval": u.interval,
                "past_t": u.past_t[: u.past_n[0]].tolist(),
                "past": u.past[: u.past_n[0]].tolist(),
                "held": [_held_item(x) for x in u.held],
                "held_recv": list(u.held_recv),
            }
            for name, u in self._units.items()
        }
        return {"units": units, "newest": self._newest, "rejected": dict(self.rejected)}

    def _set_state(self, d: dict[str, Any]) -> None:
        for name, ud in d["units"].items():
            u = self._units[name]
            u.restored(int(ud["t_last"]), float(ud["interval"]))
            n = u.past_n[0] = len(ud["past_t"])
            u.past_t[:n], u.past[:n] = ud["past_t"], np.array(ud["past"]).reshape(n, 3)
            u.held = deque(msgspec.json.decode(x, type=ImuSample if k == "sample" else ImuBatch)
                           for k, x in ud["held"])  # fmt: skip
            u.held_recv = deque(int(t) for t in ud["held_recv"])
        self._newest = int(d["newest"])
        self._n_held = sum(len(u.held) for u in self._units.values())
        self.rejected.clear()
        self.rejected.update(d["rejected"])


def _held_item(x: ImuSample | ImuBatch) -> list[Any]:
    """A waiting message as snapshot data."""
    return ["sample" if type(x) is ImuSample else "batch", msgspec.json.encode(x).decode()]


class AccelAngleCore(PairedCore):
    """Eq. 3-5 per joint, standalone: the estimation's ``accel`` angles."""

    def __init__(self, name: str, session: Session) -> None:
        super().__init__(name, session, "accel")

    def answer_joint(
        self, j: JointSpec, ts: Times, distal: Columns, proximal: Columns, batch: bool
    ) -> Output:
        c_p, c_d, c_0 = j.c_p, j.c_d, j.c_0
        pairs = list(zip(proximal.tolist(), distal.tolist(), strict=True))
        theta = [m.joint_combination(c_p, p[m.PHI], c_d, d[m.PHI], c_0) for p, d in pairs]
        var = [m.joint_variance(c_p, p[m.VAR], c_d, d[m.VAR]) for p, d in pairs]
        return angles_output(self._keys[j.name], j.name, "accel", ts, theta, var, batch)


class _Params(msgspec.Struct, forbid_unknown_fields=True):
    session: str = ""


def load_session(params: dict[str, Any], ctx: Context) -> Session:
    """The session of a factory's params: ``session`` = a path (relative to the
    dataflow's directory) or an inline table; else the dataflow's SESSION.toml."""
    from pathlib import Path

    from pipeline import session as sess

    ref = params.get("session", "")
    if isinstance(ref, dict):
        return sess.from_dict(ref)
    if ref:
        p = Path(ref)
        if not p.is_absolute():
            p = Path(ctx.base_dir) / p
        return sess.load(p)
    if ctx.session_file:
        return sess.load(ctx.session_file)
    raise ValueError("no session: give params.session (a path or a table) or a SESSION.toml")


def operator_session(params: dict[str, Any], ctx: Context) -> Session:
    """``load_session`` with the operator's site and subject, as the estimation
    takes them: the dataflow says where, the session what."""
    s = load_session(params, ctx)
    if ctx.site and ctx.subject and (ctx.site, ctx.subject) != (s.site, s.subject):
        s = msgspec.structs.replace(s, site=ctx.site, subject=ctx.subject)
    return s


def make(name: str, params: dict[str, Any], ctx: Context) -> Core:
    extra = set(params) - {"session"}
    if extra:
        raise ValueError(f"accel-angle: unknown parameter(s) {sorted(extra)!r}")
    return AccelAngleCore(name, operator_session(params, ctx))
