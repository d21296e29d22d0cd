"""Play a trace's received frames onto a bus in recorded time (like canplayer), and compare what a live
daemon sends back with the recorded commands.

Both stream: the player and the comparison each read the file once more, as they go (a
:class:`~hil.trace.reader.TraceStream` of their own), so memory does not grow with the trace. The
comparison holds at most ``window`` recorded commands ahead of the last one heard.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from hil.daemon.core import DaemonCore
from hil.trace.compare import commands_equal_within, decoded_command
from hil.trace.matching import Recorded
from hil.trace.reader import TraceStream
from hil.trace.replay import ReplayRun, controller_keys, received_by_daemon

__all__ = ["LiveMatch", "PlayResult", "live_match", "play_to_bus", "played_frames", "recorded_commands"]


def played_frames(path: str | Path, received: Callable[[can.Message], bool], rate: float = 1.0,
                  skipped: list[int] | None = None) -> Iterator[can.Message]:
    """Copies of the frames of ``path`` the daemon received (``received``), to send, as the file is read; error
    frames cannot be sent and are left out (counted in ``skipped[0]``).  ``rate`` < 1 stretches the recorded
    time (0.5: half speed)."""
    t0 = None
    for msg, _ in TraceStream(path):
        if not received(msg):
            continue
        if msg.is_error_frame:
            if skipped is not None:
                skipped[0] += 1
            continue
        t0 = msg.timestamp if t0 is None else t0
        yield can.Message(timestamp=t0 + (msg.timestamp - t0) / rate, arbitration_id=msg.arbitration_id,
                          is_extended_id=bool(msg.is_extended_id), is_remote_frame=msg.is_remote_frame,
                          is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
                          error_state_indicator=msg.error_state_indicator, dlc=msg.dlc,
                          data=bytes(msg.data) if not msg.is_remote_frame else None, is_rx=False)


def recorded_commands(run: ReplayRun) -> Iterator[Recorded]:
    """The command frames the daemon sent in the trace of ``run`` (a replay of it), read from its file again,
    in order: what `hil replay` compared its core with."""
    core = run.core
    cmd_key = controller_keys(core)[0]
    received = received_by_daemon(run.view, core)
    for i, (msg, position) in enumerate(TraceStream(run.trace.path)):
        if not received(msg) and not msg.is_error_frame and (msg.arbitration_id, bool(msg.is_extended_id)) == cmd_key:
            yield Recorded(bytes(msg.data), i, position, msg.timestamp)


class LiveMatch:
    """The commands a live daemon sent, as heard on the bus, against the recorded ones, as they come.

    A listener may miss frames the daemon did send (a full socket buffer): the heard commands are matched, in
    order, as a subsequence of the recorded ones - a recorded command may go unheard (``not_heard``, at most
    ``window`` in a row), but every command heard must equal the next recorded one still unmatched, else it
    is a mismatch.  Any mismatch, or nothing heard, fails the check.
    """

    def __init__(self, core: DaemonCore, recorded: Iterator[Recorded], *, t0: float, unit: str,
                 tolerance_V: float = 0.0, window: int = 256) -> None:
        self.core, self.t0, self.unit, self.tolerance_V, self.window = core, t0, unit, tolerance_V, window
        self._recorded = recorded
        self._ahead: deque[Recorded] = deque()  # recorded commands not yet matched, read ahead up to the window
        self.n_recorded = 0                      # recorded commands read so far
        self.next_index = 0                      # index (in recorded order) of the first of _ahead
        self.heard = self.matched = self.mismatches = self.not_heard = 0
        self.first: dict[str, Any] | None = None

    def _fill(self, n: int) -> None:
        while len(self._ahead) < n:
            r = next(self._recorded, None)
            if r is None:
                return
            self._ahead.append(r)
            self.n_recorded += 1

    def _equal(self, a: bytes, b: bytes) -> bool:
        return a == b or (self.tolerance_V > 0 and commands_equal_within(self.core, a, b, self.tolerance_V))

    def hear(self, data: bytes) -> None:
        """One command frame's payload heard from the live daemon."""
        k = self.heard
        self.heard += 1
        self._fill(self.window + 1)
        ahead = self._ahead
        hit = next((d for d, r in enumerate(ahead) if self._equal(r.data, data)), None)
        if hit is not None:
            self.not_heard += hit
            self.matched += 1
            skipped = hit + 1
        else:
            self.mismatches += 1
            if self.first is None:
                self.first = self._describe(k, ahead[0] if ahead else None, data)
            skipped = 1  # the heard command stands for the next recorded one
        for _ in range(min(skipped, len(ahead))):
            ahead.popleft()
        self.next_index += skipped

    def _describe(self, k: int, r: Recorded | None, data: bytes) -> dict[str, Any]:
        core = self.core
        return {"command_index": self.next_index, "heard_index": k,
                "reason": "payload differs" if r is not None else "more commands than the recording has",
                "frame_index": r.index if r is not None else None,
                "position": f"{self.unit} {r.position}" if r is not None else None,
                "time_s": r.time_s - self.t0 if r is not None else None,
                "expected": {**decoded_command(core, r.data), "data": r.data.hex()} if r is not None else None,
                "computed": {**decoded_command(core, data), "data": data.hex()}}

    def summary(self) -> dict[str, Any]:
        """The counts and the first mismatch; reads the rest of the recorded commands (all unheard)."""
        while next(self._recorded, None) is not None:
            self.n_recorded += 1
        unmatched = max(0, self.n_recorded - self.next_index)
        return {"commands_recorded": self.n_recorded, "commands_heard": self.heard,
                "commands_compared": self.matched + self.mismatches, "not_heard": self.not_heard + unmatched,
                "mismatches": self.mismatches, "first_mismatch": self.first, "tolerance_V": self.tolerance_V}


def live_match(run: ReplayRun, tolerance_V: float = 0.0, window: int = 256) -> LiveMatch:
    """A :class:`LiveMatch` against the recorded commands of the replayed ``run``."""
    return LiveMatch(run.core, recorded_commands(run), t0=run.t0, unit=run.trace.position_unit,
                     tolerance_V=tolerance_V, window=window)


@dataclass
class PlayResult:
    sent: int = 0
    send_errors: int = 0
    skipped_error_frames: int = 0
    wall_s: float = 0.0
    controller_seen: bool = False


def play_to_bus(run: ReplayRun, bus: can.BusABC, match: LiveMatch, *, wait_s: float = 0.0,
                listen_s: float = 0.5, rate: float = 1.0, stop: threading.Event | None = None) -> PlayResult:
    """Send the frames the daemon received in the trace of ``run`` (a replay of it) onto ``bus`` in recorded
    time (``can.MessageSync``), like canplayer.

    Meanwhile a thread hands the command frames a live daemon sends back to ``match``; ``wait_s`` > 0 first
    waits that long for its status frame.  After the last frame, listens up to ``listen_s`` more (less once as
    many commands as the replay compared have arrived).
    """
    stop = stop or threading.Event()
    res = PlayResult()
    skipped = [0]
    frames = played_frames(run.trace.path, received_by_daemon(run.view, run.core), rate, skipped)
    cmd_key, status_key = controller_keys(run.core)
    expected_commands = run.comparison()["commands_recorded"]
    seen_status = threading.Event()
    done = threading.Event()

    def listen() -> None:
        while not done.is_set():
            try:
                msg = bus.recv(timeout=0.05)
            except (can.CanError, OSError, ValueError):
                time.sleep(0.05)
                continue
            if msg is None or msg.is_error_frame:
                continue
            key = (msg.arbitration_id, bool(msg.is_extended_id))
            if key == status_key:
                seen_status.set()
            elif key == cmd_key:
                match.hear(bytes(msg.data))

    listener = threading.Thread(target=listen, name="replay-listen", daemon=True)
    listener.start()
    try:
        if wait_s > 0:
            seen_status.wait(wait_s)
        res.controller_seen = seen_status.is_set()
        start = time.perf_counter()
        for msg in can.MessageSync(frames, timestamps=True, skip=5.0):
            if stop.is_set():
                break
            try:
                bus.send(msg)
                res.sent += 1
            except (can.CanError, OSError, ValueError):
                res.send_errors += 1
        res.wall_s = time.perf_counter() - start
        end = time.monotonic() + listen_s
        while time.monotonic() < end and not stop.is_set():
            if match.heard >= expected_commands:
                time.sleep(0.05)  # a shutdown command may follow
                break
            time.sleep(0.01)
    finally:
        done.set()
        listener.join(timeout=1.0)
        frames.close()
    res.skipped_error_frames = skipped[0]
    return res
