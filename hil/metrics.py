"""Tracking metrics of a run, in the units a table shows (mm)."""
from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Sequence
from itertools import accumulate

__all__ = ["STEADY_FROM_S", "DurationHistogram", "error_band_mm", "percentile", "StepStats", "step_response",
           "tracking_metrics", "TrackingRecord"]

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


def step_response(times_s: Sequence[float], x_m: Sequence[float],
                  moves: Sequence[tuple[float, float, float, float]], *, band: float = 0.02) -> list[dict[str, float | None]]:
    """Per step of a step series ((start s, end s, from m, to m), hil.control.profiles): the rise time (10 to
    90 % of the step, from its start), the overshoot beyond the target in % of the step, the settling time
    (from the start until x stays within ``band`` of the step around the target) and the steady error (mean of
    x - target over the last fifth of the step's window), from the measured positions ``x_m``; None where a
    figure was not reached within the window."""
    out: list[dict[str, float | None]] = []
    for start, end, a, b in moves:
        lo, hi = bisect_left(times_s, start), bisect_left(times_s, end)
        t, x = times_s[lo:hi], x_m[lo:hi]
        step = b - a
        if not t or step == 0.0:
            continue
        frac = [(xi - a) / step for xi in x]  # 0 at the old level, 1 at the new one
        t10 = next((ti for ti, f in zip(t, frac) if f >= 0.1), None)
        t90 = next((ti for ti, f in zip(t, frac) if f >= 0.9), None)
        outside = [ti for ti, f in zip(t, frac) if abs(f - 1.0) > band]
        settled = outside[-1] if outside else t[0]
        tail = [xi - b for ti, xi in zip(t, x) if ti >= end - 0.2 * (end - start)]
        out.append({
            "t_s": start, "from_mm": a * 1e3, "to_mm": b * 1e3,
            "rise_s": None if t10 is None or t90 is None else t90 - t10,
            "overshoot_pct": max(0.0, 100.0 * (max(frac) - 1.0)),
            "settling_s": None if outside and outside[-1] >= t[-1] else settled - start,
            "steady_error_mm": math.fsum(tail) / len(tail) * 1e3 if tail else None,
        })
    return out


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
    without bound.  A step costs two list appends (the control step is the hot
    path); every ``BLOCK`` steps the block is folded in C: min, max, and the sum
    of squares kept *exactly* as non-overlapping partials (repeated
    ``math.fsum`` of the remainder, see :func:`_exact_partials`), so
    :meth:`band_mm` gives bit for bit what :func:`error_band_mm` gives for the
    same errors, and two halves of a run merge exactly (:meth:`merged`).
    """

    __slots__ = ("_n_folded", "_e_min_m", "_e_max_m", "_u_max_V", "_partials", "_e", "_u")

    #: steps per fold: a block is 4 kB, and folding it costs a small fraction of the steps it holds
    BLOCK = 256

    def __init__(self) -> None:
        self._n_folded = 0
        self._e_min_m = math.inf
        self._e_max_m = -math.inf
        self._u_max_V = 0.0
        self._partials: list[float] = []
        self._e: list[float] = []  # tracking errors in m since the last fold
        self._u: list[float] = []  # commands in V since the last fold

    def add(self, e_m: float, u_V: float) -> None:
        """One step: tracking error e = x - x_d in m, command u in V."""
        self._e.append(e_m)
        self._u.append(u_V)
        if len(self._e) >= self.BLOCK:
            self._fold()

    def _fold(self) -> None:
        e, u = self._e, self._u
        if not e:
            return
        self._n_folded += len(e)
        self._e_min_m = min(self._e_min_m, min(e))
        self._e_max_m = max(self._e_max_m, max(e))
        self._u_max_V = max(self._u_max_V, max(map(abs, u)))
        self._partials = _exact_partials(self._partials + [x * x for x in e])
        e.clear()
        u.clear()

    @property
    def n(self) -> int:
        """Steps added."""
        return self._n_folded + len(self._e)

    @property
    def e_min_m(self) -> float:
        """Smallest tracking error in m (inf without steps)."""
        self._fold()
        return self._e_min_m

    @property
    def e_max_m(self) -> float:
        """Largest tracking error in m (-inf without steps)."""
        self._fold()
        return self._e_max_m

    @property
    def u_max_V(self) -> float:
        """Largest |u| in V (0 without steps)."""
        self._fold()
        return self._u_max_V

    def merged(self, other: StepStats) -> StepStats:
        """The statistics of both runs of steps together."""
        self._fold()
        other._fold()
        out = StepStats()
        out._n_folded = self._n_folded + other._n_folded
        out._e_min_m = min(self._e_min_m, other._e_min_m)
        out._e_max_m = max(self._e_max_m, other._e_max_m)
        out._u_max_V = max(self._u_max_V, other._u_max_V)
        out._partials = _exact_partials(self._partials + other._partials)
        return out

    def band_mm(self) -> dict[str, float]:
        """As :func:`error_band_mm`: {"e_min_mm", "e_max_mm", "e_rms_mm"} (nan without steps)."""
        self._fold()
        if not self.n:
            return {"e_min_mm": math.nan, "e_max_mm": math.nan, "e_rms_mm": math.nan}
        rms = math.sqrt(math.fsum(self._partials) / self.n)
        return {"e_min_mm": self.e_min_m * 1e3, "e_max_mm": self.e_max_m * 1e3, "e_rms_mm": rms * 1e3}


class TrackingRecord:
    """The active phase's tracking figures: the transient (t < STEADY_FROM_S) and steady windows' streaming
    stats and, only when asked (hil replay and its reports; a live daemon must not grow without bound), every
    step as (t in s, x in m, x_d in m, u in V) lists."""

    def __init__(self, *, keep_steps: bool = False) -> None:
        self.transient, self.steady = StepStats(), StepStats()
        self.keep_steps = keep_steps
        self.n = 0  # steps added
        self.t_s: list[float] = []
        self.x_m: list[float] = []
        self.xd_m: list[float] = []
        self.u_V: list[float] = []

    def add(self, t_s: float, x_m: float, xd_m: float, e_m: float, u_V: float) -> None:
        """One control step at reference time ``t_s``: position, reference, error e = x - x_d, command."""
        (self.steady if t_s >= STEADY_FROM_S else self.transient).add(e_m, u_V)
        self.n += 1
        if self.keep_steps:
            self.t_s.append(t_s)
            self.x_m.append(x_m)
            self.xd_m.append(xd_m)
            self.u_V.append(u_V)

    def total(self) -> StepStats:
        """Both windows merged: the whole active phase."""
        return self.transient.merged(self.steady)


def _exact_partials(values: list[float]) -> list[float]:
    """Floats whose exact sum is the exact sum of ``values`` (few: each is the rounded rest of the ones before).

    ``math.fsum`` rounds the exact sum correctly; the exact rest after
    subtracting it is again a sum of floats, so repeating until the rest is 0
    loses nothing (a sum of floats is a multiple of the smallest subnormal, so
    a non-zero rest never rounds to 0).  Usually two or three rounds.
    """
    out: list[float] = []
    rest = list(values)
    while True:
        s = math.fsum(rest)
        if s == 0.0 or not math.isfinite(s):
            return out if s == 0.0 else [s]
        out.append(s)
        rest.append(-s)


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
        i = bisect_left(list(accumulate(self.hist)), rank)  # the first bin whose cumulative count reaches rank
        return i / self._per_us if i < self._last else self.max_us

    def filled_bins(self) -> tuple[list[float], list[int]]:
        """(lower edge in us, count) of every bin that holds durations; the overflow bin at the exact maximum."""
        filled = [(i, count) for i, count in enumerate(self.hist) if count]
        return ([i / self._per_us if i < self._last else self.max_us for i, _ in filled],
                [count for _, count in filled])

    def summary(self) -> dict[str, float]:
        """p50, p99, p99.9, max and mean in us (nan without samples), and the count n."""
        n = self.n
        return {"p50": self.percentile_us(50), "p99": self.percentile_us(99), "p99.9": self.percentile_us(99.9),
                "max": round(self.max_us, 1) if n else math.nan, "mean": round(self.sum_us / n, 2) if n else math.nan,
                "n": n}
