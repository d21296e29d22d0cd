"""Durations in microseconds, kept as a fixed-bin histogram: constant memory however long the run."""
from __future__ import annotations

import math


class HistogramUs:
    """One bin per microsecond up to ``max_us``; the last bin holds everything later.

    Preallocated, so recording a sample appends nothing (a daemon that runs for
    days records a million samples an hour).  Percentiles are nearest-rank at
    1 us resolution (bin lower edges); one that falls in the overflow bin is
    reported as the exact maximum, which is kept beside the bins, as is the mean.
    """

    __slots__ = ("hist", "n", "max_us", "sum_us", "_last")

    def __init__(self, max_us: int = 20_000) -> None:
        self.hist = [0] * (max_us + 1)
        self._last = max_us
        self.n = 0
        self.max_us = 0.0
        self.sum_us = 0.0

    def record_us(self, us: float) -> None:
        """One duration (>= 0) in us."""
        i = int(us)
        self.hist[i if i < self._last else self._last] += 1
        self.n += 1
        self.sum_us += us
        if us > self.max_us:
            self.max_us = us

    def percentile_us(self, q: float) -> float:
        """The q-th percentile (0..100) in us; nan without samples."""
        if self.n == 0:
            return math.nan
        rank = max(1, math.ceil(q * self.n / 100.0 - 1e-9))
        seen = 0
        for us, count in enumerate(self.hist):
            seen += count
            if seen >= rank:
                return float(us) if us < self._last else self.max_us
        return self.max_us

    def summary(self) -> dict[str, float]:
        """p50, p99, p99.9, max and mean in us, and the sample count n."""
        n = self.n
        return {"p50": self.percentile_us(50), "p99": self.percentile_us(99), "p99.9": self.percentile_us(99.9),
                "max": round(self.max_us, 1) if n else math.nan, "mean": round(self.sum_us / n, 2) if n else math.nan,
                "n": n}
