"""Figures from paired runs on a machine whose speed drifts (here: 2x within seconds, more than the per cents
measured): the ratio of each pair of runs taken one right after the other, the median of those ratios, and a
confidence interval of the median that assumes nothing of the noise."""
from __future__ import annotations

import statistics
from collections.abc import Sequence

from scipy.stats import binom

__all__ = ["median_with_ci"]


def median_with_ci(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float, float]:
    """The median of ``values`` and a distribution-free confidence interval of it: the order statistics that a
    binomial(n, 1/2) count of values below the median brackets, at ``level`` or the nearest above it that n
    values allow (with 5 values: their range, 93.75 %).  Returns (median, low, high, the interval's coverage)."""
    xs, n = sorted(values), len(values)
    k = max(1, int(binom.ppf((1.0 - level) / 2.0, n, 0.5)))
    return statistics.median(xs), xs[k - 1], xs[n - k], float(1.0 - 2.0 * binom.cdf(k - 1, n, 0.5))
