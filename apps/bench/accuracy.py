"""``jointflow bench accuracy``: RMSE of every method on simulated sessions (issue 3).

For every task (sit_to_stand, squat, shoulder_abduction by default; ``--task
walk`` for walking in 3D, issue 18), seed and joint, a 120 s session from
drivers.sim, run through the one estimation core
(operators/estimation.py) in arrival order, exactly as ``jointflow process``
drives it. Methods, each overall and per half of the session's time:

- ``gyro`` — Eq. 2 alone (from the resting pose), ``accel`` — Eq. 3 alone;
- ``camera`` — the simulated camera's angle (Eq. 1), the camera on all session;
- ``kf_fixed`` — accelerometer + gyro, fixed r (λ = 0 in Eq. 4), no camera;
- ``kf_adaptive`` — accelerometer + gyro, Eq. 4, no camera;
- ``kf_calibrated`` — Eq. 4 with the camera present in the first half only,
  initialised from the first camera frame (the paper's Fig. 5);
- ``accel_alpha`` / ``kf_calibrated_alpha`` — the same with Eq. 3 in the paper's
  α form instead of the atan2 form (the default).

Filters without a camera start from the known resting pose. RMSE is against
the simulator's exact truth at each output's ``t_ns``.

Issue 3's table is the paper's method's (its reference mode, docs/contract.md
§1.7): the paper's three tasks run with ``[filter] method = "paper"`` unless
``--method`` says otherwise (``--method vqf``: the product's default, whose
filters without a camera take their zero from the data, so issue 3's ratios of
kf_calibrated to kf_adaptive and of kf_adaptive to kf_fixed are not its goals;
the absolute ones are); walking runs its session's own (``vqf``).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import msgspec
import numpy as np

from drivers.sim import PLANAR_TASKS, TASKS, Simulation, simulate
from operators.estimation import EstimationCore
from pipeline import keys
from pipeline.messages import JointAngle
from pipeline.session import Session

METHODS = (
    "gyro",
    "accel",
    "camera",
    "kf_fixed",
    "kf_adaptive",
    "kf_calibrated",
    "accel_alpha",
    "kf_calibrated_alpha",
)
DURATION_S = 120.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    parser.add_argument("--seeds", type=int, default=5, help="seeds per task (default 5)")
    parser.add_argument("--first-seed", type=int, default=1, help="first seed (default 1)")
    parser.add_argument("--duration", type=float, default=DURATION_S, help="session length s")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--per-seed", action="store_true", help="also print each seed's table")
    parser.add_argument(
        "--method",
        choices=("paper", "vqf"),
        help="[filter] method for every session (default: paper for the paper's three "
        "tasks, issue 3's reference; walking's session's own, vqf)",
    )
    parser.add_argument(
        "--task",
        action="append",
        choices=TASKS,
        help="a task (repeatable; default: the paper's three, issue 3's table)",
    )


def run(
    core: EstimationCore, events: Iterable[tuple[int, str, Any]]
) -> dict[tuple[str, str], tuple[list[int], list[float]]]:
    """Drive the core in arrival order; collect every JointAngle by (joint, source)."""
    s = core.session
    imu_key = {u: keys.imu(s.site, s.subject, u) for u in s.units}
    skel_key = keys.skeleton(s.site, s.subject, "kinect0")
    got: dict[tuple[str, str], tuple[list[int], list[float]]] = {}
    step = core.step
    for arrival, kind, msg in events:
        key = imu_key.get(msg.unit, "") if kind == "imu" else skel_key
        for _, m in step(key, msg, arrival):
            if type(m) is JointAngle:
                slot = got.get((m.joint, m.source))
                if slot is None:
                    slot = got[(m.joint, m.source)] = ([], [])
                slot[0].append(m.t_ns)
                slot[1].append(m.angle_rad)
    return got


def _variant(s: Session, **filt: Any) -> Session:
    return msgspec.structs.replace(s, filter=msgspec.structs.replace(s.filter, **filt))


def _supervised(s: Session, init: str) -> Session:
    return msgspec.structs.replace(
        s, supervisor=msgspec.structs.replace(s.supervisor, init=init, camera_operator="")
    )


def _rmse(sim: Simulation, joint: str, series: tuple[list[int], list[float]]) -> dict[str, float]:
    t = np.asarray(series[0], dtype=np.int64)
    est = np.asarray(series[1])
    err = np.degrees(est - sim.truth_at(joint, t))
    half = sim.start_ns + int(sim.duration_s / 2 * 1e9)
    first, second = t < half, t >= half

    def r(mask: Any) -> float:
        return float(np.sqrt(np.mean(err[mask] ** 2))) if np.any(mask) else float("nan")

    return {"rmse_deg": r(slice(None)), "first_half_deg": r(first), "second_half_deg": r(second)}


def evaluate(
    task: str, seed: int, duration_s: float = DURATION_S, front: str | None = None
) -> dict[str, dict[str, dict[str, float]]]:
    """{joint: {method: {rmse_deg, first_half_deg, second_half_deg}}} for one
    session; ``front``: its ``[filter] method`` (None: the session's own)."""
    sim = simulate(task, seed, duration_s)  # type: ignore[arg-type]
    half = sim.start_ns + int(duration_s / 2 * 1e9)
    ev = sim.events()
    imu_only = [e for e in ev if e[1] == "imu"]
    cam_first = [e for e in ev if e[1] == "imu" or e[2].t_ns < half]
    cam_only = [e for e in ev if e[1] == "skeleton"]
    base = sim.session if front is None else _variant(sim.session, method=front)

    def core(s: Session, publish: tuple[str, ...]) -> EstimationCore:
        return EstimationCore("estimation", s, publish=publish, persist=False)

    rest = _supervised(base, "rest")
    cam = _supervised(base, "camera")
    runs = {
        "fixed": run(core(_variant(rest, lambda_=0.0), ("fused",)), imu_only),
        "adaptive": run(core(rest, ("fused", "gyro", "accel")), imu_only),
        "calibrated": run(core(cam, ("fused",)), cam_first),
        "camera": run(core(cam, ("camera",)), cam_only),
        "alpha": run(core(_variant(cam, accel_form="alpha"), ("fused", "accel")), cam_first),
    }
    pick = {
        "gyro": ("adaptive", "gyro"),
        "accel": ("adaptive", "accel"),
        "camera": ("camera", "camera"),
        "kf_fixed": ("fixed", "fused"),
        "kf_adaptive": ("adaptive", "fused"),
        "kf_calibrated": ("calibrated", "fused"),
        "accel_alpha": ("alpha", "accel"),
        "kf_calibrated_alpha": ("alpha", "fused"),
    }
    out: dict[str, dict[str, dict[str, float]]] = {}
    for joint in base.joints:
        out[joint] = {}
        for method, (rn, src) in pick.items():
            series = runs[rn].get((joint, src))
            if series is not None:
                out[joint][method] = _rmse(sim, joint, series)
    return out


def _job(args: tuple[str, int, float, str | None]) -> tuple[str, int, dict[str, Any]]:
    task, seed, dur, front = args
    return task, seed, evaluate(task, seed, dur, front)


def average(per_seed: dict[int, dict[str, Any]]) -> dict[str, Any]:
    """Each figure's mean over the seeds; a method that gave no output in some
    seed (e.g. a joint never initialised from the camera) is the mean of the
    others, with those seeds in ``seeds_without_output``."""
    seeds = list(per_seed)
    out: dict[str, Any] = {}
    for joint in per_seed[seeds[0]]:
        out[joint] = {}
        methods = dict.fromkeys(m for s in seeds for m in per_seed[s][joint])
        for method in methods:
            have = [s for s in seeds if method in per_seed[s][joint]]
            figs = per_seed[have[0]][joint][method]
            out[joint][method] = {
                k: float(np.mean([per_seed[s][joint][method][k] for s in have])) for k in figs
            }
            if len(have) < len(seeds):
                out[joint][method]["seeds_without_output"] = [s for s in seeds if s not in have]
    return out


def table(results: dict[str, dict[str, Any]], title: str) -> str:
    lines = [title, f"{'task':<19}{'joint':<26}{'method':<21}{'rmse°':>7}{'1st½°':>7}{'2nd½°':>7}"]
    for task, joints in results.items():
        for joint, methods in joints.items():
            for method in METHODS:
                if method in methods:
                    f = methods[method]
                    lost = f.get("seeds_without_output")
                    lines.append(
                        f"{task:<19}{joint:<26}{method:<21}{f['rmse_deg']:7.2f}"
                        f"{f['first_half_deg']:7.2f}{f['second_half_deg']:7.2f}"
                        + (f"  (no output in seeds {lost})" if lost else "")
                    )
    return "\n".join(lines)


#: issue 18, walking with the mounting unknown to the session: kf_calibrated's
#: RMSE while the camera sees (first half) and after it left (second half)
WALK_GOALS_DEG = {"knee": (2.0, 3.0), "ankle": (3.0, 4.0)}


def front_of(task: str, method: str | None) -> str | None:
    """A task's ``[filter] method``: ``method`` if given, else the paper's for
    the paper's three tasks (issue 3's reference), else the session's own."""
    if method is not None:
        return method
    return "paper" if task in PLANAR_TASKS else None


def goals(avg: dict[str, dict[str, Any]], method: str | None = None) -> list[str]:
    """The issues' 'done when' (issue 3; issue 18 for walking), checked; the
    failures as text. Issue 3's ratios (kf_calibrated's second half at most half
    kf_adaptive's, kf_adaptive below kf_fixed) are the paper's method's goals:
    with ``method = "vqf"`` only the absolute ones are checked."""
    fails = []
    for task, joints in avg.items():
        for joint, m in joints.items():
            if task == "walk":
                first, second = WALK_GOALS_DEG[joint.rsplit("_", 1)[0]]
                c = m["kf_calibrated"]
                lost = c.get("seeds_without_output")
                if lost:
                    fails.append(f"walk/{joint}: no kf_calibrated output in seeds {lost}")
                for half, goal in (("first_half_deg", first), ("second_half_deg", second)):
                    if not c[half] <= goal:
                        fails.append(f"walk/{joint}: kf_calibrated {half} {c[half]:.2f} > {goal}")
                continue
            c, a, f = m["kf_calibrated"], m["kf_adaptive"], m["kf_fixed"]
            if not c["rmse_deg"] <= 2.0:
                fails.append(f"{task}/{joint}: kf_calibrated rmse {c['rmse_deg']:.2f} > 2.0")
            if not c["second_half_deg"] <= 2.5:
                fails.append(
                    f"{task}/{joint}: kf_calibrated 2nd half {c['second_half_deg']:.2f} > 2.5"
                )
            if front_of(task, method) == "vqf":
                continue
            if not c["second_half_deg"] <= 0.5 * a["second_half_deg"]:
                fails.append(
                    f"{task}/{joint}: kf_calibrated 2nd half {c['second_half_deg']:.2f} > "
                    f"half of kf_adaptive's {a['second_half_deg']:.2f}"
                )
            if not a["rmse_deg"] < f["rmse_deg"]:
                fails.append(
                    f"{task}/{joint}: kf_adaptive {a['rmse_deg']:.2f} not below kf_fixed "
                    f"{f['rmse_deg']:.2f}"
                )
    return fails


def main(args: argparse.Namespace) -> int:
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    tasks = list(dict.fromkeys(args.task or PLANAR_TASKS))
    jobs = [(t, s, float(args.duration), front_of(t, args.method)) for t in tasks for s in seeds]
    t0 = time.perf_counter()
    per: dict[str, dict[int, dict[str, Any]]] = {str(t): {} for t in tasks}
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as ex:
            for task, seed, res in ex.map(_job, jobs):
                per[task][seed] = res
    else:
        for task, seed, res in map(_job, jobs):
            per[task][seed] = res
    avg: dict[str, dict[str, Any]] = {str(t): average(per[t]) for t in tasks}
    if args.per_seed:
        for s in seeds:
            print(table({str(t): per[t][s] for t in tasks}, f"seed {s}"))
            print()
    fronts = ", ".join(f"{t} {front_of(t, args.method) or 'session'}" for t in tasks)
    title = (
        f"mean over seeds {seeds[0]}..{seeds[-1]} ({args.duration:g} s sessions, "
        f"[filter] method: {fronts})"
    )
    print(table(avg, title))
    fails = goals(avg, args.method)
    print()
    which = (
        "issue 18, walking"
        if tasks == ["walk"]
        else "issue 3" + (", 18" if "walk" in tasks else "")
    )
    print(f"goals ({which}): " + ("all met" if not fails else "NOT met:\n  " + "\n  ".join(fails)))
    print(f"({time.perf_counter() - t0:.1f} s)")
    if args.json:
        doc = {
            "tasks": avg,
            "seeds": {t: {str(s): per[t][s] for s in seeds} for t in tasks},
            "duration_s": args.duration,
            "method": args.method or "session",
            "methods": {t: front_of(t, args.method) or "session" for t in tasks},
            "goals_met": not fails,
        }
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=1, allow_nan=False)
    return 0
