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
