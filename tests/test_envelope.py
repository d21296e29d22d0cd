"""The report's constant-memory series (hil.trace.envelope) and what rides along a replay (hil.trace.report_data)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hil.trace.envelope import Envelope
from hil.trace.report_data import KNOTS, _Knots


def test_a_short_series_keeps_every_sample():
    env = Envelope(buckets=64, width_s=0.01)
    ts = [0.1 + 0.05 * i for i in range(10)]
    for i, t in enumerate(ts):
        env.add((t, float(i * i)))
    t, y = env.line()
    assert list(y) == [float(i * i) for i in range(10)]
    assert np.all(np.abs(t - np.asarray(ts)) <= env.width_s / 2 + 1e-12)
    assert env.width_s == 0.01 and env.range() == (0.0, 81.0)


def test_a_long_series_keeps_its_extremes_in_bounded_points():
    env = Envelope(buckets=256, width_s=1e-4)
    n = 200_000
    t = np.arange(n) * 1e-3
    y = np.sin(2 * np.pi * 0.5 * t)
    y[123_457] = 5.0   # one spike of one sample
    y[7] = -3.0
    for ti, yi in zip(t, y):
        env.add((float(ti), float(yi)))
    tl, yl = env.line()
    assert len(yl) <= 2 * 256 and env.n == [n]
    assert yl.max() == 5.0 and yl.min() == -3.0
    assert env.width_s >= t[-1] / 256 and env.width_s < 2 * t[-1] / 256 * 2
    assert tl[0] >= 0 and tl[-1] <= t[-1] + env.width_s
    # away from the two spikes the envelope is the sine, to the sine's change over one span
    spikes = (np.abs(tl - t[123_457]) < env.width_s) | (np.abs(tl - t[7]) < env.width_s)
    assert np.all(np.abs(yl[~spikes] - np.sin(2 * np.pi * 0.5 * tl[~spikes])) < 2 * np.pi * 0.5 * env.width_s)


def test_nan_values_are_not_drawn_and_an_earlier_time_counts_in_the_first_span():
    env = Envelope(buckets=8, width_s=1.0)
    env.add((10.0, 1.0))
    env.add((11.0, math.nan))
    env.add((5.0, 7.0))        # a clock going backwards: the first span
    t, y = env.line()
    assert list(y) == [1.0, 7.0] and list(t) == [10.5, 10.5] and env.n == [2]


def test_breaks_stop_the_line_across_empty_spans():
    env = Envelope(buckets=16, width_s=1.0)
    for t in (0.0, 1.0, 5.0):
        env.add((t, t))
    t, y = env.line(breaks=True)
    assert np.isnan(y[2]) and list(y[[0, 1, 3]]) == [0.0, 1.0, 5.0]
    assert not np.isnan(env.line()[1]).any()


def test_columns_sampled_together_keep_their_own_extremes_and_gaps():
    env = Envelope(columns=2, buckets=8, width_s=1.0)
    for t, a, b in ((0.0, 1.0, math.nan), (0.5, 3.0, 10.0), (3.0, 2.0, math.nan)):
        env.add((t, a, b))
    assert env.n == [3, 1] and env.range(0) == (1.0, 3.0) and env.range(1) == (10.0, 10.0)
    t0, y0 = env.line(0)
    assert list(y0) == [1.0, 3.0, 2.0] and list(t0) == [0.5, 0.5, 3.5]
    assert list(env.line(1)[1]) == [10.0]


@pytest.mark.parametrize("kwargs, message", [({"buckets": 3}, "even"), ({"width_s": 0.0}, "width_s"),
                                             ({"width_s": math.inf}, "width_s"), ({"columns": 0}, "columns")])
def test_bad_envelope_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Envelope(**kwargs)


def test_time_knots_stay_bounded_and_evenly_spread():
    knots = _Knots()
    n = 20 * KNOTS + 3
    for k in range(n):
        knots.add(k * 1e-3, k, k * 1e-3)
    assert KNOTS // 2 <= len(knots.k) < KNOTS
    steps = np.diff(knots.k)
    assert knots.k[0] == 0 and len(set(steps)) == 1 and steps[0] * len(knots.k) >= n - steps[0]
