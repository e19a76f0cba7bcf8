"""SESSION.toml: what to estimate (docs/contract.md §4) — subject, units, joints, filter
and supervisor parameters.

Loaded with msgspec (unknown fields refused) and range-checked at load; every
error names the field and the bad value. The conventions are those of
docs/contract.md §1: a segment's inclination φ is the angle of its distal direction
from the downward vertical in the plane of motion, positive anterior (sagittal)
or lateral (abduction); knee = φ_thigh − φ_shank, ankle = φ_foot − φ_shank − 90°,
shoulder abduction = φ_upper_arm − φ_trunk, a ``*_incl`` joint = φ of one
segment. Radians everywhere except where a person reads (fields named ``_deg``).

A unit's axes (``along``, ``normal``, ``rotation``, each a signed sensor axis
``+x``..``-z`` or a 3-vector in sensor coordinates, unit-normalised at load and
checked orthogonal within ``AXIS_ORTHOGONALITY_TOL_DEG``) say how it sits on its
segment: ``along`` is the sensor axis pointing *proximally* along the
segment (at φ = 0 it reads +|g|), ``normal`` the axis in the plane of motion
pointing anterior/lateral at φ = 0 (it reads |g|·sin φ), ``rotation`` the gyro
axis whose positive rate is dφ/dt. Then Eq. 3 gives φ from (f_along, f_normal).
See docs/session.md.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Literal

import msgspec

from pipeline import keys

AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
#: vector axes of one unit must be within this of perpendicular to each other
AXIS_ORTHOGONALITY_TOL_DEG = 5.0
#: a unit axis: a signed sensor axis ("+y") or a 3-vector in sensor coordinates
AxisSpec = str | tuple[float, float, float]
Segment = Literal[
    "thigh_right",
    "thigh_left",
    "shank_right",
    "shank_left",
    "foot_right",
    "foot_left",
    "upper_arm_right",
    "upper_arm_left",
    "forearm_right",
    "forearm_left",
    "trunk",
]
JointKind = Literal["knee", "ankle", "shoulder_abduction", "inclination"]
SEGMENTS: tuple[str, ...] = Segment.__args__  # type: ignore[attr-defined]

#: the skeleton joints (docs/contract.md §3) spanning each segment, proximal → distal
SEGMENT_JOINTS: dict[str, tuple[str, str]] = {
    "thigh_right": ("hip_right", "knee_right"),
    "thigh_left": ("hip_left", "knee_left"),
    "shank_right": ("knee_right", "ankle_right"),
    "shank_left": ("knee_left", "ankle_left"),
    "foot_right": ("ankle_right", "foot_right"),
    "foot_left": ("ankle_left", "foot_left"),
    "upper_arm_right": ("shoulder_right", "elbow_right"),
    "upper_arm_left": ("shoulder_left", "elbow_left"),
    "forearm_right": ("elbow_right", "wrist_right"),
    "forearm_left": ("elbow_left", "wrist_left"),
    "trunk": ("shoulder_center", "hip_center"),
}


def plane_of(segment: str) -> Literal["sagittal", "frontal"]:
    """The plane of motion: the upper arm abducts (frontal); the legs and the
    forearm (elbow flexion, an arm curl) move in the sagittal plane."""
    return "frontal" if segment.startswith("upper_arm") else "sagittal"


def limb_of(segment: str) -> Literal["leg", "arm", "trunk"]:
    if segment.startswith(("thigh", "shank", "foot")):
        return "leg"
    if segment.startswith(("upper_arm", "forearm")):
        return "arm"
    return "trunk"


def side_of(segment: str) -> Literal["left", "right", "center"]:
    if segment.endswith("_left"):
        return "left"
    if segment.endswith("_right"):
        return "right"
    return "center"


#: joint kind -> (coefficient of φ_proximal, coefficient of φ_distal, constant rad)
JOINT_FORM: dict[str, tuple[float, float, float]] = {
    "knee": (1.0, -1.0, 0.0),  # φ_thigh − φ_shank; the shank is distal
    "ankle": (-1.0, 1.0, -math.pi / 2),  # φ_foot − φ_shank − 90°
    "shoulder_abduction": (-1.0, 1.0, 0.0),  # φ_upper_arm − φ_trunk
    "inclination": (0.0, 1.0, 0.0),  # φ of the distal segment
}
#: the segment kind each joint kind wants as (proximal, distal)
JOINT_SEGMENTS: dict[str, tuple[str, str]] = {
    "knee": ("thigh", "shank"),
    "ankle": ("shank", "foot"),
    "shoulder_abduction": ("trunk", "upper_arm"),
    "inclination": ("", ""),
}


class SessionError(ValueError):
    """A SESSION.toml that does not load or does not check."""


class Unit(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """One inertial unit: its segment and which sensor axes lie in the plane."""

    segment: Segment
    along: AxisSpec = "+x"
    normal: AxisSpec = "+z"
    rotation: AxisSpec = "+y"
    #: per-unit α of Eq. 3 (None: the filter's α)
    alpha: float | None = None


class Joint(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """One estimated joint (1 DOF).

    ``proximal``/``distal`` name units (keys of ``[units]``) or, for a segment
    without a unit, the segment (only ``trunk``, taken upright: φ = 0).
    ``rest_deg`` is the angle in the session's known resting pose.
    """

    kind: JointKind
    distal: str
    proximal: str = ""
    rest_deg: float = 0.0
    #: a knee's or ankle's hinge found from data (``jointflow axes``,
    #: operators/hinge.py): its axis in the proximal and the distal unit's
    #: frame (unit-normalised at load), and the joint centre seen from each
    #: unit (m, its frame); None: found online from the session's first motion
    hinge_proximal: tuple[float, float, float] | None = None
    hinge_distal: tuple[float, float, float] | None = None
    centre_proximal_m: tuple[float, float, float] | None = None
    centre_distal_m: tuple[float, float, float] | None = None


class Filter(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The Kalman filter (Eq. 3-6); variances in rad², densities per second."""

    accel_form: Literal["alpha", "atan2"] = "atan2"
    alpha: float = 0.5  # Eq. 3
    q_theta: float = 1e-4  # rad²/s, θ process noise (gyro noise, scale)
    q_b: float = 1e-6  # (rad/s)²/s, bias random walk while calibrating
    q_e: float = 1e-6  # rad²/s, offset random walk while calibrating
    q_b_inertial: float = 0.0  # bias random walk in inertial mode (0: held)
    r_accel: float = 4e-3  # rad², r of Eq. 4, per unit
    # Eq. 4: r(f) doubles at |r_i| ≈ 0.03 and is ≈ 30 r at 0.2 (λ is the rise at |r_i| = 1)
    lambda_: float = msgspec.field(default=1e6, name="lambda")
    beta: float = 20.0  # Eq. 4
    r_camera: float = 0.0  # rad²; 0: from camera_sigma_m and the segment lengths
    camera_sigma_m: float = 0.015  # camera noise per coordinate
    gate_nis: float = 12.0  # innovation test: reject camera when y²/S > this
    history_ms: float = 400.0  # bounded history for late camera frames
    gravity_m_s2: float = 9.80665
    p0_theta_rest: float = 3e-3  # rad², θ variance after a resting-pose init
    p0_b: float = 1e-3  # (rad/s)², bias prior
    p0_e: float = 3e-2  # rad², offset prior
    #: the inertial front end (docs/contract.md §1.7): "vqf" (the default) —
    #: each unit's inclination from VQF (operators/orientation.py) and each
    #: knee's and ankle's angle from its hinge (operators/hinge.py), the filter
    #: above unchanged; "paper" (the reference mode) — Eq. 3 on each sample, the
    #: rate about the unit's axis
    method: Literal["paper", "vqf"] = "vqf"
    front_tau_acc_s: float = 3.0  # s, VQF's accelerometer time constant
    #: rad², the variance of φ from the front end (in plane): chosen on the
    #: simulator's shoulder abduction, seeds 6-10 (kf_calibrated, mean RMSE over
    #: {1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 3e-2, 0.1}: 0.62, 0.61, 0.60, 0.57, 0.51,
    #: 0.53, 0.60°; the paper's method 0.61°): VQF's φ wanders by ~1° over tens of
    #: seconds, which a tight r hands to θ; a knee's or ankle's hinge uses r_accel
    r_front: float = 1e-2
    hinge_learn_s: float = 10.0  # s of a hinge's first samples before it is found
    hinge_refit_s: float = 30.0  # s between refinements of a found hinge


class Supervisor(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """The calibration supervisor (issue 5 item 1)."""

    camera: str = ""  # camera name ("" = any); its operator's liveliness is alive/{camera_operator}
    camera_operator: str = ""  # "" = do not require a liveliness token
    frame_timeout_ms: float = 220.0  # no frame captured within this: camera absent
    min_confidence: float = 0.5
    length_tolerance_m: float = 0.08  # segment length vs the learned one
    length_learn_frames: int = 30
    init: Literal["auto", "camera", "rest"] = "auto"
    #: e_θ at a camera initialisation: "calibration" (the last one, else 0 with
    #: its prior) or "camera" (θ_camera − θ_a at the frame's capture time)
    init_offset: Literal["calibration", "camera"] = "calibration"
    #: "online": b_ω, e_θ estimated while the camera is trusted; "none": held
    #: from the start (uncalibrated), the camera only initialises
    calibration: Literal["online", "none"] = "online"
    max_consecutive_rejects: int = 20  # then re-initialise θ from the camera
    recal_offset_sigma: float = 5.0  # e jump beyond this many random-walk σ: flag
    recal_offset_min_deg: float = 2.0
    recal_inertial: bool = True  # also watch the accelerometer correction in inertial mode
    # inertial test (method.pull_step): the pull's step off its 12 s ramp fit
    recal_inertial_deg: float = 1.5  # threshold on the step (deg) ...
    recal_inertial_drift_deg_s: float = 0.2  # ... plus this per second of extrapolation
    swap_check: bool = True
    swap_window_s: float = 6.0
    store_dir: str = ""  # "" = the operator context's state_dir
    publish_period_ms: float = 500.0  # calib/{joint} while nothing changes


class Session(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    site: str
    subject: str
    units: dict[str, Unit]
    joints: dict[str, Joint]
    task: str = ""
    filter: Filter = Filter()
    supervisor: Supervisor = Supervisor()


SessionConfig = Session


def _range(path: str, value: float, lo: float, hi: float, *, lo_open: bool = False) -> None:
    ok = (lo < value if lo_open else lo <= value) and value <= hi and math.isfinite(value)
    if not ok:
        lo_s = f"({lo}" if lo_open else f"[{lo}"
        raise SessionError(f"{path} = {value!r} is out of range {lo_s}, {hi}]")


def axis_vector(spec: AxisSpec) -> tuple[float, float, float]:
    """A unit axis as a 3-vector: ``"-y"`` → (0, −1, 0); a vector as it is."""
    if isinstance(spec, str):
        v = [0.0, 0.0, 0.0]
        v["xyz".index(spec[1])] = 1.0 if spec[0] == "+" else -1.0
        return (v[0], v[1], v[2])
    return (float(spec[0]), float(spec[1]), float(spec[2]))


def _check_unit_axes(name: str, u: Unit) -> Unit:
    """Signed axes checked; vectors unit-normalised and checked orthogonal."""
    fields = ("along", "normal", "rotation")
    specs: tuple[AxisSpec, ...] = (u.along, u.normal, u.rotation)
    vecs = []
    changed = {}
    for field, ax in zip(fields, specs, strict=True):
        if isinstance(ax, str):
            if ax not in AXES:
                raise SessionError(
                    f"units.{name}.{field} = {ax!r} is not one of {AXES} nor a 3-vector"
                )
            vecs.append(axis_vector(ax))
            continue
        n = math.sqrt(sum(c * c for c in ax))
        if not (math.isfinite(n) and n > 1e-9):
            raise SessionError(f"units.{name}.{field} = {list(ax)!r} is not a usable vector")
        v = (ax[0] / n, ax[1] / n, ax[2] / n)
        vecs.append(v)
        changed[field] = v
    if all(isinstance(a, str) for a in specs):
        if len({str(a)[1] for a in specs}) != 3:
            raise SessionError(
                f"units.{name}: along/normal/rotation = {specs!r} must be three different axes"
            )
    else:
        tol = math.sin(math.radians(AXIS_ORTHOGONALITY_TOL_DEG))
        for i, j in ((0, 1), (0, 2), (1, 2)):
            c = sum(a * b for a, b in zip(vecs[i], vecs[j], strict=True))
            if abs(c) > tol:
                off = 90.0 - math.degrees(math.acos(min(1.0, abs(c))))
                raise SessionError(
                    f"units.{name}: {fields[i]} and {fields[j]} are {off:.1f} deg from "
                    f"perpendicular (tolerance {AXIS_ORTHOGONALITY_TOL_DEG} deg)"
                )
    return msgspec.structs.replace(u, **changed) if changed else u


HINGE_FIELDS = ("hinge_proximal", "hinge_distal", "centre_proximal_m", "centre_distal_m")


def _check_hinge(name: str, j: Joint) -> Joint:
    """A hinge's axes unit-normalised, its centres within 1 m of their units;
    all four given or none, and only on a knee or an ankle."""
    given = [f for f in HINGE_FIELDS if getattr(j, f) is not None]
    if not given:
        return j
    if j.kind not in ("knee", "ankle"):
        raise SessionError(f"joints.{name}.{given[0]}: only a knee or an ankle has a hinge")
    if len(given) != len(HINGE_FIELDS):
        missing = [f for f in HINGE_FIELDS if f not in given]
        raise SessionError(f"joints.{name}: {given[0]} given without {', '.join(missing)}")
    changed = {}
    for f in HINGE_FIELDS:
        v = getattr(j, f)
        n = math.sqrt(sum(c * c for c in v))
        if not math.isfinite(n):
            raise SessionError(f"joints.{name}.{f} = {list(v)!r} is not finite")
        if f.startswith("hinge"):
            if n < 1e-9:
                raise SessionError(f"joints.{name}.{f} = {list(v)!r} is not a usable vector")
            changed[f] = (v[0] / n, v[1] / n, v[2] / n)
        elif n > 1.0:
            raise SessionError(
                f"joints.{name}.{f} = {list(v)!r} is {n:.2f} m from its unit (> 1 m)"
            )
    return msgspec.structs.replace(j, **changed)


def check(s: Session) -> Session:
    """Range and cross-reference checks; raises SessionError naming the bad value."""
    keys.chunk(s.site, "site")
    keys.chunk(s.subject, "subject")
    if not s.units:
        raise SessionError("[units] is empty")
    if not s.joints:
        raise SessionError("[joints] is empty")
    units = {}
    for name, u in s.units.items():
        keys.chunk(name, "unit")
        units[name] = _check_unit_axes(name, u)
        if u.alpha is not None:
            _range(f"units.{name}.alpha", u.alpha, 0.0, 1.0)
    if units != s.units:
        s = msgspec.structs.replace(s, units=units)
    for name, j in s.joints.items():
        keys.chunk(name, "joint")
        want_p, want_d = JOINT_SEGMENTS[j.kind]
        for role, ref, want in (("distal", j.distal, want_d), ("proximal", j.proximal, want_p)):
            if role == "proximal" and ref == "":
                if j.kind in ("knee", "ankle"):
                    raise SessionError(f"joints.{name}.proximal is required for a {j.kind}")
                continue
            seg: str
            if ref in s.units:
                seg = s.units[ref].segment
            elif ref in SEGMENTS and role == "proximal" and ref == "trunk":
                seg = ref
            else:
                raise SessionError(f"joints.{name}.{role} = {ref!r} is not a unit of [units]")
            if want and not seg.startswith(want):
                raise SessionError(
                    f"joints.{name}.{role} = {ref!r} is on {seg!r}; a {j.kind} wants a {want}"
                )
        if j.kind == "inclination" and j.proximal:
            raise SessionError(f"joints.{name}.proximal = {j.proximal!r}: an inclination has none")
        _range(f"joints.{name}.rest_deg", j.rest_deg, -180.0, 180.0)
        j = _check_hinge(name, j)
        if j is not s.joints[name]:
            s = msgspec.structs.replace(s, joints={**s.joints, name: j})
    f = s.filter
    _range("filter.alpha", f.alpha, 0.0, 1.0)
    for field in ("q_theta", "q_b", "q_e", "q_b_inertial", "r_camera", "lambda_", "beta"):
        _range(f"filter.{field.rstrip('_')}", getattr(f, field), 0.0, 1e9)
    for field in ("r_accel", "p0_theta_rest", "p0_b", "p0_e"):
        _range(f"filter.{field}", getattr(f, field), 0.0, 1e3, lo_open=True)
    _range("filter.camera_sigma_m", f.camera_sigma_m, 0.0, 1.0, lo_open=True)
    _range("filter.gate_nis", f.gate_nis, 0.0, 1e6, lo_open=True)
    _range("filter.history_ms", f.history_ms, 0.0, 10_000.0)
    _range("filter.gravity_m_s2", f.gravity_m_s2, 9.7, 9.9)
    _range("filter.front_tau_acc_s", f.front_tau_acc_s, 0.0, 1e6, lo_open=True)
    _range("filter.r_front", f.r_front, 0.0, 1e3, lo_open=True)
    _range("filter.hinge_learn_s", f.hinge_learn_s, 1.0, 3600.0)
    _range("filter.hinge_refit_s", f.hinge_refit_s, 1.0, 3600.0)
    v = s.supervisor
    _range("supervisor.frame_timeout_ms", v.frame_timeout_ms, 0.0, 60_000.0, lo_open=True)
    _range("supervisor.min_confidence", v.min_confidence, 0.0, 1.0)
    _range("supervisor.length_tolerance_m", v.length_tolerance_m, 0.0, 2.0, lo_open=True)
    _range("supervisor.length_learn_frames", v.length_learn_frames, 1, 100_000)
    _range("supervisor.max_consecutive_rejects", v.max_consecutive_rejects, 1, 100_000)
    _range("supervisor.recal_offset_sigma", v.recal_offset_sigma, 0.0, 1e3, lo_open=True)
    _range("supervisor.recal_offset_min_deg", v.recal_offset_min_deg, 0.0, 180.0)
    _range("supervisor.recal_inertial_deg", v.recal_inertial_deg, 0.0, 180.0, lo_open=True)
    _range("supervisor.recal_inertial_drift_deg_s", v.recal_inertial_drift_deg_s, 0.0, 100.0)
    _range("supervisor.swap_window_s", v.swap_window_s, 0.5, 600.0)
    _range("supervisor.publish_period_ms", v.publish_period_ms, 0.0, 3_600_000.0, lo_open=True)
    return s


def from_dict(data: dict[str, Any]) -> Session:
    try:
        s = msgspec.convert(data, Session)
    except msgspec.ValidationError as e:
        raise SessionError(f"SESSION: {e}") from None
    return check(s)


def loads(text: str, *, source: str = "SESSION.toml") -> Session:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SessionError(f"{source}: {e}") from None
    try:
        return from_dict(data)
    except SessionError as e:
        raise SessionError(f"{source}: {e}") from None


def load(path: str | Path) -> Session:
    p = Path(path)
    return loads(p.read_text(encoding="utf-8"), source=str(p))


def to_dict(s: Session) -> dict[str, Any]:
    out: dict[str, Any] = msgspec.to_builtins(s)
    return out


def dumps(s: Session) -> str:
    """TOML text of a session (written by hand: tomllib reads, does not write)."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int | float):
            return repr(v)
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return '"' + str(v).replace("\\", "\\\\").replace('"', '\\"') + '"'

    d = to_dict(s)
    lines = [f"{k} = {val(d[k])}" for k in ("site", "subject", "task") if d.get(k) != ""]
    for table in ("filter", "supervisor"):
        lines.append(f"\n[{table}]")
        lines += [f"{k} = {val(v)}" for k, v in d[table].items() if v is not None]
    for table in ("units", "joints"):
        for name, body in d[table].items():
            lines.append(f"\n[{table}.{name}]")
            lines += [f"{k} = {val(v)}" for k, v in body.items() if v is not None]
    return "\n".join(lines) + "\n"
