"""``jointflow axes RECORDING.mcap --config SESSION.toml [-o OUT.toml] [--plot FILE.png]``:
the ``[units]`` entries (and each knee's and ankle's hinge) found from a
recording's data, with or without a camera, and a figure of how well each fit
holds (issue 18 item 2). The session names each unit's segment and each
joint's units; the sensor axes it may give are ignored and found again.

- A knee or an ankle (both units recorded): its hinge, axis and centre in
  each unit's frame (operators/hinge.py: Olsson et al. 2020, Seel et al.),
  from the distal unit's samples with the proximal's interpolated at their
  times. Figures: the gyro residual of the hinge model (°/s), the centres'
  residual (m/s²), and how far the two independent measurements of the joint
  angle part: the accelerometer's at the centres against the integrated
  hinge rate, after an offset and a linear drift (°). The sign of flexion:
  from the camera (the integrated rate against the camera's joint angle,
  Eq. 1), else from the joint's range (a knee flexes from its extension: the
  angle above its rest value more than below), an ankle's from its knee's
  axis in the shank (the two axes point the same way) where there is one.
- Each unit: ``rotation`` = the hinge axis of its joint (as the distal unit,
  else as the proximal), or, for a unit in no hinge, the principal axis of
  its rates (operators/axes.py ``dominant_axis``) signed so that its
  segment's excursions from rest are mostly positive (anterior, lateral;
  ``excursion_sign``, on the front end's gravity direction);
  ``along`` = the rest pose's gravity direction (the first ``--rest-s``
  seconds' mean) ⟂ rotation, turned to the segment's standing inclination
  (``STANDING_DEG``: 90° for a foot, 0 otherwise); with a camera, ``along`` and
  ``normal`` are turned instead so that the accelerometer's angle matches the
  camera's φ on average (operators/axes.py ``zero_in_plane``; figure: the RMS
  of their difference, °). ``normal`` = along × rotation (docs/session.md).

Prints the TOML; ``-o`` writes the whole session with them; ``--plot`` draws
each hinge's two measurements (and the camera's angle) over time.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import numpy.typing as npt

from apps.importers import ImuArrays, Recording, load_recording
from operators import axes as axfit
from operators import hinge
from operators.joints import JointSpec, joint_specs
from operators.kinect_angle import UP, body_plane, joint_angle
from operators.orientation import FrontParams, UnitFront, front_update
from pipeline import session as session_mod
from pipeline.mcap_io import iter_messages
from pipeline.messages import SkeletonFrame, decoder
from pipeline.session import Joint, Session, Unit, axis_vector, plane_of, side_of

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
V3 = tuple[float, float, float]
#: the skeleton frames: capture times and the joints tracked in each
Camera = tuple[I64, list[dict[str, V3]]]

#: a segment's inclination φ in the standing rest pose (deg): the foot points forward
STANDING_DEG = {"foot": 90.0}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", type=Path, help="the recording (MCAP)")
    parser.add_argument(
        "--config", type=Path, required=True, metavar="SESSION.toml",
        help="the session: its units' segments and its joints",
    )  # fmt: skip
    parser.add_argument(
        "-o", "--output", type=Path, metavar="OUT.toml",
        help="write the session with the found entries (else print them)",
    )  # fmt: skip
    parser.add_argument(
        "--plot", type=Path, metavar="FILE.png", help="draw each hinge's measurements"
    )
    parser.add_argument(
        "--rest-s", type=float, default=0.5, metavar="S",
        help="the recording starts at rest for this long (default 0.5 s)",
    )  # fmt: skip


@dataclass
class Found:
    """What the recording gave: per unit its axes, per hinge joint its hinge,
    and the figures (lines for the TOML's comments)."""

    units: dict[str, tuple[F64, F64, F64]] = field(default_factory=dict)  # rotation, along, normal
    hinges: dict[str, hinge.Hinge] = field(default_factory=dict)
    notes: dict[str, list[str]] = field(default_factory=dict)
    #: per hinge: (t_ns, θ_a, ∫rate, camera t_ns, camera θ) for the plot
    traces: dict[str, tuple[I64, F64, F64, I64, F64]] = field(default_factory=dict)


def _rows_at(src: ImuArrays, t: I64) -> tuple[F64, F64]:
    """The unit's acc and gyr interpolated at ``t`` (column by column)."""

    def at(x: F64) -> F64:
        return np.stack([np.interp(t, src.t_ns, x[:, k]) for k in range(3)], axis=1)

    return at(src.acc), at(src.gyr)


def _rest_up(imu: ImuArrays, rest_s: float) -> F64:
    still = imu.t_ns <= imu.t_ns[0] + int(rest_s * 1e9)
    a = imu.acc[still].mean(axis=0) if still.any() else imu.acc[0]
    return np.asarray(a / np.linalg.norm(a))


def _turned_along(up: F64, rotation: F64, phi: float) -> tuple[F64, F64]:
    """(along, normal) ⟂ rotation such that the rest up reads φ:
    up⊥ = cos φ·A + sin φ·N, N = A × rotation."""
    b = hinge.along_perpendicular(up, rotation)
    c = np.cross(b, rotation)
    along = math.cos(phi) * b - math.sin(phi) * c
    return along, np.cross(along, rotation)


def tracked_frames(path: Path, min_confidence: float) -> tuple[I64, list[dict[str, V3]]]:
    """Each skeleton frame's capture time and the joints it tracked (confidence
    at least ``min_confidence``, or no confidence given), in log-time order."""
    dec = decoder(SkeletonFrame)
    t: list[int] = []
    frames: list[dict[str, V3]] = []
    for m in iter_messages(path, topics=lambda topic: "/skeleton/" in topic):
        f = dec.decode(m.data)
        conf = f.confidence
        t.append(f.t_ns)
        frames.append({k: v for k, v in f.joints.items() if conf.get(k, 1.0) >= min_confidence})
    return np.asarray(t, dtype=np.int64), frames


def _camera_angles(cam: Camera, spec: JointSpec) -> tuple[I64, F64]:
    """The joint's (or a segment inclination's) angle by Eq. 1 per frame, in
    that frame's own body plane (NaN where the frame lacks it)."""
    t, frames = cam
    out = np.full(len(frames), np.nan)
    for k, f in enumerate(frames):
        res = joint_angle(spec, f, body_plane(f, UP))
        if not isinstance(res, str):
            out[k] = res.theta
    return t, out


def _inclination_spec(segment: str) -> JointSpec:
    """A segment's inclination φ as a camera angle (docs/contract.md §1.2)."""
    return JointSpec(
        name=f"{segment}_incl", kind="inclination", distal="", proximal="", c_p=0.0,
        c_d=1.0, c_0=0.0, rest_rad=0.0, distal_segment=segment, proximal_segment="",
        plane=plane_of(segment), side=side_of(segment),
    )  # fmt: skip


def _detrended_rms_deg(x: F64, y: F64, t: F64) -> float:
    """RMS of x − y after the best offset and linear drift (deg)."""
    d = x - y
    design = np.column_stack([np.ones_like(t), t])
    coef, *_ = np.linalg.lstsq(design, d, rcond=None)
    return float(np.degrees(np.sqrt(np.mean((d - design @ coef) ** 2))))


def _fit_joint(
    rec: Recording,
    cam: Camera,
    s: Session,
    name: str,
    spec: JointSpec,
    rest_s: float,
    found: Found,
) -> None:
    p, d = rec.imu[spec.proximal], rec.imu[spec.distal]
    inside = (d.t_ns >= p.t_ns[0]) & (d.t_ns <= p.t_ns[-1])
    t = d.t_ns[inside]
    acc_d, gyr_d = d.acc[inside], d.gyr[inside]
    acc_p, gyr_p = _rows_at(p, t)
    fit = hinge.fit_hinge(t, gyr_p, acc_p, gyr_d, acc_d)
    # the angle both ways, to sign it and to say how well the hinge holds
    j_p, j_d = fit.axes.axis_p, fit.axes.axis_d
    relative = ""
    if fit.axes.sign_ratio < hinge.SIGN_RATIO_MIN:
        # a planar motion cannot tell j_d's sign from j_p's: the session's axes do
        r_p, r_d = (
            np.array(axis_vector(s.units[u].rotation)) for u in (spec.proximal, spec.distal)
        )
        if (float(j_p @ r_p) >= 0) != (float(j_d @ r_d) >= 0):
            j_d = -j_d
        relative = (
            f"; the relative sign from the session's rotation axes (j_d flipped fits as well: "
            f"{fit.axes.sign_ratio:.2f}× the accelerometer residual, a planar motion)"
        )
    fp = hinge.unit_frame(_rest_up(p, rest_s), j_p)
    fd = hinge.unit_frame(_rest_up(d, rest_s), j_d)
    n = len(t)
    theta_a, var, rate = np.empty(n), np.empty(n), np.empty(n)
    hinge.hinge_columns(
        acc_p, gyr_p, hinge.angular_acceleration(t, gyr_p, central=True),
        acc_d, gyr_d, hinge.angular_acceleration(t, gyr_d, central=True),
        fp, fd, fit.centres.centre_p, fit.centres.centre_d, spec.c_p, spec.c_d, 0.0,
        s.filter.gravity_m_s2, 1e-3, 0.0, 0.0, theta_a, var, rate,
    )  # fmt: skip
    theta_a = np.unwrap(theta_a)
    secs = (t - t[0]) * 1e-9
    integral = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * np.diff(secs))])
    cam_t, cam_theta = _camera_angles(cam, spec)
    seen = np.isfinite(cam_theta) & (cam_t >= t[0]) & (cam_t <= t[-1])
    knee = next(
        (k for k in found.hinges if spec.kind == "ankle" and s.joints[k].distal == spec.proximal),
        None,
    )
    if knee is not None:  # the ankle's axis points as the knee's does, in the shank
        sign = math.copysign(1.0, float(found.hinges[knee].axes.axis_d @ j_p))
        how = f"sign from {knee}'s axis in the shank"
    elif int(seen.sum()) >= 10:
        g = np.interp(cam_t[seen], t, integral)
        c = float(np.corrcoef(g - g.mean(), cam_theta[seen] - cam_theta[seen].mean())[0, 1])
        sign, how = math.copysign(1.0, c), f"sign from the camera (correlation {abs(c):.2f})"
    elif spec.kind == "knee":
        rest = float(np.median(theta_a[secs <= rest_s]))
        above = float(np.mean(theta_a - rest))
        sign, how = math.copysign(1.0, above), "sign from the knee's range (flexion > 0)"
    else:
        sign, how = 1.0, "sign unknown (no camera, no knee): check it"
    if sign < 0:
        j_p, j_d = -j_p, -j_d
        theta_a, integral = -theta_a, -integral
    fit = hinge.Hinge(axes=dataclasses.replace(fit.axes, axis_p=j_p, axis_d=j_d),
                      centres=fit.centres)  # fmt: skip
    found.hinges[name] = fit
    agree = _detrended_rms_deg(theta_a, integral, secs)
    notes = [
        f"{name}: hinge from {fit.axes.samples} moving samples; gyro residual "
        f"{math.degrees(fit.axes.gyro_residual_rad_s):.2f} °/s, centres' residual "
        f"{fit.centres.residual_m_s2:.2f} m/s², centres "
        f"{100 * np.linalg.norm(fit.centres.centre_p):.0f} cm / "
        f"{100 * np.linalg.norm(fit.centres.centre_d):.0f} cm from the units",
        f"{name}: accelerometer angle vs integrated rate {agree:.2f}° RMS (offset, drift removed); "
        + how
        + relative,
    ]
    if int(seen.sum()) >= 10:
        est = np.interp(cam_t[seen], t, theta_a)
        rms = _detrended_rms_deg(est, cam_theta[seen], (cam_t[seen] - t[0]) * 1e-9)
        notes.append(
            f"{name}: accelerometer angle vs the camera {rms:.2f}° RMS ({int(seen.sum())} frames)"
        )
    found.notes[name] = notes
    found.traces[name] = (t, theta_a, integral, cam_t[seen], cam_theta[seen])


def _unit_axes(
    rec: Recording,
    cam: Camera,
    s: Session,
    name: str,
    unit: Unit,
    rest_s: float,
    found: Found,
) -> None:
    imu = rec.imu[name]
    up = _rest_up(imu, rest_s)
    kind = unit.segment.rsplit("_", 1)[0]
    notes = found.notes.setdefault(name, [])
    rotation = None
    for jn, j in s.joints.items():  # the hinge where the unit is distal, else proximal
        if jn in found.hinges and j.distal == name:
            rotation = found.hinges[jn].axes.axis_d
            notes.append(f"{name}: rotation = {jn}'s hinge axis")
    if rotation is None:
        for jn, j in s.joints.items():
            if jn in found.hinges and j.proximal == name:
                rotation = found.hinges[jn].axes.axis_p
                notes.append(f"{name}: rotation = {jn}'s hinge axis")
                break
    if rotation is None:
        rotation, ratio = axfit.dominant_axis(imu.gyr)
        up_all, _ = front_update(UnitFront(FrontParams()), imu.t_ns, imu.acc, imu.gyr)
        rotation = rotation * axfit.excursion_sign(up_all, rotation)
        notes.append(
            f"{name}: rotation = the rates' principal axis (eigenvalue ratio {ratio:.1f}), "
            "signed so that the segment's excursions are mostly positive"
        )
    along, normal = _turned_along(up, rotation, math.radians(STANDING_DEG.get(kind, 0.0)))
    cam_t, cam_phi = _camera_angles(cam, _inclination_spec(unit.segment))
    seen = np.isfinite(cam_phi) & (cam_t >= imu.t_ns[0]) & (cam_t <= imu.t_ns[-1])
    if int(seen.sum()) >= 10 and kind != "trunk":
        # the camera's φ at each sample between two tracked frames at most 0.2 s apart
        ct, cp = cam_t[seen], np.unwrap(cam_phi[seen])
        k = np.clip(np.searchsorted(ct, imu.t_ns), 1, len(ct) - 1)
        near = (imu.t_ns >= ct[0]) & (imu.t_ns <= ct[-1]) & (ct[k] - ct[k - 1] < 200_000_000)
        ph = np.interp(imu.t_ns[near], ct, cp)
        # the gravity direction of the front end, not f: walking accelerates the units
        up_all, _ = front_update(UnitFront(FrontParams()), imu.t_ns, imu.acc, imu.gyr)
        along, normal, zero = axfit.zero_in_plane(up_all[near], ph, along, normal)
        phi = np.arctan2(up_all[near] @ normal, up_all[near] @ along)
        d = np.remainder(phi - ph + math.pi, 2 * math.pi) - math.pi
        rms = math.degrees(float(np.sqrt(np.mean(d**2))))
        notes.append(
            f"{name}: along turned {math.degrees(zero):+.1f}° onto the camera's φ "
            f"(the front end's φ vs the camera's {rms:.1f}° RMS, {int(seen.sum())} frames)"
        )
    else:
        notes.append(f"{name}: along from the rest pose ({STANDING_DEG.get(kind, 0.0):.0f}°)")
    found.units[name] = (np.asarray(rotation), np.asarray(along), np.asarray(normal))


def find(rec: Recording, cam: Camera, s: Session, *, rest_s: float = 0.5) -> Found:
    """The units' axes and the hinges from one recording (module docstring)."""
    missing = sorted(set(s.units) - set(rec.imu))
    if missing:
        raise ValueError(f"the recording has no samples of unit(s) {missing} of the session")
    found = Found()
    specs = joint_specs(s)
    # knees before ankles: an ankle's sign may come from its knee
    for name in sorted(specs, key=lambda n: specs[n].kind != "knee"):
        spec = specs[name]
        if spec.kind in ("knee", "ankle") and spec.proximal:
            _fit_joint(rec, cam, s, name, spec, rest_s, found)
    for name, unit in s.units.items():
        _unit_axes(rec, cam, s, name, unit, rest_s, found)
    return found


def _tuple(v: F64) -> tuple[float, float, float]:
    return (round(float(v[0]), 5), round(float(v[1]), 5), round(float(v[2]), 5))


def apply(s: Session, found: Found) -> Session:
    """The session with the found units' axes and joints' hinges."""
    units = dict(s.units)
    for name, (rot, along, normal) in found.units.items():
        units[name] = msgspec.structs.replace(
            units[name], rotation=_tuple(rot), along=_tuple(along), normal=_tuple(normal)
        )
    joints: dict[str, Joint] = dict(s.joints)
    for name, h in found.hinges.items():
        joints[name] = msgspec.structs.replace(
            joints[name],
            hinge_proximal=_tuple(h.axes.axis_p),
            hinge_distal=_tuple(h.axes.axis_d),
            centre_proximal_m=_tuple(h.centres.centre_p),
            centre_distal_m=_tuple(h.centres.centre_d),
        )
    return session_mod.check(msgspec.structs.replace(s, units=units, joints=joints))


def toml_entries(s: Session, found: Found) -> str:
    """The ``[units.*]`` and hinge ``[joints.*]`` tables, the figures as comments."""

    def v(x: tuple[float, float, float] | str | None) -> str:
        assert x is not None and not isinstance(x, str)
        return "[" + ", ".join(f"{c:.5f}" for c in x) + "]"

    out: list[str] = []
    for name in found.units:
        u = s.units[name]
        out += [f"# {line}" for line in found.notes.get(name, [])]
        out += [
            f"[units.{name}]",
            f'segment = "{u.segment}"',
            f"rotation = {v(u.rotation)}",
            f"along = {v(u.along)}",
            f"normal = {v(u.normal)}",
            "",
        ]
    for name in found.hinges:
        j = s.joints[name]
        out += [f"# {line}" for line in found.notes.get(name, [])]
        out += [f"[joints.{name}]", f'kind = "{j.kind}"']
        out += [f'proximal = "{j.proximal}"', f'distal = "{j.distal}"']
        if j.rest_deg:
            out.append(f"rest_deg = {j.rest_deg!r}")
        for f in session_mod.HINGE_FIELDS:
            out.append(f"{f} = {v(getattr(j, f))}")
        out.append("")
    return "\n".join(out)


def plot(found: Found, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(found.traces)
    if not names:
        raise ValueError("no hinge to draw (no knee or ankle with both units)")
    fig, axs = plt.subplots(len(names), 1, figsize=(10, 2.8 * len(names)), squeeze=False)
    for ax, name in zip(axs[:, 0], names, strict=True):
        t, theta_a, integral, ct, cam = found.traces[name]
        secs = (t - t[0]) * 1e-9
        off = float(np.median(theta_a - integral))
        ax.plot(secs, np.degrees(theta_a), lw=0.6, label="accelerometer at the centres")
        ax.plot(secs, np.degrees(integral + off), lw=0.6, label="integrated hinge rate")
        if len(ct):
            c_off = float(np.median(np.interp(ct, t, theta_a) - cam))
            ax.plot((ct - t[0]) * 1e-9, np.degrees(cam + c_off), ".", ms=2, label="camera")
        ax.set_title(name)
        ax.set_ylabel("deg")
        ax.legend(loc="upper right", fontsize=7)
    axs[-1, 0].set_xlabel("s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    from pipeline.cli import UserError

    if not args.recording.is_file():
        raise UserError(f"no recording {args.recording}")
    try:
        s = session_mod.load(args.config)
    except (OSError, session_mod.SessionError) as e:
        raise UserError(str(e)) from None
    rec = load_recording(args.recording)
    cam = tracked_frames(args.recording, s.supervisor.min_confidence)
    try:
        found = find(rec, cam, s, rest_s=args.rest_s)
    except ValueError as e:
        raise UserError(f"{args.recording}: {e}") from None
    out = apply(s, found)
    if args.output is not None:
        args.output.write_text(session_mod.dumps(out))
        for lines in found.notes.values():
            for line in lines:
                print(line)
        print(f"wrote {args.output}")
    else:
        print(toml_entries(out, found))
    if args.plot is not None:
        plot(found, args.plot)
        print(f"wrote {args.plot}")
    return 0
