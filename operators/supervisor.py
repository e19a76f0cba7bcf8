"""The calibration supervisor (the paper's experimental flow, docs/contract.md §1).

A pure core that decides, per joint, whether the camera is present and
trustworthy, and so the filter's mode (``calibrating`` / ``inertial``). The
estimation operator (operators/estimation.py) composes it with the filter, so
the live pipeline and ``jointflow process`` make the same decisions; run alone
it checks frames and answers calibration queries.

Inputs (alone): ``jf/{site}/{subject}/skeleton/{camera}`` SkeletonFrame (fifo),
``jf/{site}/{subject}/alive/{camera_operator}`` (liveliness → Presence), and a
queryable on ``jf/{site}/{subject}/calib/**`` answering the last CalibState of
each joint. Outputs: ``jf/{site}/{subject}/calib/{joint}`` CalibState (b_ω rad/s,
e_θ rad, their variances, mode, last calibration time ns, recalibration flag).

The camera is present for a joint when (all in message time, no wall clock):
its liveliness token is not known to be gone; a frame was captured within
``frame_timeout_ms`` of the latest IMU sample time; and the joint's frames pass
the checks: the skeleton joints' confidence ≥ ``min_confidence``; every segment
length within ``length_tolerance_m`` of the subject's learned length (median of
the first ``length_learn_frames`` frames — a chair taken for a leg changes it);
the filter's innovation test (counted here; after ``max_consecutive_rejects``
refusals in a row with consistent lengths, the filter is re-initialised from
the camera); no unit swap.

Unit swap: while the camera sees the subject, each unit's gyro rotation about
its axis (∫ω dt at the frames' capture times, from the estimation core) is
compared over ``swap_window_s`` with the rotation of every camera segment of
the same limb, both sides: over lags of 0.4 s while the unit moves, the median
of |Δ∫ω − Δφ_segment| against the median |Δ∫ω|. If the configured segment
explains the gyro worse than the camera's noise allows and another segment
explains it at least twice as well (a left/right or thigh/shank swap), the swap
is reported (CalibState.reason, ``recalibration_needed``, the operator's notes)
and the joints of that unit are not fused with the camera; it is cleared when
the configured segment explains the gyro again.

Persistence: the last calibration of each joint, ``{store}/{subject}/{joint}.json``
(CalibState JSON), written atomically (temp file + os.replace) when a joint
leaves ``calibrating``, every 10 s while calibrating, and at close; read on the
first step. Recalibration: once e_θ has converged (σ < 1°) its value is the
reference (taken again when a hinge's θ_a gets a new zero: a fit, or an
initialisation of e_θ from it, ``new_zero``); a later e_θ beyond
``recal_offset_sigma`` random-walk σ (and at least ``recal_offset_min_deg``)
from it, or a loaded calibration's e_θ that far
from the camera's, sets ``recalibration_needed`` (a displaced sensor). In
inertial mode, with b_ω and e_θ held at a calibration, the accelerometer's
pull on θ (the filter's Σ k_θ·y; with ``[filter] method = "vqf"``, for a
joint that is not a hinge, Eq. 3's angle less the rate's integral,
orientation.UnitFront.pull: VQF's angle, and the filter on top, would only
ramp) follows the gyro's bias as it drifts (a ramp) and steps when the
sensor is displaced. The test (method.pull_step) keeps
estimating that residual bias against the accelerometer, e_θ held: the pull
over 12 s is fitted as a ramp plus the gyro's scale error times θ, and the
pull's mean over the 2 s after departing from the fit by more than
``recal_inertial_deg`` + ``recal_inertial_drift_deg_s`` × the time from the
fit's centre (a bias that changed since; the defaults: 1.5 + 0.2 × 7 = 2.9°)
flags a displaced sensor while the camera is away; a hinge's accelerometer
residual (hinge.HingeJoint.along) stepping by more than 10 of its standard
deviations over the same windows does too (a unit turned out of the plane its
hinge was fitted in, which θ_a sees little of). The test runs once 14 s of
inertial mode are in: a displacement sooner goes into the fit unseen. The
windows were chosen on seeds 1-10 of ``jointflow bench supervisor``; a fit
over 6 s (one repetition of sit-to-stand: θ and the ramp confounded) flagged
a clean session of seeds 11-20, so the fit waits for its 12 s
(docs/contract.md §1 gives the figures).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from operators import method
from operators.joints import JointSpec, joint_specs
from operators.kinect_angle import UP, V, body_plane, inclinations, segment_vector
from pipeline import keys
from pipeline.core import Context, Core, Input, Outputs, Presence
from pipeline.messages import CalibState, HingeMounting, SkeletonFrame, decode, encode
from pipeline.session import SEGMENT_JOINTS, Session, limb_of, plane_of, side_of

DEG = math.pi / 180.0
_PERSIST_EVERY_NS = 10_000_000_000
_SWAP_LAG_NS = 400_000_000  # lag of the rotation differences compared
_SWAP_MIN_PAIRS = 10  # moving pairs needed to decide
_SWAP_MIN_MOVE = 5.0 * DEG  # |Δ∫ω − bias·Δt| for a pair to count as moving
# the inertial test (seeds 1-10 of ``jointflow bench supervisor`` chose them):
_RECAL_FIT_NS = 12_000_000_000  # the pull fitted over this (method.pull_step)
_RECAL_NEW_NS = 2_000_000_000  # then its mean over the last 2 s against the fit
_RECAL_SCALE_MAX = 0.1  # the gyro scale error the fit may take (MEMS: a few %)
# a hinge's accelerometer residual a'_p·j_p − a'_d·j_d whose mean over the last
# 2 s departs from the 12 s before by more than this many of their standard
# deviations flags (method.along_step; seeds 1-20 chose it: clean ≤ 2.7, a
# displaced still foot 107-260)
_RECAL_ALONG_SIGMAS = 10.0
# ... and by at least this (m/s²): |g|·sin 2°, a turn below what a strap holds
# to, so that a joint held so still that its residual hardly varies is not
# flagged for a change no sensor turn makes (displaced feet step it 0.86-1.05)
_RECAL_ALONG_MIN = 9.80665 * math.sin(math.radians(2.0))


class JointWatch:
    """What the supervisor knows of one joint."""

    __slots__ = (
        "calib",
        "camera_inited",
        "consecutive_rejects",
        "e_ref",
        "e_ref_ns",
        "e_ref_var",
        "in_along_max",
        "in_max",
        "in_step",
        "in_t",
        "in_win",
        "last_persist_ns",
        "last_publish_ns",
        "mode",
        "reason",
        "recal",
    )

    def __init__(self) -> None:
        self.mode = "inertial"
        self.camera_inited = False
        self.consecutive_rejects = 0
        self.calib: CalibState | None = None
        self.e_ref: float | None = None
        self.e_ref_var = 0.0
        self.e_ref_ns = 0
        self.recal = False
        self.reason = ""
        self.last_persist_ns = 0
        self.last_publish_ns = 0
        # the inertial test on the accelerometer's pull (t = -1: not running): its
        # (t, pull, θ, a hinge's accelerometer residual or NaN) samples, the last
        # step, the largest |step| / limit (1: flag), the residual's likewise
        self.in_t = -1
        self.in_step = self.in_max = self.in_along_max = 0.0
        self.in_win: deque[tuple[int, float, float, float]] = deque()


class Verdict(msgspec.Struct, frozen=True):
    """The supervisor's word on one joint of one frame."""

    joint: str
    ok: bool
    reason: str = ""
    theta: float = 0.0
    r: float = 0.0


class SupervisorCore(Core):
    def __init__(
        self,
        name: str,
        session: Session,
        *,
        store_dir: str | None = None,
        persist: bool = True,
    ) -> None:
        super().__init__(name)
        self.session = session
        self.p = session.supervisor
        self.specs: dict[str, JointSpec] = joint_specs(session)
        self.watch = {j: JointWatch() for j in self.specs}
        self.store = Path(store_dir) / session.subject if (persist and store_dir) else None
        self._timeout_ns = math.floor(self.p.frame_timeout_ms * 1e6)
        self._loaded = False
        self.alive: bool | None = None  # None: no liveliness seen
        self.last_frame_ns: int | None = None
        self.lengths: dict[str, float] = {}
        self._len_buf: dict[str, list[float]] = {}
        # per frame: (capture t_ns, {unit: ∫ω dt}, {segment: camera φ})
        self._swap_buf: deque[tuple[int, dict[str, float], dict[str, float]]] = deque()
        self.swapped: dict[str, str] = {}  # unit -> segment it seems to be on
        #: per unit, how near the swap check came to a report (1: reported; diagnostics)
        self.swap_peak: dict[str, float] = {}
        s = session
        self._calib_keys = {j: keys.calib(s.site, s.subject, j) for j in self.specs}
        # segments the camera is looked at for (joints' own and, for swaps, all in a plane)
        self._unit_seg = {u: v.segment for u, v in session.units.items()}
        self._candidates: dict[str, list[str]] = {
            u: [g for g in SEGMENT_JOINTS if g != "trunk" and limb_of(g) == limb_of(seg)]
            for u, seg in self._unit_seg.items()
        }
        self._swap_segs = sorted({g for c in self._candidates.values() for g in c})
        from operators.kinect_angle import camera_variance, joint_angle, shares_point

        self._joint_angle = joint_angle
        self._cam_var = camera_variance
        self._shares = {j: shares_point(sp) for j, sp in self.specs.items()}

    # --- Core interface (run alone) -------------------------------------------

    def inputs(self) -> Sequence[Input]:
        s = self.session
        ins = [Input(keys.skeleton(s.site, s.subject, self.p.camera or "*"), SkeletonFrame)]
        if self.p.camera_operator:
            ins.append(
                Input(keys.alive(s.site, s.subject, self.p.camera_operator), kind="liveliness")
            )
        ins.append(Input(keys.prefix(s.site, s.subject) + "/calib/**", kind="query"))
        return ins

    def outputs(self) -> Sequence[str]:
        return list(self._calib_keys.values())

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if isinstance(msg, Presence):
            self.presence(msg)
        elif isinstance(msg, SkeletonFrame):
            self.frame(msg, {})
        elif isinstance(msg, CalibState):
            self.adopt(msg)
        return ()

    def answer(self, selector: str) -> Outputs:
        out = []
        for j, w in self.watch.items():
            if w.calib is not None and keys.intersects(selector, self._calib_keys[j]):
                out.append((self._calib_keys[j], w.calib))
        return out

    def snapshot(self) -> bytes:
        d = {
            "alive": self.alive,
            "last_frame_ns": self.last_frame_ns,
            "lengths": self.lengths,
            "len_buf": self._len_buf,
            "swapped": self.swapped,
            "watch": {
                j: {
                    "mode": w.mode,
                    "camera_inited": w.camera_inited,
                    "rejects": w.consecutive_rejects,
                    "calib": None if w.calib is None else msgspec.to_builtins(w.calib),
                    "e_ref": w.e_ref,
                    "e_ref_var": w.e_ref_var,
                    "e_ref_ns": w.e_ref_ns,
                    "recal": w.recal,
                    "reason": w.reason,
                    "persist": w.last_persist_ns,
                    "publish": w.last_publish_ns,
                    "inertial": [
                        w.in_t,
                        w.in_step,
                        w.in_max,
                        [list(x) for x in w.in_win],
                        w.in_along_max,
                    ],
                }
                for j, w in self.watch.items()
            },
            "swap_buf": [list(e) for e in self._swap_buf],
            "loaded": self._loaded,
        }
        return msgspec.json.encode(d)

    def restore(self, state: bytes) -> None:
        d = msgspec.json.decode(state)
        self.alive = d["alive"]
        self.last_frame_ns = d["last_frame_ns"]
        self.lengths = d["lengths"]
        self._len_buf = d["len_buf"]
        self.swapped = d["swapped"]
        self._loaded = d["loaded"]
        for j, wd in d["watch"].items():
            w = self.watch[j]
            w.mode = wd["mode"]
            w.camera_inited = wd["camera_inited"]
            w.consecutive_rejects = wd["rejects"]
            w.calib = None if wd["calib"] is None else msgspec.convert(wd["calib"], CalibState)
            w.e_ref, w.e_ref_var, w.e_ref_ns = wd["e_ref"], wd["e_ref_var"], wd["e_ref_ns"]
            w.recal, w.reason = wd["recal"], wd["reason"]
            w.last_persist_ns, w.last_publish_ns = wd["persist"], wd["publish"]
            it, step, most, win, *along = wd.get("inertial", [-1, 0.0, 0.0, []])
            w.in_t, w.in_step, w.in_max = int(it), float(step), float(most)
            w.in_along_max = float(along[0]) if along else 0.0
            w.in_win = deque(  # (a NaN residual, no hinge, is JSON's null)
                (int(x[0]), float(x[1]), float(x[2]), math.nan if x[3:4] in ([], [None]) else x[3])
                for x in win
            )
        self._swap_buf = deque(
            (int(t), {k: float(x) for k, x in th.items()}, {k: float(x) for k, x in ph.items()})
            for t, th, ph in d["swap_buf"]
        )

    # --- decisions -------------------------------------------------------------

    def presence(self, p: Presence) -> None:
        self.alive = p.alive

    def camera_present(self, now_ns: int) -> bool:
        return now_ns <= method.present_until(self.last_frame_ns, self.alive, self._timeout_ns)

    def trusted(self, joint: str) -> bool:
        """The camera may calibrate this joint: none of its units seems swapped."""
        spec = self.specs[joint]
        return spec.distal not in self.swapped and not (
            spec.proximal and spec.proximal in self.swapped
        )

    def mode_for(self, joint: str, now_ns: int) -> str:
        if self.camera_present(now_ns) and self.trusted(joint):
            return "calibrating"
        return "inertial"

    def frame(self, f: SkeletonFrame, unit_theta: dict[str, float]) -> list[Verdict]:
        """Check one frame: a verdict per joint (the camera angle and its r when ok).
        ``unit_theta``: each unit's ∫ω dt about its axis at the capture time (rad;
        the estimation core's), for the swap check; {} skips it."""
        if self.p.camera and f.camera != self.p.camera:
            self.rejected["other_camera"] += 1
            return []
        if self.last_frame_ns is None or f.t_ns > self.last_frame_ns:
            self.last_frame_ns = f.t_ns
        joints, conf, least = f.joints, f.confidence, self.p.min_confidence
        plane = body_plane(joints, UP)
        # the segments the camera tracks: an untracked joint (the far leg side-on,
        # confidence 0) stands at the tracker's guess, so neither a length nor a
        # swap can be judged from it
        seen: dict[str, float] = {}
        for seg, (a, b) in SEGMENT_JOINTS.items():
            if a in joints and b in joints and min(conf.get(a, 1.0), conf.get(b, 1.0)) >= least:
                v = segment_vector(joints, seg)
                if v is not None:
                    seen[seg] = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        self._learn_lengths(seen)
        if self.p.swap_check and plane is not None and unit_theta:
            self._swap_observe(f.t_ns, joints, plane, unit_theta, seen)
        out = []
        fp = self.session.filter
        for jn, spec in self.specs.items():
            res = self._joint_angle(spec, joints, plane)
            if isinstance(res, str):
                out.append(Verdict(jn, False, res))
                continue
            bad = self._check(spec, joints, res.lengths, f.confidence)
            if bad:
                out.append(Verdict(jn, False, bad, res.theta))
                continue
            if fp.r_camera > 0.0:
                r = fp.r_camera
            else:
                ls = [self.lengths.get(s, L) for s, L in res.lengths.items()]
                lp = ls[1] if len(ls) > 1 else 0.0
                r = self._cam_var(fp.camera_sigma_m, lp, ls[0], self._shares[jn])
            out.append(Verdict(jn, True, "", res.theta, r))
        return out

    def _check(
        self,
        spec: JointSpec,
        joints: dict[str, V],
        lengths: dict[str, float],
        conf: dict[str, float],
    ) -> str:
        for seg in lengths:
            for jp in SEGMENT_JOINTS[seg]:
                if conf.get(jp, 1.0) < self.p.min_confidence:
                    return "low_confidence"
        for seg, L in lengths.items():
            ref = self.lengths.get(seg)
            if ref is None:
                return "learning_lengths"
            if not method.length_ok(L, ref, self.p.length_tolerance_m):
                return "segment_length"
        for u in (spec.distal, spec.proximal):
            if u and u in self.swapped:
                return "unit_swap"
        return ""

    def _learn_lengths(self, seen: dict[str, float]) -> None:
        n = self.p.length_learn_frames
        for seg, L in seen.items():
            if seg in self.lengths:
                continue
            buf = self._len_buf.setdefault(seg, [])
            buf.append(L)
            if len(buf) >= n:
                srt = sorted(buf)
                self.lengths[seg] = srt[len(srt) // 2]
                del self._len_buf[seg]

    def _swap_observe(
        self,
        t_ns: int,
        joints: dict[str, V],
        plane: Any,
        unit_theta: dict[str, float],
        seen: dict[str, float],
    ) -> None:
        tol = self.p.length_tolerance_m
        segs: list[str] = []
        vectors: list[V] = []
        normals: list[V] = []
        for seg in self._swap_segs:
            L, ref = seen.get(seg), self.lengths.get(seg)
            if L is None or ref is None or not method.length_ok(L, ref, tol):
                continue  # not seen, lengths not learned yet, or a gross error
            v = segment_vector(joints, seg)
            if v is None:
                continue
            segs.append(seg)
            vectors.append(v)
            normals.append(plane.normal(plane_of(seg), side_of(seg)))
        if not segs:
            return
        # φ of each segment: Eq. 1 from "down" to it in its plane of motion
        incl = inclinations(np.array(vectors), np.array(normals), UP)
        phis = {seg: phi for seg, phi in zip(segs, incl.tolist(), strict=True) if phi == phi}
        if not phis:
            return
        buf = self._swap_buf
        buf.append((t_ns, dict(unit_theta), phis))
        lim = t_ns - int(self.p.swap_window_s * 1e9)
        while buf and buf[0][0] < lim:
            buf.popleft()
        if len(buf) >= 30 and len(buf) % 15 == 0:
            pairs = self._swap_pairs()
            for u in self._unit_seg:
                self._swap_decide(u, pairs)

    def _swap_pairs(self) -> list[tuple[int, int]]:
        """(a, b) frame indices of the buffer with t_b − t_a just over the lag."""
        buf = self._swap_buf
        out = []
        a = 0
        for b in range(len(buf)):
            tb = buf[b][0]
            if tb - buf[0][0] < _SWAP_LAG_NS:
                continue
            while a + 1 < b and tb - buf[a + 1][0] >= _SWAP_LAG_NS:
                a += 1
            out.append((a, b))
        return out

    def _swap_decide(self, u: str, pairs: list[tuple[int, int]]) -> None:
        buf = self._swap_buf
        own: str = self._unit_seg[u]
        cands = self._candidates[u]
        rows = []  # per pair: Δt s, Δ∫ω, then Δφ of each candidate (NaN: not seen)
        for a, b in pairs:
            ta, tb = buf[a][1].get(u), buf[b][1].get(u)
            if ta is None or tb is None:
                continue
            pa, pb = buf[a][2], buf[b][2]
            phis = [pb[g] - pa[g] if g in pa and g in pb else math.nan for g in cands]
            rows.append([(buf[b][0] - buf[a][0]) * 1e-9, tb - ta, *phis])
        if len(rows) < _SWAP_MIN_PAIRS:
            return
        arr = np.array(rows)
        dt, d_unit = arr[:, 0], arr[:, 1]
        # the unit moves where Δ∫ω departs from its median rate × Δt: a constant
        # gyro bias (15-20 °/s on an MPU-6050) moves every Δ∫ω alike
        motion = np.abs(d_unit - float(np.median(d_unit / dt)) * dt)
        moving = motion >= _SWAP_MIN_MOVE
        if np.count_nonzero(moving) < _SWAP_MIN_PAIRS:
            return
        move = float(np.median(motion[moving]))

        def residual(g: str, sign: float) -> tuple[float, float] | None:
            """(residual, the segment's own motion) on the moving pairs"""
            d_seg = arr[:, 2 + cands.index(g)]
            r = method.swap_residual(d_unit, sign * d_seg, dt, moving, _SWAP_MIN_PAIRS)
            if r is None:
                return None
            return r, float(np.nanmedian(np.abs(d_seg[moving])))

        mine = residual(own, 1.0)
        if mine is None:
            return
        r_own = mine[0]
        # what the camera's noise alone gives on the configured segment: Δφ has
        # σ = 2σ_cam/L (two points, two frames); its median |·| is 0.674 σ
        L = self.lengths.get(own, 0.4)
        noise = 0.674 * 2.0 * self.session.filter.camera_sigma_m / max(L, 0.05)
        lim = 2.5 * noise + 0.15 * move
        best, r_best = own, r_own
        for g in cands:
            if g == own:
                continue
            for sign in (1.0, -1.0):
                other = residual(g, sign)
                # a segment that stands still cannot be where a moving unit is (the
                # foot flat in a squat); prefer the configured side on a near tie
                if other is None or other[1] < 0.5 * move:
                    continue
                r = other[0]
                same_side = side_of(g) == side_of(own)
                if r < 0.9 * r_best or (same_side and r < r_best):
                    best, r_best = g, r
        if best != own:  # how near a report (both above 1: reported), diagnostics
            near = min(r_own / lim, 0.5 * r_own / max(r_best, 1e-9))
            self.swap_peak[u] = max(self.swap_peak.get(u, 0.0), near)
        consistent = r_own <= lim
        if not consistent and best != own and r_best < 0.5 * r_own:
            if self.swapped.get(u) != best:
                self.swapped[u] = best
                self.rejected["unit_swap"] += 1
                for j, sp in self.specs.items():
                    if u in (sp.distal, sp.proximal):
                        w = self.watch[j]
                        w.recal = True
                        w.reason = (
                            f"unit {u} seems to be on {best}, not {own} (its gyro follows "
                            f"{best}'s camera rotation within {math.degrees(r_best):.1f} deg, "
                            f"{own}'s within {math.degrees(r_own):.1f}, each with the "
                            f"gyro's own bias taken off)"
                        )
        elif consistent and u in self.swapped:
            del self.swapped[u]

    def new_zero(self, joint: str) -> None:
        """The joint's accelerometer angle has a new zero (its hinge fitted
        again, or the filter initialised with e_θ from it): e_θ is learned
        again, and its reference taken again once it has converged."""
        self.watch[joint].e_ref = None

    def flag(self, joint: str, reason: str) -> None:
        """``recalibration_needed`` for ``joint`` (the first reason stays)."""
        w = self.watch[joint]
        if not w.recal:
            w.recal, w.reason = True, reason

    def camera_result(self, joint: str, result: str, lengths_ok: bool = True) -> bool:
        """The filter's answer to a verdict; True: re-initialise θ from the camera."""
        w = self.watch[joint]
        if result == "rejected":
            self.rejected["innovation"] += 1
            w.consecutive_rejects += 1
            if method.reinitialise(
                w.consecutive_rejects, self.p.max_consecutive_rejects, lengths_ok
            ):
                w.consecutive_rejects = 0
                return True
        elif result == "fused":
            w.consecutive_rejects = 0
        return False

    # --- calibration state ------------------------------------------------------

    def initial_calibration(self, joint: str) -> CalibState | None:
        self._load()
        return self.watch[joint].calib

    def adopt(self, c: CalibState) -> None:
        """A calibration from elsewhere (a startup query): kept if newer."""
        if c.joint not in self.watch or c.subject != self.session.subject:
            return
        w = self.watch[c.joint]
        if w.mode == "calibrating":
            return
        if w.calib is None or c.last_calibrated_ns > w.calib.last_calibrated_ns:
            w.calib = c

    def _load(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        if self.store is None:
            return
        for j, w in self.watch.items():
            p = self.store / f"{j}.json"
            try:
                c = decode(CalibState, p.read_bytes())
            except (OSError, msgspec.DecodeError):
                continue
            if w.calib is None or c.last_calibrated_ns > w.calib.last_calibrated_ns:
                w.calib = c
                w.e_ref, w.e_ref_var, w.e_ref_ns = c.accel_offset_rad, c.accel_offset_var, c.t_ns
                if c.recalibration_needed:  # a restart does not make the sensor right
                    w.recal, w.reason = True, c.reason

    def _persist(self, c: CalibState) -> None:
        if self.store is None:
            return
        self.store.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=self.store, prefix=f".{c.joint}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(encode(c))
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.store / f"{c.joint}.json")
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def update(
        self,
        joint: str,
        t_ns: int,
        mode: str,
        x: tuple[float, float, float],
        p_bb: float,
        p_ee: float,
        *,
        force: bool = False,
        pull: float | None = None,
        along: float = math.nan,
        hinge: HingeMounting | None = None,
    ) -> CalibState | None:
        """After a filter step: the CalibState to publish on calib/{joint}, when
        the mode changed, the period passed, or ``force``; persists it. ``pull``:
        the filter's accumulated accelerometer pull on θ (the inertial test);
        ``along``: a hinge's accelerometer residual (hinge.HingeJoint.along);
        ``hinge``: a hinge's mounting as θ_a is measured (what e_θ is against)."""
        w = self.watch[joint]
        changed = mode != w.mode
        leaving = changed and w.mode == "calibrating"
        w.mode = mode
        if pull is not None:
            self._inertial_test(w, t_ns, mode, pull, x[0], changed, along)
        if mode == "calibrating":
            fp = self.session.filter
            if w.e_ref is None:
                if p_ee < (1.0 * DEG) ** 2:
                    w.e_ref, w.e_ref_var, w.e_ref_ns = x[2], p_ee, t_ns
            elif p_ee < (1.0 * DEG) ** 2:
                moved, lim = method.offset_moved(
                    x[2],
                    w.e_ref,
                    var=p_ee,
                    ref_var=w.e_ref_var,
                    q_e=fp.q_e,
                    dt_s=max(0.0, (t_ns - w.e_ref_ns) * 1e-9),
                    n_sigma=self.p.recal_offset_sigma,
                    min_rad=self.p.recal_offset_min_deg * DEG,
                )
                if moved and not w.recal:
                    w.recal = True
                    w.reason = (
                        f"accelerometer offset moved {math.degrees(x[2] - w.e_ref):+.1f} deg "
                        f"(limit {math.degrees(lim):.1f}): a displaced sensor?"
                    )
        if w.recal and w.calib is not None and not w.calib.recalibration_needed:
            # flagged (in inertial mode, say): into the file now, for a restart
            w.calib = msgspec.structs.replace(w.calib, recalibration_needed=True, reason=w.reason)
            self._persist(w.calib)
        period = self.p.publish_period_ms * 1e6
        if not (changed or force or t_ns - w.last_publish_ns >= period):
            return None
        w.last_publish_ns = t_ns
        last_cal = t_ns if mode == "calibrating" else (w.calib.last_calibrated_ns if w.calib else 0)
        c = CalibState(
            t_ns=t_ns,
            subject=self.session.subject,
            joint=joint,
            mode="calibrating" if mode == "calibrating" else "inertial",
            gyro_bias_rad_s=x[1],
            gyro_bias_var=p_bb,
            accel_offset_rad=x[2],
            accel_offset_var=p_ee,
            last_calibrated_ns=last_cal,
            site=self.session.site,
            recalibration_needed=w.recal,
            reason=w.reason,
            hinge=msgspec.UNSET if hinge is None else hinge,
        )
        if mode == "calibrating" or leaving:
            w.calib = c
        if w.calib is not None and (
            leaving
            or force
            or (mode == "calibrating" and t_ns - w.last_persist_ns >= _PERSIST_EVERY_NS)
        ):
            w.last_persist_ns = t_ns
            self._persist(w.calib)
        return c

    def _inertial_test(
        self,
        w: JointWatch,
        t_ns: int,
        mode: str,
        pull: float,
        theta: float,
        changed: bool,
        along: float = math.nan,
    ) -> None:
        """The step test on the accelerometer's pull while b_ω and e_θ are held
        at a calibration (see the module docstring; method.pull_step)."""
        calibrated = w.calib is not None and w.calib.last_calibrated_ns > 0
        if mode == "calibrating" or not self.p.recal_inertial or not calibrated:
            w.in_t = -1
            return
        if w.in_t < 0 or changed or t_ns <= w.in_t:
            w.in_win.clear()
        w.in_t = t_ns
        win = w.in_win
        win.append((t_ns, pull, theta, along))
        while win[0][0] < t_ns - _RECAL_FIT_NS - _RECAL_NEW_NS:
            win.popleft()
        split = t_ns - _RECAL_NEW_NS
        if win[0][0] > split - _RECAL_FIT_NS + self.p.publish_period_ms * 1e6:
            return  # the fit's window not full yet (a sample every publish period)
        ts, pulls, thetas, alongs = (np.array(c) for c in zip(*win, strict=True))
        step, bias, lag = method.pull_step(
            (ts - split) * 1e-9, pulls, thetas, 0.0, _RECAL_SCALE_MAX
        )
        # a bias that changed by up to the drift allowance since the fit's centre
        allow = self.p.recal_inertial_drift_deg_s * DEG * lag
        limit = self.p.recal_inertial_deg * DEG
        w.in_step = step
        w.in_max = max(w.in_max, abs(step) / (allow + limit))
        if method.pull_moved(step, allowance=allow, limit=limit) and not w.recal:
            w.recal = True
            w.reason = (
                f"inertial mode: the accelerometer's pull on the angle stepped "
                f"{math.degrees(step):+.1f} deg in {_RECAL_NEW_NS * 1e-9:g} s against the gyro "
                f"(its residual bias {math.degrees(bias):+.2f} deg/s taken off; limit "
                f"{math.degrees(limit + allow):.1f}): a displaced sensor?"
            )
        if np.isnan(alongs).any():
            return
        moved, sd = method.along_step((ts - split) * 1e-9, alongs, 0.0)
        sigmas = abs(moved) / max(sd, 1e-9)
        w.in_along_max = max(w.in_along_max, sigmas / _RECAL_ALONG_SIGMAS)
        if sigmas > _RECAL_ALONG_SIGMAS and abs(moved) > _RECAL_ALONG_MIN and not w.recal:
            w.recal = True
            w.reason = (
                f"inertial mode: the hinge's accelerometer residual stepped "
                f"{moved:+.2f} m/s² in {_RECAL_NEW_NS * 1e-9:g} s, {sigmas:.0f} times its "
                f"spread (limit {_RECAL_ALONG_SIGMAS:g}): a sensor turned on its segment?"
            )


def make(name: str, params: dict[str, Any], ctx: Context) -> Core:
    from operators.accel_angle import load_session

    extra = set(params) - {"session", "persist"}
    if extra:
        raise ValueError(f"supervisor: unknown parameter(s) {sorted(extra)!r}")
    s = load_session(params, ctx)
    store = s.supervisor.store_dir or os.path.join(ctx.state_dir, "calib")
    return SupervisorCore(name, s, store_dir=store, persist=bool(params.get("persist", True)))
