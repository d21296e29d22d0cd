"""Play a trace's received frames onto a bus in recorded time (like canplayer), and compare what a live
daemon sends back with the recorded commands.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import can

from hil.daemon.core import DaemonCore
from hil.trace.reader import Trace
from hil.trace.compare import commands_equal_within, decoded_command
from hil.trace.replay import ReplayRun, controller_keys

__all__ = ["PlayResult", "compare_live", "play_to_bus", "played_frames"]


def played_frames(trace: Trace, received: list[bool], rate: float = 1.0) -> list[can.Message]:
    """Copies of the frames the daemon received, to send (error frames cannot be sent and are left out).

    ``rate`` < 1 stretches the recorded time (0.5: half speed).
    """
    out = []
    t0 = None
    for msg, rx in zip(trace.frames, received):
        if not rx or msg.is_error_frame:
            continue
        t0 = msg.timestamp if t0 is None else t0
        out.append(can.Message(timestamp=t0 + (msg.timestamp - t0) / rate, arbitration_id=msg.arbitration_id,
                               is_extended_id=bool(msg.is_extended_id), is_remote_frame=msg.is_remote_frame,
                               is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch,
                               error_state_indicator=msg.error_state_indicator, dlc=msg.dlc,
                               data=bytes(msg.data) if not msg.is_remote_frame else None, is_rx=False))
    return out


@dataclass
class PlayResult:
    sent: int = 0
    send_errors: int = 0
    skipped_error_frames: int = 0
    wall_s: float = 0.0
    controller_seen: bool = False
    commands: list[bytes] = field(default_factory=list)   # ValveCommand payloads heard while playing


def play_to_bus(trace: Trace, received: list[bool], bus: can.BusABC, core: DaemonCore, *, wait_s: float = 0.0,
                listen_s: float = 0.5, expected_commands: int | None = None, rate: float = 1.0,
                stop: threading.Event | None = None) -> PlayResult:
    """Send the received frames onto ``bus`` in recorded time (``can.MessageSync``), like canplayer.

    Meanwhile a thread collects the command frames a live daemon sends back
    (``core``, the replayed core, names them); ``wait_s`` > 0 first waits that
    long for its status frame.
    After the last frame, listens up to ``listen_s`` more (less once
    ``expected_commands`` have arrived).
    """
    stop = stop or threading.Event()
    res = PlayResult()
    res.skipped_error_frames = sum(1 for m, rx in zip(trace.frames, received) if rx and m.is_error_frame)
    frames = played_frames(trace, received, rate)
    cmd_key, status_key = controller_keys(core)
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
                res.commands.append(bytes(msg.data))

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
            if expected_commands is not None and len(res.commands) >= expected_commands:
                time.sleep(0.05)  # a shutdown command may follow
                break
            time.sleep(0.01)
    finally:
        done.set()
        listener.join(timeout=1.0)
    return res


def compare_live(run: ReplayRun, heard: list[bytes], tolerance_V: float = 0.0, window: int = 256) -> dict[str, Any]:
    """The recorded commands against those a live daemon sent, as heard on the bus.

    A listener may miss frames the daemon did send (a full socket buffer):
    the heard commands are matched, in order, as a subsequence of the
    recorded ones - a recorded command may go unheard (``not_heard``, at most
    ``window`` in a row), but every command heard must equal the next
    recorded one still unmatched, else it is a mismatch.  Any mismatch, or
    nothing heard, fails the check.
    """
    core = run.core
    frames = run.trace.frames
    expected = [bytes(frames[i].data) for i in run.recorded]

    def equal(a: bytes, b: bytes) -> bool:
        return a == b or (tolerance_V > 0 and commands_equal_within(core, a, b, tolerance_V))

    j = matched = mismatches = 0
    not_heard = 0
    first: dict[str, Any] | None = None
    for k, h in enumerate(heard):
        hit = next((j + d for d in range(window + 1) if j + d < len(expected) and equal(expected[j + d], h)), None)
        if hit is not None:
            not_heard += hit - j
            matched += 1
            j = hit + 1
            continue
        mismatches += 1
        if first is None:
            index = run.recorded[j] if j < len(expected) else None
            first = {"command_index": j, "heard_index": k,
                     "reason": "payload differs" if j < len(expected) else "more commands than the recording has",
                     "frame_index": index, "position": run.trace.where(index) if index is not None else None,
                     "time_s": frames[index].timestamp - run.t0 if index is not None else None,
                     "expected": {**decoded_command(core, expected[j]), "data": expected[j].hex()} if j < len(expected)
                     else None,
                     "computed": {**decoded_command(core, h), "data": h.hex()}}
        j += 1   # the heard command stands for the recorded one at j
    not_heard += max(0, len(expected) - j)
    return {"commands_recorded": len(expected), "commands_heard": len(heard), "commands_compared": matched + mismatches,
            "not_heard": not_heard, "mismatches": mismatches, "first_mismatch": first, "tolerance_V": tolerance_V}


