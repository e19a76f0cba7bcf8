"""Who is streaming now: the newest fused angle of every subject on the bus.

A sink like any other (pipeline/core.py), hosted by the adapter on the web
server's own zenoh session (``jointflow clinic serve --zenoh-config …``, the
clinic server's client configuration). Inputs: ``jf/*/*/angle/*/fused``
(JointAngle, rad) and its ``/batch`` form (JointAngleBatch), on ``latest``
queues: the page shows the newest angle, so what the adapter replaces
before the core sees it is not lost information. No outputs. A subject is
*streaming* while a fused angle of it arrived within ``STREAMING_S``.

The web server's event stream (Server-Sent Events) reads ``snapshot`` a few
times a second; the core's state is written on the adapter's thread and read
on the server's, under one lock.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from pipeline import keys
from pipeline.core import Core, Input, Outputs
from pipeline.messages import JointAngle, JointAngleBatch

#: a subject whose last fused angle is older than this is no longer streaming
STREAMING_S = 3.0


@dataclass(frozen=True)
class Latest:
    t_ns: int  # the angle's time
    angle_deg: float
    recv_ns: int  # when it arrived here (wall clock)


class LiveAngles(Core):
    """The newest fused angle per (site, subject, joint)."""

    def __init__(self, name: str = "clinic-live", *, clock: Callable[[], int] = time.time_ns):
        super().__init__(name)
        self._latest: dict[tuple[str, str, str], Latest] = {}
        self._lock = threading.Lock()
        self._clock = clock

    def inputs(self) -> Sequence[Input]:
        fused = keys.angle("*", "*", "*", "fused")
        return (
            Input(fused, JointAngle, "latest"),
            Input(keys.batch(fused), JointAngleBatch, "latest", optional=True),
        )

    def step(self, key: str, msg: Any, recv_ns: int) -> Outputs:
        parts = key.split("/")
        if isinstance(msg, JointAngleBatch):
            t_ns, angle = msg.t_ns, float(msg.angle_rad[-1])  # t_ns: the last sample's
        else:
            t_ns, angle = msg.t_ns, msg.angle_rad
        who = (parts[1], parts[2], parts[4])
        with self._lock:
            old = self._latest.get(who)
            if old is None or t_ns >= old.t_ns:
                self._latest[who] = Latest(t_ns, math.degrees(angle), self._clock())
        return ()

    def streaming(self, may_see: Callable[[str], bool]) -> list[dict[str, Any]]:
        """Subjects streaming now that ``may_see`` allows, with their angles."""
        now = self._clock()
        horizon = now - int(STREAMING_S * 1e9)
        with self._lock:
            items = [(w, v) for w, v in self._latest.items() if v.recv_ns >= horizon]
            stale = [w for w, v in self._latest.items() if v.recv_ns < horizon]
            for w in stale:
                del self._latest[w]
        out: dict[tuple[str, str], dict[str, Any]] = {}
        for (site, subject, joint), v in sorted(items):
            if not may_see(subject):
                continue
            entry = out.setdefault(
                (site, subject), {"site": site, "subject": subject, "joints": {}, "t_ns": 0}
            )
            entry["joints"][joint] = round(v.angle_deg, 1)
            entry["t_ns"] = max(entry["t_ns"], v.t_ns)
        return list(out.values())
