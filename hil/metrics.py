"""Tracking metrics of a run, in the units a table shows (mm)."""
from __future__ import annotations

import math
from collections.abc import Sequence

STEADY_FROM_S = 5.0
"""Start of the steady window: the plant starts at rest while dx_d/dt(0) = 0.377 m/s (eq (35))."""


def error_band_mm(errors_m: Sequence[float]) -> dict[str, float]:
    """{"e_min_mm", "e_max_mm", "e_rms_mm"} of tracking errors e = x - x_d given in m."""
    if not errors_m:
        return {"e_min_mm": math.nan, "e_max_mm": math.nan, "e_rms_mm": math.nan}
    rms = math.sqrt(math.fsum(e * e for e in errors_m) / len(errors_m))
    return {"e_min_mm": min(errors_m) * 1e3, "e_max_mm": max(errors_m) * 1e3, "e_rms_mm": rms * 1e3}


def tracking_metrics(times_s: Sequence[float], errors_m: Sequence[float],
                     steady_from_s: float = STEADY_FROM_S) -> dict[str, dict[str, float]]:
    """``steady`` (t >= steady_from_s) and ``total`` error bands."""
    steady = [e for t, e in zip(times_s, errors_m) if t >= steady_from_s]
    return {"steady": error_band_mm(steady), "total": error_band_mm(list(errors_m))}


def percentile(samples: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) by nearest rank of sorted samples (nan when there are none)."""
    ordered = sorted(samples)
    if not ordered:
        return math.nan
    k = min(len(ordered) - 1, max(0, int(round(q / 100.0 * (len(ordered) - 1)))))
    return ordered[k]


class StepStats:
    """Tracking error band and largest command of a run's control steps, one step at a time, in constant memory.

    Why: a rig daemon runs for hours; keeping every step (32 bytes each) grows
    without bound.  The sum of squares is kept exactly (Shewchuk's partials, as
    ``math.fsum``), so :meth:`band_mm` gives bit for bit what
    :func:`error_band_mm` gives for the same errors, and two halves of a run
    merge exactly (:meth:`merged`).
    """

    __slots__ = ("n", "e_min_m", "e_max_m", "u_max_V", "_partials")

    def __init__(self) -> None:
        self.n = 0
        self.e_min_m = math.inf
        self.e_max_m = -math.inf
        self.u_max_V = 0.0
        self._partials: list[float] = []

    def add(self, e_m: float, u_V: float) -> None:
        """One step: tracking error e = x - x_d in m, command u in V."""
        self.n += 1
        if e_m < self.e_min_m:
            self.e_min_m = e_m
        if e_m > self.e_max_m:
            self.e_max_m = e_m
        if abs(u_V) > self.u_max_V:
            self.u_max_V = abs(u_V)
        x = e_m * e_m
        partials = self._partials
        i = 0
        for y in partials:
            if abs(x) < abs(y):
                x, y = y, x
            hi = x + y
            lo = y - (hi - x)
            if lo:
                partials[i] = lo
                i += 1
            x = hi
        del partials[i:]
        partials.append(x)

    def merged(self, other: StepStats) -> StepStats:
        """The statistics of both runs of steps together."""
        out = StepStats()
        out.n = self.n + other.n
        out.e_min_m, out.e_max_m = min(self.e_min_m, other.e_min_m), max(self.e_max_m, other.e_max_m)
        out.u_max_V = max(self.u_max_V, other.u_max_V)
        out._partials = [math.fsum(self._partials + other._partials)]
        return out

    def band_mm(self) -> dict[str, float]:
        """As :func:`error_band_mm`: {"e_min_mm", "e_max_mm", "e_rms_mm"} (nan without steps)."""
        if not self.n:
            return {"e_min_mm": math.nan, "e_max_mm": math.nan, "e_rms_mm": math.nan}
        rms = math.sqrt(math.fsum(self._partials) / self.n)
        return {"e_min_mm": self.e_min_m * 1e3, "e_max_mm": self.e_max_m * 1e3, "e_rms_mm": rms * 1e3}


class DurationHistogram:
    """Durations (latency, lateness) in fixed bins of ``resolution_us``, preallocated: constant memory.

    The last bin holds everything from ``max_us`` on (its exact worst case is
    kept in ``max_us``), so recording appends nothing however long the run.
    Percentiles are nearest-rank at the bin resolution (bin lower edges); one
    that falls in the overflow bin is reported as the maximum.
    """

    __slots__ = ("hist", "n", "max_us", "sum_us", "_last", "_per_us")

    def __init__(self, max_us: int = 20_000, resolution_us: float = 1.0) -> None:
        self._per_us = 1.0 / resolution_us
        self._last = round(max_us * self._per_us)
        self.hist = [0] * (self._last + 1)
        self.n = 0
        self.max_us = 0.0
        self.sum_us = 0.0

    def record(self, duration_s: float) -> None:
        """One duration in seconds (>= 0)."""
        us = duration_s * 1e6
        i = int(us * self._per_us)
        self.hist[i if i < self._last else self._last] += 1
        self.n += 1
        self.sum_us += us
        if us > self.max_us:
            self.max_us = us

    def percentile_us(self, q: float) -> float:
        """Nearest-rank percentile ``q`` (0..100) in microseconds; nan without samples."""
        if self.n == 0:
            return math.nan
        rank = max(1, math.ceil(q * self.n / 100.0 - 1e-9))
        seen = 0
        for i, count in enumerate(self.hist):
            seen += count
            if seen >= rank:
                return i / self._per_us if i < self._last else self.max_us
        return self.max_us

    def summary(self) -> dict[str, float]:
        """p50, p99, p99.9, max and mean in us (nan without samples), and the count n."""
        n = self.n
        return {"p50": self.percentile_us(50), "p99": self.percentile_us(99), "p99.9": self.percentile_us(99.9),
                "max": round(self.max_us, 1) if n else math.nan, "mean": round(self.sum_us / n, 2) if n else math.nan,
                "n": n}
