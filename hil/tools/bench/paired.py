"""Figures from paired runs on a machine whose speed drifts (here: 2x within seconds, more than the per cents
measured): the ratio of each pair of runs taken one right after the other, the median of those ratios, and a
confidence interval of the median that assumes nothing of the noise."""
from __future__ import annotations

import statistics
from collections.abc import Sequence
from math import comb

__all__ = ["median_with_ci"]


def median_with_ci(values: Sequence[float], level: float = 0.95) -> tuple[float, float, float, float]:
    """The median of ``values`` and a distribution-free confidence interval of it: the order statistics that a
    binomial(n, 1/2) count of values below the median brackets, at ``level`` or the nearest above it that n
    values allow (with 5 values: their range, 93.75 %).  Returns (median, low, high, the interval's coverage).
    The binomial sums are exact integers (math.comb; a few dozen values): no scipy.stats, whose import takes
    0.6 s here."""
    xs, n = sorted(values), len(values)
    tail, total = (1.0 - level) / 2.0, 2 ** n
    k, below = 0, comb(n, 0)  # k: the binomial(n, 1/2) quantile at tail; below: P(count <= k) x 2^n
    while below < tail * total:
        k += 1
        below += comb(n, k)
    k = max(1, k)
    outside = sum(comb(n, i) for i in range(k))  # P(count <= k - 1) x 2^n, on each side
    return statistics.median(xs), xs[k - 1], xs[n - k], 1.0 - 2.0 * outside / total
