"""Streaming tracking metrics (hil.metrics.StepStats) against the list-based figures, and the latency histogram."""
import math

import pytest
from hypothesis import given, settings, strategies as st

from hil.metrics import DurationHistogram, StepStats, error_band_mm

errors = st.lists(st.floats(min_value=-0.05, max_value=0.05, allow_nan=False), max_size=3 * StepStats.BLOCK + 7)
commands = st.floats(min_value=-10.0, max_value=10.0, allow_nan=False)


def _stats(es, us):
    s = StepStats()
    for e, u in zip(es, us):
        s.add(e, u)
    return s


@settings(max_examples=60, deadline=None)
@given(errors, st.data())
def test_step_stats_band_is_bit_for_bit_the_list_band(es, data):
    us = data.draw(st.lists(commands, min_size=len(es), max_size=len(es)))
    s = _stats(es, us)
    assert s.n == len(es)
    band = s.band_mm()
    if es:
        assert band == error_band_mm(es)
        assert s.u_max_V == max(abs(u) for u in us)
    else:
        assert all(math.isnan(v) for v in band.values())


@settings(max_examples=40, deadline=None)
@given(errors, errors)
def test_step_stats_merge_of_two_halves_equals_the_whole(a, b):
    whole = _stats(a + b, [0.0] * (len(a) + len(b)))
    merged = _stats(a, [0.0] * len(a)).merged(_stats(b, [0.0] * len(b)))
    assert merged.n == whole.n
    if a or b:
        assert merged.band_mm() == whole.band_mm() == error_band_mm(a + b)


def test_step_stats_sum_of_squares_stays_exact_over_many_blocks():
    # squares of very different magnitude: a float running sum would lose the small ones
    es = [1e-2 if i % 97 == 0 else 1e-9 * (i % 13) for i in range(20 * StepStats.BLOCK + 3)]
    assert _stats(es, [0.0] * len(es)).band_mm() == error_band_mm(es)


def test_duration_histogram_percentiles_at_bin_resolution():
    h = DurationHistogram(max_us=100)
    for us in range(1, 101):
        h.record(us * 1e-6)
    h.record(0.5)  # 500 ms: the overflow bin, kept as the max
    s = h.summary()
    assert s["n"] == 101 and s["max"] == 500000.0
    assert 49 <= s["p50"] <= 51 and s["p99.9"] == 500000.0


def test_filled_bins_give_every_duration_once_and_the_overflow_at_the_maximum():
    h = DurationHistogram(max_us=100, resolution_us=0.5)
    for us in (1.2, 1.3, 7.0, 250.0, 400.0):
        h.record(us * 1e-6)
    edges, counts = h.filled_bins()
    assert edges == [1.0, 7.0, pytest.approx(400.0)] and counts == [2, 1, 2] and sum(counts) == h.n
