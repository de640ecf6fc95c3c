"""Latency and compute statistics of a running engine (DESIGN.md §10), bounded for hours of running.

:class:`Histogram` keeps every sample ever added in fixed 10 µs bins up to
2 s (one overflow bin above, whose samples still count in ``max``), so its
percentiles cover the whole run in constant memory; :class:`Window` keeps the
last few seconds for the once-a-second status. Both take milliseconds.
"""

from __future__ import annotations

import math
from array import array

import numpy as np

BIN_MS = 0.01
RANGE_MS = 2000.0
PERCENTILES = (("p50", 50.0), ("p95", 95.0), ("p99", 99.0))


class Histogram:
    """Fixed-bin histogram of durations in ms: exact to one bin (10 µs) below 2 s, O(1) memory."""

    def __init__(self, bin_ms: float = BIN_MS, range_ms: float = RANGE_MS) -> None:
        self.bin_ms = bin_ms
        n_bins = int(round(range_ms / bin_ms)) + 1  # the last bin: overflow
        self._counts = array("q", bytes(8 * n_bins))  # a plain array: one add touches no numpy scalar
        self._last = n_bins - 1
        self.n = 0
        self.max = 0.0
        self.total = 0.0

    def add(self, ms: float) -> None:
        if not math.isfinite(ms):
            return
        ms = max(0.0, ms)
        self._counts[min(self._last, int(ms / self.bin_ms))] += 1
        self.n += 1
        self.total += ms
        if ms > self.max:
            self.max = ms

    @property
    def counts(self) -> np.ndarray:
        """Samples per bin (a read-only int64 view; the last bin is the overflow)."""
        v = np.frombuffer(self._counts, np.int64)
        v.flags.writeable = False
        return v

    def add_many(self, ms: np.ndarray) -> None:
        for v in np.asarray(ms, np.float64).ravel():
            self.add(float(v))

    def percentile(self, q: float) -> float:
        """q-th percentile in ms (upper edge of its bin; the max in the overflow bin); NaN when empty."""
        if not self.n:
            return math.nan
        rank = max(1, int(math.ceil(q / 100.0 * self.n)))
        i = int(np.searchsorted(np.cumsum(self.counts), rank))
        if i >= self._last:
            return self.max
        return min(self.max, (i + 1) * self.bin_ms)

    def summary(self) -> dict[str, float | None]:
        """{"p50", "p95", "p99", "max", "mean"} in ms (None when nothing was added)."""
        if not self.n:
            return {k: None for k in ("p50", "p95", "p99", "max", "mean")}
        out: dict[str, float | None] = {k: round(self.percentile(q), 3) for k, q in PERCENTILES}
        out["max"] = round(self.max, 3)
        out["mean"] = round(self.total / self.n, 3)
        return out


class Window:
    """The last ``size`` values (ms), for a live status line and the status message."""

    def __init__(self, size: int = 600) -> None:
        self._buf = array("d", [math.nan]) * size
        self.size = size
        self.i = 0

    def add(self, ms: float) -> None:
        self._buf[self.i % self.size] = ms
        self.i += 1

    @property
    def buf(self) -> np.ndarray:
        """The window's values (a read-only view; NaN where nothing was added yet)."""
        v = np.frombuffer(self._buf, np.float64)
        v.flags.writeable = False
        return v

    def percentile(self, q: float) -> float:
        v = self.buf[np.isfinite(self.buf)]
        return float(np.percentile(v, q)) if len(v) else math.nan
