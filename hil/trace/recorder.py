"""Record every frame a process sees or sends, with python-can's writers (format by file suffix).

``.log`` (candump -L), ``.asc``, ``.blf``, ``.csv``, ``.trc``, ``.txt`` and, where
its dependency is installed, ``.mf4``: whatever ``can.Logger`` writes.  Writing
happens on a background thread, so the control loop only pays for a queue put.
"""
from __future__ import annotations

import queue
import threading
import time
from pathlib import Path

import can

_STOP = object()


class TraceRecorder:
    """Callable with a frame: ``rx`` frames as received, ``tx`` frames stamped now and marked as sent."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._writer = can.Logger(str(self.path))
        except ValueError as exc:  # unknown suffix
            raise ValueError(f"{self.path}: cannot record this format: {exc}") from None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self.frames = 0
        self._thread = threading.Thread(target=self._drain, name="trace-recorder", daemon=True)
        self._thread.start()

    def rx(self, msg: can.Message) -> None:
        self._queue.put(msg)

    def tx(self, msg: can.Message) -> None:
        msg.timestamp = time.time()
        msg.is_rx = False
        self._queue.put(msg)

    def _drain(self) -> None:
        while True:
            msg = self._queue.get()
            if msg is _STOP:
                break
            self._writer.on_message_received(msg)
            self.frames += 1

    def close(self) -> None:
        self._queue.put(_STOP)
        self._thread.join()
        self._writer.stop()
