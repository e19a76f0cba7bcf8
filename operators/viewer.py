"""Viewer: a rerun sink for the live bus or a recording (``jointflow view``).

Input keys (all newest-wins, ``queue="latest"``: a slow viewer drops
intermediate messages, counted by the adapter, and never holds up the
estimation):

- ``jf/{site}/{subject}/angle/{joint}/{source}`` (JointAngle, rad, var rad²);
- ``jf/{site}/{subject}/truth/{joint}`` (JointAngle, rad), simulated sessions;
- ``jf/{site}/{subject}/calib/{joint}`` (CalibState: mode, b_ω rad/s, e_θ rad);
- ``jf/{site}/{subject}/skeleton/{camera}`` (SkeletonFrame, metres, camera frame);
- ``jf/{site}/{subject}/diag/{operator}/filter/{joint}`` (FilterDiag: rejected
  corrections become events on the timeline);
- the batch keys of these, ``angle/{joint}/{source}/batch``, ``truth/{joint}/batch``
  (JointAngleBatch) and ``diag/{operator}/filter/{joint}/batch`` (FilterDiagBatch),
  docs/deviations.md item 9: every sample shown on the per-sample key's entities,
  as its per-sample message would be, column by column. Newest-wins per batch
  key too: a superseded batch is all its samples missing (a gap in that curve).

Output: no keys; a rerun recording (spawned viewer, ``--connect URL`` or
``--save FILE.rrd``). Zenoh keys are rerun entity paths:

- ``{key of angle}``: the angle in degrees (gyro Eq. 2, accel Eq. 3, camera
  Eq. 1, fused KF), ``.../fused/plus_2sigma`` and ``.../fused/minus_2sigma`` the
  ±2σ band of the fused estimate where it carries a variance;
- ``{key of truth}``: the truth in degrees;
- ``{key of calib}/gyro_bias_deg_s``, ``/accel_offset_deg``, ``/calibrating``
  (1 calibrating, 0 inertial), ``/events`` (mode changes, rejected frames);
- ``{key of skeleton}``: the joints as keypoints, the bones from an annotation
  context logged once as static; ``.../present`` camera presence (1/0) and
  ``.../events``; ``.../inertial``: the limbs as the inertial estimate places
  them (from the camera's hip and shoulder, with the camera's segment
  lengths, and the fused angles at the frame's capture time), so that a wrong
  estimate shows against the camera's skeleton.

One timeline, ``time``, the messages' ``t_ns`` (the deployment's shared clock).
Logging is batched with ``send_columns``, never one call per sample: once
per view relay frame (250 ms), or every ``flush_ms`` of data time on the
direct inputs and from a recording, and on a tick when the data stopped for
``flush_ms``. Each call costs ~0.1 ms whatever its rows, so the flushes are
the viewer's main cost. The core's own buffer is bounded by
``max_pending_rows`` (reaching it forces a flush). ``notes()`` gives the
buffer depth, its high water, the flushes and their cost.
"""

from __future__ import annotations

import argparse
import bisect
import logging
import math
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import numpy.typing as npt

from operators.viewrelay import ReceivedFrame, view_key
from pipeline import cpus
from pipeline.core import Context, Core, Input, Outputs
from pipeline.messages import (
    BATCH_FOR,
    BATCH_OF,
    SKELETON_JOINTS,
    CalibState,
    FilterDiag,
    FilterDiagBatch,
    JointAngle,
    JointAngleBatch,
    SkeletonFrame,
    decoder,
)
from pipeline.up import free_loopback_port

log = logging.getLogger(__name__)

TIMELINE = "time"
KINECT_JOINTS = SKELETON_JOINTS
_JID = {n: i for i, n in enumerate(KINECT_JOINTS)}
BONES = [
    (a, b)
    for a, b in (
        ("hip_center", "spine"),
        ("spine", "shoulder_center"),
        ("shoulder_center", "head"),
        ("shoulder_center", "shoulder_left"),
        ("shoulder_left", "elbow_left"),
        ("elbow_left", "wrist_left"),
        ("wrist_left", "hand_left"),
        ("shoulder_center", "shoulder_right"),
        ("shoulder_right", "elbow_right"),
        ("elbow_right", "wrist_right"),
        ("wrist_right", "hand_right"),
        ("hip_center", "hip_left"),
        ("hip_left", "knee_left"),
        ("knee_left", "ankle_left"),
        ("ankle_left", "foot_left"),
        ("hip_center", "hip_right"),
        ("hip_right", "knee_right"),
        ("knee_right", "ankle_right"),
        ("ankle_right", "foot_right"),
    )
]
COLORS: dict[str, tuple[int, int, int]] = {
    "gyro": (44, 160, 44),
    "accel": (214, 39, 40),
    "camera": (30, 30, 30),
    "fused": (31, 119, 180),
    "band": (120, 170, 215),
    "truth": (150, 150, 150),
    "inertial": (31, 119, 220),
    "bias": (44, 160, 44),
    "offset": (214, 39, 40),
    "mode": (230, 170, 20),
}
LIVE_FLUSH_MS = 250.0  # a quarter-second refresh; a flush costs ~0.1 ms a curve (one call each)
FILE_FLUSH_MS = 2000.0  # from a recording nothing waits: bigger batches, fewer calls
HISTORY = 4096  # fused samples kept per joint to place limbs at a frame's capture time


class ViewerParams(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Parameters of the viewer core (dataflow ``params`` or command line)."""

    site: str = "*"
    subject: str = "*"
    flush_ms: float = LIVE_FLUSH_MS
    max_pending_rows: int = 50_000
    presence_timeout_s: float = 0.5
    band_sigma: float = 2.0
    skeleton: bool = True
    #: live: the name of the view relay (operators/viewrelay.py) whose frames to
    #: take instead of subscribing to the full-rate keys
    relay: str | None = None
    save: str | None = None
    connect: str | None = None

    def __post_init__(self) -> None:
        if not 1.0 <= self.flush_ms <= 10_000.0:
            raise ValueError(f"flush_ms must be in 1..10000, got {self.flush_ms!r}")
        if self.max_pending_rows < 100:
            raise ValueError(f"max_pending_rows must be >= 100, got {self.max_pending_rows!r}")
        if not self.presence_timeout_s > 0:
            raise ValueError(f"presence_timeout_s must be > 0, got {self.presence_timeout_s!r}")
        if self.save is not None and self.connect is not None:
            raise ValueError("give save or connect, not both")


# -- where the limbs are, by the inertial estimate ----------------------------------------


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else None


@dataclass(frozen=True)
class BodyFrame:
    """Up, lateral (towards the subject's right) and anterior directions of a
    skeleton, in the camera frame."""

    up: npt.NDArray[np.float64]
    right: npt.NDArray[np.float64]
    forward: npt.NDArray[np.float64]

    @classmethod
    def of(cls, j: dict[str, np.ndarray]) -> BodyFrame | None:
        up = None
        if "shoulder_center" in j and "hip_center" in j:
            up = _unit(j["shoulder_center"] - j["hip_center"])
        if up is None:
            return None
        right = None
        for a, b in (("hip_left", "hip_right"), ("shoulder_left", "shoulder_right")):
            if a in j and b in j:
                r = j[b] - j[a]
                right = _unit(r - np.dot(r, up) * up)
                if right is not None:
                    break
        if right is None:
            return None
        return cls(up, right, np.cross(up, right))

    def sagittal(self, phi: float) -> npt.NDArray[np.float64]:
        """Direction at inclination φ from the downward vertical, positive anterior."""
        return math.cos(phi) * -self.up + math.sin(phi) * self.forward

    def frontal(self, phi: float, side: str) -> npt.NDArray[np.float64]:
        """Direction at φ from the downward vertical, positive lateral (away from the body)."""
        lateral = self.right if side == "right" else -self.right
        return math.cos(phi) * -self.up + math.sin(phi) * lateral

    def inclination(self, d: np.ndarray) -> float:
        return math.atan2(float(np.dot(d, self.forward)), float(np.dot(d, -self.up)))


def inertial_limbs(
    joints: dict[str, np.ndarray], angles: dict[str, float]
) -> list[list[np.ndarray]]:
    """Line strips of the limbs placed by joint angles (rad, docs/contract.md §1 conventions).

    Knee = φ_thigh − φ_shank, ankle = φ_foot − φ_shank − 90°, shoulder abduction
    = φ_upper_arm (upright trunk). The thigh is the camera's (or, with a
    ``thigh_{side}_incl`` angle, placed from the camera's hip by it); the shank
    hangs from its end by the knee angle, the foot from the shank's end by the
    ankle angle; the upper arm hangs from the camera's shoulder. Segment
    lengths are the camera's.
    """
    body = BodyFrame.of(joints)
    if body is None:
        return []
    strips: list[list[np.ndarray]] = []
    for side in ("left", "right"):
        hip, knee, ankle, foot = (
            joints.get(f"{n}_{side}") for n in ("hip", "knee", "ankle", "foot")
        )
        k = angles.get(f"knee_{side}")
        a = angles.get(f"ankle_{side}")
        thigh_incl = angles.get(f"thigh_{side}_incl")
        if (
            hip is not None
            and knee is not None
            and ankle is not None
            and (k is not None or a is not None or thigh_incl is not None)
        ):
            l_thigh = float(np.linalg.norm(knee - hip))
            l_shank = float(np.linalg.norm(ankle - knee))
            phi_thigh = body.inclination(knee - hip) if thigh_incl is None else thigh_incl
            knee_est = hip + l_thigh * body.sagittal(phi_thigh)
            strip = [hip, knee_est]
            if k is not None:
                phi_shank = phi_thigh - k
                ankle_est = knee_est + l_shank * body.sagittal(phi_shank)
                strip.append(ankle_est)
            else:
                phi_shank = body.inclination(ankle - knee)
                ankle_est = ankle
            if a is not None and foot is not None:
                l_foot = float(np.linalg.norm(foot - ankle))
                if k is None:
                    strip = [ankle]
                strip.append(ankle_est + l_foot * body.sagittal(a + phi_shank + math.pi / 2))
            if len(strip) > 1:
                strips.append(strip)
        sh, el = joints.get(f"shoulder_{side}"), joints.get(f"elbow_{side}")
        s = angles.get(f"shoulder_abduction_{side}")
        if s is not None and sh is not None and el is not None:
            l_arm = float(np.linalg.norm(el - sh))
            strips.append([sh, sh + l_arm * body.frontal(s, side)])
    return strips


# -- column buffers -----------------------------------------------------------------------


@dataclass
class _Scalars:
    t: list[int] = field(default_factory=list)
    v: list[float] = field(default_factory=list)


@dataclass
class _Texts:
    t: list[int] = field(default_factory=list)
    text: list[str] = field(default_factory=list)
    level: list[str] = field(default_factory=list)


@dataclass
class _Frames:
    t: list[int] = field(default_factory=list)
    positions: list[np.ndarray] = field(default_factory=list)
    ids: list[list[int]] = field(default_factory=list)
    strips_t: list[int] = field(default_factory=list)
    strips: list[list[list[np.ndarray]]] = field(default_factory=list)


@dataclass
class _Camera:
    last_t: int = 0
    present: bool = False


StreamFactory = Callable[[], Any]  # () -> rr.RecordingStream


class ViewerCore(Core):
    """The viewer as a pure-ish core: ``step`` buffers, ``flush`` sends columns."""

    tick_period_s = 0.1

    def __init__(self, name: str, params: ViewerParams, stream: StreamFactory) -> None:
        super().__init__(name)
        self.params = params
        self._open_stream = stream
        self._rec: Any = None
        self._flush_ns = int(params.flush_ms * 1e6)
        self._scalars: dict[str, _Scalars] = defaultdict(_Scalars)
        self._texts: dict[str, _Texts] = defaultdict(_Texts)
        self._frames: dict[str, _Frames] = defaultdict(_Frames)
        self._styled: set[str] = set()
        self._cameras: dict[str, _Camera] = defaultdict(_Camera)
        self._modes: dict[str, bool] = {}
        self._history: dict[tuple[str, str], deque[tuple[int, float]]] = {}
        self._joints: set[tuple[str, str]] = set()  # (prefix, joint)
        self._camera_keys: set[str] = set()
        self._blueprint_sent: tuple[frozenset[tuple[str, str]], frozenset[str]] | None = None
        self._last_flush_t = 0  # data time
        self._flushed_at = 0  # time.monotonic_ns()
        self._latest_t = 0
        self.pending = 0
        self.pending_high_water = 0
        self.received = 0  # per-sample messages: a batch counts its samples
        self.batches = 0
        self.rows_sent = 0
        self.flushes = 0
        self.flush_s_total = 0.0
        self.flush_s_max = 0.0
        self.step_s_total = 0.0
        self.frames = 0
        self._frame_seqs: dict[str, tuple[int, int]] = {}  # relay's key -> (first, last) seq
        self.relay_saturated = 0

    # -- the core interface ------------------------------------------------------------------

    def inputs(self) -> Sequence[Input]:
        root = f"jf/{self.params.site}/{self.params.subject}"
        if (relay := self.params.relay) is not None:
            # One frame per relay tick; a viewer that falls behind skips whole
            # frames (counted as superseded) and never holds up the relay.
            # Slot by slot (operators/viewrelay.py): up to 8 frames wait while the
            # viewer is held up, bounded, before one is superseded. One relay by
            # name: two relays of a subject would each carry every sample.
            frames = view_key(self.params.site, self.params.subject, relay)
            return (Input(frames, ReceivedFrame, queue="latest", max_bytes=1 << 24),)
        # The batch keys (docs/deviations.md item 9) are newest-wins too: a
        # superseded batch is all its samples missing from that curve (10 ms
        # of it at --batch-ms 10), counted once as superseded. A lossless
        # (fifo) input would let a slow viewer's queue grow without bound;
        # the relay above is the path that loses nothing.
        return (
            Input(f"{root}/angle/*/*", JointAngle, queue="latest"),
            Input(f"{root}/truth/*", JointAngle, queue="latest"),
            Input(f"{root}/calib/*", CalibState, queue="latest"),
            Input(f"{root}/skeleton/*", SkeletonFrame, queue="latest"),
            Input(f"{root}/diag/*/filter/*", FilterDiag, queue="latest"),
            Input(f"{root}/angle/*/*/batch", JointAngleBatch, queue="latest", optional=True),
            Input(f"{root}/truth/*/batch", JointAngleBatch, queue="latest", optional=True),
            Input(f"{root}/diag/*/filter/*/batch", FilterDiagBatch, queue="latest", optional=True),
        )

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        if isinstance(msg, ReceivedFrame):
            # One frame, one flush: a relay's frame is already a batch (250 ms).
            self._frame(key.rsplit("/", 1)[0], msg, recv_ns)
            self.flush()
            return ()
        self._step(key, msg, recv_ns)
        if self._latest_t - self._last_flush_t >= self._flush_ns:
            self.flush()
        return ()

    def _frame(self, relay: str, frame: ReceivedFrame, recv_ns: int) -> None:
        """A relay's frame: its samples, shown as the direct inputs would show
        them, angles first so that a skeleton in the same frame finds them.
        Each key's samples are one JSON array, decoded in one call; the angles
        and corrections go into the columns without a ``_step`` per sample."""
        self.frames += 1
        first, last = self._frame_seqs.get(relay, (frame.seq, frame.seq))
        self._frame_seqs[relay] = (min(first, frame.seq), max(last, frame.seq))
        self.relay_saturated = max(self.relay_saturated, frame.saturated)
        for key in sorted(frame.samples, key=_frame_order):
            msg_type = _type_of(key)
            if msg_type is None:
                self.rejected["not a viewed key"] += 1
                continue
            msgs = self._decode_all(msg_type, frame.samples[key])
            if not msgs:
                continue
            started = time.perf_counter()
            parts = key.split("/")
            if msg_type is JointAngle and (
                parts[-1] != "fused" or all(m.var_rad2 is not msgspec.UNSET for m in msgs)
            ):
                ts = [m.t_ns for m in msgs]
                angles = [m.angle_rad for m in msgs]
                variances = [m.var_rad2 for m in msgs] if parts[-1] == "fused" else []
                self._angle_columns(key, parts, msgs[0].joint, ts, angles, variances)
            elif msg_type is FilterDiag:
                for m in msgs:
                    if m.rejected:
                        self._rejected(parts, m.joint, m.source, m.t_ns, m.innovation_rad, m.nis)
            else:
                for msg in msgs:
                    self._step(key, msg, recv_ns)
                continue
            self._account(len(msgs), max(m.t_ns for m in msgs), started)

    def _decode_all(self, msg_type: type[msgspec.Struct], samples: msgspec.Raw) -> list[Any]:
        """A key's samples (one JSON array); where the array does not decode,
        each sample on its own, the malformed ones counted and skipped."""
        if msg_type not in BATCH_OF:  # a batch: its own decoder (values checked, older forms)
            try:
                return _array_decoder(msg_type).decode(samples)
            except msgspec.DecodeError:
                pass
        try:
            raws = _RAWS.decode(samples)
        except msgspec.DecodeError:
            self.rejected["malformed"] += 1
            return []
        decode = decoder(msg_type).decode
        msgs = []
        for raw in raws:
            try:
                msgs.append(decode(raw))
            except msgspec.DecodeError:
                self.rejected["malformed"] += 1
        return msgs

    def _step(self, key: str, msg: Any, recv_ns: int) -> None:
        started = time.perf_counter()
        parts = key.split("/")
        kind = parts[3] if len(parts) > 4 else ""
        batch = type(msg) is JointAngleBatch or type(msg) is FilterDiagBatch
        if batch:
            # A batch is shown as its samples would be, on the per-sample
            # key's entities, column by column (no per-sample objects).
            self.batches += 1
            if parts[-1] == "batch":
                parts = parts[:-1]
                key = key[: -len("/batch")]
        if batch and kind in ("angle", "truth"):
            self._angle_columns(key, parts, msg.joint, msg.ts_ns.tolist(),
                                msg.angle_rad.tolist(), msg.var_rad2.tolist())  # fmt: skip
        elif batch and kind == "diag":
            for i in np.flatnonzero(msg.rejected).tolist():  # empty: none was
                t, y, nis = int(msg.ts_ns[i]), float(msg.innovation_rad[i]), float(msg.nis[i])
                self._rejected(parts, msg.joint, msg.source, t, y, nis)
        elif batch:
            pass
        elif kind in ("angle", "truth"):
            self._angle(key, parts, msg)
        elif kind == "calib":
            self._calib(key, msg)
        elif kind == "skeleton" and self.params.skeleton:
            self._skeleton(key, parts, msg)
        elif kind == "diag" and msg.rejected:
            self._rejected(parts, msg.joint, msg.source, msg.t_ns, msg.innovation_rad, msg.nis)
        self._account(len(msg) if batch else 1, int(getattr(msg, "t_ns", 0)), started)

    def _account(self, n: int, t_ns: int, started: float) -> None:
        """After ``n`` samples up to data time ``t_ns``: the counts, and a flush
        if the buffer is full (``step`` flushes every ``flush_ms`` of data)."""
        self.received += n
        if t_ns > self._latest_t:
            self._latest_t = t_ns
        if self.pending > self.pending_high_water:
            self.pending_high_water = self.pending
        if self.pending >= self.params.max_pending_rows:
            self.flush()
        self.step_s_total += time.perf_counter() - started

    @property
    def frames_missed(self) -> int:
        """Frames of the relays' sequences that never reached ``step`` (superseded
        while the viewer was held up, or lost)."""
        seen = sum(last - first + 1 for first, last in self._frame_seqs.values())
        return max(0, seen - self.frames)

    def tick(self, now_ns: int) -> Outputs:
        # Only when the data stopped (or came too slowly) for flush_ms: while
        # it flows, _account flushes every flush_ms of it, and a tick's flush
        # on top would double the send_columns calls, the viewer's main cost.
        if time.monotonic_ns() - self._flushed_at >= self._flush_ns:
            self.flush()
        return ()

    def close(self) -> Outputs:
        self._presence_timeouts()
        self.flush()
        if self._rec is not None:
            self._rec.flush()
        return ()

    def notes(self) -> dict[str, str]:
        n = max(1, self.flushes)
        return {
            "pending_rows": str(self.pending),
            "pending_high_water": str(self.pending_high_water),
            "received": str(self.received),
            "batches": str(self.batches),
            "rows_sent": str(self.rows_sent),
            "flushes": str(self.flushes),
            "flush_ms_mean": f"{1e3 * self.flush_s_total / n:.3f}",
            "flush_ms_max": f"{1e3 * self.flush_s_max:.3f}",
            "step_us_mean": f"{1e6 * self.step_s_total / max(1, self.received):.2f}",
        } | (
            {
                "frames": str(self.frames),
                "frames_missed": str(self.frames_missed),
                "relay_saturated": str(self.relay_saturated),
            }
            if self.params.relay is not None
            else {}
        )

    # -- buffering -----------------------------------------------------------------------------

    def _add(self, entity: str, t_ns: int, value: float) -> None:
        col = self._scalars[entity]
        col.t.append(t_ns)
        col.v.append(value)
        self.pending += 1

    def _text(self, entity: str, t_ns: int, text: str, level: str = "INFO") -> None:
        col = self._texts[entity]
        col.t.append(t_ns)
        col.text.append(text)
        col.level.append(level)
        self.pending += 1

    def _angle(self, key: str, parts: list[str], msg: JointAngle) -> None:
        deg = math.degrees(msg.angle_rad)
        self._add(key, msg.t_ns, deg)
        prefix = "/".join(parts[:3])
        self._joints.add((prefix, parts[4]))
        if parts[3] == "angle" and parts[-1] == "fused":
            if msg.var_rad2 is not msgspec.UNSET:
                band = self.params.band_sigma * math.degrees(math.sqrt(msg.var_rad2))
                self._add(f"{key}/plus_2sigma", msg.t_ns, deg + band)
                self._add(f"{key}/minus_2sigma", msg.t_ns, deg - band)
            hist = self._history.get((prefix, msg.joint))
            if hist is None:
                hist = self._history[(prefix, msg.joint)] = deque(maxlen=HISTORY)
            if not hist or msg.t_ns > hist[-1][0]:
                hist.append((msg.t_ns, msg.angle_rad))

    def _angle_columns(
        self,
        key: str,
        parts: list[str],
        joint: str,
        ts: list[int],
        angle_rad: list[float],
        var_rad2: list[float],
    ) -> None:
        """``_angle`` of consecutive samples of one key, by columns (the same
        rows); ``var_rad2`` empty where unknown."""
        deg = list(map(math.degrees, angle_rad))
        col = self._scalars[key]
        col.t += ts
        col.v += deg
        self.pending += len(ts)
        prefix = "/".join(parts[:3])
        self._joints.add((prefix, parts[4]))
        if parts[3] == "angle" and parts[-1] == "fused":
            if var_rad2:
                sigma = self.params.band_sigma
                band = [sigma * math.degrees(math.sqrt(v)) for v in var_rad2]
                plus = [d + w for d, w in zip(deg, band, strict=True)]
                minus = [d - w for d, w in zip(deg, band, strict=True)]
                for leaf, values in (("plus_2sigma", plus), ("minus_2sigma", minus)):
                    c = self._scalars[f"{key}/{leaf}"]
                    c.t += ts
                    c.v += values
                    self.pending += len(ts)
            hist = self._history.get((prefix, joint))
            if hist is None:
                hist = self._history[(prefix, joint)] = deque(maxlen=HISTORY)
            last = hist[-1][0] if hist else -1
            for t, a in zip(ts, angle_rad, strict=True):
                if t > last:  # in time order, for the bisection of _angle_at
                    hist.append((t, a))
                    last = t

    def _rejected(
        self, parts: list[str], joint: str, source: str, t_ns: int, innovation: float, nis: float
    ) -> None:
        self._text(
            "/".join(parts[:3]) + f"/calib/{joint}/events",
            t_ns,
            f"{source} correction rejected (innovation "
            f"{math.degrees(innovation):.1f}°, NIS {nis:.1f})",
            "WARN",
        )

    def _calib(self, key: str, msg: CalibState) -> None:
        self._add(f"{key}/gyro_bias_deg_s", msg.t_ns, math.degrees(msg.gyro_bias_rad_s))
        self._add(f"{key}/accel_offset_deg", msg.t_ns, math.degrees(msg.accel_offset_rad))
        calibrating = msg.mode == "calibrating"
        self._add(f"{key}/calibrating", msg.t_ns, 1.0 if calibrating else 0.0)
        if self._modes.get(key) != calibrating:
            self._modes[key] = calibrating
            why = f" ({msg.reason})" if msg.reason else ""
            self._text(f"{key}/events", msg.t_ns, f"mode: {msg.mode}{why}")

    def _angle_at(self, prefix: str, joint: str, t_ns: int) -> float | None:
        hist = self._history.get((prefix, joint))
        if not hist:
            return None
        i = bisect.bisect_left(hist, (t_ns, -math.inf))
        if i == 0:
            return hist[0][1] if hist[0][0] - t_ns < self._flush_ns else None
        if i == len(hist):
            return hist[-1][1]
        (t0, a0), (t1, a1) = hist[i - 1], hist[i]
        return a0 + (a1 - a0) * (t_ns - t0) / (t1 - t0)

    def _skeleton(self, key: str, parts: list[str], frame: SkeletonFrame) -> None:
        self._camera_keys.add(key)
        cam = self._cameras[key]
        gap = frame.t_ns - cam.last_t
        if cam.present and gap > self.params.presence_timeout_s * 1e9:
            self._camera_lost(key, cam)
        if not cam.present:
            cam.present = True
            self._add(f"{key}/present", frame.t_ns, 1.0)
            self._text(f"{key}/events", frame.t_ns, "camera present")
        cam.last_t = max(cam.last_t, frame.t_ns)
        names = [n for n in frame.joints if n in _JID]
        if not names:
            return
        xyz = {n: np.asarray(frame.joints[n], dtype=np.float64) for n in names}
        buf = self._frames[key]
        buf.t.append(frame.t_ns)
        buf.positions.append(np.array([xyz[n] for n in names], dtype=np.float32))
        buf.ids.append([_JID[n] for n in names])
        self.pending += 1
        prefix = "/".join(parts[:3])
        angles = {}
        for p, joint in self._joints:
            if p == prefix:
                a = self._angle_at(prefix, joint, frame.t_ns)
                if a is not None:
                    angles[joint] = a
        strips = inertial_limbs(xyz, angles) if angles else []
        if strips:
            buf.strips_t.append(frame.t_ns)
            buf.strips.append(strips)

    def _camera_lost(self, key: str, cam: _Camera) -> None:
        t_lost = cam.last_t + int(self.params.presence_timeout_s * 1e9)
        cam.present = False
        self._add(f"{key}/present", t_lost, 0.0)
        self._text(f"{key}/events", t_lost, "camera lost", "WARN")

    def _presence_timeouts(self) -> None:
        limit = int(self.params.presence_timeout_s * 1e9)
        for key, cam in self._cameras.items():
            if cam.present and self._latest_t - cam.last_t > limit:
                self._camera_lost(key, cam)

    # -- sending ---------------------------------------------------------------------------------

    def open(self) -> None:
        """Open the recording stream now (importing rerun takes ~1 s): a live
        viewer does it before it subscribes, so its first frames do not wait."""
        self._stream()

    def _stream(self) -> Any:
        if self._rec is None:
            import rerun as rr

            self._rec = self._open_stream()
            self._rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Y_UP, static=True)
        return self._rec

    def flush(self) -> None:
        """Send every buffered row, one ``send_columns`` per entity."""
        self._presence_timeouts()
        self._last_flush_t = self._latest_t
        self._flushed_at = time.monotonic_ns()
        if self.pending == 0:
            return
        import rerun as rr

        started = time.perf_counter()
        rec = self._stream()
        self._send_blueprint(rec)
        for entity, col in self._scalars.items():
            if not col.t:
                continue
            self._style(rec, entity)
            rr.send_columns(
                entity,
                indexes=[
                    rr.TimeColumn(TIMELINE, timestamp=np.array(col.t, dtype="datetime64[ns]"))
                ],
                columns=[_scalars_column(col.v)],
                recording=rec,
            )
            self.rows_sent += len(col.t)
            col.t.clear()
            col.v.clear()
        for entity, tcol in self._texts.items():
            if not tcol.t:
                continue
            rr.send_columns(
                entity,
                indexes=[
                    rr.TimeColumn(TIMELINE, timestamp=np.array(tcol.t, dtype="datetime64[ns]"))
                ],
                columns=rr.TextLog.columns(text=tcol.text, level=tcol.level),
                recording=rec,
            )
            self.rows_sent += len(tcol.t)
            tcol.t.clear()
            tcol.text.clear()
            tcol.level.clear()
        for entity, fr in self._frames.items():
            if fr.t:
                self._style_skeleton(rec, entity)
                lengths = [len(p) for p in fr.positions]
                rr.send_columns(
                    entity,
                    indexes=[
                        rr.TimeColumn(TIMELINE, timestamp=np.array(fr.t, dtype="datetime64[ns]"))
                    ],
                    columns=rr.Points3D.columns(
                        positions=np.concatenate(fr.positions),
                        keypoint_ids=np.concatenate([np.array(i, dtype=np.uint16) for i in fr.ids]),
                        class_ids=np.zeros(sum(lengths), dtype=np.uint16),
                    ).partition(lengths),
                    recording=rec,
                )
                self.rows_sent += len(fr.t)
            if fr.strips_t:
                flat = [np.array(s, dtype=np.float32) for strips in fr.strips for s in strips]
                rr.send_columns(
                    f"{entity}/inertial",
                    indexes=[
                        rr.TimeColumn(
                            TIMELINE, timestamp=np.array(fr.strips_t, dtype="datetime64[ns]")
                        )
                    ],
                    columns=rr.LineStrips3D.columns(strips=flat).partition(
                        [len(s) for s in fr.strips]
                    ),
                    recording=rec,
                )
            fr.t.clear()
            fr.positions.clear()
            fr.ids.clear()
            fr.strips_t.clear()
            fr.strips.clear()
        self.pending = 0
        self.flushes += 1
        elapsed = time.perf_counter() - started
        self.flush_s_total += elapsed
        self.flush_s_max = max(self.flush_s_max, elapsed)

    def _style(self, rec: Any, entity: str) -> None:
        if entity in self._styled:
            return
        import rerun as rr

        self._styled.add(entity)
        leaf = entity.rsplit("/", 1)[-1]
        if leaf == "camera":
            rr_style: Any = rr.SeriesPoints(
                colors=[COLORS["camera"]], names=["camera"], markers=["circle"], marker_sizes=[2.0]
            )
        elif leaf in ("plus_2sigma", "minus_2sigma"):
            sign = "+" if leaf.startswith("plus") else "−"
            rr_style = rr.SeriesLines(
                colors=[COLORS["band"]],
                names=[f"fused {sign}{self.params.band_sigma:g}σ"],
                widths=[0.5],
            )
        elif "/truth/" in entity:
            rr_style = rr.SeriesLines(colors=[COLORS["truth"]], names=["truth"], widths=[1.0])
        elif leaf in COLORS:
            rr_style = rr.SeriesLines(colors=[COLORS[leaf]], names=[leaf], widths=[1.5])
        elif leaf == "gyro_bias_deg_s":
            rr_style = rr.SeriesLines(colors=[COLORS["bias"]], names=["gyro bias b_ω (°/s)"])
        elif leaf == "accel_offset_deg":
            rr_style = rr.SeriesLines(colors=[COLORS["offset"]], names=["accel offset e_θ (°)"])
        elif leaf == "calibrating":
            rr_style = rr.SeriesLines(
                colors=[COLORS["mode"]], names=["calibrating (1) / inertial (0)"]
            )
        elif leaf == "present":
            rr_style = rr.SeriesLines(colors=[COLORS["camera"]], names=["camera present"])
        else:
            return
        rec.log(entity, rr_style, static=True)

    def _style_skeleton(self, rec: Any, entity: str) -> None:
        if entity in self._styled:
            return
        import rerun as rr

        self._styled.add(entity)
        context = rr.AnnotationContext(
            [
                rr.ClassDescription(
                    info=rr.AnnotationInfo(id=0, label="skeleton", color=(200, 200, 200)),
                    keypoint_annotations=[
                        rr.AnnotationInfo(id=i, label=n) for i, n in enumerate(KINECT_JOINTS)
                    ],
                    keypoint_connections=[(_JID[a], _JID[b]) for a, b in BONES],
                )
            ]
        )
        rec.log(entity, context, static=True)  # the bones, once
        rec.log(
            f"{entity}/inertial",
            rr.LineStrips3D.from_fields(colors=[COLORS["inertial"]], radii=[0.012]),
            static=True,
        )

    def _send_blueprint(self, rec: Any) -> None:
        state = (frozenset(self._joints), frozenset(self._camera_keys))
        if state == self._blueprint_sent or not self._joints:
            return
        self._blueprint_sent = state
        rec.send_blueprint(blueprint(sorted(self._joints), sorted(self._camera_keys)))


def blueprint(joints: Sequence[tuple[str, str]], cameras: Sequence[str]) -> Any:
    """The layout: the 3D skeleton, per joint the angles, the calibration and modes."""
    import rerun.blueprint as rrb

    angle_views = [
        rrb.TimeSeriesView(
            name=f"{joint} (°)",
            origin="/",
            contents=[f"+ {prefix}/angle/{joint}/**", f"+ {prefix}/truth/{joint}"],
        )
        for prefix, joint in joints
    ]
    calib_views = [
        rrb.TimeSeriesView(
            name=f"{joint}: calibration and mode",
            origin="/",
            contents=[f"+ {prefix}/calib/{joint}/**"]
            + [f"+ {c}/present" for c in cameras if c.startswith(prefix + "/")],
        )
        for prefix, joint in joints
    ]
    spatial = [
        rrb.Spatial3DView(
            name="skeleton (grey: camera, blue: inertial estimate)",
            origin="/",
            contents=[f"+ {c}/**" for c in cameras] + [f"- {c}/present" for c in cameras],
        )
    ]
    texts = [rrb.TextLogView(name="events", origin="/")]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*spatial, *texts, row_shares=[3, 1]),
            rrb.Vertical(*angle_views),
            rrb.Vertical(*calib_views),
            column_shares=[2, 3, 2],
        ),
        collapse_panels=True,
    )


def make(name: str, params: dict[str, Any], ctx: Context) -> ViewerCore:
    """Dataflow factory: ``save`` a .rrd file or ``connect`` to a viewer (else spawn)."""
    p = msgspec.convert({"site": ctx.site, "subject": ctx.subject, **params}, ViewerParams)
    return ViewerCore(name, p, stream_factory(save=p.save, connect=p.connect, spawn=True))


# -- sinks --------------------------------------------------------------------------------


def _rerun_binary() -> str | None:
    local = Path(sys.executable).parent / "rerun"
    if local.is_file():
        return str(local)
    return shutil.which("rerun")


def can_spawn() -> str | None:
    """None when a local viewer can be spawned, else the reason why not."""
    if not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ) and sys.platform.startswith("linux"):
        return "no display (DISPLAY/WAYLAND_DISPLAY unset)"
    if _rerun_binary() is None:
        return "no rerun viewer binary (pip install rerun-sdk)"
    return None


def spawn_loopback_viewer(*, timeout_s: float = 10.0) -> str:
    """Start a native rerun viewer whose gRPC server listens on 127.0.0.1 only.

    ``rr.spawn`` leaves the viewer's server on its default bind address
    (0.0.0.0, every interface); this passes ``--bind 127.0.0.1``. Returns the
    URL to connect to.
    """
    binary = _rerun_binary()
    if binary is None:
        raise RuntimeError("no rerun viewer binary")
    port = free_loopback_port()
    subprocess.Popen(  # our own binary, fixed arguments
        [
            binary,
            "--bind",
            "127.0.0.1",
            "--port",
            str(port),
            "--hide-welcome-screen",
            "--expect-data-soon",
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return f"rerun+http://127.0.0.1:{port}/proxy"
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"the rerun viewer did not listen on 127.0.0.1:{port} within {timeout_s} s")


def stream_factory(
    *, save: str | None, connect: str | None, spawn: bool, application_id: str = "jointflow"
) -> StreamFactory:
    """A function that opens the recording stream on first use (cores have no
    side effects at construction)."""

    def open_stream() -> Any:
        import rerun as rr

        rec = rr.RecordingStream(application_id)
        if save is not None:
            rec.save(save)
        elif connect is not None:
            rec.connect_grpc(connect)
        elif spawn:
            rec.connect_grpc(spawn_loopback_viewer())
        return rec

    return open_stream


# -- from a recording ---------------------------------------------------------------------

_TYPES: dict[str, type[msgspec.Struct]] = {
    "angle": JointAngle,
    "truth": JointAngle,
    "calib": CalibState,
    "skeleton": SkeletonFrame,
    "diag": FilterDiag,
}


#: the number of parts of a per-sample key of each kind the viewer shows
_PARTS = {"angle": 6, "truth": 5, "calib": 5, "skeleton": 5, "diag": 7}


def _type_of(key: str) -> type[msgspec.Struct] | None:
    """The message type of a key the viewer shows (a batch type on the
    ``/batch`` key of one that has batches), None for any other key."""
    parts = key.split("/")
    if len(parts) < 5 or parts[0] != "jf":
        return None
    kind = parts[3]
    n = _PARTS.get(kind)
    if n is None:
        return None
    batch = len(parts) == n + 1 and parts[-1] == "batch"
    if len(parts) != n and not batch:
        return None
    if kind == "diag" and parts[5] != "filter":
        return None
    msg_type = _TYPES[kind]
    return BATCH_FOR.get(msg_type) if batch else msg_type


_RAWS = msgspec.json.Decoder(list[msgspec.Raw])


class _Arrow:
    """A ready arrow array as a rerun component batch (``ComponentBatchLike``)."""

    __slots__ = ("array",)

    def __init__(self, array: Any) -> None:
        self.array = array

    def as_arrow_array(self) -> Any:
        return self.array


def _scalars_column(values: list[float]) -> Any:
    """``rr.Scalars.columns(scalars=values)``, one scalar a row, built straight
    from the floats: rerun's converters cost ~130 µs a call of the ~240 µs a
    whole ``send_columns`` took, and a live flush makes one call per curve."""
    import pyarrow as pa  # rerun's own dependency
    import rerun as rr

    return rr.ComponentColumn(
        rr.Scalars.descriptor_scalars(),
        _Arrow(pa.array(values, type=pa.float64())),
        offsets=np.arange(len(values) + 1, dtype=np.int32),
    )


@cache
def _array_decoder(msg_type: type[msgspec.Struct]) -> msgspec.json.Decoder[list[Any]]:
    return msgspec.json.Decoder(list[msg_type])  # type: ignore[valid-type]


_ORDER = {"angle": 0, "truth": 1, "calib": 2, "diag": 3, "skeleton": 4}


def _frame_order(key: str) -> tuple[int, str]:
    parts = key.split("/")
    return (_ORDER.get(parts[3], 5) if len(parts) > 3 else 5, key)


def messages_for_viewer(
    records: Iterable[tuple[int, str, bytes]],
) -> Iterator[tuple[int, str, msgspec.Struct]]:
    """Decode what the viewer shows from (log time, key, payload), skipping the rest."""
    for log_ns, key, data in records:
        msg_type = _type_of(key)
        if msg_type is None:
            continue
        try:
            yield log_ns, key, decoder(msg_type).decode(data)
        except msgspec.DecodeError:
            continue


def view_recording(path: str | Path, core: ViewerCore) -> int:
    """Feed a recording to the viewer in log-time order (as it arrived); returns
    the number of messages shown."""
    from pipeline.mcap_io import iter_messages

    n = 0
    recording = ((m.log_ns, m.topic, m.data) for m in iter_messages(path))
    for log_ns, key, msg in messages_for_viewer(recording):
        core.step(key, msg, log_ns)
        n += 1
    core.close()
    return n


def recording_to_rrd(mcap: str | Path, rrd: str | Path, **params: Any) -> int:
    """Convert a recording into a rerun .rrd file (what ``jointflow view FILE.mcap
    --save FILE.rrd`` does); returns the number of messages shown."""
    p = ViewerParams(**{"flush_ms": FILE_FLUSH_MS, **params})
    core = ViewerCore("viewer", p, stream_factory(save=str(rrd), connect=None, spawn=False))
    n = view_recording(mcap, core)
    if core._rec is not None:
        core._rec.flush()
        core._rec.disconnect()
    return n


# -- command line -------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.bus import add_bus_arguments

    parser.add_argument(
        "recording", nargs="?", metavar="FILE.mcap", help="show a recording (default: the live bus)"
    )
    parser.add_argument("--save", metavar="FILE.rrd", help="write a rerun recording file")
    parser.add_argument("--site", default="*", help="site to show (default: all)")
    parser.add_argument("--subject", default="*", help="subject to show (default: all)")
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="live: stop after S seconds"
    )
    parser.add_argument(
        "--flush-ms",
        type=float,
        default=None,
        help="batch period in data time (default: 250 live, 2000 from a recording)",
    )
    parser.add_argument("--no-skeleton", action="store_true", help="leave out the 3D skeleton")
    parser.add_argument(
        "--direct",
        action="store_true",
        help="live: subscribe to the full-rate keys even where a view relay is on the bus",
    )
    parser.add_argument(
        "--relay-wait",
        type=float,
        default=3.0,
        metavar="S",
        help="live: how long to look for a view relay on the bus (default: 3 s)",
    )
    cpus.add_argument(
        parser,
        "last",
        "live: keep off the estimation's CPUs; beside it, run the estimation with "
        "--cpus all-but-last",
    )
    add_bus_arguments(parser)
    parser.epilog = (
        "--connect takes both kinds of address: a rerun viewer URL "
        "(rerun+http://127.0.0.1:9876/proxy) sends the view there; a zenoh endpoint "
        "(tcp/127.0.0.1:7447) is where the live bus is."
    )


RERUN_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def main(args: argparse.Namespace) -> int:
    from pipeline.cli import UserError

    # One --connect flag serves both: rerun viewer URLs and zenoh endpoints.
    viewers = [c for c in args.connect if c.startswith(RERUN_SCHEMES)]
    args.connect = [c for c in args.connect if not c.startswith(RERUN_SCHEMES)]
    if len(viewers) > 1:
        raise UserError(f"one rerun viewer at a time, got {', '.join(viewers)}")
    args.viewer_url = viewers[0] if viewers else None
    if args.save is not None and args.viewer_url is not None:
        raise UserError("give --save FILE.rrd or --connect URL, not both")
    spawn = args.save is None and args.viewer_url is None
    if spawn:
        why = can_spawn()
        if why is None and not sys.stdout.isatty():
            why = "not an interactive terminal"
        if why is not None:
            raise UserError(
                f"cannot spawn a rerun viewer here ({why}); "
                "use --save FILE.rrd (then `rerun FILE.rrd`) or --connect URL"
            )
    try:
        params = ViewerParams(
            site=args.site,
            subject=args.subject,
            flush_ms=args.flush_ms or (FILE_FLUSH_MS if args.recording else LIVE_FLUSH_MS),
            skeleton=not args.no_skeleton,
            save=args.save,
            connect=args.viewer_url,
        )
    except ValueError as e:
        raise UserError(str(e)) from None
    factory = stream_factory(save=args.save, connect=args.viewer_url, spawn=spawn)
    core = ViewerCore("viewer", params, factory)
    if args.recording is not None:
        if not Path(args.recording).is_file():
            raise FileNotFoundError(args.recording)
        try:
            n = view_recording(args.recording, core)
        except ValueError as e:
            raise UserError(f"{args.recording}: {e}") from None
        if core._rec is not None:
            core._rec.flush()
        batches = f" ({core.batches} batches)" if core.batches else ""
        print(
            f"viewer: {core.received} samples in {n} messages{batches} from {args.recording}"
            + (f" -> {args.save}" if args.save else "")
        )
        return 0
    return _run_live(args, core)


def _run_live(args: argparse.Namespace, core: ViewerCore) -> int:
    from pipeline.adapter import Node, stop_on_signals
    from pipeline.bus import options_from_args

    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        stop_on_signals(stop)
    # A live viewer must never slow the estimation: on a machine that runs
    # both, the scheduler serves the estimation first, and the viewer keeps
    # to its own CPU (pipeline/cpus.py; before any thread of zenoh or rerun
    # exists, so that they all inherit both).
    print(f"viewer: scheduled {lower_priority()}, {cpus.place(args.cpus)}", flush=True)
    bus = options_from_args(args)
    node = Node(bus)
    relay = None
    if not args.direct and not bus.isolated:
        relay = find_relay(node.session, args.site, args.subject, wait_s=args.relay_wait)
    if relay is not None:
        print(f"viewer: frames of the view relay {relay!r} (display rate)", flush=True)
    elif not bus.isolated:
        print(
            "viewer: "
            + ("--direct" if args.direct else "no view relay on the bus")
            + ": subscribing to the full-rate keys (each of their puts costs the publisher; "
            "see docs/viewing.md)",
            flush=True,
        )
    core.params = msgspec.structs.replace(core.params, relay=relay)
    core.open()
    site = args.site if args.site != "*" else "any"
    subject = args.subject if args.subject != "*" else "any"
    host = node.add(core, site=site, subject=subject)
    node.start()
    try:
        stop.wait(args.duration)
    finally:
        node.stop()
    d = host.diagnostics()
    frames = f", {core.frames} frames ({core.frames_missed} missed)" if relay is not None else ""
    batches = f" ({core.batches} batches)" if core.batches else ""
    print(
        f"viewer: {core.received} messages{batches}{frames}, {sum(d.dropped.values())} "
        f"superseded (newest-wins), buffer high water {core.pending_high_water} rows"
    )
    return 0


def lower_priority() -> str:
    """Run this thread (and the threads it starts) as ``SCHED_IDLE``: it gets a
    core only when nothing else wants one, whichever terminal started it (a
    nice value is weighed only within the terminal's own scheduling group
    where autogroup is on). Falls back to nice 10; returns what it did."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return "SCHED_IDLE"
    except (AttributeError, OSError):
        os.nice(10)
        return "at nice 10"


def find_relay(session: Any, site: str, subject: str, *, wait_s: float = 3.0) -> str | None:
    """The name of a view relay of ``site``/``subject`` on the bus (by its
    liveliness token; the first by name if there are several), or None when
    none answers within ``wait_s`` (the session may still be connecting)."""
    from operators.viewrelay import token_key

    selector = token_key(site, subject, "*")
    deadline = time.monotonic() + wait_s
    while True:
        replies = session.liveliness().get(selector, timeout=0.5)
        names = sorted(str(r.ok.key_expr).rsplit("/", 1)[1] for r in replies if r.ok is not None)
        if names:
            return names[0]
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.1)
