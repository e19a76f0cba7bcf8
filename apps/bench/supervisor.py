"""``jointflow bench supervisor``: the supervisor's false alarms and its flags
of a displaced sensor, on simulated sessions (issue 18 item 5).

Each session is ``--duration`` s (120) with a gyro bias random walk of
``--drift`` (0.05 °/s/√s), the camera there for the first half only (the
paper's Fig. 5, then inertial mode), run through the one estimation core as
``jointflow bench accuracy`` runs it. Seed k's situation cycles through
``--situations`` (drivers/sim/situations.py: a squat whose foot stays flat, a
drifting bias in sit-to-stand and in shoulder abduction, a squat with a large
constant bias of 15-20 °/s). Each seed is run twice: clean, and displaced (a
unit drawn per seed turned by ``--delta`` 6° about the joint axis at
``--at`` 0.7 of the session).

JSON (``--json``; other tools read these keys):
- ``clean_sessions``: how many clean sessions ran;
- ``false_recalibrations``: clean sessions in which a calib/{joint} said
  ``recalibration_needed``;
- ``false_swaps``: clean sessions in which the supervisor reported a unit swap;
- ``displaced_sessions``: how many displaced sessions ran;
- ``displacements_flagged``: displaced sessions in which a joint of the
  displaced unit said ``recalibration_needed`` within ``--within`` s (5) after the
  displacement, and no joint before it;
- ``flag_delay_max_s``: the longest delay from displacement to that flag among
  the displaced sessions flagged after it (null when none was);
- ``clean_inertial_peak``: the inertial test's largest |step| / limit in any
  clean session (1 flags; below 1, the margin);
- ``clean_along_peak``: likewise the hinges' accelerometer residual test's
  (``[filter] method = "vqf"``; 0 without a hinge);
- ``sessions``: each session's situation, unit, flags (time s, joint, reason),
  ``inertial_peak`` and ``along_peak`` per joint.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import msgspec

from apps.bench.accuracy import _supervised, _variant
from drivers.sim import situations
from drivers.sim.situations import Situation
from operators.estimation import EstimationCore
from pipeline import keys
from pipeline.messages import CalibState, ImuSample
from pipeline.session import Filter

DURATION_S = 120.0
SITUATIONS = ("foot_flat", "drift_sit_to_stand", "drift_shoulder_abduction", "large_bias")


def situation(name: str, drift: float) -> Situation:
    if name == "foot_flat":
        return situations.foot_flat(drift)
    if name == "large_bias":
        return situations.large_bias("squat", rw_deg_s_sqrt_s=drift)
    if name.startswith("drift_"):
        return situations.drift(name.removeprefix("drift_"), drift)  # type: ignore[arg-type]
    raise ValueError(f"situation {name!r}: one of {', '.join(SITUATIONS)}, drift_walk")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    parser.add_argument("--sessions", type=int, default=20, help="clean and displaced (20)")
    parser.add_argument("--first-seed", type=int, default=1)
    parser.add_argument("--duration", type=float, default=DURATION_S, help="session length s")
    parser.add_argument("--drift", type=float, default=0.05, help="bias random walk °/s/√s")
    parser.add_argument("--delta", type=float, default=6.0, help="the displacement (deg)")
    parser.add_argument("--at", type=float, default=0.7, help="its time, fraction of a session")
    parser.add_argument("--within", type=float, default=5.0, help="a flag in time (s)")
    parser.add_argument(
        "--situations",
        default=",".join(SITUATIONS),
        help=f"cycled over the seeds (default {','.join(SITUATIONS)}; also drift_walk)",
    )
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument(
        "--method",
        choices=("paper", "vqf"),
        help="[filter] method of every session (default: the sessions' own, the default's)",
    )


def run_session(
    sit: Situation, seed: int, duration_s: float, method: str | None = None
) -> dict[str, Any]:
    """One session through the estimation core (``method``: its ``[filter]
    method``, None: the session's own): its flags and swap reports."""
    sim = sit.simulate(seed, duration_s)
    half = sim.start_ns + int(duration_s / 2 * 1e9)
    events = [e for e in sim.events() if e[1] == "imu" or e[2].t_ns < half]
    s = _supervised(sim.session, "camera")
    if method is not None:
        s = _variant(s, method=method)
    core = EstimationCore("estimation", s, publish=("calib",), persist=False)
    imu_key = {u: keys.imu(s.site, s.subject, u) for u in s.units}
    skel_key = keys.skeleton(s.site, s.subject, sim.camera_name)
    flags: dict[str, tuple[float, str]] = {}  # joint -> (first flag s, reason)
    step = core.step
    for arrival, _, msg in events:
        key = imu_key[msg.unit] if isinstance(msg, ImuSample) else skel_key
        for _, m in step(key, msg, arrival):
            if type(m) is CalibState and m.recalibration_needed and m.joint not in flags:
                flags[m.joint] = ((m.t_ns - sim.start_ns) * 1e-9, m.reason)
    core.close()
    unit = sit.unit(seed)
    return {
        "situation": sit.name,
        "task": sit.task,
        "seed": seed,
        "displaced_unit": unit,
        "displaced_at_s": None if unit is None else sit.at_fraction * duration_s,
        "flags": {j: {"t_s": t, "reason": r} for j, (t, r) in sorted(flags.items())},
        "swaps": dict(core.sup.swapped),
        "inertial_peak": {j: w.in_max for j, w in sorted(core.sup.watch.items())},
        "along_peak": {j: w.in_along_max for j, w in sorted(core.sup.watch.items())},
        "swap_reports": core.sup.rejected["unit_swap"],
        "joints_of_unit": [
            j
            for j, spec in s.joints.items()
            if unit is not None and unit in (spec.distal, spec.proximal)
        ],
    }


def _job(args: tuple[str, float, float, float, int, float, str | None]) -> dict[str, Any]:
    name, drift, delta, at, seed, dur, method = args
    sit = situation(name, drift)
    if delta:
        sit = sit.displaced(delta, at)
    return run_session(sit, seed, dur, method)


def summary(
    clean: list[dict[str, Any]], displaced: list[dict[str, Any]], within_s: float
) -> dict[str, Any]:
    flagged = 0
    delays = []
    for r in displaced:
        at = r["displaced_at_s"]
        times = [f["t_s"] for f in r["flags"].values()]
        own = [r["flags"][j]["t_s"] for j in r["joints_of_unit"] if j in r["flags"]]
        early = any(t < at for t in times)
        r["early_flag"] = early
        r["flag_delay_s"] = min(own) - at if own and not early else None
        if r["flag_delay_s"] is not None:
            delays.append(r["flag_delay_s"])
            flagged += r["flag_delay_s"] <= within_s
    return {
        "clean_sessions": len(clean),
        "false_recalibrations": sum(1 for r in clean if r["flags"]),
        "false_swaps": sum(1 for r in clean if r["swap_reports"]),
        "displaced_sessions": len(displaced),
        "displacements_flagged": flagged,
        "flag_delay_max_s": max(delays) if delays else None,
        "displaced_flagged_early": sum(1 for r in displaced if r["early_flag"]),
        "displaced_swaps": sum(1 for r in displaced if r["swap_reports"]),
        "clean_inertial_peak": max(
            (p for r in clean for p in r["inertial_peak"].values()), default=None
        ),
        "clean_along_peak": max((p for r in clean for p in r["along_peak"].values()), default=None),
    }


def main(args: argparse.Namespace) -> int:
    names = [n.strip() for n in args.situations.split(",") if n.strip()]
    for n in names:
        situation(n, args.drift)  # an unknown name fails before any work
    seeds = list(range(args.first_seed, args.first_seed + args.sessions))
    jobs = [
        (names[k % len(names)], args.drift, delta, args.at, seed, float(args.duration), args.method)
        for delta in (0.0, args.delta)
        for k, seed in enumerate(seeds)
    ]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as ex:
            results = list(ex.map(_job, jobs))
    else:
        results = [_job(j) for j in jobs]
    clean, displaced = results[: len(seeds)], results[len(seeds) :]
    doc = summary(clean, displaced, args.within)
    for title, rows in (("clean", clean), ("displaced", displaced)):
        print(f"{title} sessions ({args.duration:g} s, bias random walk {args.drift:g} °/s/√s):")
        for r in rows:
            flags = ", ".join(f"{j} at {f['t_s']:.1f} s" for j, f in r["flags"].items()) or "-"
            extra = (
                f" {r['displaced_unit']} at {r['displaced_at_s']:.0f} s"
                if r["displaced_unit"]
                else ""
            )
            swaps = f"; {r['swap_reports']} swap report(s)" if r["swap_reports"] else ""
            what = f"{r['situation']} ({r['task']})"
            peak = (
                f" (peak {max(r['inertial_peak'].values(), default=0.0):.2f},"
                f" hinge {max(r['along_peak'].values(), default=0.0):.2f})"
            )
            print(f"  seed {r['seed']:>3} {what:<32}{extra}: flags {flags}{swaps}{peak}")
    print()
    for k, v in doc.items():
        print(f"{k}: {v if not isinstance(v, float) else round(v, 2)}")
    ok = (
        doc["false_recalibrations"] == 0
        and doc["false_swaps"] == 0
        and doc["displacements_flagged"] == doc["displaced_sessions"]
    )
    front = args.method or f"the sessions' own, {Filter().method}"
    print(
        f"goals (issue 18, supervisor, [filter] method {front}): {'all met' if ok else 'NOT met'}"
    )
    print(f"({time.perf_counter() - t0:.1f} s)")
    if args.json:
        doc.update(
            {
                "duration_s": args.duration,
                "drift_deg_s_sqrt_s": args.drift,
                "delta_deg": args.delta,
                "at_fraction": args.at,
                "within_s": args.within,
                "goals_met": ok,
                "method": args.method or Filter().method,
                "sessions": {"clean": clean, "displaced": displaced},
            }
        )
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(msgspec.to_builtins(doc), fh, indent=1, allow_nan=False)
    return 0
