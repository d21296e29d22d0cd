"""A time series of any length in constant memory: the lowest and highest value per span of its time axis.

Why: a report draws traces of hours (3.6 million samples per signal at 1 kHz)
on a picture about 1,000 pixels wide.  Keeping every sample grows without
bound; keeping, per one of at most ``buckets`` equal spans of the time
axis, the lowest and the highest value loses nothing a line plot at that
width shows (the classic min/max decimation of oscilloscopes and plotting
tools).  The span starts narrow (``width_s``: a short trace keeps every
sample) and doubles, merging neighbouring spans, whenever a sample lies
beyond the last one.  Rows are buffered and folded into the spans in
blocks with numpy, so adding one costs one list append.

Times are relative to the first sample's; one earlier than that (a clock
going backwards) counts in the first span.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["Envelope"]


class Envelope:
    """Per span of the time axis and per column, the lowest and highest finite value added; see the module
    docstring.  Rows are ``(t, y_0, ..., y_{columns-1})``: the series sampled together share one row (one
    append per sample on the hot path)."""

    #: rows buffered before they are folded into the spans
    BLOCK = 4096

    def __init__(self, columns: int = 1, buckets: int = 4096, width_s: float = 1e-4) -> None:
        if buckets < 2 or buckets % 2:
            raise ValueError(f"buckets must be an even number >= 2, got {buckets}")
        if not (math.isfinite(width_s) and width_s > 0):
            raise ValueError(f"width_s must be a finite number > 0, got {width_s}")
        if columns < 1:
            raise ValueError(f"columns must be >= 1, got {columns}")
        self.width_s = width_s
        self.t0_s: float | None = None
        self._lo = np.full((buckets, columns), np.inf)
        self._hi = np.full((buckets, columns), -np.inf)
        self._rows: list[tuple[float, ...]] = []
        self._n = [0] * columns

    @property
    def n(self) -> list[int]:
        """Finite values added, per column."""
        self._fold()
        return list(self._n)

    def add(self, row: tuple[float, ...]) -> None:
        """One row ``(t in s on any clock, y_0, ...)``; NaN values are not drawn."""
        rows = self._rows
        rows.append(row)
        if len(rows) >= self.BLOCK:
            self._fold()

    def _fold(self) -> None:
        if not self._rows:
            return
        a = np.asarray(self._rows, dtype=float)
        self._rows.clear()
        a = a[np.isfinite(a[:, 0])]
        if not len(a):
            return
        t, y = a[:, 0], a[:, 1:]
        if self.t0_s is None:
            self.t0_s = float(t[0])
        index = np.maximum(((t - self.t0_s) / self.width_s).astype(np.int64), 0)
        half = len(self._lo) // 2
        while index.max() >= len(self._lo):  # beyond the last span: twice as wide, neighbours merged
            lo, hi = self._lo.reshape(half, 2, -1).min(axis=1), self._hi.reshape(half, 2, -1).max(axis=1)
            self._lo[:half], self._hi[:half] = lo, hi
            self._lo[half:], self._hi[half:] = np.inf, -np.inf
            self.width_s *= 2.0
            index //= 2
        np.fmin.at(self._lo, index, y)  # fmin/fmax: a NaN leaves the span as it was
        np.fmax.at(self._hi, index, y)
        for c, count in enumerate(np.isfinite(y).sum(axis=0)):
            self._n[c] += int(count)

    def line(self, column: int = 0, breaks: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(t in s on the rows' clock, y) of one column to draw: per span that holds values its lowest then its
        highest (one point where they are equal), at the span's middle; ``breaks``: NaN across empty spans,
        so the line stops where the series has no values."""
        self._fold()
        lo_all, hi_all = self._lo[:, column], self._hi[:, column]
        filled = np.flatnonzero(np.isfinite(lo_all))
        if self.t0_s is None or not len(filled):
            return np.array([]), np.array([])
        middle = self.t0_s + (filled + 0.5) * self.width_s
        lo, hi = lo_all[filled], hi_all[filled]
        two = hi != lo
        # per span: lo, then hi where it differs, then NaN where the next filled span is not adjacent
        gap = np.zeros(len(filled), dtype=bool)
        if breaks:
            gap[:-1] = np.diff(filled) > 1
        count = 1 + two + gap
        t = np.repeat(middle, count)
        y = np.empty(len(t))
        first = np.cumsum(count) - count
        y[first] = lo
        y[first[two] + 1] = hi[two]
        y[first[gap] + count[gap] - 1] = np.nan
        return t, y

    def range(self, column: int = 0) -> tuple[float, float] | None:
        """(lowest, highest) value of a column; None without values."""
        self._fold()
        lo, hi = self._lo[:, column], self._hi[:, column]
        filled = np.isfinite(lo)
        if not filled.any():
            return None
        return float(lo[filled].min()), float(hi[filled].max())
