"""The trend of a subject's range of motion across sessions, as SVG geometry.

One plot per (exercise, joint). Each session is a point: the mean over its
repetitions of a repetition's range of motion (apps/report.py's excursion,
max − min of the angle in it, degrees), with a bar from its smallest to its
largest repetition. Home and clinic sessions have different markers;
a session that ran on a stale calibration (older than the server's
``--stale-days``, never calibrated, or not recorded) is drawn hollow. The
page's template draws the shapes; nothing here needs JavaScript.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

WIDTH, HEIGHT = 720, 240
LEFT, RIGHT, TOP, BOTTOM = 52, 20, 14, 34
DAY_NS = 86_400 * 10**9


@dataclass(frozen=True)
class Point:
    key: str
    x: float
    y: float
    y_lo: float
    y_hi: float
    mean_deg: float
    lo_deg: float
    hi_deg: float
    repetitions: int
    place: str
    stale: bool
    when: str


@dataclass
class Plot:
    exercise: str
    joint: str
    points: list[Point] = field(default_factory=list)
    x_ticks: list[tuple[float, str]] = field(default_factory=list)
    y_ticks: list[tuple[float, str]] = field(default_factory=list)
    width: int = WIDTH
    height: int = HEIGHT
    left: int = LEFT
    right: int = WIDTH - RIGHT
    top: int = TOP
    bottom: int = HEIGHT - BOTTOM

    @property
    def line(self) -> str:
        """The points joined in time order (an SVG path)."""
        return " ".join(
            f"{'M' if i == 0 else 'L'}{p.x:.1f},{p.y:.1f}" for i, p in enumerate(self.points)
        )


def known(values: Sequence[float | None]) -> list[float]:
    return [v for v in values if v is not None]


def _nice_step(span: float) -> float:
    for step in (5, 10, 20, 30, 45, 60, 90):
        if span / step <= 6:
            return float(step)
    return 180.0


def plots(sessions: Sequence[dict[str, Any]], *, fmt_day: Any = None) -> list[Plot]:
    """The plots of a subject's sessions (each a dict of ``db.sessions``, with
    ``stale`` added)."""
    fmt_day = fmt_day or (lambda ns: time.strftime("%d %b", time.localtime(ns / 1e9)))
    series: dict[tuple[str, str], list[tuple[dict[str, Any], list[float]]]] = {}
    for s in sessions:
        for joint, j in s["joints"].items():
            values = known(j["excursion_deg"])
            if values:
                series.setdefault((s["exercise"] or "exercise not recorded", joint), []).append(
                    (s, values)
                )
    out = []
    for (exercise, joint), items in sorted(series.items()):
        plot = Plot(exercise, joint)
        t_lo = min(s["t_start_ns"] for s, _ in items)
        t_hi = max(s["t_start_ns"] for s, _ in items)
        if t_hi - t_lo < DAY_NS:  # one day or less: a day either side
            t_lo, t_hi = t_lo - DAY_NS, t_hi + DAY_NS
        pad = (t_hi - t_lo) * 0.04
        t_lo, t_hi = t_lo - pad, t_hi + pad
        top_deg = max(max(v) for _, v in items)
        step = _nice_step(max(top_deg, 10.0))
        y_max = step * math.ceil(max(top_deg, 10.0) * 1.05 / step)

        def x_of(t: float, plot: Plot = plot, lo: float = t_lo, hi: float = t_hi) -> float:
            return plot.left + (t - lo) / (hi - lo) * (plot.right - plot.left)

        def y_of(deg: float, plot: Plot = plot, top: float = y_max) -> float:
            return plot.bottom - deg / top * (plot.bottom - plot.top)

        for s, values in sorted(items, key=lambda item: item[0]["t_start_ns"]):
            mean = sum(values) / len(values)
            plot.points.append(
                Point(
                    key=s["key"],
                    x=x_of(s["t_start_ns"]),
                    y=y_of(mean),
                    y_lo=y_of(min(values)),
                    y_hi=y_of(max(values)),
                    mean_deg=mean,
                    lo_deg=min(values),
                    hi_deg=max(values),
                    repetitions=len(values),
                    place=s["place"],
                    stale=bool(s.get("stale")),
                    when=s.get("when", ""),
                )
            )
        plot.y_ticks = [(y_of(d), f"{d:.0f}°") for d in _frange(0.0, y_max, step)]
        ticks = [t_lo + (t_hi - t_lo) * (i + 0.5) / 5 for i in range(5)]
        plot.x_ticks = [(x_of(t), fmt_day(t)) for t in ticks]
        out.append(plot)
    return out


def _frange(lo: float, hi: float, step: float) -> list[float]:
    n = round((hi - lo) / step)
    return [lo + i * step for i in range(n + 1)]
