"""A time series of any length in constant memory: the lowest and highest value per span of its time axis.

Why: a report draws traces of hours (3.6 million samples per signal at 1 kHz)
on a picture about 1,000 pixels wide.  Keeping every sample grows without
bound; keeping, per one of at most ``buckets`` equal spans of the time
axis, the lowest and the highest value loses nothing a line plot at that
width shows (the classic min/max decimation of oscilloscopes and plotting
tools).  The span starts narrow (``width_s``: a short trace keeps every
sample) and doubles, merging neighbouring spans, whenever a sample lies
beyond the last one.  Samples are buffered and folded into the spans in
blocks with numpy, so adding one costs two list appends.

Times are relative to the first sample's; one earlier than that (a clock
going backwards) counts in the first span.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["Envelope"]


class Envelope:
    """Per span of the time axis, the lowest and highest finite value added; see the module docstring."""

    #: samples buffered before they are folded into the spans
    BLOCK = 4096

    def __init__(self, buckets: int = 4096, width_s: float = 1e-4) -> None:
        if buckets < 2 or buckets % 2:
            raise ValueError(f"buckets must be an even number >= 2, got {buckets}")
        if not (math.isfinite(width_s) and width_s > 0):
            raise ValueError(f"width_s must be a finite number > 0, got {width_s}")
        self.width_s = width_s
        self.t0_s: float | None = None
        self._lo = np.full(buckets, np.inf)
        self._hi = np.full(buckets, -np.inf)
        self._t: list[float] = []
        self._y: list[float] = []
        self.n = 0  # finite samples folded

    def add(self, t_s: float, y: float) -> None:
        """One sample: ``y`` at time ``t_s`` (s, any clock; NaN values are not drawn)."""
        self._t.append(t_s)
        self._y.append(y)
        if len(self._t) >= self.BLOCK:
            self._fold()

    def _fold(self) -> None:
        if not self._t:
            return
        t, y = np.asarray(self._t, dtype=float), np.asarray(self._y, dtype=float)
        self._t.clear()
        self._y.clear()
        keep = np.isfinite(y) & np.isfinite(t)
        t, y = t[keep], y[keep]
        if not len(t):
            return
        if self.t0_s is None:
            self.t0_s = float(t[0])
        index = np.maximum(((t - self.t0_s) / self.width_s).astype(np.int64), 0)
        half = len(self._lo) // 2
        while index.max() >= len(self._lo):  # beyond the last span: twice as wide, neighbours merged
            lo, hi = self._lo.reshape(-1, 2).min(axis=1), self._hi.reshape(-1, 2).max(axis=1)
            self._lo[:half], self._hi[:half] = lo, hi
            self._lo[half:], self._hi[half:] = np.inf, -np.inf
            self.width_s *= 2.0
            index //= 2
        np.minimum.at(self._lo, index, y)
        np.maximum.at(self._hi, index, y)
        self.n += len(y)

    def line(self, breaks: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(t in s on the samples' clock, y) to draw: per span that holds samples its lowest then its highest
        value (one point where they are equal), at the span's middle; ``breaks``: NaN across empty spans, so the
        line stops where the series has no samples."""
        self._fold()
        if self.t0_s is None:
            return np.array([]), np.array([])
        filled = np.isfinite(self._lo)
        middle = self.t0_s + (np.arange(len(self._lo)) + 0.5) * self.width_s
        t, y = [], []
        previous = -2
        for i in np.flatnonzero(filled):
            if breaks and i != previous + 1 and previous >= 0:
                t.append(middle[i])
                y.append(math.nan)
            lo, hi = self._lo[i], self._hi[i]
            t.append(middle[i])
            y.append(lo)
            if hi != lo:
                t.append(middle[i])
                y.append(hi)
            previous = i
        return np.asarray(t, dtype=float), np.asarray(y, dtype=float)

    def range(self) -> tuple[float, float] | None:
        """(lowest, highest) value added; None without samples."""
        self._fold()
        filled = np.isfinite(self._lo)
        if not filled.any():
            return None
        return float(self._lo[filled].min()), float(self._hi[filled].max())
