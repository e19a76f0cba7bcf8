"""Device clock -> shared clock: offset and drift, robust to transport jitter.

Every sample carries a device time ``d`` (the unit's own microsecond counter,
or ``seq / rate`` when it has no clock) and is stamped with its arrival time
``a`` on the shared clock. Serial and USB only ever *delay* a sample, so
``a - d = offset(d) + delay`` with ``delay >= delay_min``: the true offset line
is the lower envelope of the points ``(d, a - d)``, not their mean.

The estimate: device time is cut into blocks (``block_s``, 1 s); each block
keeps its lowest point; a least-squares line through the lowest points of the
last ``window_blocks`` blocks gives offset and drift (the slope, in ppm). The
minimum of N jittered delays lies within about ``jitter/N`` of the least delay,
so at 100 Hz and ±2 ms of jitter a block's minimum is within ~40 µs, and the
line through 60 of them is better still. A point below the line lowers it at
once (it proves the line was too high); a point above it is only delay.

``t_ns = d + offset(d) - min_latency_ns``: samples come out on the device's
time base, in the shared clock, delayed by the least transport latency (which
no estimate from arrival times alone can see; give it as ``min_latency_ns``).

Steps: a point more than ``jump_ns`` below the line cannot be delay (the device
clock jumped forward, or the host clock stepped back); it is refused
(``time_jump``) unless ``patience`` such points come in a row, then the
estimator restarts from them (``clock_reset``). A whole block more than
``jump_ns`` above the line for ``step_confirm_s`` in a row (host clock
stepped forward) restarts it too; a shorter stretch is only delay (a starved
reader on a loaded machine is late for a few hundred ms, then catches up).

``Unwrap`` turns a counter that wraps (uint32 microseconds, uint16 sequence)
into an ever-growing integer.
"""

from __future__ import annotations

from collections import deque

import msgspec


class ClockParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    block_s: float = 0.1
    window_blocks: int = 600
    min_latency_ns: int = 0
    jump_ns: int = 50_000_000
    patience: int = 3
    #: blocks far above the line for this long in a row: the host clock stepped
    step_confirm_s: float = 2.0
    #: the slope is trusted once the kept points span this much device time
    min_span_s: float = 2.0
    #: bound on |drift| (crystals: 100 ppm; RC oscillators, or a wrong --rate: more)
    max_drift_ppm: float = 20_000.0

    def __post_init__(self) -> None:
        if not 0.01 <= self.block_s <= 60.0:
            raise ValueError(f"clock block_s = {self.block_s!r}: must be in 0.01..60")
        if not 2 <= self.window_blocks <= 10_000:
            raise ValueError(f"clock window_blocks = {self.window_blocks!r}: must be in 2..10000")
        if self.min_latency_ns < 0:
            raise ValueError(f"clock min_latency_ns = {self.min_latency_ns!r}: must be >= 0")
        if self.jump_ns <= 0:
            raise ValueError(f"clock jump_ns = {self.jump_ns!r}: must be > 0")
        if self.patience < 1:
            raise ValueError(f"clock patience = {self.patience!r}: must be >= 1")
        if not self.block_s <= self.step_confirm_s <= 600.0:
            raise ValueError(
                f"clock step_confirm_s = {self.step_confirm_s!r}: must be in block_s..600"
            )


class Unwrap:
    """A wrapping counter made monotonic: ``step(raw) -> (value, delta)``.

    ``delta`` is the signed change, taken as forward when less than half the
    range; a negative delta means the counter went back (a restart, a stale
    value): the value is not updated then, the caller decides.
    """

    def __init__(self, bits: int) -> None:
        self.modulus = 1 << bits
        self.half = self.modulus >> 1
        self.value: int | None = None
        self._raw = 0

    def step(self, raw: int) -> tuple[int, int]:
        if self.value is None:
            self.value, self._raw = raw, raw
            return raw, 0
        delta = (raw - self._raw) % self.modulus
        if delta >= self.half:
            return self.value, delta - self.modulus
        self.value += delta
        self._raw = raw
        return self.value, delta

    def reset(self, raw: int | None = None) -> None:
        self.value = None
        if raw is not None:
            self.step(raw)


class ClockMapper:
    """Maps device time (ns) to the shared clock (ns); see the module docstring."""

    def __init__(self, params: ClockParams | None = None) -> None:
        self.params = params or ClockParams()
        self._block_ns = int(self.params.block_s * 1e9)
        self._confirm_blocks = max(1, round(self.params.step_confirm_s / self.params.block_s))
        self.resets = 0
        self.refused = 0
        self.reset()

    def reset(self) -> None:
        # Points are (x, y) = (d - d0, o - o0) around the origin (d0, o0), in
        # integers: epoch nanoseconds do not fit a float's 53 bits.
        self._origin: tuple[int, int] | None = None
        self._blocks: deque[tuple[int, int]] = deque()  # lowest point of each closed block
        self._sum_x = 0
        self._hull: list[tuple[int, int]] = []  # lower convex hull of _blocks
        self._block_start = 0  # x where the open block started
        self._cur: tuple[int, int] = (0, 0)  # lowest point of the open block
        self._a = 0.0  # the line y = a + b x
        self._b = 0.0
        self._below = 0
        self._above = 0  # closed blocks in a row far above the line
        self.last_t_ns: int | None = None

    # -- the estimate ---------------------------------------------------------

    def offset_at(self, d: int) -> int:
        """The fitted offset (ns) at device time ``d``; call after at least one point."""
        assert self._origin is not None
        d0, o0 = self._origin
        return o0 + round(self._a + self._b * (d - d0))

    @property
    def drift_ppm(self) -> float:
        """d(offset)/d(device time): negative when the device clock runs fast."""
        return self._b * 1e6

    @property
    def ready(self) -> bool:
        return self._origin is not None

    def map(self, d: int, a: int) -> int | None:
        """The shared-clock time of a sample with device time ``d`` that arrived at
        ``a``; None if the point is refused (counted in ``refused``)."""
        if self._origin is None:
            self._start(d, a - d)
        else:
            d0, o0 = self._origin
            x, y = d - d0, a - d - o0
            if x - self._block_start >= self._block_ns:
                self._close_block(x, y)
            residual = y - (self._a + self._b * x)
            if residual < -self.params.jump_ns and self._blocks:
                self._below += 1
                if self._below < self.params.patience:
                    self.refused += 1
                    return None
                self.resets += 1
                self._start(d, a - d)
            else:
                self._below = 0
                if y < self._cur[1]:
                    self._cur = (x, y)
                    if residual < 0:
                        self._fit(include_current=True)
        t = d + self.offset_at(d) - self.params.min_latency_ns
        if self.last_t_ns is not None and t <= self.last_t_ns:
            t = self.last_t_ns + 1
        self.last_t_ns = t
        return t

    def restart(self) -> None:
        """Forget the estimate (the device restarted) but keep ``t_ns`` increasing."""
        last = self.last_t_ns
        self.reset()
        self.last_t_ns = last

    def _start(self, d: int, o: int) -> None:
        self.restart()
        self._origin = (d, o)

    def _close_block(self, x: int, y: int) -> None:
        cur = self._cur
        if self._blocks and cur[1] - (self._a + self._b * cur[0]) > self.params.jump_ns:
            self._above += 1
            if self._above >= self._confirm_blocks:
                # Blocks far above the line for long: the host clock stepped forward.
                assert self._origin is not None
                d0, o0 = self._origin
                self.resets += 1
                self._start(d0 + x, o0 + y)
                return
        else:
            self._above = 0
        if len(self._blocks) >= self.params.window_blocks:
            old = self._blocks.popleft()
            self._sum_x -= old[0]
            if self._hull and self._hull[0] == old:
                self._hull = _lower_hull(self._blocks)
        self._blocks.append(cur)
        self._sum_x += cur[0]
        _push(self._hull, cur)
        # Blocks follow device time; a long silence leaves no empty blocks behind.
        self._block_start += ((x - self._block_start) // self._block_ns) * self._block_ns
        self._cur = (x, y)
        self._fit(include_current=False)

    def _fit(self, *, include_current: bool) -> None:
        """The line under every kept point that is highest at their centroid.

        That line minimises the mean residual (delay) subject to no point lying
        below it (Moon, Skelly & Towsley, "Estimation and removal of clock skew
        from network delay measurements", 1999): it is the edge of the lower
        convex hull above the centroid. Until the points span ``min_span_s`` the
        slope is not trusted and the line is the lowest point, level.
        """
        hull, n, sum_x = self._hull, len(self._blocks), self._sum_x
        if include_current:
            hull = list(hull)
            _push(hull, self._cur)
            n += 1
            sum_x += self._cur[0]
        if not hull:
            return
        span = hull[-1][0] - hull[0][0]
        if len(hull) < 2 or span < self.params.min_span_s * 1e9:
            self._a, self._b = float(min(y for _, y in hull)), 0.0
            return
        xc = sum_x / n
        k = 0
        while k < len(hull) - 2 and hull[k + 1][0] < xc:
            k += 1
        (x1, y1), (x2, y2) = hull[k], hull[k + 1]
        limit = self.params.max_drift_ppm * 1e-6
        b = max(-limit, min(limit, (y2 - y1) / (x2 - x1)))
        self._b = b
        self._a = y2 - b * x2  # through the edge's vertex nearer the present


def _push(hull: list[tuple[int, int]], p: tuple[int, int]) -> None:
    """Append a point right of all others to a lower convex hull (monotone chain)."""
    while len(hull) >= 2:
        (x1, y1), (x2, y2) = hull[-2], hull[-1]
        if (x2 - x1) * (p[1] - y1) - (y2 - y1) * (p[0] - x1) <= 0:
            hull.pop()  # hull[-1] is on or above the segment hull[-2] -> p
        else:
            break
    hull.append(p)


def _lower_hull(points: deque[tuple[int, int]]) -> list[tuple[int, int]]:
    hull: list[tuple[int, int]] = []
    for p in points:
        _push(hull, p)
    return hull
