"""ASAM MDF 4 recordings (``--record run.mf4``): python-can's MF4Writer for the raw frames, made fast enough to
record live.

Why batching: python-can 4.6's MF4Writer hands asammdf one record per frame (``MDF.extend``), about 120-280 us
of C code holding the GIL each time, so at ~3,000 frames/s the recorder thread would take a whole core from
the control loop and fall behind.  :func:`batch_writes` puts a shim between the writer and its ``MDF`` that
keeps python-can's own records (the writer fills a fresh one per frame) and extends each channel group with
:data:`BATCH_FRAMES` of them at once; the file is the same, the cost per frame that of python-can's own
record building.

asammdf is an optional dependency (``pip install 'vccs-hil[mf4]'``), imported by python-can's writer.
"""
from __future__ import annotations

from typing import Any

import can
import numpy as np

__all__ = ["BATCH_FRAMES", "batch_writes"]

#: records handed to asammdf per channel group at once: under 1 us per frame instead of 120-280 us, and a
#: flush short enough (~0.1 ms) not to hold up the control loop
BATCH_FRAMES = 256


class _BatchedMDF:
    """The ``MDF`` of a python-can MF4Writer with ``extend`` batched per channel group; all else passes through."""

    def __init__(self, mdf: Any, frames: int) -> None:
        self._mdf, self._frames = mdf, frames
        self._pending: dict[int, list[Any]] = {}  # group index -> [timestamps, records, how many]

    def extend(self, index: int, signals: list[tuple[np.ndarray, Any]]) -> None:
        (timestamps, _), (records, _) = signals  # what MF4Writer.on_message_received hands over: one frame
        pending = self._pending.get(index)
        if pending is None:  # copied into one array each (numpy's concatenate of records costs 25 us a frame)
            pending = self._pending[index] = [np.empty(self._frames), np.empty(self._frames, records.dtype), 0]
        n = pending[2]
        pending[0][n], pending[1][n] = timestamps[0], records[0]
        pending[2] = n + 1
        if n + 1 == self._frames:
            self._flush(index)

    def _flush(self, index: int) -> None:
        timestamps, records, n = self._pending.pop(index)
        self._mdf.extend(index, [(timestamps[:n], None), (records[:n], None)])

    def save(self, *args: Any, **kwargs: Any) -> Any:
        for index in sorted(self._pending):
            self._flush(index)
        return self._mdf.save(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._mdf, name)


def batch_writes(writer: can.MF4Writer, frames: int = BATCH_FRAMES) -> None:
    """Make ``writer`` hand its records to asammdf ``frames`` at a time (see the module docstring); the frames
    still pending are written when the writer stops."""
    writer._mdf = _BatchedMDF(writer._mdf, frames)
