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
``jump_ns`` above the line (host clock stepped forward) restarts it too.

``Unwrap`` turns a counter that wraps (uint32 microseconds, uint16 sequence)
into an ever-growing integer.
"""

from __future__ import annotations

from collections import deque

import msgspec


class ClockParams(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    block_s: float = 1.0
    window_blocks: int = 60
    min_latency_ns: int = 0
    jump_ns: int = 50_000_000
    patience: int = 3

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
        self.resets = 0
        self.refused = 0
        self.reset()

    def reset(self) -> None:
        self._blocks: deque[tuple[int, int]] = deque(maxlen=self.params.window_blocks)
        self._ref: tuple[int, int] | None = None  # (d, o) origin of the fit
        self._block_start = 0
        self._cur: tuple[int, int] | None = None  # lowest (d, o) of the open block
        self._a = 0.0  # fitted offset at d_ref (ns, relative to o_ref)
        self._b = 0.0  # fitted slope (ns of offset per ns of device time)
        self._below = 0
        self.last_t_ns: int | None = None

    # -- the estimate ---------------------------------------------------------

    def offset_at(self, d: int) -> int:
        """The fitted offset (ns) at device time ``d``; call after at least one point.

        Integer arithmetic around the fit's origin: epoch nanoseconds do not fit a
        float's 53 bits (a float would round them to 256 ns).
        """
        assert self._ref is not None
        return self._ref[1] + round(self._a + self._b * (d - self._ref[0]))

    @property
    def drift_ppm(self) -> float:
        return self._b * 1e6

    @property
    def ready(self) -> bool:
        return self._ref is not None

    def map(self, d: int, a: int) -> int | None:
        """The shared-clock time of a sample with device time ``d`` that arrived at
        ``a``; None if the point is refused (counted in ``refused``)."""
        o = a - d
        if self._ref is None:
            self._start(d, o)
        else:
            if d - self._block_start >= self._block_ns:
                self._close_block(d, o)
            residual = o - self.offset_at(d)
            if residual < -self.params.jump_ns and len(self._blocks) > 0:
                self._below += 1
                if self._below < self.params.patience:
                    self.refused += 1
                    return None
                self.resets += 1
                self._start(d, o)
            else:
                self._below = 0
                assert self._cur is not None
                if o < self._cur[1]:
                    self._cur = (d, o)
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
        self._ref = (d, o)
        self._block_start = d
        self._cur = (d, o)

    def _close_block(self, d: int, o: int) -> None:
        assert self._cur is not None
        if self._blocks and self._cur[1] - self.offset_at(self._cur[0]) > self.params.jump_ns:
            # A whole block far above the line: the host clock stepped forward.
            self.resets += 1
            self._start(d, o)
            return
        self._blocks.append(self._cur)
        # Blocks follow device time; a long silence leaves no empty blocks behind.
        self._block_start += ((d - self._block_start) // self._block_ns) * self._block_ns
        self._cur = (d, o)
        self._fit(include_current=False)

    def _fit(self, *, include_current: bool) -> None:
        points = list(self._blocks)
        if include_current and self._cur is not None:
            points.append(self._cur)
        if not points:
            return
        d0, o0 = points[-1]
        self._ref = (d0, o0)
        if len(points) == 1:
            self._a, self._b = 0.0, 0.0
            return
        xs = [(d - d0) * 1e-9 for d, _ in points]
        ys = [float(o - o0) for _, o in points]
        n = len(points)
        mx = sum(xs) / n
        my = sum(ys) / n
        sxx = sum((x - mx) ** 2 for x in xs)
        if sxx <= 0.0:
            self._a, self._b = min(ys), 0.0
            return
        sxy = sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True))
        slope = sxy / sxx  # ns per s
        self._b = slope * 1e-9
        self._a = my - slope * mx  # value at x = 0, i.e. d = d0
