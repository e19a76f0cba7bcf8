"""``jointflow report FILE.mcap -o DIR``: the session report a clinician reads.

Input: a recording in the layout of docs/contract.md §5 (one channel per zenoh key,
JSON messages). What it reads, by key (any site and subject; the subject with
the most angle messages is reported, the others are named):

- ``jf/{site}/{subject}/angle/{joint}/{source}`` (JointAngle, rad; ``var_rad2``
  rad² where known), ``source`` one of gyro, accel, camera, fused;
- ``jf/{site}/{subject}/truth/{joint}`` (JointAngle, rad), simulated sessions;
- ``jf/{site}/{subject}/calib/{joint}`` (CalibState: mode, b_ω rad/s, e_θ rad);
- ``jf/{site}/{subject}/imu/{unit}`` (ImuSample: only ``seq`` and ``t_ns``, to
  count samples lost);
- ``jf/{site}/{subject}/skeleton/{camera}`` (SkeletonFrame: capture ``t_ns`` and
  the log time, for camera coverage and lateness);
- ``jf/{site}/{subject}/diag/{operator}/filter/{joint}`` (FilterDiag: counts of
  rejected corrections);
- the batch keys of these (``angle/{joint}/{source}/batch``, ``truth/{joint}/batch``
  JointAngleBatch, ``imu/{unit}/batch`` ImuBatch, ``diag/{operator}/filter/{joint}/batch``
  FilterDiagBatch; docs/deviations.md item 9), read column by column into the
  same series as their per-sample keys, so a recording made with batches gives
  the report its per-sample recording gives (the subject chosen by angle
  samples, not messages).

Output, in DIR: ``report.html`` (self-contained: the PNG figures are embedded
as data URIs), the same figures as ``fig_*.png``, and ``summary.json`` shaped
``{"joints": {JOINT: {"repetitions": n, "rom_deg": [[min, max], ...], ...}}}``
(degrees; extra fields per joint: ``excursion_deg``, ``peak_s`` and, with truth,
``truth``: the same figures from the ground truth and the errors).

Figures follow the paper's Figs. 3-5 (Bó, Hayashibe & Poignet, EMBC 2011): per
joint, the gyro (Eq. 2), accelerometer (Eq. 3), camera (Eq. 1) and fused
angles over time, the calibration periods shaded (the camera calibrating
online, as in the first half of Fig. 5), and the calibration state (b_ω and
e_θ of Eq. 6's state) below.

Repetitions are found on the fused angle (else camera, accel, gyro): the angle
is averaged into 10 ms bins, smoothed (Savitzky-Golay, which keeps the peaks),
and each excursion away from the resting posture whose prominence is at least
``max(min_excursion_deg, rel_prominence × robust range)`` is one repetition; its
window runs from the lowest point before it to the lowest point after it, and
its range of motion is the (min, max) of the smoothed angle in the window.
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import itertools
import json
import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import numpy.typing as npt
from matplotlib.figure import Figure
from scipy.signal import find_peaks, savgol_filter

from pipeline.messages import (
    CalibState,
    FilterDiag,
    FilterDiagBatch,
    JointAngle,
    JointAngleBatch,
    SkeletonFrame,
    decoder,
)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

SOURCES = ("gyro", "accel", "camera", "fused")
#: the source repetitions are counted on, in order of preference
DETECT_ORDER = ("fused", "camera", "accel", "gyro")
COLORS = {
    "gyro": "#2ca02c",
    "accel": "#d62728",
    "camera": "#000000",
    "fused": "#1f77b4",
    "truth": "#7f7f7f",
}
GRID_S = 0.01  # bin width of the resampled angle used for repetitions
CAMERA_PRESENT_GAP_S = 0.5  # frames closer than this count as continuous coverage


# -- reading a recording --------------------------------------------------------


class _Seq(msgspec.Struct):
    """The part of an ImuSample the report needs (decoded fast, not validated)."""

    t_ns: int
    seq: int


class _SeqBatch(msgspec.Struct):
    """The part of an ImuBatch the report needs: sample i is (ts_ns[i], seq + i)."""

    seq: int
    ts_ns: list[int]


@dataclass
class AngleSeries:
    t_ns: I64
    angle_rad: F64
    var_rad2: F64 | None  # None where no message carried a variance

    @property
    def deg(self) -> F64:
        return np.degrees(self.angle_rad)


@dataclass
class CalibSeries:
    t_ns: I64
    calibrating: npt.NDArray[np.bool_]
    gyro_bias_rad_s: F64
    accel_offset_rad: F64


@dataclass
class CameraStream:
    t_ns: I64  # capture times
    log_ns: I64  # receive times


@dataclass
class Session:
    """What a recording holds for one subject, as arrays (SI units)."""

    path: str
    site: str
    subject: str
    angles: dict[str, dict[str, AngleSeries]]
    truth: dict[str, AngleSeries]
    calib: dict[str, CalibSeries]
    imu: dict[str, tuple[I64, I64]]  # unit -> (t_ns, seq)
    cameras: dict[str, CameraStream]
    rejected: dict[str, Counter[str]]  # joint -> source -> rejected corrections
    undecodable: Counter[str]
    other_subjects: list[str]

    @property
    def joints(self) -> list[str]:
        return sorted(set(self.angles) | set(self.truth))

    @property
    def span_ns(self) -> tuple[int, int]:
        starts: list[int] = []
        ends: list[int] = []
        for series in [s for j in self.angles.values() for s in j.values()] + list(
            self.truth.values()
        ):
            if len(series.t_ns):
                starts.append(int(series.t_ns[0]))
                ends.append(int(series.t_ns[-1]))
        if not starts:
            return 0, 0
        return min(starts), max(ends)


def iter_recording(path: str | Path) -> Iterator[tuple[int, str, bytes]]:
    """(log time ns, zenoh key, payload) of every message, in log-time order
    (pipeline.mcap_io's reader)."""
    from pipeline.mcap_io import iter_messages

    for m in iter_messages(path):
        yield m.log_ns, m.topic, m.data


def load_session(path: str | Path, *, subject: str | None = None) -> Session:
    """Read a recording into arrays; ``subject`` is ``site/subject`` or ``subject``."""
    path = str(path)
    if not Path(path).is_file():
        raise FileNotFoundError(path)
    try:
        return session_from_messages(iter_recording(path), name=path, subject=subject)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    except Exception as e:  # the mcap library raises its own types on a bad file
        if isinstance(e, OSError):
            raise
        raise ValueError(f"{path}: not a readable MCAP recording ({e})") from None


def session_from_messages(
    messages: Iterable[tuple[int, str, bytes]], *, name: str = "", subject: str | None = None
) -> Session:
    """The same as ``load_session`` from (log time ns, key, JSON payload) triples."""
    rows: dict[tuple[str, str], dict[str, list[Any]]] = defaultdict(lambda: defaultdict(list))
    angle_count: Counter[tuple[str, str]] = Counter()
    undecodable: Counter[str] = Counter()
    seq_decoder = msgspec.json.Decoder(_Seq)
    seq_batch_decoder = msgspec.json.Decoder(_SeqBatch)
    angle_decoder, angle_batch_decoder = decoder(JointAngle), decoder(JointAngleBatch)
    for log_ns, key, data in messages:
        parts = key.split("/")
        if len(parts) < 5 or parts[0] != "jf":
            continue
        who = (parts[1], parts[2])
        kind, rest = parts[3], parts[4:]
        batch = rest[-1] == "batch"
        if batch:
            rest = rest[:-1]
        bucket = rows[who]
        try:
            if kind == "angle" and len(rest) == 2:
                if batch:
                    b = angle_batch_decoder.decode(data)
                    bucket[f"angle/{rest[0]}/{rest[1]}"].append(b)
                    angle_count[who] += len(b.ts_ns)
                else:
                    bucket[f"angle/{rest[0]}/{rest[1]}"].append(angle_decoder.decode(data))
                    angle_count[who] += 1
            elif kind == "truth" and len(rest) == 1:
                dec = angle_batch_decoder if batch else angle_decoder
                bucket[f"truth/{rest[0]}"].append(dec.decode(data))
            elif kind == "calib" and len(rest) == 1 and not batch:
                bucket[f"calib/{rest[0]}"].append(decoder(CalibState).decode(data))
            elif kind == "imu" and len(rest) == 1:
                cols = bucket[f"imu/{rest[0]}"]  # [t_ns list, seq list]
                if not cols:
                    cols += [[], []]
                if batch:
                    sb = seq_batch_decoder.decode(data)
                    cols[0].extend(sb.ts_ns)
                    cols[1].extend(range(sb.seq, sb.seq + len(sb.ts_ns)))
                else:
                    s = seq_decoder.decode(data)
                    cols[0].append(s.t_ns)
                    cols[1].append(s.seq)
            elif kind == "skeleton" and len(rest) == 1 and not batch:
                frame = decoder(SkeletonFrame).decode(data)
                bucket[f"skeleton/{rest[0]}"].append((frame.t_ns, log_ns))
            elif kind == "diag" and len(rest) == 3 and rest[1] == "filter":
                if batch:
                    db = decoder(FilterDiagBatch).decode(data)
                    if any(db.rejected):
                        bucket[f"rejected/{rest[2]}"].extend([db.source] * sum(db.rejected))
                else:
                    d = decoder(FilterDiag).decode(data)
                    if d.rejected:
                        bucket[f"rejected/{rest[2]}"].append(d.source)
        except msgspec.DecodeError:
            undecodable[kind] += 1
    if not rows:
        raise ValueError("no jointflow topics (jf/...) in this recording")
    chosen = _choose_subject(rows, angle_count, subject)
    others = [f"{s}/{u}" for (s, u) in rows if (s, u) != chosen]
    return _to_session(name, chosen, rows[chosen], undecodable, others)


def _choose_subject(
    rows: dict[tuple[str, str], Any], counts: Counter[tuple[str, str]], subject: str | None
) -> tuple[str, str]:
    if subject is None:
        return max(rows, key=lambda w: (counts[w], len(rows[w])))
    for who in rows:
        if subject in (f"{who[0]}/{who[1]}", who[1]):
            return who
    known = ", ".join(f"{s}/{u}" for s, u in rows)
    raise ValueError(f"subject {subject!r} is not in the recording (it holds {known})")


def _angles(msgs: list[JointAngle | JointAngleBatch]) -> AngleSeries:
    """One series from per-sample messages and batches (their columns), in
    ``t_ns`` order (ties in arrival order); ``var_rad2`` NaN where unknown."""
    t: list[int] = []
    a: list[float] = []
    v: list[float] = []
    has_var = False
    nan = math.nan
    for m in msgs:
        if type(m) is JointAngleBatch:
            t += m.ts_ns
            a += m.angle_rad
            if m.var_rad2:
                v += m.var_rad2
                has_var = True
            else:
                v += [nan] * len(m.ts_ns)
        else:
            assert type(m) is JointAngle
            t.append(m.t_ns)
            a.append(m.angle_rad)
            if m.var_rad2 is msgspec.UNSET:
                v.append(nan)
            else:
                v.append(m.var_rad2)
                has_var = True
    tt = np.asarray(t, dtype=np.int64)
    order = np.argsort(tt, kind="stable")
    var = np.asarray(v, dtype=np.float64)[order] if has_var else None
    return AngleSeries(tt[order], np.asarray(a, dtype=np.float64)[order], var)


def _to_session(
    path: str,
    who: tuple[str, str],
    bucket: dict[str, list[Any]],
    undecodable: Counter[str],
    others: list[str],
) -> Session:
    angles: dict[str, dict[str, AngleSeries]] = defaultdict(dict)
    truth: dict[str, AngleSeries] = {}
    calib: dict[str, CalibSeries] = {}
    imu: dict[str, tuple[I64, I64]] = {}
    cameras: dict[str, CameraStream] = {}
    rejected: dict[str, Counter[str]] = defaultdict(Counter)
    for name, items in bucket.items():
        kind, _, rest = name.partition("/")
        if kind == "angle":
            joint, source = rest.split("/")
            angles[joint][source] = _angles(items)
        elif kind == "truth":
            truth[rest] = _angles(items)
        elif kind == "calib":
            cs = sorted(items, key=lambda c: c.t_ns)
            calib[rest] = CalibSeries(
                np.array([c.t_ns for c in cs], dtype=np.int64),
                np.array([c.mode == "calibrating" for c in cs], dtype=bool),
                np.array([c.gyro_bias_rad_s for c in cs], dtype=np.float64),
                np.array([c.accel_offset_rad for c in cs], dtype=np.float64),
            )
        elif kind == "imu":
            imu[rest] = (np.asarray(items[0], dtype=np.int64), np.asarray(items[1], dtype=np.int64))
        elif kind == "skeleton":
            arr = np.array(items, dtype=np.int64).reshape(-1, 2)
            order = np.argsort(arr[:, 0], kind="stable")
            cameras[rest] = CameraStream(arr[order, 0], arr[order, 1])
        elif kind == "rejected":
            rejected[rest].update(items)
    return Session(
        path=path,
        site=who[0],
        subject=who[1],
        angles=dict(angles),
        truth=truth,
        calib=calib,
        imu=imu,
        cameras=cameras,
        rejected=dict(rejected),
        undecodable=undecodable,
        other_subjects=others,
    )


# -- repetitions and range of motion ---------------------------------------------


@dataclass(frozen=True)
class DetectParams:
    """How repetitions are found (degrees and seconds)."""

    min_excursion_deg: float = 10.0
    rel_prominence: float = 0.4
    min_period_s: float = 0.8
    smooth_s: float = 0.3
    #: the estimate's first seconds (the filter converging from its initial state) are
    #: left out of repetitions and ROM
    settle_s: float = 1.0

    def __post_init__(self) -> None:
        if not self.min_excursion_deg > 0:
            raise ValueError(f"min_excursion_deg must be > 0, got {self.min_excursion_deg}")
        if not 0 < self.rel_prominence < 1:
            raise ValueError(f"rel_prominence must be in (0, 1), got {self.rel_prominence}")
        if not self.min_period_s > 0:
            raise ValueError(f"min_period_s must be > 0, got {self.min_period_s}")
        if not self.smooth_s >= 0:
            raise ValueError(f"smooth_s must be >= 0, got {self.smooth_s}")
        if not self.settle_s >= 0:
            raise ValueError(f"settle_s must be >= 0, got {self.settle_s}")


@dataclass(frozen=True)
class Repetition:
    start_ns: int
    peak_ns: int
    end_ns: int
    min_deg: float
    max_deg: float

    @property
    def excursion_deg(self) -> float:
        return self.max_deg - self.min_deg


def resample(t_ns: I64, values: F64, *, step_s: float = GRID_S) -> tuple[I64, F64]:
    """Average into bins of ``step_s`` and fill empty bins linearly."""
    if len(t_ns) == 0:
        return t_ns, values
    step = int(step_s * 1e9)
    t0 = int(t_ns[0])
    idx = ((t_ns - t0) // step).astype(np.int64)
    n = int(idx[-1]) + 1 if len(idx) else 0
    idx = np.clip(idx, 0, n - 1)
    counts = np.bincount(idx, minlength=n)
    sums = np.bincount(idx, weights=values, minlength=n)
    grid_t = t0 + np.arange(n, dtype=np.int64) * step + step // 2
    have = counts > 0
    out = np.empty(n, dtype=np.float64)
    out[have] = sums[have] / counts[have]
    if not have.all():
        out[~have] = np.interp(grid_t[~have], grid_t[have], out[have])
    return grid_t, out


def smooth(values: F64, *, window_s: float, step_s: float = GRID_S) -> F64:
    """Savitzky-Golay smoothing (cubic), which keeps the height of the peaks."""
    n = round(window_s / step_s) | 1  # odd
    if n < 5 or len(values) < n:
        return values.copy()
    return np.asarray(savgol_filter(values, n, 3), dtype=np.float64)


def detect_repetitions(
    t_ns: I64, angle_deg: F64, params: DetectParams = DetectParams()
) -> list[Repetition]:
    """The repetitions of an exercise in one joint's angle (see the module doc)."""
    if len(t_ns) < 10:
        return []
    order = np.argsort(t_ns, kind="stable")
    grid_t, x = resample(t_ns[order], angle_deg[order])
    x = smooth(x, window_s=params.smooth_s)
    lo, med, hi = np.percentile(x, [1.0, 50.0, 99.0])
    spread = hi - lo
    if spread < params.min_excursion_deg:
        return []
    # Excursions go away from the resting posture, where the angle spends its time.
    sign = 1.0 if (hi - med) >= (med - lo) else -1.0
    s = sign * x
    prominence = max(params.min_excursion_deg, params.rel_prominence * spread)
    distance = max(1, int(params.min_period_s / GRID_S))
    peaks, props = find_peaks(s, prominence=prominence, distance=distance)
    if len(peaks) == 0:
        return []
    bounds = [int(props["left_bases"][0])]
    for a, b in itertools.pairwise(peaks):
        bounds.append(int(a + np.argmin(s[a : b + 1])))
    bounds.append(int(props["right_bases"][-1]))
    reps = []
    for i, p in enumerate(peaks):
        lo_i, hi_i = bounds[i], bounds[i + 1]
        window = x[lo_i : hi_i + 1]
        reps.append(
            Repetition(
                start_ns=int(grid_t[lo_i]),
                peak_ns=int(grid_t[p]),
                end_ns=int(grid_t[hi_i]),
                min_deg=float(window.min()),
                max_deg=float(window.max()),
            )
        )
    return reps


def rom_in_window(series: AngleSeries, rep: Repetition) -> tuple[float, float] | None:
    """(min, max) in degrees of a series within a repetition's window."""
    sel = (series.t_ns >= rep.start_ns) & (series.t_ns <= rep.end_ns)
    if not sel.any():
        return None
    d = np.degrees(series.angle_rad[sel])
    return float(d.min()), float(d.max())


def rmse_deg(estimate: AngleSeries, truth: AngleSeries) -> float:
    """RMSE in degrees of an estimate against the truth interpolated at its times."""
    sel = (estimate.t_ns >= truth.t_ns[0]) & (estimate.t_ns <= truth.t_ns[-1])
    if not sel.any():
        return math.nan
    ref = np.interp(estimate.t_ns[sel], truth.t_ns, truth.angle_rad)
    return float(np.degrees(np.sqrt(np.mean((estimate.angle_rad[sel] - ref) ** 2))))


# -- data quality -----------------------------------------------------------------


@dataclass
class Quality:
    duration_s: float
    imu: dict[str, dict[str, float]] = field(default_factory=dict)
    cameras: dict[str, dict[str, float]] = field(default_factory=dict)
    modes_s: dict[str, dict[str, float]] = field(default_factory=dict)
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)
    undecodable: dict[str, int] = field(default_factory=dict)


def imu_quality(t_ns: I64, seq: I64) -> dict[str, float]:
    order = np.argsort(seq, kind="stable")
    s = seq[order]
    uniq = np.unique(s)
    gaps = np.diff(uniq)
    lost = int(np.sum(gaps[gaps > 1] - 1)) if len(gaps) else 0
    expected = len(uniq) + lost
    span = (int(t_ns.max()) - int(t_ns.min())) / 1e9 if len(t_ns) > 1 else 0.0
    return {
        "received": float(len(seq)),
        "lost": float(lost),
        "lost_pct": 100.0 * lost / expected if expected else 0.0,
        "duplicates": float(len(seq) - len(uniq)),
        "rate_hz": (len(uniq) - 1) / span if span > 0 else 0.0,
    }


def camera_quality(cam: CameraStream, span_ns: tuple[int, int]) -> dict[str, float]:
    t = cam.t_ns
    duration = max(1e-9, (span_ns[1] - span_ns[0]) / 1e9)
    if len(t) == 0:
        return {"frames": 0.0, "coverage_pct": 0.0}
    gaps = np.diff(t) / 1e9
    covered = float(np.sum(gaps[gaps <= CAMERA_PRESENT_GAP_S]))
    late_ms = (cam.log_ns - cam.t_ns) / 1e6
    return {
        "frames": float(len(t)),
        "rate_hz": (len(t) - 1) / (gaps.sum()) if gaps.sum() > 0 else 0.0,
        "coverage_pct": min(100.0, 100.0 * covered / duration),
        "longest_gap_s": float(gaps.max()) if len(gaps) else 0.0,
        "late_p50_ms": float(np.percentile(late_ms, 50)),
        "late_p95_ms": float(np.percentile(late_ms, 95)),
    }


def mode_intervals(calib: CalibSeries, end_ns: int) -> list[tuple[int, int, bool]]:
    """(start, end, calibrating) runs of the mode, the last one held to ``end_ns``."""
    runs: list[tuple[int, int, bool]] = []
    if len(calib.t_ns) == 0:
        return runs
    change = np.flatnonzero(np.diff(calib.calibrating.astype(np.int8))) + 1
    starts = np.concatenate([[0], change])
    for i, k in enumerate(starts):
        t_start = int(calib.t_ns[k])
        t_end = int(calib.t_ns[starts[i + 1]]) if i + 1 < len(starts) else max(end_ns, t_start)
        runs.append((t_start, t_end, bool(calib.calibrating[k])))
    return runs


def quality(session: Session) -> Quality:
    span = session.span_ns
    q = Quality(duration_s=(span[1] - span[0]) / 1e9)
    for unit, (t, seq) in sorted(session.imu.items()):
        q.imu[unit] = imu_quality(t, seq)
    for cam, stream in sorted(session.cameras.items()):
        q.cameras[cam] = camera_quality(stream, span)
    for joint, cal in sorted(session.calib.items()):
        modes: dict[str, float] = {"calibrating": 0.0, "inertial": 0.0}
        for a, b, calibrating in mode_intervals(cal, span[1]):
            modes["calibrating" if calibrating else "inertial"] += (b - a) / 1e9
        modes["unknown"] = max(0.0, q.duration_s - modes["calibrating"] - modes["inertial"])
        q.modes_s[joint] = modes
    q.rejected = {j: dict(c) for j, c in sorted(session.rejected.items())}
    q.undecodable = dict(session.undecodable)
    return q


# -- the analysis -------------------------------------------------------------------


@dataclass
class JointResult:
    joint: str
    source: str  # the series the repetitions were counted on
    repetitions: list[Repetition]
    truth_repetitions: list[Repetition] | None = None
    truth_rom: list[tuple[float, float] | None] | None = None
    fused_rmse_deg: float | None = None

    @property
    def tolerance_deg(self) -> float | None:
        if self.fused_rmse_deg is None or math.isnan(self.fused_rmse_deg):
            return None
        return max(2.0, 1.5 * self.fused_rmse_deg)

    def truth_errors_deg(self) -> list[float] | None:
        """Per repetition, the larger of |Δmin| and |Δmax| against the truth."""
        if self.truth_rom is None:
            return None
        out = []
        for rep, tr in zip(self.repetitions, self.truth_rom, strict=True):
            if tr is None:
                out.append(math.nan)
            else:
                out.append(max(abs(rep.min_deg - tr[0]), abs(rep.max_deg - tr[1])))
        return out

    def matches_truth(self) -> bool | None:
        """Same count as the truth and every ROM within max(2°, 1.5 × fused RMSE)."""
        if self.truth_repetitions is None:
            return None
        if len(self.truth_repetitions) != len(self.repetitions):
            return False
        tol = self.tolerance_deg
        errs = self.truth_errors_deg() or []
        if tol is None:
            return False
        return all(e <= tol for e in errs)


@dataclass
class Analysis:
    session: Session
    joints: dict[str, JointResult]
    quality: Quality
    params: DetectParams

    def summary(self) -> dict[str, Any]:
        t0 = self.session.span_ns[0]
        joints: dict[str, Any] = {}
        for name, r in self.joints.items():
            entry: dict[str, Any] = {
                "repetitions": len(r.repetitions),
                "rom_deg": [[_r2(x.min_deg), _r2(x.max_deg)] for x in r.repetitions],
                "excursion_deg": [_r2(x.excursion_deg) for x in r.repetitions],
                "peak_s": [_r2((x.peak_ns - t0) / 1e9) for x in r.repetitions],
                "source": r.source,
            }
            if r.truth_repetitions is not None:
                errs = r.truth_errors_deg() or []
                entry["truth"] = {
                    "repetitions": len(r.truth_repetitions),
                    "rom_deg": [
                        [_r2(tr[0]), _r2(tr[1])] if tr is not None else None
                        for tr in (r.truth_rom or [])
                    ],
                    "rom_error_deg": [_r2(e) for e in errs],
                    "fused_rmse_deg": _r2(r.fused_rmse_deg),
                    "tolerance_deg": _r2(r.tolerance_deg),
                    "ok": r.matches_truth(),
                }
            joints[name] = entry
        return {
            "recording": Path(self.session.path).name,
            "site": self.session.site,
            "subject": self.session.subject,
            "duration_s": _r2(self.quality.duration_s),
            "joints": joints,
            "quality": {
                "imu": {u: _round_dict(d) for u, d in self.quality.imu.items()},
                "cameras": {c: _round_dict(d) for c, d in self.quality.cameras.items()},
                "modes_s": {j: _round_dict(d) for j, d in self.quality.modes_s.items()},
                "rejected": self.quality.rejected,
                "undecodable": self.quality.undecodable,
            },
        }


def _r2(x: float | None) -> float | None:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return None
    return round(float(x), 2)


def _round_dict(d: dict[str, float]) -> dict[str, float | None]:
    return {k: _r2(v) for k, v in d.items()}


def analyse(session: Session, params: DetectParams = DetectParams()) -> Analysis:
    results: dict[str, JointResult] = {}
    for joint in session.joints:
        sources = session.angles.get(joint, {})
        source = next((s for s in DETECT_ORDER if s in sources and len(sources[s].t_ns)), None)
        if source is None:
            continue
        series = sources[source]
        if params.settle_s > 0 and len(series.t_ns):
            keep = series.t_ns >= series.t_ns[0] + int(params.settle_s * 1e9)
            var = series.var_rad2[keep] if series.var_rad2 is not None else None
            series = AngleSeries(series.t_ns[keep], series.angle_rad[keep], var)
        reps = detect_repetitions(series.t_ns, series.deg, params)
        result = JointResult(joint, source, reps)
        truth = session.truth.get(joint)
        if truth is not None and len(truth.t_ns) > 1:
            result.truth_repetitions = detect_repetitions(truth.t_ns, truth.deg, params)
            result.truth_rom = [rom_in_window(truth, r) for r in reps]
            if "fused" in sources:
                result.fused_rmse_deg = rmse_deg(sources["fused"], truth)
        results[joint] = result
    return Analysis(session, results, quality(session), params)


# -- figures --------------------------------------------------------------------------


def _thin(t: I64, y: F64, max_points: int = 3000) -> tuple[I64, F64]:
    step = max(1, len(t) // max_points)
    return t[::step], y[::step]


def joint_figure(analysis: Analysis, joint: str) -> Figure:
    """Fig. 4/5 style: angles from every source, calibration shaded, b_ω and e_θ below."""
    s = analysis.session
    t0 = s.span_ns[0]
    cal = s.calib.get(joint)
    fig = Figure(figsize=(10, 6.2 if cal is not None else 4.6), dpi=100)
    if cal is not None:
        ax, axc = fig.subplots(2, 1, sharex=True, height_ratios=[3, 1.3])
    else:
        ax, axc = fig.subplots(1, 1), None
    sources = s.angles.get(joint, {})
    for src in SOURCES:
        series = sources.get(src)
        if series is None or len(series.t_ns) == 0:
            continue
        secs = (series.t_ns - t0) / 1e9
        if src == "camera":
            ax.plot(secs, series.deg, ".", ms=2.5, color=COLORS[src], label="camera (Eq. 1)")
            continue
        tt, yy = _thin(series.t_ns, series.deg)
        label = {"gyro": "gyro (Eq. 2)", "accel": "accel (Eq. 3)", "fused": "fused (KF)"}[src]
        ax.plot(
            (tt - t0) / 1e9,
            yy,
            "-",
            lw=1.4 if src == "fused" else 0.9,
            color=COLORS[src],
            label=label,
            alpha=1.0 if src == "fused" else 0.8,
        )
        if src == "fused" and series.var_rad2 is not None:
            tv, var = _thin(series.t_ns, series.var_rad2)
            _, yv = _thin(series.t_ns, series.deg)
            band = 2.0 * np.degrees(np.sqrt(np.nan_to_num(var, nan=0.0)))
            ax.fill_between(
                (tv - t0) / 1e9,
                yv - band,
                yv + band,
                color=COLORS[src],
                alpha=0.2,
                lw=0,
                label="fused ±2σ",
            )
    truth = s.truth.get(joint)
    if truth is not None:
        tt, yy = _thin(truth.t_ns, truth.deg)
        ax.plot((tt - t0) / 1e9, yy, "--", lw=1.0, color=COLORS["truth"], label="truth")
    result = analysis.joints.get(joint)
    if result is not None:
        for i, rep in enumerate(result.repetitions, 1):
            x = (rep.peak_ns - t0) / 1e9
            peak = rep.max_deg if abs(rep.max_deg) >= abs(rep.min_deg) else rep.min_deg
            ax.annotate(
                str(i),
                (x, peak),
                textcoords="offset points",
                xytext=(0, 4),
                ha="center",
                fontsize=8,
            )
    shaded = False
    if cal is not None:
        for a, b, calibrating in mode_intervals(cal, s.span_ns[1]):
            if calibrating:
                for axis in (ax, axc):
                    axis.axvspan(
                        (a - t0) / 1e9,
                        (b - t0) / 1e9,
                        color="#f2d16b",
                        alpha=0.3,
                        lw=0,
                        label="calibrating (camera)" if not shaded else None,
                    )
                    shaded = True
        secs = (cal.t_ns - t0) / 1e9
        axc.step(
            secs,
            np.degrees(cal.gyro_bias_rad_s),
            where="post",
            color=COLORS["gyro"],
            label="gyro bias b_ω (°/s)",
        )
        axc.step(
            secs,
            np.degrees(cal.accel_offset_rad),
            where="post",
            color=COLORS["accel"],
            label="accel offset e_θ (°)",
        )
        axc.set_ylabel("calibration")
        axc.legend(loc="upper right", fontsize=7)
        axc.grid(alpha=0.3)
        axc.set_xlabel("time (s)")
    else:
        ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{joint} (°)")
    ax.set_title(f"{joint}: angle by source, calibration periods shaded")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7, ncol=3)
    fig.tight_layout()
    return fig


def rom_figure(analysis: Analysis) -> Figure | None:
    """Range of motion of each repetition (floating bars), truth as ticks."""
    joints = [j for j, r in analysis.joints.items() if r.repetitions]
    if not joints:
        return None
    fig = Figure(figsize=(10, 1.0 + 1.6 * len(joints)), dpi=100)
    axes = fig.subplots(len(joints), 1, squeeze=False)[:, 0]
    for axis, joint in zip(axes, joints, strict=True):
        r = analysis.joints[joint]
        idx = np.arange(1, len(r.repetitions) + 1)
        lows = np.array([x.min_deg for x in r.repetitions])
        highs = np.array([x.max_deg for x in r.repetitions])
        axis.bar(
            idx,
            highs - lows,
            bottom=lows,
            color=COLORS["fused"],
            alpha=0.7,
            width=0.6,
            label=f"ROM ({r.source})",
        )
        if r.truth_rom is not None:
            for i, tr in zip(idx, r.truth_rom, strict=True):
                if tr is not None:
                    axis.hlines(tr, i - 0.35, i + 0.35, colors="k", lw=1.2)
        axis.set_ylabel(f"{joint} (°)", fontsize=8)
        axis.set_xticks(idx)
        axis.grid(alpha=0.3, axis="y")
    axes[-1].set_xlabel("repetition (black ticks: truth min/max)")
    axes[0].set_title("Range of motion per repetition")
    fig.tight_layout()
    return fig


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


# -- the page ---------------------------------------------------------------------------


def _side_split(joints: Sequence[str]) -> dict[str, dict[str, str]]:
    """``{"knee": {"left": "knee_left", "right": "knee_right"}, "x_incl": {"-": ...}}``."""
    groups: dict[str, dict[str, str]] = defaultdict(dict)
    for j in joints:
        for side in ("left", "right"):
            if j.endswith("_" + side):
                groups[j[: -len(side) - 1]][side] = j
                break
            if f"_{side}_" in j:
                groups[j.replace(f"_{side}_", "_")][side] = j
                break
        else:
            groups[j]["-"] = j
    return dict(groups)


def _table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in row) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _fmt(x: object) -> str:
    if isinstance(x, float):
        return "–" if not math.isfinite(x) else f"{x:.1f}"
    if x is None:
        return "–"
    return str(x)


CSS = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:0.6em 0 1.4em}
th,td{border:1px solid #ccc;padding:3px 9px;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
img{max-width:100%;border:1px solid #eee}.ok{color:#1a7f37}.bad{color:#b42318}
.note{color:#666;font-size:0.9em}
"""


def render_html(analysis: Analysis, figures: dict[str, bytes]) -> str:
    s = analysis.session
    q = analysis.quality
    out: list[str] = []
    add = out.append
    add("<!doctype html><html><head><meta charset='utf-8'>")
    add(f"<title>jointflow report: {html.escape(s.subject)}</title><style>{CSS}</style></head>")
    add("<body>")
    add(f"<h1>Session report: {html.escape(s.site)} / {html.escape(s.subject)}</h1>")
    add(
        f"<p>Recording <code>{html.escape(Path(s.path).name)}</code>, "
        f"{q.duration_s:.1f} s, joints: {html.escape(', '.join(s.joints) or 'none')}.</p>"
    )
    if s.other_subjects:
        add(
            f"<p class='note'>The recording also holds: "
            f"{html.escape(', '.join(s.other_subjects))} (not in this report; "
            "choose with --subject).</p>"
        )

    add("<h2>Summary</h2>")
    rows: list[list[object]] = []
    for base, sides in sorted(_side_split(list(analysis.joints)).items()):
        for side, joint in sorted(sides.items()):
            r = analysis.joints[joint]
            exc = [x.excursion_deg for x in r.repetitions]
            rows.append(
                [
                    base,
                    side,
                    len(r.repetitions),
                    float(np.mean(exc)) if exc else None,
                    min((x.min_deg for x in r.repetitions), default=None),
                    max((x.max_deg for x in r.repetitions), default=None),
                    r.source,
                ]
            )
        if {"left", "right"} <= set(sides):
            le = [x.excursion_deg for x in analysis.joints[sides["left"]].repetitions]
            ri = [x.excursion_deg for x in analysis.joints[sides["right"]].repetitions]
            if le and ri:
                rows.append(
                    [
                        base,
                        "|left − right|",
                        abs(len(le) - len(ri)),
                        abs(float(np.mean(le)) - float(np.mean(ri))),
                        None,
                        None,
                        "",
                    ]
                )
    add(
        _table(
            [
                "joint",
                "side",
                "repetitions",
                "mean excursion (°)",
                "min (°)",
                "max (°)",
                "counted on",
            ],
            rows,
        )
    )
    if "rom" in figures:
        add(_img(figures["rom"], "range of motion per repetition"))

    add("<h2>Repetitions</h2>")
    for joint, r in analysis.joints.items():
        add(f"<h3>{html.escape(joint)}: {len(r.repetitions)} repetitions</h3>")
        t0 = s.span_ns[0]
        errs = r.truth_errors_deg()
        header = ["#", "start (s)", "peak (s)", "end (s)", "min (°)", "max (°)", "excursion (°)"]
        if r.truth_rom is not None:
            header += ["truth min (°)", "truth max (°)", "error (°)"]
        rrows: list[list[object]] = []
        for i, rep in enumerate(r.repetitions):
            row: list[object] = [
                i + 1,
                (rep.start_ns - t0) / 1e9,
                (rep.peak_ns - t0) / 1e9,
                (rep.end_ns - t0) / 1e9,
                rep.min_deg,
                rep.max_deg,
                rep.excursion_deg,
            ]
            if r.truth_rom is not None:
                tr = r.truth_rom[i]
                row += [tr[0] if tr else None, tr[1] if tr else None, errs[i] if errs else None]
            rrows.append(row)
        add(_table(header, rrows))
        if r.truth_repetitions is not None:
            ok = r.matches_truth()
            cls = "ok" if ok else "bad"
            add(
                f"<p class='{cls}'>Against the simulated truth: {len(r.truth_repetitions)} "
                f"repetitions; fused RMSE {_fmt(r.fused_rmse_deg)}°, tolerance "
                f"max(2°, 1.5 × RMSE) = {_fmt(r.tolerance_deg)}°: "
                f"{'within' if ok else 'NOT within'}.</p>"
            )
        if f"joint:{joint}" in figures:
            add(_img(figures[f"joint:{joint}"], f"{joint} angles"))

    add("<h2>Data quality</h2>")
    if q.imu:
        add("<h3>Inertial units</h3>")
        add(
            _table(
                ["unit", "received", "lost", "lost (%)", "duplicates", "rate (Hz)"],
                [
                    [
                        u,
                        int(d["received"]),
                        int(d["lost"]),
                        d["lost_pct"],
                        int(d["duplicates"]),
                        d["rate_hz"],
                    ]
                    for u, d in q.imu.items()
                ],
            )
        )
    else:
        add("<p class='note'>No imu/ topics in the recording: samples lost unknown.</p>")
    if q.cameras:
        add("<h3>Camera</h3>")
        add(
            _table(
                [
                    "camera",
                    "frames",
                    "rate (Hz)",
                    "coverage (%)",
                    "longest gap (s)",
                    "late p50 (ms)",
                    "late p95 (ms)",
                ],
                [
                    [
                        c,
                        int(d["frames"]),
                        d.get("rate_hz"),
                        d["coverage_pct"],
                        d.get("longest_gap_s"),
                        d.get("late_p50_ms"),
                        d.get("late_p95_ms"),
                    ]
                    for c, d in q.cameras.items()
                ],
            )
        )
        add(
            f"<p class='note'>Coverage: time between consecutive frames no more than "
            f"{CAMERA_PRESENT_GAP_S} s apart, over the session.</p>"
        )
    else:
        add("<p class='note'>No skeleton/ topics in the recording: camera coverage unknown.</p>")
    if q.modes_s:
        add("<h3>Time in each mode</h3>")
        add(
            _table(
                ["joint", "calibrating (s)", "inertial (s)", "unknown (s)"],
                [[j, d["calibrating"], d["inertial"], d["unknown"]] for j, d in q.modes_s.items()],
            )
        )
    if q.rejected:
        add("<h3>Rejected corrections (gross errors)</h3>")
        add(
            _table(
                ["joint", "source", "rejected"],
                [[j, src, n] for j, c in q.rejected.items() for src, n in sorted(c.items())],
            )
        )
    if q.undecodable:
        add(f"<p class='bad'>Messages that did not decode: {html.escape(str(q.undecodable))}</p>")
    p = analysis.params
    add(
        f"<p class='note'>Repetitions: excursions of at least max({p.min_excursion_deg}°, "
        f"{p.rel_prominence} × range), at least {p.min_period_s} s apart, on the angle smoothed "
        f"over {p.smooth_s} s. jointflow report.</p>"
    )
    add("</body></html>")
    return "\n".join(out)


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f"<p><img alt='{html.escape(alt)}' src='data:image/png;base64,{data}'></p>"


@dataclass
class Report:
    analysis: Analysis
    summary: dict[str, Any]
    html_path: Path
    summary_path: Path
    figure_paths: list[Path]

    def truth_failures(self) -> list[str]:
        """Joints whose count or ROM does not match the truth (empty: all match)."""
        bad = []
        for joint, r in self.analysis.joints.items():
            if r.matches_truth() is False:
                truth_n = len(r.truth_repetitions or [])
                bad.append(
                    f"{joint}: {len(r.repetitions)} repetitions (truth {truth_n}), "
                    f"ROM errors {r.truth_errors_deg()} vs tolerance {r.tolerance_deg}"
                )
        return bad


def build_report(
    recording: str | Path,
    out_dir: str | Path,
    *,
    params: DetectParams = DetectParams(),
    subject: str | None = None,
) -> Report:
    """Read a recording, write ``report.html``, ``summary.json`` and figures to ``out_dir``.

    This is the function to call from code (the demo, benchmarks, tests);
    ``Report.truth_failures()`` says whether a simulated session's repetitions
    and ranges of motion match its truth within max(2°, 1.5 × fused RMSE).
    """
    return write_report(load_session(recording, subject=subject), out_dir, params=params)


def write_report(
    session: Session, out_dir: str | Path, *, params: DetectParams = DetectParams()
) -> Report:
    """``build_report`` for a session already read (``session_from_messages``)."""
    analysis = analyse(session, params)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures: dict[str, bytes] = {}
    paths: list[Path] = []
    for joint in session.joints:
        if joint in session.angles:
            png = _png(joint_figure(analysis, joint))
            figures[f"joint:{joint}"] = png
            path = out / f"fig_{joint}.png"
            path.write_bytes(png)
            paths.append(path)
    rom = rom_figure(analysis)
    if rom is not None:
        figures["rom"] = _png(rom)
        path = out / "fig_rom.png"
        path.write_bytes(figures["rom"])
        paths.append(path)
    summary = analysis.summary()
    summary_path = out / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    html_path = out / "report.html"
    html_path.write_text(render_html(analysis, figures), encoding="utf-8")
    return Report(analysis, summary, html_path, summary_path, paths)


# -- command line ---------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="FILE.mcap", help="a jointflow recording")
    parser.add_argument(
        "-o",
        "--output",
        metavar="DIR",
        required=True,
        help="directory for report.html, summary.json and the figures",
    )
    parser.add_argument(
        "--subject",
        default=None,
        help="SITE/SUBJECT or SUBJECT to report (default: the one with most data)",
    )
    parser.add_argument(
        "--min-excursion-deg",
        type=float,
        default=DetectParams.min_excursion_deg,
        help="smallest excursion that counts as a repetition (default: %(default)s)",
    )
    parser.add_argument(
        "--min-period-s",
        type=float,
        default=DetectParams.min_period_s,
        help="shortest time between two repetitions (default: %(default)s)",
    )


def main(args: argparse.Namespace) -> int:
    from pipeline.cli import UserError

    try:
        params = DetectParams(
            min_excursion_deg=args.min_excursion_deg, min_period_s=args.min_period_s
        )
        report = build_report(args.recording, args.output, params=params, subject=args.subject)
    except ValueError as e:
        raise UserError(str(e)) from None
    for joint, entry in report.summary["joints"].items():
        roms = ", ".join(f"{lo:.0f}–{hi:.0f}°" for lo, hi in entry["rom_deg"])
        print(f"{joint}: {entry['repetitions']} repetitions  {roms}")
    print(f"report: {report.html_path}")
    return 0
