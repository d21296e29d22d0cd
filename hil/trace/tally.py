"""What a trace holds, counted as it is read: frames per ID and direction, the kinds the daemon refuses, and
timestamps that repeat or run backwards.

Why counted where the frames are read (:attr:`hil.trace.reader.TraceStream.counter`): a long trace is read in
a second process (:mod:`hil.trace.prefetch`), and there the counting costs the replayed core nothing; the counts
come back whole at the end.  Which frames the daemon received (the trace's view, :mod:`hil.trace.replay`) is
known only after the first frames, so :class:`FrameCounts` counts every frame both ways a view may take it: by
its own direction flag (the ``daemon`` and ``emulator`` views) and by its ID (the ``ids`` view: the controller's
own frames sent, every other one received).  :class:`FrameTally` names the counts of one view.
"""
from __future__ import annotations

from collections import Counter
from typing import Any

import can

from hil.codec import Codec

__all__ = ["FrameCounts", "FrameTally", "VIEWS"]

#: the views of a trace (see hil.trace.replay): who recorded it, so which of its frames the daemon received
VIEWS = ("daemon", "emulator", "ids")


class _Clock:
    """The timestamps of one direction: how many equal (``duplicated``) or fall below (``backwards``) the latest
    one before them, and where the first backwards one is."""

    __slots__ = ("latest", "duplicated", "backwards", "first_backwards")

    def __init__(self) -> None:
        self.latest: float | None = None
        self.duplicated = self.backwards = 0
        self.first_backwards: int | None = None

    def see(self, t: float, position: int) -> None:
        latest = self.latest
        if latest is None or t > latest:
            self.latest = t
        elif t == latest:
            self.duplicated += 1
        else:
            self.backwards += 1
            if self.first_backwards is None:
                self.first_backwards = position


class FrameCounts:
    """Every frame counted by (ID or -1 for an error frame, extended, direction flag), by kind, and its timestamp
    seen by the clock of its direction both ways (see the module doc); ``controller_keys``: (ID, extended) of the
    daemon's own frames, sent in the ``ids`` view.  Plain data: it crosses to the reading process and back."""

    def __init__(self, controller_keys: set[tuple[int, bool]]) -> None:
        self._controller = frozenset(controller_keys)
        self.by_key: dict[tuple[int, bool, bool], int] = {}
        self.kinds: Counter[str] = Counter({"error": 0, "remote": 0, "fd": 0, "extended": 0})
        self.by_flag = {True: _Clock(), False: _Clock()}  # is_rx -> its clock
        self.by_id = {True: _Clock(), False: _Clock()}    # received in the ids view -> its clock

    def add(self, msg: can.Message, position: int) -> None:
        """One frame, at ``position`` (its line or frame number) of its file."""
        error, extended, flag = msg.is_error_frame, bool(msg.is_extended_id), bool(msg.is_rx)
        key = (-1, False, flag) if error else (msg.arbitration_id, extended, flag)
        by_key = self.by_key
        by_key[key] = by_key.get(key, 0) + 1
        if error or extended or msg.is_remote_frame or msg.is_fd:
            kinds = self.kinds
            kinds["error"] += error
            kinds["remote"] += msg.is_remote_frame
            kinds["fd"] += msg.is_fd
            kinds["extended"] += extended and not error
        t = msg.timestamp
        self.by_flag[flag].see(t, position)
        self.by_id[error or key[:2] not in self._controller].see(t, position)

    def received(self, view: str, frame_id: int, extended: bool, flag: bool) -> bool:
        """Whether the daemon received the frames of one key of :attr:`by_key`, in ``view``."""
        if view == "daemon":
            return flag
        if view == "emulator":
            return not flag
        return frame_id < 0 or (frame_id, extended) not in self._controller

    def clocks(self, view: str) -> dict[bool, _Clock]:
        """received -> the clock of that direction, in ``view``."""
        if view == "daemon":
            return self.by_flag
        if view == "emulator":
            return {True: self.by_flag[False], False: self.by_flag[True]}
        return self.by_id


class FrameTally:
    """The counts of one view, named: frames per message name (+ "unknown"), per direction, the frame kinds the
    daemon refuses, and per direction the timestamps equal to (``duplicated``) or below (``backwards``) the one
    before; ``unit``: what a position is ("line" or "frame")."""

    def __init__(self, codec: Codec, counts: FrameCounts, view: str, unit: str) -> None:
        if view not in VIEWS:
            raise ValueError(f"view {view!r}: expected one of {', '.join(VIEWS)}")
        self._codec, self._counts, self.view, self.unit = codec, counts, view, unit

    def _named(self, rx: bool | None) -> dict[str, int]:
        """Frames per message name (all of them, or of one direction), every message of the DBC listed."""
        counts, view = self._counts, self.view
        out = dict.fromkeys(self._codec.names, 0)
        out["unknown"] = 0
        for (frame_id, extended, flag), n in counts.by_key.items():
            if rx is None or counts.received(view, frame_id, extended, flag) == rx:
                name = "unknown" if frame_id < 0 else self._codec.name_of(frame_id, extended)
                out[name] += n
        return out

    def counts(self) -> dict[str, Any]:
        named = {rx: {k: v for k, v in self._named(rx).items() if v} for rx in (True, False)}
        return {"frames": self._named(None), "frames_received": named[True], "frames_sent": named[False],
                "frame_kinds": dict(self._counts.kinds)}

    def timestamps(self) -> dict[str, Any]:
        clocks = self._counts.clocks(self.view)
        return {direction: {"duplicated": clock.duplicated, "backwards": clock.backwards,
                            "first_backwards": None if clock.first_backwards is None
                            else f"{self.unit} {clock.first_backwards}"}
                for direction, clock in (("received", clocks[True]), ("sent", clocks[False]))}
