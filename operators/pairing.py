"""A joint's distal sample meets its proximal unit's sample of the same time.

The rule of docs/contract.md §1.3, written once for the composed estimation
(operators/estimation.py) and the split deployment's accel-angle and
gyro-integrator: a unit that is a joint's proximal keeps its latest input rows
(method.PAST; each distal sample takes the one at or before its time,
method.past_row), and a distal message whose last sample is at or beyond the
time its proximal's next sample is due (``Paced.next_ns``) waits for it
(``Paced.waits``, ``release``), bounded by ``PROXIMAL_WAIT_NS`` (then counted:
``proximal_late_held``). What a core steps and what it answers stays its own.
"""

from __future__ import annotations

from collections import Counter, deque
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np

from pipeline.messages import ImuBatch, ImuSample

#: how far (in its own sample time) a unit's newest sample may run ahead of a
#: joint's proximal unit before its samples stop waiting for the proximal's of
#: the same time (``release``; docs/contract.md §1.3). Separate hubs, a
#: driver's batch_ms and a loaded machine deliver a unit's samples 4-60 ms
#: after another's (90 ms with their jitter); beyond 150 ms the proximal is
#: taken as stopped, its latest sample held and the samples counted
#: (``proximal_late_held``). Below the filter's history (400 ms) less the
#: camera's latency (up to 120 ms), so late frames still find their place.
PROXIMAL_WAIT_NS = 150_000_000
#: a proximal unit's next sample is not expected before this fraction of its
#: interval after its latest: a distal sample before that takes the latest as
#: the one at or before its time, without waiting (units on their own clocks,
#: in step); the simulator's intervals jitter by 0.3 ms of 5-10 ms
NEXT_FRACTION = 0.75
#: what waits goes once it came this long ago by the receive clock (a core's
#: ``tick``), for when no unit sends any more and no sample can release it:
#: a second, not PROXIMAL_WAIT_NS, so that a loaded machine's stall of a few
#: hundred ms between a distal message and its proximal's never lets the
#: distal go first (live the angles would then depend on the machine's load)
STOPPED_WAIT_NS = 1_000_000_000
#: no sample yet: nothing to wait for
NEVER = 1 << 62


class Paced:
    """A unit's place in the wait: its newest sample stepped, its interval and
    next sample due (kept where it ``paces``, a joint's proximal), the units
    its joints' samples wait for (``needs``) and its messages waiting."""

    __slots__ = ("held", "held_recv", "interval", "needs", "next_ns", "paces", "t_last")

    def __init__(self) -> None:
        self.t_last = -1  # the newest sample time stepped (either key: no sample twice)
        #: its sample interval (ns, a running mean; 0: not known yet), and the time
        #: before which its next sample is not expected (``NEXT_FRACTION`` of it on)
        self.interval = 0.0
        self.next_ns = NEVER
        self.paces = False  # it is a joint's proximal: its interval kept
        #: the proximal units of its joints, whose samples of the same time its own wait for
        self.needs: tuple[Paced, ...] = ()
        #: its messages waiting for them, in arrival order (a core may queue
        #: what must follow them, as the estimation the camera's verdicts)
        self.held: deque[Any] = deque()
        self.held_recv: deque[int] = deque()  # when each waiting message came (receive clock)

    def stepped(self, t_last: int, n: int) -> None:
        """``n`` new samples stepped, the last at ``t_last``: its interval (the
        mean over them and the gap before them) and its next sample due."""
        if self.paces:
            if self.t_last >= 0:
                dt = (t_last - self.t_last) / n
                if self.interval:  # (a sample weighs 1/16)
                    self.interval += (dt - self.interval) * (n / 16 if n < 16 else 1.0)
                else:
                    self.interval = dt
            self.next_ns = t_last + int(NEXT_FRACTION * self.interval)
        self.t_last = t_last

    def restored(self, t_last: int, interval: float) -> None:
        self.t_last, self.interval = t_last, interval
        self.next_ns = t_last + int(NEXT_FRACTION * interval) if t_last >= 0 else NEVER

    def behind(self, t: int) -> list[Paced]:
        """The proximal units whose sample of time ``t`` is still to come (a
        sample not due yet, or none yet but some waiting)."""
        return [p for p in self.needs if t >= p.next_ns or (p.t_last < 0 and bool(p.held))]

    def waits(self, t: int) -> bool:
        """A message of this unit whose last sample is at ``t`` waits: behind
        its own that wait, or ``behind`` some (written out: once a sample)."""
        if self.held:
            return True
        for p in self.needs:  # noqa: SIM110 (a generator costs 0.3 us a sample)
            if t >= p.next_ns or (p.t_last < 0 and p.held):
                return True
        return False


U = TypeVar("U", bound=Paced)


def order(units: Sequence[U]) -> list[U]:
    """The units, each after the proximal units its samples wait for (each
    unit's ``needs`` are of ``units``)."""
    out: list[U] = []

    def after_needs(u: U) -> None:
        if u not in out:
            for p in u.needs:
                after_needs(p)  # type: ignore[arg-type]
            out.append(u)

    for u in units:
        after_needs(u)
    return out


def release(
    units: Sequence[U],
    newest: Callable[[], int],
    go: Callable[[U, Any], None],
    rejected: Counter[str],
    *,
    closing: bool = False,
    came_by: int = -1,
) -> None:
    """The waiting messages that may go now (``go``), each unit's in arrival
    order, ``units`` in ``order``: those whose last sample is before the next
    sample the proximal units of its joints are expected to give (their latest
    plus NEXT_FRACTION of their interval: each sample then meets the
    proximal's at or before its time); or, once a proximal is PROXIMAL_WAIT_NS
    behind ``newest()`` (the newest sample time of any unit) and waits for
    nothing itself (stopped, or later than that), or ``closing``, or where it
    came by ``came_by`` (a core's tick, the receive clock: no unit sends any
    more), with its latest held (the samples beyond it counted,
    ``proximal_late_held``). What else a core queued (not an ImuSample or
    ImuBatch) goes when it is first."""
    for u in units:
        held = u.held
        while held:
            msg = held[0]
            kind = type(msg)
            if kind is not ImuSample and kind is not ImuBatch:
                held.popleft()
                go(u, msg)
                continue
            t = msg.t_ns  # a batch's: its last sample's
            behind = u.behind(t)
            if behind and not closing and u.held_recv[0] > came_by:
                if any(p.held for p in behind):
                    break  # it waits for its own proximal: that one goes first
                if newest() - min(p.t_last for p in behind) <= PROXIMAL_WAIT_NS:
                    break
            held.popleft()
            u.held_recv.popleft()
            if behind:
                due = min(p.next_ns for p in behind)  # the samples that waited for it
                late = 1
                if kind is ImuBatch:
                    late = len(msg) - int(np.searchsorted(msg.ts_ns, due))
                rejected["proximal_late_held"] += late
            go(u, msg)
