"""``jointflow report FILE.mcap -o DIR``: the session report a physiotherapist reads.

The page (docs/report.md), in the order it is read: the exercise, side, date
and subject, how the angles are signed; the repetitions counted from the
movement (stands of a sit-to-stand, squats, abductions), with the range of
motion of each and its mean ± SD, the duration and peak angular velocity; the
standard outcome where the exercise has one (stands in 30 s, time for five
sit-to-stands) and cited reference ranges; left/right symmetry where both
sides are measured; the repetitions overlaid on one normalised time scale;
the angle over time, scaled to the measured (fused) angle, with the camera
and a reference where the recording has them (each source's own curve with
``--sources``); and a data-quality section that is always there.

Input: a recording in the layout of docs/contract.md §5, by key (any site and
subject; the subject with the most angle samples is reported, the others are
named):

- ``jf/{site}/{subject}/angle/{joint}/{source}`` (JointAngle, rad; ``var_rad2``
  rad² where known), ``source`` one of gyro, accel, camera, fused;
- ``jf/{site}/{subject}/truth/{joint}`` (JointAngle, rad): a reference (a
  simulated session's true angle, an optical system's);
- ``jf/{site}/{subject}/calib/{joint}`` (CalibState: mode, b_ω rad/s, e_θ rad);
- ``jf/{site}/{subject}/imu/{unit}`` (ImuSample: only ``seq`` and ``t_ns``, to
  count samples lost);
- ``jf/{site}/{subject}/skeleton/{camera}`` (SkeletonFrame: capture ``t_ns``,
  ``seq`` and the log time: coverage, lateness, frames the camera did not send);
- ``jf/{site}/{subject}/diag/{operator}/filter/{joint}`` (FilterDiag: counts of
  rejected corrections);
- the batch keys of these (``…/batch``, docs/deviations.md item 9), read column
  by column into the same series as their per-sample keys;
- the metadata records ``jointflow.session`` (the exercise, the joints' kinds),
  ``jointflow`` (who wrote the file, the input of a ``process`` output),
  ``jointflow.recovered``.

Output, in DIR: ``report.html`` (self-contained: the PNG figures are embedded
as data URIs; A4 print layout), the same figures as ``fig_*.png``, and
``summary.json`` shaped ``{"joints": {JOINT: {"repetitions": n, "rom_deg":
[[min, max], ...], ...}}, "exercise": {"sides": {SIDE: {"repetitions": n,
"partial": {"start": n, "end": n}, "seen_before": n, ...}}}, "quality": {...}}``
(degrees, seconds; per joint also ``excursion_deg``, ``peak_s``,
``duration_s``, ``peak_velocity_deg_s`` and, with a reference, ``truth``: the
same figures from the reference and the errors).

Repetitions are counted once per exercise and side, on the joint the exercise
moves (the knee for a sit-to-stand or a squat, the shoulder for an
abduction; otherwise the joint with the largest range), in the direction it
moves (a stand extends the knee from seated). The angle (fused, else camera,
accel, gyro) is averaged into 10 ms bins and smoothed (Savitzky-Golay, which
keeps the peaks); each excursion whose prominence is at least
``max(min_excursion_deg, rel_prominence × robust range)`` is one repetition,
its window running from the lowest point before it to the lowest point after
it. The estimate's first ``settle_s`` (1 s) are left out while its filter
settles, except a knee's or ankle's hinge found from data, whose filter starts
settled at the rest pose (``settled_ns``). A repetition cut by the start or end
of the estimate (the first has no rest before it) is not counted, and is
reported (``partial`` in the summary, a note on the page), as are those the
camera saw before the estimate began (``seen_before``). The other joints
of that side are measured in the same windows. Per repetition: the range of
motion (min, max of the smoothed angle in the window), the duration (from
leaving rest, 10 % of the excursion, to being back, 10 %), the peak angular
velocity (the largest |dθ/dt| of the smoothed angle in that time).
"""

from __future__ import annotations

import argparse
import base64
import datetime as dt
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
    TimesColumn,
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
    "camera": "#555555",
    "fused": "#1f5fa8",
    "truth": "#e07b00",
}
#: what each source is called on the page
SOURCE_WORDS = {
    "fused": "measured (sensors, corrected by the camera)",
    "camera": "camera alone",
    "accel": "accelerometers alone",
    "gyro": "gyroscopes alone",
    "truth": "reference",
}
GRID_S = 0.01  # bin width of the resampled angle used for repetitions
CAMERA_PRESENT_GAP_S = 0.5  # frames closer than this count as continuous coverage
#: fraction of a repetition's excursion that marks leaving rest and being back
ONSET_FRACTION = 0.1
#: a repetition whose bases are further than this fraction of its excursion
#: from the resting level was cut by the start or the end of the estimate
CUT_FRACTION = 0.25
NORMALISED_POINTS = 101


# -- what the page says about exercises and joints ---------------------------------


@dataclass(frozen=True)
class Reference:
    what: str
    value: str
    source: str  # short citation, the full one in REFERENCES


@dataclass(frozen=True)
class Exercise:
    name: str
    #: the joint kind whose movement is counted
    counted_kind: str
    #: the word for one repetition, and its plural
    rep: tuple[str, str]
    #: +1: a repetition raises the angle from rest (flexion, abduction), -1 lowers it
    direction: int
    outcomes: tuple[str, ...] = ()
    references: tuple[Reference, ...] = ()


REFERENCES = {
    "Roaas & Andersson 1982": "Roaas A, Andersson GBJ. Normal range of motion of the hip, knee "
    "and ankle joints in male subjects, 30–40 years of age. Acta Orthop Scand 1982;53:205–8.",
    "Soucie et al. 2011": "Soucie JM, Wang C, Forsyth A, et al. Range of motion measurements: "
    "reference values and a database for comparison studies. Haemophilia 2011;17:500–7 "
    "(the CDC normal joint range of motion study).",
    "Boone & Azen 1979": "Boone DC, Azen SP. Normal range of motion of joints in male subjects. "
    "J Bone Joint Surg Am 1979;61:756–9.",
    "Jones et al. 1999": "Jones CJ, Rikli RE, Beam WC. A 30-s chair-stand test as a measure of "
    "lower body strength in community-residing older adults. Res Q Exerc Sport "
    "1999;70:113–9.",
    "Rikli & Jones 1999": "Rikli RE, Jones CJ. Functional fitness normative scores for "
    "community-residing older adults, ages 60–94. J Aging Phys Act 1999;7:162–81.",
    "Bohannon 2006": "Bohannon RW. Reference values for the five-repetition sit-to-stand test: "
    "a descriptive meta-analysis of data from elders. Percept Mot Skills 2006;103:215–22.",
    "Robinson et al. 1987": "Robinson RO, Herzog W, Nigg BM. Use of force platform variables to "
    "quantify the effects of chiropractic manipulation on gait symmetry. J Manipulative "
    "Physiol Ther 1987;10:172–6.",
}

KNEE_ROM = Reference(
    "knee flexion, full active range, adults",
    "about 140° (143° in men aged 30–40; 133–142° across adult age and sex groups)",
    "Roaas & Andersson 1982; Soucie et al. 2011",
)
ANKLE_ROM = Reference(
    "ankle dorsiflexion, full active range, adults, the foot unloaded",
    "about 15° (men aged 30–40); standing on the foot (a squat, a lunge) takes it further",
    "Roaas & Andersson 1982",
)
SHOULDER_ROM = Reference(
    "shoulder abduction, full active range, adults",
    "about 180° (184° in men)",
    "Boone & Azen 1979",
)
CHAIR_STAND = Reference(
    "30 s chair stand, below average if fewer than",
    "women 12 (60–64 y), 11 (65–69), 10 (70–79), 9 (80–84), 8 (85–89), 4 (90–94); "
    "men 14 (60–64), 12 (65–74), 11 (75–79), 10 (80–84), 8 (85–89), 7 (90–94)",
    "Jones et al. 1999; Rikli & Jones 1999",
)
FIVE_STS = Reference(
    "five-times sit-to-stand, worse than average if longer than",
    "11.4 s (60–69 y), 12.6 s (70–79 y), 14.8 s (80–89 y)",
    "Bohannon 2006",
)

EXERCISES: dict[str, Exercise] = {
    "sit_to_stand": Exercise(
        "Sit-to-stand",
        "knee",
        ("stand", "stands"),
        -1,  # seated is the rest (knee flexed ~90°): a stand extends the knee
        outcomes=("chair_stand_30s", "five_sit_to_stand_s"),
        references=(CHAIR_STAND, FIVE_STS, KNEE_ROM, ANKLE_ROM),
    ),
    "squat": Exercise("Squat", "knee", ("squat", "squats"), +1, references=(KNEE_ROM, ANKLE_ROM)),
    "shoulder_abduction": Exercise(
        "Shoulder abduction",
        "shoulder_abduction",
        ("abduction", "abductions"),
        +1,
        references=(SHOULDER_ROM,),
    ),
}
#: any other task (or none recorded): counted on the joint with the largest range
GENERIC = Exercise("Exercise", "", ("repetition", "repetitions"), 0)

#: joint kind -> (name on the page, what a positive angle is)
KIND_WORDS = {
    "knee": ("knee", "0° straight, flexion +"),
    "ankle": ("ankle", "0° foot at right angles to the shank, dorsiflexion (toes up) +"),
    "shoulder_abduction": ("shoulder", "0° arm by the side, abduction +"),
    "inclination": ("segment", "inclination from vertical"),
}


# -- reading a recording --------------------------------------------------------


class _Seq(msgspec.Struct):
    """The part of an ImuSample the report needs (decoded fast, not validated)."""

    t_ns: int
    seq: int


class _SeqBatch(msgspec.Struct):
    """The part of an ImuBatch the report needs: sample i is (ts_ns[i], seq + i)."""

    seq: int
    ts_ns: TimesColumn  # the binary column, or an older recording's list

    def times(self) -> list[int]:
        ts = self.ts_ns
        return np.frombuffer(ts, "<i8").tolist() if isinstance(ts, bytes) else ts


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
    #: a knee's or ankle's hinge found from data (``hinge`` set: ``[filter] method = "vqf"``)
    hinge: npt.NDArray[np.bool_]
    recalibration_needed: npt.NDArray[np.bool_]


@dataclass
class CameraStream:
    t_ns: I64  # capture times
    log_ns: I64  # receive times
    seq: I64  # the camera's frame counter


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
    #: the recording's metadata records (name -> str -> str)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    #: every key of the recording, for an error saying what it holds
    topics: list[str] = field(default_factory=list)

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

    @property
    def task(self) -> str:
        return str(self.session_toml().get("task", ""))

    def session_toml(self) -> dict[str, Any]:
        """The recorded SESSION.toml as a table ({} where none was recorded)."""
        import tomllib

        text = self.metadata.get("jointflow.session", {}).get("text", "")
        try:
            return tomllib.loads(text) if text else {}
        except tomllib.TOMLDecodeError:
            return {}

    def joint_kind(self, joint: str) -> str:
        kind = self.session_toml().get("joints", {}).get(joint, {}).get("kind")
        if isinstance(kind, str):
            return kind
        base = side_of(joint)[0]
        return "shoulder_abduction" if base.startswith("shoulder") else base


def side_of(joint: str) -> tuple[str, str]:
    """``("knee", "right")`` of ``knee_right``; ``(joint, "")`` without a side."""
    for side in ("left", "right"):
        if joint.endswith("_" + side):
            return joint[: -len(side) - 1], side
        if f"_{side}_" in joint:
            return joint.replace(f"_{side}_", "_"), side
    return joint, ""


def iter_recording(path: str | Path) -> Iterator[tuple[int, str, bytes]]:
    """(log time ns, zenoh key, payload) of every message, in log-time order
    (pipeline.mcap_io's reader)."""
    from pipeline.mcap_io import iter_messages

    for m in iter_messages(path):
        yield m.log_ns, m.topic, m.data


def load_session(path: str | Path, *, subject: str | None = None) -> Session:
    """Read a recording into arrays; ``subject`` is ``site/subject`` or ``subject``."""
    from pipeline.mcap_io import read_info

    path = str(path)
    if not Path(path).is_file():
        raise FileNotFoundError(path)
    try:
        info = read_info(path)
        topics = sorted({c.topic for c in info.channels.values()})
        session = session_from_messages(iter_recording(path), name=path, subject=subject)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None
    except Exception as e:  # the mcap library raises its own types on a bad file
        if isinstance(e, OSError):
            raise
        raise ValueError(f"{path}: not a readable MCAP recording ({e})") from None
    session.metadata = info.metadata
    session.topics = topics
    return session


def session_from_messages(
    messages: Iterable[tuple[int, str, bytes]],
    *,
    name: str = "",
    subject: str | None = None,
    metadata: dict[str, dict[str, str]] | None = None,
) -> Session:
    """The same as ``load_session`` from (log time ns, key, JSON payload) triples."""
    rows: dict[tuple[str, str], dict[str, list[Any]]] = defaultdict(lambda: defaultdict(list))
    angle_count: Counter[tuple[str, str]] = Counter()
    undecodable: Counter[str] = Counter()
    topics: set[str] = set()
    seq_decoder = msgspec.json.Decoder(_Seq)
    seq_batch_decoder = msgspec.json.Decoder(_SeqBatch)
    angle_decoder, angle_batch_decoder = decoder(JointAngle), decoder(JointAngleBatch)
    for log_ns, key, data in messages:
        topics.add(key)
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
                    angle_count[who] += len(b)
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
                    times = sb.times()
                    cols[0].extend(times)
                    cols[1].extend(range(sb.seq, sb.seq + len(times)))
                else:
                    s = seq_decoder.decode(data)
                    cols[0].append(s.t_ns)
                    cols[1].append(s.seq)
            elif kind == "skeleton" and len(rest) == 1 and not batch:
                frame = decoder(SkeletonFrame).decode(data)
                bucket[f"skeleton/{rest[0]}"].append((frame.t_ns, log_ns, frame.seq))
            elif kind == "diag" and len(rest) == 3 and rest[1] == "filter":
                if batch:
                    db = decoder(FilterDiagBatch).decode(data)
                    rejected = int(np.count_nonzero(db.rejected))
                    if rejected:
                        bucket[f"rejected/{rest[2]}"].extend([db.source] * rejected)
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
    session = _to_session(name, chosen, rows[chosen], undecodable, others)
    session.metadata = metadata or {}
    session.topics = sorted(topics)
    return session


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
            t += m.ts_ns.tolist()
            a += m.angle_rad.tolist()
            if m.var_rad2_le:
                v += m.var_rad2.tolist()
                has_var = True
            else:
                v += [nan] * len(m)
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
                np.array([c.hinge is not msgspec.UNSET for c in cs], dtype=bool),
                np.array([c.recalibration_needed for c in cs], dtype=bool),
            )
        elif kind == "imu":
            imu[rest] = (np.asarray(items[0], dtype=np.int64), np.asarray(items[1], dtype=np.int64))
        elif kind == "skeleton":
            arr = np.array(items, dtype=np.int64).reshape(-1, 3)
            order = np.argsort(arr[:, 0], kind="stable")
            cameras[rest] = CameraStream(arr[order, 0], arr[order, 1], arr[order, 2])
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
    #: left out of repetitions and ROM (``settled_ns``: not a hinge's that starts settled)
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
    start_ns: int  # the window: rest before ...
    peak_ns: int
    end_ns: int  # ... rest after
    min_deg: float
    max_deg: float
    onset_ns: int = 0  # leaving rest (ONSET_FRACTION of the excursion)
    reached_ns: int = 0  # at the far position (1 - ONSET_FRACTION)
    back_ns: int = 0  # back at rest (ONSET_FRACTION)
    peak_velocity_deg_s: float = math.nan

    @property
    def excursion_deg(self) -> float:
        return self.max_deg - self.min_deg

    @property
    def duration_s(self) -> float:
        return (self.back_ns - self.onset_ns) / 1e9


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


def smooth(values: F64, *, window_s: float, step_s: float = GRID_S, deriv: int = 0) -> F64:
    """Savitzky-Golay smoothing (cubic), which keeps the height of the peaks;
    ``deriv`` 1: its derivative per second."""
    n = round(window_s / step_s) | 1  # odd
    if n < 5 or len(values) < n:
        if deriv:
            return np.gradient(values, step_s) if len(values) > 1 else np.zeros_like(values)
        return values.copy()
    out = savgol_filter(values, n, 3, deriv=deriv, delta=step_s)
    return np.asarray(out, dtype=np.float64)


@dataclass
class Curve:
    """A series on the 10 ms grid, smoothed, with its rate (°/s)."""

    t_ns: I64
    deg: F64
    rate_deg_s: F64

    @classmethod
    def of(cls, t_ns: I64, angle_deg: F64, params: DetectParams) -> Curve:
        order = np.argsort(t_ns, kind="stable")
        grid_t, x = resample(t_ns[order], angle_deg[order])
        return cls(
            grid_t,
            smooth(x, window_s=params.smooth_s),
            smooth(x, window_s=max(params.smooth_s, 0.05), deriv=1),
        )


def detect_repetitions(
    t_ns: I64, angle_deg: F64, params: DetectParams = DetectParams(), *, direction: int = 0
) -> list[Repetition]:
    """The repetitions of an exercise in one joint's angle (see the module doc);
    ``direction`` +1 or -1: the way a repetition moves the angle from rest,
    0: away from where the angle spends its time."""
    if len(t_ns) < 10:
        return []
    return _repetitions(Curve.of(t_ns, angle_deg, params), params, direction)[0]


def _repetitions(
    c: Curve, params: DetectParams, direction: int
) -> tuple[list[Repetition], list[str]]:
    """The whole repetitions, and where the cut ones were ("start", "end")."""
    x = c.deg
    lo, med, hi = np.percentile(x, [1.0, 50.0, 99.0])
    spread = hi - lo
    if spread < params.min_excursion_deg:
        return [], []
    sign = float(direction) if direction else (1.0 if (hi - med) >= (med - lo) else -1.0)
    s = sign * x
    prominence = max(params.min_excursion_deg, params.rel_prominence * spread)
    distance = max(1, int(params.min_period_s / GRID_S))
    peaks, props = find_peaks(s, prominence=prominence, distance=distance)
    if len(peaks) == 0:
        return [], []
    bounds = [int(props["left_bases"][0])]
    for a, b in itertools.pairwise(peaks):
        bounds.append(int(a + np.argmin(s[a : b + 1])))
    bounds.append(int(props["right_bases"][-1]))
    # the resting level: where the windows begin and end, most of them whole
    rest = float(np.median([s[b] for b in bounds]))
    reps = []
    cut = []
    for i, p in enumerate(peaks):
        lo_i, hi_i = bounds[i], bounds[i + 1]
        top = float(s[p])
        exc = top - rest
        if exc <= 0 or max(s[lo_i], s[hi_i]) - rest > CUT_FRACTION * exc:
            # cut by the start or the end of the series: not a whole repetition
            cut.append("start" if p < len(s) / 2 else "end")
            continue
        rise = s[lo_i : p + 1]
        fall = s[p : hi_i + 1]
        base_before, base_after = float(s[lo_i]), float(s[hi_i])
        onset = lo_i + _last_at_or_below(rise, base_before + ONSET_FRACTION * (top - base_before))
        reached = lo_i + int(np.argmax(rise >= top - ONSET_FRACTION * (top - base_before)))
        back = p + int(np.argmax(fall <= base_after + ONSET_FRACTION * (top - base_after)))
        window = x[lo_i : hi_i + 1]
        moving = np.abs(c.rate_deg_s[onset : back + 1])
        reps.append(
            Repetition(
                start_ns=int(c.t_ns[lo_i]),
                peak_ns=int(c.t_ns[p]),
                end_ns=int(c.t_ns[hi_i]),
                min_deg=float(window.min()),
                max_deg=float(window.max()),
                onset_ns=int(c.t_ns[onset]),
                reached_ns=int(c.t_ns[reached]),
                back_ns=int(c.t_ns[back]),
                peak_velocity_deg_s=float(moving.max()) if len(moving) else math.nan,
            )
        )
    return reps, cut


def _last_at_or_below(x: F64, level: float) -> int:
    below = np.flatnonzero(x <= level)
    return int(below[-1]) if len(below) else 0


def in_windows(c: Curve, reps: Sequence[Repetition]) -> list[Repetition]:
    """Another joint measured in the repetitions of the counted joint."""
    out = []
    for r in reps:
        w = (c.t_ns >= r.start_ns) & (c.t_ns <= r.end_ns)
        m = (c.t_ns >= r.onset_ns) & (c.t_ns <= r.back_ns)
        if not w.any():
            continue
        window = c.deg[w]
        rest = (window[0] + window[-1]) / 2  # the window begins and ends at rest
        peak = int(np.flatnonzero(w)[0] + np.argmax(np.abs(window - rest)))
        out.append(
            Repetition(
                start_ns=r.start_ns,
                peak_ns=int(c.t_ns[peak]),
                end_ns=r.end_ns,
                min_deg=float(window.min()),
                max_deg=float(window.max()),
                onset_ns=r.onset_ns,
                reached_ns=r.reached_ns,
                back_ns=r.back_ns,
                peak_velocity_deg_s=float(np.abs(c.rate_deg_s[m]).max()) if m.any() else math.nan,
            )
        )
    return out


def normalised(c: Curve, reps: Sequence[Repetition]) -> F64:
    """Each repetition from leaving rest to being back, on 0..100 % of its time
    (rows: repetitions, NORMALISED_POINTS columns)."""
    rows = []
    pct = np.linspace(0.0, 1.0, NORMALISED_POINTS)
    for r in reps:
        sel = (c.t_ns >= r.onset_ns) & (c.t_ns <= r.back_ns)
        if sel.sum() < 3:
            continue
        t = (c.t_ns[sel] - r.onset_ns) / max(1, r.back_ns - r.onset_ns)
        rows.append(np.interp(pct, t, c.deg[sel]))
    return np.array(rows, dtype=np.float64).reshape(-1, NORMALISED_POINTS)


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


def _trim(series: AngleSeries, lo_ns: int, hi_ns: int) -> AngleSeries:
    keep = (series.t_ns >= lo_ns) & (series.t_ns <= hi_ns)
    var = series.var_rad2[keep] if series.var_rad2 is not None else None
    return AngleSeries(series.t_ns[keep], series.angle_rad[keep], var)


# -- data quality -----------------------------------------------------------------


@dataclass
class Quality:
    duration_s: float
    imu: dict[str, dict[str, float]] = field(default_factory=dict)
    cameras: dict[str, dict[str, float]] = field(default_factory=dict)
    modes_s: dict[str, dict[str, float]] = field(default_factory=dict)
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)
    undecodable: dict[str, int] = field(default_factory=dict)
    #: seconds from the start of the recording to the first measured (fused) angle
    first_estimate_s: float | None = None
    #: why sample loss is unknown (None: it is known)
    loss_unknown_because: str | None = None
    recovered: dict[str, str] | None = None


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
    # frame numbers the camera skipped: frames it never sent (dropped in the
    # device, or no body found), not messages lost on the way
    seq = np.unique(cam.seq)
    not_sent = int(np.sum(np.diff(seq) - 1)) if len(seq) > 1 else 0
    return {
        "frames": float(len(t)),
        "rate_hz": (len(t) - 1) / (gaps.sum()) if gaps.sum() > 0 else 0.0,
        "coverage_pct": min(100.0, 100.0 * covered / duration),
        "longest_gap_s": float(gaps.max()) if len(gaps) else 0.0,
        "late_p50_ms": float(np.percentile(late_ms, 50)),
        "late_p95_ms": float(np.percentile(late_ms, 95)),
        "not_sent": float(not_sent),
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
    if not session.imu:
        meta = session.metadata.get("jointflow", {})
        if meta.get("writer") == "jointflow process":
            q.loss_unknown_because = (
                "this file is the output of `jointflow process` of "
                f"{meta.get('input', 'a recording')}, made without --copy-inputs: the "
                "sensors' samples are not in it. Report the recording itself, or process it "
                "again with --copy-inputs"
            )
        else:
            q.loss_unknown_because = "the recording holds no sensor samples (no imu/ keys)"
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
    firsts = [
        int(s["fused"].t_ns[0])
        for s in session.angles.values()
        if "fused" in s and len(s["fused"].t_ns)
    ]
    if firsts:
        q.first_estimate_s = (min(firsts) - span[0]) / 1e9
    q.recovered = session.metadata.get("jointflow.recovered")
    return q


# -- the analysis -------------------------------------------------------------------


@dataclass
class JointResult:
    joint: str
    kind: str
    side: str
    source: str  # the series measured
    #: the joint whose movement counts the repetitions of its side (itself, or another)
    counted_on: str
    repetitions: list[Repetition]
    curve: Curve
    #: the repetitions on 0..100 % of their time (rows), degrees
    normalised: F64
    #: repetitions of the reference over the time the estimate covers (the side's
    #: counted joint: the exercise's count)
    truth_count: int | None = None
    truth_rom: list[tuple[float, float] | None] | None = None
    fused_rmse_deg: float | None = None
    #: seconds of the estimate's start not used while it settled (``settled_ns``)
    left_out_s: float = 0.0

    @property
    def counted(self) -> bool:
        return self.counted_on == self.joint

    @property
    def tolerance_deg(self) -> float | None:
        if self.fused_rmse_deg is None or math.isnan(self.fused_rmse_deg):
            return None
        return max(2.0, 1.5 * self.fused_rmse_deg)

    def truth_errors_deg(self) -> list[float] | None:
        """Per repetition, the larger of |Δmin| and |Δmax| against the reference."""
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
        """Same count as the reference and every ROM within max(2°, 1.5 × fused RMSE)."""
        if self.truth_count is None or self.truth_rom is None:
            return None
        if self.truth_count != len(self.repetitions):
            return False
        tol = self.tolerance_deg
        errs = self.truth_errors_deg() or []
        if tol is None:
            return False
        return all(e <= tol for e in errs)


@dataclass
class SideResult:
    side: str
    counted_joint: str
    repetitions: int
    #: the standard outcomes of the exercise measured on this side (None: cannot be)
    outcomes: dict[str, float | None] = field(default_factory=dict)
    #: movements not counted, cut by the "start" or the "end" of the measured angle, or
    #: "before" it began (seen by the camera alone)
    cut: list[str] = field(default_factory=list)


@dataclass
class Analysis:
    session: Session
    exercise: Exercise
    joints: dict[str, JointResult]
    sides: dict[str, SideResult]
    quality: Quality
    params: DetectParams

    @property
    def started(self) -> dt.datetime | None:
        t0 = self.session.span_ns[0]
        return dt.datetime.fromtimestamp(t0 / 1e9).astimezone() if t0 > 0 else None

    def symmetry(self) -> list[dict[str, Any]]:
        """Per joint kind measured on both sides: the mean ROM of each and the
        symmetry index |L − R| / ((L + R) / 2) × 100 (Robinson et al. 1987)."""
        by_kind: dict[str, dict[str, JointResult]] = defaultdict(dict)
        for r in self.joints.values():
            if r.side in ("left", "right") and r.repetitions:
                by_kind[r.kind][r.side] = r
        out = []
        for kind, sides in sorted(by_kind.items()):
            if set(sides) != {"left", "right"}:
                continue
            left = mean_sd([x.excursion_deg for x in sides["left"].repetitions])[0]
            right = mean_sd([x.excursion_deg for x in sides["right"].repetitions])[0]
            si = 100.0 * abs(left - right) / ((left + right) / 2) if left + right > 0 else math.nan
            out.append({"kind": kind, "left_deg": left, "right_deg": right, "index_pct": si})
        return out

    def summary(self) -> dict[str, Any]:
        t0 = self.session.span_ns[0]
        joints: dict[str, Any] = {}
        for name, r in self.joints.items():
            rom = [x.excursion_deg for x in r.repetitions]
            m, sd = mean_sd(rom)
            entry: dict[str, Any] = {
                "repetitions": len(r.repetitions),
                "rom_deg": [[_r2(x.min_deg), _r2(x.max_deg)] for x in r.repetitions],
                "excursion_deg": [_r2(x) for x in rom],
                "rom_mean_deg": _r2(m),
                "rom_sd_deg": _r2(sd),
                "peak_s": [_r2((x.peak_ns - t0) / 1e9) for x in r.repetitions],
                "duration_s": [_r2(x.duration_s) for x in r.repetitions],
                "peak_velocity_deg_s": [_r2(x.peak_velocity_deg_s) for x in r.repetitions],
                "source": r.source,
                "kind": r.kind,
                "side": r.side,
                "counted_on": r.counted_on,
            }
            if r.truth_rom is not None:
                errs = r.truth_errors_deg() or []
                entry["truth"] = {
                    "repetitions": r.truth_count,
                    "rom_deg": [
                        [_r2(tr[0]), _r2(tr[1])] if tr is not None else None for tr in r.truth_rom
                    ],
                    "rom_error_deg": [_r2(e) for e in errs],
                    "fused_rmse_deg": _r2(r.fused_rmse_deg),
                    "tolerance_deg": _r2(r.tolerance_deg),
                    "ok": r.matches_truth(),
                }
            joints[name] = entry
        q = self.quality
        started = self.started
        return {
            "recording": Path(self.session.path).name,
            "site": self.session.site,
            "subject": self.session.subject,
            "task": self.session.task,
            "started": started.isoformat(timespec="seconds") if started else None,
            "duration_s": _r2(q.duration_s),
            "exercise": {
                "name": self.exercise.name,
                "sides": {
                    side: {
                        "counted_joint": sr.counted_joint,
                        "repetitions": sr.repetitions,
                        "partial": {w: sr.cut.count(w) for w in ("start", "end")},
                        "seen_before": sr.cut.count("before"),
                        **{k: _r2(v) for k, v in sr.outcomes.items()},
                    }
                    for side, sr in self.sides.items()
                },
                "symmetry": [
                    {k: (_r2(v) if isinstance(v, float) else v) for k, v in row.items()}
                    for row in self.symmetry()
                ],
            },
            "joints": joints,
            "quality": {
                "imu": {u: _round_dict(d) for u, d in q.imu.items()},
                "samples_lost_unknown": q.loss_unknown_because,
                "cameras": {c: _round_dict(d) for c, d in q.cameras.items()},
                "modes_s": {j: _round_dict(d) for j, d in q.modes_s.items()},
                "rejected": q.rejected,
                "undecodable": q.undecodable,
                "first_estimate_s": _r2(q.first_estimate_s),
            },
        }


def mean_sd(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (NaN where undefined)."""
    v = [x for x in values if math.isfinite(x)]
    if not v:
        return math.nan, math.nan
    return float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else math.nan


def _r2(x: float | None) -> float | None:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return None
    return round(float(x), 2)


def _round_dict(d: dict[str, float]) -> dict[str, float | None]:
    return {k: _r2(v) for k, v in d.items()}


def analyse(session: Session, params: DetectParams = DetectParams()) -> Analysis:
    exercise = EXERCISES.get(session.task, GENERIC)
    measured: dict[str, tuple[str, AngleSeries]] = {}
    left_out_s: dict[str, float] = {}
    for joint in session.joints:
        sources = session.angles.get(joint, {})
        source = next((s for s in DETECT_ORDER if s in sources and len(sources[s].t_ns) > 1), None)
        if source is None:
            continue
        series = sources[source]
        first = int(series.t_ns[0])
        series = _trim(series, settled_ns(session, joint, first, params), int(series.t_ns[-1]))
        if len(series.t_ns) > 1:
            measured[joint] = (source, series)
            left_out_s[joint] = (int(series.t_ns[0]) - first) / 1e9
    curves = {j: Curve.of(s.t_ns, s.deg, params) for j, (_, s) in measured.items()}
    by_side: dict[str, list[str]] = defaultdict(list)
    for joint in measured:
        by_side[side_of(joint)[1]].append(joint)
    results: dict[str, JointResult] = {}
    sides: dict[str, SideResult] = {}
    for side, joints in sorted(by_side.items()):
        wanted = [j for j in joints if session.joint_kind(j) == exercise.counted_kind]
        counted = wanted[0] if wanted else max(joints, key=lambda j: _robust_range(curves[j]))
        direction = exercise.direction if wanted else 0
        reps, cut = _repetitions(curves[counted], params, direction)
        before = seen_before(session, counted, measured[counted], params, direction)
        cut = ["before"] * len(before) + cut
        for joint in joints:
            own = reps if joint == counted else in_windows(curves[joint], reps)
            source, series = measured[joint]
            r = JointResult(
                joint=joint,
                kind=session.joint_kind(joint),
                side=side,
                source=source,
                counted_on=counted,
                repetitions=own,
                curve=curves[joint],
                normalised=normalised(curves[joint], own),
                left_out_s=left_out_s[joint],
            )
            truth = session.truth.get(joint)
            if truth is not None and len(truth.t_ns) > 1:
                r.truth_rom = [rom_in_window(truth, x) for x in own]
                fused = session.angles.get(joint, {}).get("fused")
                if fused is not None and len(fused.t_ns):
                    r.fused_rmse_deg = rmse_deg(fused, truth)
            results[joint] = r
        sides[side] = SideResult(
            side, counted, len(reps), _outcomes(exercise, reps, curves[counted]), cut
        )
        # the reference's own count, over the time the estimate covers, by the same rule
        truth = session.truth.get(counted)
        if truth is not None and len(truth.t_ns) > 1:
            span = measured[counted][1].t_ns
            covered = _trim(truth, int(span[0]), int(span[-1]))
            n = len(detect_repetitions(covered.t_ns, covered.deg, params, direction=direction))
            for joint in joints:
                if results[joint].truth_rom is not None:
                    results[joint].truth_count = n
    return Analysis(session, exercise, results, sides, quality(session), params)


def settled_ns(session: Session, joint: str, first_ns: int, params: DetectParams) -> int:
    """From when the estimate of ``joint`` (its first sample at ``first_ns``)
    is used for repetitions: ``settle_s`` after its first sample, the filter
    converging from its initial state (θ from ``rest_deg`` or a camera frame,
    e_θ from the last calibration or 0: ``method = "paper"``, a segment's
    inclination). A knee's or ankle's hinge found from data (``vqf``: its
    CalibStates carry the hinge) starts settled: its filter is initialised at
    the rest pose at θ = θ_a + e_θ (e_θ from the camera's angles of the while,
    else from the rest pose, or the stored calibration's) and run over the
    seconds since as over the rest (docs/contract.md §1.7); leaving out its
    first second cut a squat begun 2 s in. Not where its calibration is to be
    learned again (a stored one refused: e_θ from one camera frame, 2.6-4.9°
    off in its first 0.5 s in the simulator)."""
    settle_ns = int(params.settle_s * 1e9)
    cal = session.calib.get(joint)
    if cal is not None:
        # this session's own states (a stored calibration replayed at the start is older)
        own = (cal.t_ns >= first_ns) & (cal.t_ns <= first_ns + settle_ns)
        if own.any() and (cal.hinge[own] & ~cal.recalibration_needed[own]).all():
            return first_ns
    return first_ns + settle_ns


def seen_before(
    session: Session,
    joint: str,
    measured: tuple[str, AngleSeries],
    params: DetectParams,
    direction: int,
) -> list[Repetition]:
    """The camera's repetitions of ``joint`` that peaked before its measured
    angle (``measured``: source, series as used) begins: a hinge's estimate
    starts at VQF's first rest, after any movement before it. The measured
    angle cannot see them (a repetition cut by its start peaks in it)."""
    source, series = measured
    camera = session.angles.get(joint, {}).get("camera")
    start = int(series.t_ns[0])
    if source == "camera" or camera is None or not len(camera.t_ns) or camera.t_ns[0] >= start:
        return []
    seen = detect_repetitions(camera.t_ns, camera.deg, params, direction=direction)
    return [r for r in seen if r.peak_ns < start]


def _robust_range(c: Curve) -> float:
    lo, hi = np.percentile(c.deg, [1.0, 99.0])
    return float(hi - lo)


def _outcomes(exercise: Exercise, reps: Sequence[Repetition], c: Curve) -> dict[str, float | None]:
    """The standard outcomes of the exercise, as performed in the session."""
    out: dict[str, float | None] = {}
    if "chair_stand_30s" in exercise.outcomes:
        # stands completed in the 30 s from leaving the chair the first time
        start = reps[0].onset_ns if reps else None
        covered = start is not None and int(c.t_ns[-1]) >= start + 30_000_000_000
        out["chair_stand_30s"] = (
            float(sum(1 for r in reps if r.reached_ns <= start + 30_000_000_000))
            if covered and start is not None
            else None
        )
    if "five_sit_to_stand_s" in exercise.outcomes:
        # from leaving the chair to standing the fifth time
        out["five_sit_to_stand_s"] = (
            (reps[4].reached_ns - reps[0].onset_ns) / 1e9 if len(reps) >= 5 else None
        )
    return out


# -- figures --------------------------------------------------------------------------

FIG_W = 7.2  # inches: the width of an A4 page inside 14 mm margins
DPI = 150


def _thin(t: I64, y: F64, max_points: int = 3000) -> tuple[I64, F64]:
    step = max(1, len(t) // max_points)
    return t[::step], y[::step]


def joint_words(analysis: Analysis, joint: str) -> str:
    """``right knee`` for knee_right (of kind knee)."""
    r = analysis.joints.get(joint)
    kind = r.kind if r is not None else analysis.session.joint_kind(joint)
    name = KIND_WORDS.get(kind, (side_of(joint)[0],))[0]
    side = side_of(joint)[1]
    return f"{side} {name}" if side else name


def _limits(*series: F64) -> tuple[float, float]:
    """Axis limits that show these series whole, however far a stray source goes."""
    vals = np.concatenate([s[np.isfinite(s)] for s in series if len(s)]) if series else np.zeros(1)
    if len(vals) == 0:
        return -1.0, 1.0
    lo, hi = np.percentile(vals, [0.2, 99.8])
    pad = 0.08 * (hi - lo) + 2.0
    return float(lo - pad), float(hi + pad)


def _camera_periods(analysis: Analysis, joint: str) -> list[tuple[float, float]]:
    s = analysis.session
    cal = s.calib.get(joint)
    if cal is None:
        return []
    t0 = s.span_ns[0]
    return [
        ((a - t0) / 1e9, (b - t0) / 1e9) for a, b, on in mode_intervals(cal, s.span_ns[1]) if on
    ]


def time_figure(analysis: Analysis, joint: str) -> Figure:
    """The measured angle over time, scaled to it, with the camera's and the
    reference's where the recording has them; repetitions numbered."""
    s = analysis.session
    t0 = s.span_ns[0]
    fig = Figure(figsize=(FIG_W, 2.5), dpi=DPI)
    ax = fig.subplots(1, 1)
    sources = s.angles.get(joint, {})
    r = analysis.joints.get(joint)
    main = r.source if r is not None else next(iter(sources), "fused")
    shown = sources.get(main)
    truth = s.truth.get(joint)
    scale = [x.deg for x in (shown, truth) if x is not None and len(x.t_ns)]
    lo, hi = _limits(*scale)
    for i, (a, b) in enumerate(_camera_periods(analysis, joint)):
        label = "camera correcting the sensors" if i == 0 else None
        ax.axvspan(a, b, color="#dde8f5", lw=0, label=label, zorder=0)
    if truth is not None:
        tt, yy = _thin(truth.t_ns, truth.deg)
        ax.plot((tt - t0) / 1e9, yy, "--", lw=1.0, color=COLORS["truth"], label="reference")
    cam = sources.get("camera")
    if cam is not None and main != "camera" and len(cam.t_ns):
        ax.plot((cam.t_ns - t0) / 1e9, cam.deg, ".", ms=1.6, color=COLORS["camera"], label="camera")
    if shown is not None and len(shown.t_ns):
        tt, yy = _thin(shown.t_ns, shown.deg)
        ax.plot((tt - t0) / 1e9, yy, "-", lw=1.3, color=COLORS["fused"], label="measured")
    if r is not None:
        span = hi - lo
        for i, rep in enumerate(r.repetitions, 1):
            x = (rep.peak_ns - t0) / 1e9
            at_peak = float(np.interp(rep.peak_ns, r.curve.t_ns, r.curve.deg))
            up = at_peak >= (rep.min_deg + rep.max_deg) / 2
            y = rep.max_deg + 0.03 * span if up else rep.min_deg - 0.03 * span
            # room for the number inside the axes (about 8 % of its height)
            lo, hi = (lo, max(hi, y + 0.1 * span)) if up else (min(lo, y - 0.1 * span), hi)
            ax.text(
                x,
                y,
                str(i),
                ha="center",
                va="bottom" if up else "top",
                fontsize=7,
                zorder=5,
                bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.85},
            )
    ax.set_ylim(lo, hi)
    ax.set_xlim(0, max(1e-3, (s.span_ns[1] - t0) / 1e9))
    ax.set_xlabel("time (s)", fontsize=8)
    ax.set_ylabel("angle (°)", fontsize=8)
    ax.set_title(
        f"{joint_words(analysis, joint).capitalize()}: angle over time", fontsize=9, loc="left"
    )
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=4, fontsize=7, frameon=False)
    fig.tight_layout()
    return fig


def overlay_figure(analysis: Analysis, side: str) -> Figure | None:
    """Each joint of a side: its repetitions on 0..100 % of their time, the
    mean and ± 1 SD."""
    rs = [r for r in analysis.joints.values() if r.side == side and len(r.normalised)]
    if not rs:
        return None
    rs.sort(key=lambda r: (not r.counted, r.joint))
    fig = Figure(figsize=(FIG_W, 2.3), dpi=DPI)
    axes = fig.subplots(1, len(rs), squeeze=False)[0]
    pct = np.linspace(0, 100, NORMALISED_POINTS)
    for ax, r in zip(axes, rs, strict=True):
        for row in r.normalised:
            ax.plot(pct, row, color="#b8b8b8", lw=0.6)
        m = r.normalised.mean(axis=0)
        sd = r.normalised.std(axis=0, ddof=1) if len(r.normalised) > 1 else np.zeros_like(m)
        ax.fill_between(
            pct, m - sd, m + sd, color=COLORS["fused"], alpha=0.25, lw=0, label="± 1 SD"
        )
        ax.plot(pct, m, color=COLORS["fused"], lw=1.6, label="mean")
        ax.set_title(
            f"{joint_words(analysis, r.joint).capitalize()} ({len(r.normalised)} repetitions)",
            fontsize=8,
            loc="left",
        )
        ax.set_xlabel("% of the repetition", fontsize=7)
        ax.set_ylabel("angle (°)", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.set_xlim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best", frameon=False)
    fig.tight_layout()
    return fig


def rom_figure(analysis: Analysis) -> Figure | None:
    """Range of motion of each repetition (floating bars), the mean ± SD, the
    reference's as ticks."""
    rs = [r for r in analysis.joints.values() if r.repetitions]
    if not rs:
        return None
    rs.sort(key=lambda r: (r.side, not r.counted, r.joint))
    fig = Figure(figsize=(FIG_W, 0.7 + 1.25 * len(rs)), dpi=DPI)
    axes = fig.subplots(len(rs), 1, squeeze=False)[:, 0]
    for ax, r in zip(axes, rs, strict=True):
        idx = np.arange(1, len(r.repetitions) + 1)
        lows = np.array([x.min_deg for x in r.repetitions])
        highs = np.array([x.max_deg for x in r.repetitions])
        ax.bar(idx, highs - lows, bottom=lows, color=COLORS["fused"], alpha=0.75, width=0.6)
        if r.truth_rom is not None:
            for i, tr in zip(idx, r.truth_rom, strict=True):
                if tr is not None:
                    ax.hlines(tr, i - 0.35, i + 0.35, colors=COLORS["truth"], lw=1.4)
        m, sd = mean_sd([x.excursion_deg for x in r.repetitions])
        sd_text = f" ± {sd:.0f}°" if math.isfinite(sd) else ""
        ax.set_ylabel(joint_words(analysis, r.joint), fontsize=7)
        ax.set_title(f"range of motion {m:.0f}°{sd_text}", fontsize=7, loc="right")
        ax.set_xticks(idx)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3, axis="y")
        ax.set_xlim(0.4, len(idx) + 0.6)
    ref = " (orange ticks: the reference's)" if any(r.truth_rom for r in rs) else ""
    axes[-1].set_xlabel(f"repetition{ref}", fontsize=7)
    fig.tight_layout()
    return fig


def sources_figure(analysis: Analysis, joint: str) -> Figure:
    """For the technical reader: every source's own angle (the paper's Figs.
    4-5), the camera's correction periods shaded, the calibration state below."""
    s = analysis.session
    t0 = s.span_ns[0]
    cal = s.calib.get(joint)
    fig = Figure(figsize=(FIG_W, 4.2 if cal is not None else 2.8), dpi=DPI)
    if cal is not None:
        ax, axc = fig.subplots(2, 1, sharex=True, height_ratios=[3, 1.3])
    else:
        ax, axc = fig.subplots(1, 1), None
    sources = s.angles.get(joint, {})
    for src in SOURCES:
        series = sources.get(src)
        if series is None or len(series.t_ns) == 0:
            continue
        if src == "camera":
            ax.plot(
                (series.t_ns - t0) / 1e9,
                series.deg,
                ".",
                ms=1.5,
                color=COLORS[src],
                label=SOURCE_WORDS[src],
            )
            continue
        tt, yy = _thin(series.t_ns, series.deg)
        ax.plot(
            (tt - t0) / 1e9,
            yy,
            "-",
            lw=1.2 if src == "fused" else 0.8,
            color=COLORS[src],
            label=SOURCE_WORDS[src],
        )
    truth = s.truth.get(joint)
    if truth is not None:
        tt, yy = _thin(truth.t_ns, truth.deg)
        ax.plot((tt - t0) / 1e9, yy, "--", lw=0.9, color=COLORS["truth"], label="reference")
    for i, (a, b) in enumerate(_camera_periods(analysis, joint)):
        for axis in (ax, axc) if axc is not None else (ax,):
            axis.axvspan(
                a,
                b,
                color="#dde8f5",
                lw=0,
                zorder=0,
                label="camera correcting" if i == 0 and axis is ax else None,
            )
    if cal is not None and axc is not None:
        secs = (cal.t_ns - t0) / 1e9
        axc.step(
            secs,
            np.degrees(cal.gyro_bias_rad_s),
            where="post",
            color=COLORS["gyro"],
            label="gyroscope bias (°/s)",
        )
        axc.step(
            secs,
            np.degrees(cal.accel_offset_rad),
            where="post",
            color=COLORS["accel"],
            label="accelerometer offset (°)",
        )
        axc.set_ylabel("calibration", fontsize=7)
        axc.legend(loc="upper right", fontsize=6)
        axc.grid(alpha=0.3)
        axc.set_xlabel("time (s)", fontsize=7)
        axc.tick_params(labelsize=7)
    else:
        ax.set_xlabel("time (s)", fontsize=7)
    ax.set_ylabel("angle (°)", fontsize=7)
    ax.set_title(
        f"{joint_words(analysis, joint).capitalize()}: each source", fontsize=8, loc="left"
    )
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)
    ax.legend(
        loc="upper center",
        bbox_to_anchor=(0.5, -0.12 if cal is None else -0.05),
        ncol=3,
        fontsize=6,
        frameon=False,
    )
    fig.tight_layout()
    return fig


def _png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", facecolor="white")
    return buf.getvalue()


# -- the page ---------------------------------------------------------------------------

CSS = """
@page{size:A4;margin:14mm}
*{box-sizing:border-box}
html{background:#fff}
body{font-family:"DejaVu Sans",system-ui,sans-serif;font-size:10.5pt;line-height:1.35;
 color:#1d1d1d;background:#fff;margin:0 auto;max-width:182mm;padding:10mm 0}
h1{font-size:17pt;margin:0 0 2mm}
h2{font-size:12.5pt;margin:6mm 0 2mm;border-bottom:1px solid #c9d3df;padding-bottom:1mm;
 break-after:avoid}
h3{font-size:10.5pt;margin:4mm 0 1mm;break-after:avoid}
p{margin:1mm 0 2mm}
.meta{color:#333}.signs{background:#f2f5f9;padding:1.5mm 3mm;border-left:3px solid #1f5fa8}
.outcomes{display:flex;flex-wrap:wrap;gap:3mm;margin:3mm 0 1mm}
.outcome{border:1px solid #c9d3df;border-radius:2mm;padding:2mm 4mm;min-width:48mm}
.outcome .n{font-size:20pt;font-weight:bold;color:#1f5fa8}
.outcome .what{display:block;font-size:9pt;color:#333}
table{border-collapse:collapse;margin:1mm 0 3mm;font-size:9pt;break-inside:avoid}
th,td{border:1px solid #c9d3df;padding:1mm 2.2mm;text-align:right;vertical-align:top}
th{background:#eef2f7;font-weight:600}
td:first-child,th:first-child{text-align:left}
td.l,th.l{text-align:left}
figure{margin:2mm 0 4mm;break-inside:avoid}
figure img{width:100%;display:block}
figcaption{font-size:8.5pt;color:#444}
.note{color:#444;font-size:9pt}.warn{color:#8a3b00}
ol.refs{font-size:8.5pt;color:#333;padding-left:5mm}
@media print{body{padding:0;max-width:none}h2{break-before:auto}
 .pagebreak{break-before:page}*{-webkit-print-color-adjust:exact;print-color-adjust:exact}}
"""


def _fmt(x: object, digits: int = 1) -> str:
    if isinstance(x, float):
        return "–" if not math.isfinite(x) else f"{x:.{digits}f}"
    if x is None:
        return "–"
    return str(x)


def _deg(x: float) -> str:
    """An angle in whole degrees, with a proper minus and no ``-0``."""
    if not math.isfinite(x):
        return "–"
    v = round(x)
    return f"−{-v}°" if v < 0 else f"{v}°"


def _pm(values: Sequence[float], unit: str, digits: int = 0) -> str:
    m, sd = mean_sd(values)
    if not math.isfinite(m):
        return "–"
    if not math.isfinite(sd):
        return f"{m:.{digits}f}{unit}"
    return f"{m:.{digits}f} ± {sd:.{digits}f}{unit}"


def _span(values: Sequence[float], sep: str) -> str:
    return f"{_deg(min(values))}{sep}{_deg(max(values))}" if values else "–"


def _count(n: int, words: tuple[str, str]) -> str:
    return f"{n} {words[0] if n == 1 else words[1]}"


def _table(header: Sequence[str], rows: Sequence[Sequence[object]], *, left: int = 1) -> str:
    def cell(tag: str, i: int, c: object) -> str:
        cls = " class='l'" if i < left else ""
        return f"<{tag}{cls}>{html.escape(_fmt(c))}</{tag}>"

    head = "".join(cell("th", i, h) for i, h in enumerate(header))
    body = "".join(
        "<tr>" + "".join(cell("td", i, c) for i, c in enumerate(row)) + "</tr>" for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _figure(png: bytes, alt: str, caption: str = "") -> str:
    data = base64.b64encode(png).decode("ascii")
    cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
    return (
        f"<figure><img alt='{html.escape(alt)}' src='data:image/png;base64,{data}'>{cap}</figure>"
    )


def _sides_words(analysis: Analysis) -> str:
    sides = sorted({r.side for r in analysis.joints.values() if r.side})
    if not sides:
        return ""
    return "both sides" if len(sides) == 2 else f"{sides[0]} side"


def _header(analysis: Analysis) -> list[str]:
    s = analysis.session
    q = analysis.quality
    ex = analysis.exercise
    title = ex.name if ex is not GENERIC else (s.task.replace("_", " ").capitalize() or "Session")
    sides = _sides_words(analysis)
    out = [f"<h1>{html.escape(title)}{' — ' + sides if sides else ''}</h1>"]
    started = analysis.started
    when = started.strftime("%A %d %B %Y, %H:%M") if started else "date unknown"
    out.append(
        f"<p class='meta'>Subject <b>{html.escape(s.subject)}</b> (site {html.escape(s.site)}) · "
        f"recorded <b>{html.escape(when)}</b> · {q.duration_s:.0f} s · file "
        f"<code>{html.escape(Path(s.path).name)}</code></p>"
    )
    kinds = sorted(
        {r.kind for r in analysis.joints.values()},
        key=lambda k: list(KIND_WORDS).index(k) if k in KIND_WORDS else 99,
    )
    signs = "; ".join(f"{KIND_WORDS[k][0]}: {KIND_WORDS[k][1]}" for k in kinds if k in KIND_WORDS)
    out.append(f"<p class='signs'>Angles in degrees. {html.escape(signs.capitalize())}.</p>")
    if s.other_subjects:
        out.append(
            f"<p class='note'>The recording also holds {html.escape(', '.join(s.other_subjects))}"
            " (not in this report; choose with --subject).</p>"
        )
    return out


def _outcome_boxes(analysis: Analysis) -> list[str]:
    ex = analysis.exercise
    boxes = []
    notes = []
    for side, sr in sorted(analysis.sides.items()):
        where = f" ({side})" if side and len(analysis.sides) > 1 else ""
        boxes.append(
            (
                f"{sr.repetitions}",
                f"{ex.rep[0] if sr.repetitions == 1 else ex.rep[1]}{where}, "
                f"counted on the {joint_words(analysis, sr.counted_joint)}",
            )
        )
        stand = sr.outcomes.get("chair_stand_30s", math.nan)
        if "chair_stand_30s" in sr.outcomes:
            if stand is None:
                notes.append(
                    "30 s chair stand: the session holds less than 30 s after the first stand."
                )
            else:
                boxes.append((f"{stand:.0f}", f"stands in 30 s{where} (30 s chair stand)"))
        five = sr.outcomes.get("five_sit_to_stand_s")
        if "five_sit_to_stand_s" in sr.outcomes:
            if five is None:
                notes.append("Five-times sit-to-stand: fewer than five stands in the session.")
            else:
                boxes.append((f"{five:.1f} s", f"for five stands{where} (five-times sit-to-stand)"))
        for where_cut in ("start", "end"):
            k = sr.cut.count(where_cut)
            if k:
                why = (
                    "the measurement began, or was still settling,"
                    if where_cut == "start"
                    else "the recording ended"
                )
                notes.append(
                    f"{_count(k, ex.rep).capitalize()} not counted{where}: cut short because "
                    f"{why} during {'it' if k == 1 else 'them'}."
                )
        k = sr.cut.count("before")
        if k:
            notes.append(
                f"{_count(k, ex.rep).capitalize()} not counted{where}: before the measured angle "
                "began, seen by the camera alone."
            )
        if len(analysis.sides) > 1 and ex.outcomes:
            break  # both legs stand together: the outcomes once
    out = ["<div class='outcomes'>"]
    for n, what in boxes:
        out.append(
            f"<div class='outcome'><span class='n'>{html.escape(n)}</span>"
            f"<span class='what'>{html.escape(what)}</span></div>"
        )
    out.append("</div>")
    if ex.outcomes:
        notes.append(
            "The outcomes are the session's as performed: the standard tests ask for the "
            "stands as fast as possible, arms folded across the chest, from a chair of "
            "about 43 cm."
        )
    if ex is GENERIC:
        notes.append(
            "No exercise is recorded for this session: the repetitions are counted on the "
            "joint that moved most."
        )
    out += [f"<p class='note'>{html.escape(n)}</p>" for n in notes]
    return out


def _repetition_tables(analysis: Analysis) -> list[str]:
    s = analysis.session
    t0 = s.span_ns[0]
    out = ["<h2>Repetitions</h2>"]
    rows = []
    for r in sorted(analysis.joints.values(), key=lambda r: (r.side, not r.counted, r.joint)):
        reps = r.repetitions
        rows.append(
            [
                joint_words(analysis, r.joint),
                len(reps),
                _pm([x.excursion_deg for x in reps], "°"),
                _span([x.excursion_deg for x in reps], " – "),
                f"{_deg(min(x.min_deg for x in reps))} to {_deg(max(x.max_deg for x in reps))}"
                if reps
                else "–",
                _pm([x.duration_s for x in reps], " s", 1),
                _pm([x.peak_velocity_deg_s for x in reps], " °/s"),
            ]
        )
    out.append(
        _table(
            [
                "joint",
                "repetitions",
                "range of motion (mean ± SD)",
                "smallest – largest",
                "angles reached",
                "duration",
                "peak angular velocity",
            ],
            rows,
        )
    )
    out.append(
        "<p class='note'>Range of motion: from the lowest to the highest angle of a repetition. "
        "Duration: from leaving the resting posture to being back in it. Mean ± standard "
        "deviation over the repetitions.</p>"
    )
    for side in sorted(analysis.sides):
        rs = sorted(
            (r for r in analysis.joints.values() if r.side == side),
            key=lambda r: (not r.counted, r.joint),
        )
        counted = next((r for r in rs if r.counted), None)
        if counted is None or not counted.repetitions:
            continue
        header = ["#", "start (s)", "duration (s)"]
        for r in rs:
            w = joint_words(analysis, r.joint)
            header += [f"{w}: angles", f"{w}: range", f"{w}: peak °/s"]
        body = []
        for i, rep in enumerate(counted.repetitions):
            row: list[object] = [i + 1, f"{(rep.onset_ns - t0) / 1e9:.1f}", f"{rep.duration_s:.1f}"]
            for r in rs:
                x = r.repetitions[i] if i < len(r.repetitions) else None
                row += (
                    [
                        f"{_deg(x.min_deg)} to {_deg(x.max_deg)}",
                        _deg(x.excursion_deg),
                        f"{x.peak_velocity_deg_s:.0f}",
                    ]
                    if x is not None
                    else ["–", "–", "–"]
                )
            body.append(row)
        title = f"Each {analysis.exercise.rep[0]}" + (f", {side} side" if side else "")
        out.append(f"<h3>{html.escape(title)}</h3>")
        out.append(_table(header, body))
    return out


def _references(analysis: Analysis) -> tuple[list[str], list[str]]:
    """The reference-range table and the citations it uses."""
    refs = list(analysis.exercise.references)
    kinds = {r.kind for r in analysis.joints.values()}
    for kind, ref in (
        ("knee", KNEE_ROM),
        ("ankle", ANKLE_ROM),
        ("shoulder_abduction", SHOULDER_ROM),
    ):
        if kind in kinds and ref not in refs:
            refs.append(ref)
    if not refs:
        return [], []
    cited = [c.strip() for ref in refs for c in ref.source.split(";")]
    out = ["<h3>Reference ranges</h3>"]
    out.append(
        _table(["", "reference", "source"], [[r.what, r.value, r.source] for r in refs], left=3)
    )
    chair = (
        " (rising from a chair takes about 90° of knee flexion)"
        if "chair_stand_30s" in (analysis.exercise.outcomes)
        else ""
    )
    out.append(
        "<p class='note'>The full ranges of the joints, for comparison; an exercise uses part "
        f"of them{chair}.</p>"
    )
    return out, cited


def _symmetry(analysis: Analysis) -> list[str]:
    rows = analysis.symmetry()
    if not rows:
        return []
    out = ["<h3>Left and right</h3>"]
    out.append(
        _table(
            ["joint", "left: range of motion", "right", "symmetry index"],
            [
                [
                    KIND_WORDS.get(r["kind"], (r["kind"],))[0],
                    _deg(r["left_deg"]),
                    _deg(r["right_deg"]),
                    f"{r['index_pct']:.0f} %",
                ]
                for r in rows
            ],
        )
    )
    out.append(
        "<p class='note'>Symmetry index: |left − right| / mean of the two × 100; 0 % is "
        "symmetrical (Robinson et al. 1987).</p>"
    )
    return out


def _quality_section(analysis: Analysis) -> list[str]:
    q = analysis.quality
    p = analysis.params
    out = ["<h2>Data quality</h2>"]
    if q.first_estimate_s is not None:
        settling = [joint_words(analysis, j) for j, r in analysis.joints.items() if r.left_out_s]
        if not settling:
            left_out = "it starts settled: all of it is used for the repetitions"
        else:
            whose = (
                "its" if len(settling) == len(analysis.joints) else f"the {', '.join(settling)}'s"
            )
            left_out = (
                f"{whose} first {p.settle_s:g} s, while the estimate settles, are not used for "
                "the repetitions"
            )
        out.append(
            f"<p>The measured angle starts {q.first_estimate_s:.1f} s into the recording "
            f"(the sensors are set up at the rest pose or from the camera's first frames); "
            f"{left_out}.</p>"
        )
    out.append("<h3>Sensors</h3>")
    if q.imu:
        out.append(
            _table(
                ["sensor", "samples", "lost on the way", "lost (%)", "twice", "rate (Hz)"],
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
        out.append(
            "<p class='warn'>Samples lost: unknown — "
            f"{html.escape(q.loss_unknown_because or '')}.</p>"
        )
    out.append("<h3>Camera</h3>")
    if q.cameras:
        out.append(
            _table(
                [
                    "camera",
                    "frames",
                    "not sent by the camera",
                    "rate (Hz)",
                    "in view (% of the session)",
                    "longest gap (s)",
                    "delay, median (ms)",
                    "delay, 95 % (ms)",
                ],
                [
                    [
                        c,
                        int(d["frames"]),
                        int(d.get("not_sent", 0)),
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
        out.append(
            "<p class='note'>Frames not sent: numbers the camera's frame counter skipped (it "
            "found no body, or dropped the frame itself); they are not data lost by jointflow. "
            f"In view: frames no more than {CAMERA_PRESENT_GAP_S} s apart.</p>"
        )
    else:
        out.append(
            "<p class='note'>No camera frames in the recording: its coverage is unknown.</p>"
        )
    if q.modes_s:
        out.append("<h3>Time the camera corrected the sensors</h3>")
        out.append(
            _table(
                ["joint", "camera correcting (s)", "sensors alone (s)", "not known (s)"],
                [
                    [joint_words(analysis, j), d["calibrating"], d["inertial"], d["unknown"]]
                    for j, d in q.modes_s.items()
                ],
            )
        )
    if q.rejected:
        n = sum(sum(c.values()) for c in q.rejected.values())
        out.append(
            f"<p>{n} camera corrections were refused as gross errors (a joint of the skeleton "
            "far from where the sensors put it): "
            + html.escape(
                ", ".join(
                    f"{joint_words(analysis, j)} {sum(c.values())}" for j, c in q.rejected.items()
                )
            )
            + ".</p>"
        )
    if q.undecodable:
        out.append(
            "<p class='warn'>Messages that could not be read: "
            + html.escape(", ".join(f"{k} {v}" for k, v in q.undecodable.items()))
            + ".</p>"
        )
    if q.recovered:
        out.append(
            f"<p class='warn'>This file was recovered from a recording cut short "
            f"({html.escape(q.recovered.get('source', ''))}): what followed the last whole "
            "chunk is missing.</p>"
        )
    checks = [r for r in analysis.joints.values() if r.truth_rom is not None]
    if checks:
        out.append("<h3>Agreement with the reference</h3>")
        rows = []
        for r in checks:
            errs = [e for e in (r.truth_errors_deg() or []) if math.isfinite(e)]
            ok = r.matches_truth()
            rows.append(
                [
                    joint_words(analysis, r.joint),
                    f"{len(r.repetitions)} / {r.truth_count}",
                    _fmt(r.fused_rmse_deg),
                    _fmt(max(errs)) if errs else "–",
                    _fmt(r.tolerance_deg),
                    "yes" if ok else "no",
                ]
            )
        out.append(
            _table(
                [
                    "joint",
                    "repetitions: measured / reference",
                    "RMSE (°)",
                    "largest range error (°)",
                    "tolerance (°)",
                    "within",
                ],
                rows,
            )
        )
        out.append(
            "<p class='note'>Over the time the measured angle covers. Tolerance: 2°, or 1.5 × "
            "the RMSE where larger. Range error: the larger of the differences of the lowest "
            "and of the highest angle of a repetition.</p>"
        )
    counted_on = (
        "joint the exercise moves" if analysis.exercise is not GENERIC else "joint that moved most"
    )
    out.append(
        f"<p class='note'>How repetitions are counted: on the {counted_on}, "
        f"each movement away from rest of at least max({p.min_excursion_deg:g}°, "
        f"{p.rel_prominence:g} × its range), at least {p.min_period_s:g} s apart, on the angle "
        f"smoothed over {p.smooth_s:g} s; a movement cut by the start or the end is not "
        "counted.</p>"
    )
    return out


def render_html(analysis: Analysis, figures: dict[str, bytes]) -> str:
    s = analysis.session
    out: list[str] = ["<!doctype html><html lang='en'><head><meta charset='utf-8'>"]
    title = f"{analysis.exercise.name}: {s.subject}"
    out.append(f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>")
    out += _header(analysis)
    out += _outcome_boxes(analysis)
    out += _repetition_tables(analysis)
    refs, cited = _references(analysis)
    out += refs
    sym = _symmetry(analysis)
    if sym:
        cited.append("Robinson et al. 1987")
    out += sym
    out.append("<h2 class='pagebreak'>The movement</h2>")
    for side in sorted(analysis.sides):
        if f"overlay:{side}" in figures:
            out.append(
                _figure(
                    figures[f"overlay:{side}"],
                    "repetitions overlaid",
                    "Each repetition from leaving rest (0 %) to being back (100 %): every "
                    "repetition in grey, their mean in blue, ± 1 SD shaded.",
                )
            )
    if "rom" in figures:
        out.append(
            _figure(
                figures["rom"],
                "range of motion per repetition",
                "Range of motion of each repetition, from its lowest to its highest angle.",
            )
        )
    for joint in s.joints:
        if f"time:{joint}" in figures:
            out.append(
                _figure(
                    figures[f"time:{joint}"],
                    f"{joint} over time",
                    "The measured angle (blue), the camera's (grey dots) and the "
                    "reference (orange, dashed) where the recording has them; the "
                    "repetitions numbered; shaded while the camera corrected the sensors.",
                )
            )
    sources = [j for j in s.joints if f"sources:{j}" in figures]
    if sources:
        out.append("<h2 class='pagebreak'>Each source (technical)</h2>")
        for joint in sources:
            out.append(
                _figure(
                    figures[f"sources:{joint}"],
                    f"{joint} by source",
                    "Gyroscopes alone drift; accelerometers alone are disturbed by the "
                    "movement; the measured angle combines them, corrected by the camera "
                    "while it sees the subject (Bó, Hayashibe & Poignet 2011).",
                )
            )
    out += _quality_section(analysis)
    if cited:
        out.append("<h3>References</h3><ol class='refs'>")
        for key in dict.fromkeys(cited):
            out.append(f"<li>{html.escape(REFERENCES.get(key, key))}</li>")
        out.append("</ol>")
    out.append("<p class='note'>jointflow report.</p></body></html>")
    return "\n".join(out)


@dataclass
class Report:
    analysis: Analysis
    summary: dict[str, Any]
    html_path: Path
    summary_path: Path
    figure_paths: list[Path]

    def truth_failures(self) -> list[str]:
        """Joints whose count or ROM does not match the reference (empty: all match)."""
        bad = []
        for joint, r in self.analysis.joints.items():
            if r.matches_truth() is False:
                bad.append(
                    f"{joint}: {len(r.repetitions)} repetitions (reference {r.truth_count}), "
                    f"ROM errors {r.truth_errors_deg()} vs tolerance {r.tolerance_deg}"
                )
        return bad


class NoAngles(ValueError):
    """The recording holds no joint angle to report."""


def build_report(
    recording: str | Path,
    out_dir: str | Path,
    *,
    params: DetectParams = DetectParams(),
    subject: str | None = None,
    sources: bool = False,
) -> Report:
    """Read a recording, write ``report.html``, ``summary.json`` and figures to ``out_dir``.

    This is the function to call from code (the demo, benchmarks, tests);
    ``Report.truth_failures()`` says whether a session's repetitions and ranges
    of motion match its reference within max(2°, 1.5 × fused RMSE).
    """
    session = load_session(recording, subject=subject)
    return write_report(session, out_dir, params=params, sources=sources)


def write_report(
    session: Session,
    out_dir: str | Path,
    *,
    params: DetectParams = DetectParams(),
    sources: bool = False,
) -> Report:
    """``build_report`` for a session already read (``session_from_messages``)."""
    if not session.angles:
        from pipeline.cli import holds

        raise NoAngles(
            f"{session.path or 'the recording'} holds no joint angles (no angle/ keys; it holds "
            f"{holds(session.topics)}): run `jointflow process {session.path or 'FILE'} -o "
            "OUT.mcap` first, then report OUT.mcap"
        )
    analysis = analyse(session, params)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures: dict[str, Figure | None] = {}
    for side in analysis.sides:
        figures[f"overlay:{side}"] = overlay_figure(analysis, side)
    figures["rom"] = rom_figure(analysis)
    for joint in session.joints:
        if joint in session.angles:
            figures[f"time:{joint}"] = time_figure(analysis, joint)
            if sources:
                figures[f"sources:{joint}"] = sources_figure(analysis, joint)
    pngs: dict[str, bytes] = {}
    paths: list[Path] = []
    for name, fig in figures.items():
        if fig is None:
            continue
        pngs[name] = _png(fig)
        kind, _, what = name.partition(":")
        path = out / f"fig_{kind}{'_' + what if what else ''}.png"
        path.write_bytes(pngs[name])
        paths.append(path)
    summary = analysis.summary()
    summary_path = out / "summary.json"
    summary_path.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    html_path = out / "report.html"
    html_path.write_text(render_html(analysis, pngs), encoding="utf-8")
    return Report(analysis, summary, html_path, summary_path, paths)


# -- command line ---------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="FILE.mcap", help="a jointflow recording")
    parser.add_argument(
        "-o",
        "--output",
        metavar="DIR",
        required=True,
        help="folder for report.html, summary.json and the figures",
    )
    parser.add_argument(
        "--subject",
        default=None,
        help="SITE/SUBJECT or SUBJECT to report (default: the one with most data)",
    )
    parser.add_argument(
        "--sources",
        action="store_true",
        help="add each source's own curve (gyroscopes, accelerometers, camera) per joint",
    )
    parser.add_argument(
        "--min-excursion-deg",
        type=float,
        default=DetectParams.min_excursion_deg,
        help="smallest movement that counts as a repetition (default: %(default)s)",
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
        report = build_report(
            args.recording, args.output, params=params, subject=args.subject, sources=args.sources
        )
    except ValueError as e:
        raise UserError(str(e)) from None
    a = report.analysis
    for side, sr in sorted(a.sides.items()):
        where = f" ({side})" if side else ""
        print(f"{a.exercise.name}{where}: {_count(sr.repetitions, a.exercise.rep)}")
    for joint, entry in report.summary["joints"].items():
        print(
            f"  {joint}: {entry['repetitions']} repetitions, range of motion "
            f"{_pm(entry['excursion_deg'], '°')}"
        )
    print(f"report: {report.html_path}")
    return 0
