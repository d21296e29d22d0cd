"""Recorded and computed valve commands, matched in order as they come: the comparison of `hil replay`.

Why a class of its own: a replay streams (hil.trace.replay), so the pairs are
compared while the trace is read, holding only the commands one side has
produced and the other not yet; the first mismatch is described when it is
found (its frame's position, both payloads decoded), and nothing else is kept.
A replay kept in memory (``keep=True``, for the report) is compared the same
way afterwards (:func:`hil.trace.compare.compare`).
"""
from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hil.daemon.core import DaemonCore

__all__ = ["MAX_WAITING", "CommandMatch", "Computed", "ComputedFields", "Recorded", "commands_equal_within",
           "decoded_command"]


@dataclass(slots=True)
class Computed:
    """One command the replayed core produced."""

    data: bytes
    time_s: float                  # now_s given to the core (recorded timestamp)
    trigger_index: int | None      # trace index of the frame that triggered it (None: tick/shutdown)
    trigger_position: int | None   # where that frame is in the file (its line or frame number)
    source: str                    # "frame", "tick", "deadline", "shutdown"
    t_control_s: float | None      # reference time of its control step, when active


#: a Computed's fields in its order, as a command waits in CommandMatch (a Computed is built only where one is needed)
ComputedFields = tuple[bytes, float, int | None, int | None, str, float | None]


@dataclass(slots=True)
class Recorded:
    """One ValveCommand frame the trace holds as sent."""

    data: bytes
    index: int                     # trace index
    position: int                  # its line or frame number in the file
    time_s: float


def decoded_command(core: DaemonCore, data: bytes) -> dict[str, float]:
    """A command payload's signals (the DBC's names, the CRC left out), or {"error": why}."""
    crc = core.signals.e2e.get(core.command_message)
    try:
        sig = core.codec.message(core.command_message).decode(bytes(data), decode_choices=False)
    except Exception as exc:  # noqa: BLE001 - a recorded frame may be anything
        return {"error": str(exc)}
    return {k: v for k, v in sig.items() if crc is None or k != crc.crc}


def _command_V(core: DaemonCore, sig: dict[str, float]) -> float:
    """The valve command of decoded command signals, in V."""
    v = core.signals.command.valve_V
    return v.to_si(sig[v.signal])


def commands_equal_within(core: DaemonCore, a: bytes, b: bytes, tolerance_V: float) -> bool:
    """Two command payloads alike but for at most ``tolerance_V`` of valve command (enable and echo equal)."""
    x, y = decoded_command(core, a), decoded_command(core, b)
    if "error" in x or "error" in y:
        return False
    flags = [k for k in (core.signals.command.enable, core.signals.command.encoder_counter_echo) if k is not None]
    return (all(x[f.signal] == y[f.signal] for f in flags)
            and abs(_command_V(core, x) - _command_V(core, y)) <= tolerance_V + 1e-12)


#: commands of one side that wait for the other's before the oldest is given up on (a streamed replay)
MAX_WAITING = 10_000


class CommandMatch:
    """Command k of the trace against command k of the core, for every k, fed in any interleaving."""

    def __init__(self, core: DaemonCore, tolerance_V: float, t0: float, unit: str,
                 on_pair: Callable[[Recorded, Computed, bool], None] | None = None,
                 max_waiting: int | None = MAX_WAITING) -> None:
        self.core, self.tolerance_V, self.t0, self.unit = core, tolerance_V, t0, unit  # unit: "line" or "frame"
        self.on_pair = on_pair  # told of every pair compared: (recorded, computed, equal)
        self.max_waiting = max_waiting  # None: all of one side may come before the other (a kept replay)
        self.n_recorded = self.n_computed = self.compared = self.mismatches = 0
        self.unpaired = 0  # commands of one side given up on while the other had none (counted as mismatches)
        self.first: dict[str, Any] | None = None
        self.sha256 = hashlib.sha256()  # of every computed payload, in order (a run's commands_sha256)
        self._recorded: deque[Recorded] = deque()
        self._computed: deque[ComputedFields] = deque()

    def recorded(self, r: Recorded) -> None:
        self.n_recorded += 1
        if self._computed:
            self._pair(r, Computed(*self._computed.popleft()))
        else:
            self._recorded.append(r)
            if self.max_waiting is not None and len(self._recorded) > self.max_waiting:
                self._give_up(self._recorded.popleft(), None)

    def recorded_frame(self, data: bytes | bytearray, index: int, position: int, time_s: float) -> None:
        """:meth:`recorded` of a frame's fields: its Recorded is built only where one is needed (it waits, an
        observer is told of it, or it differs), as a streamed replay pairs nearly every command as it comes, equal."""
        waiting = self._computed
        if waiting and self.on_pair is None and waiting[0][0] == data:
            waiting.popleft()
            self.n_recorded += 1
            self.compared += 1
            return
        self.recorded(Recorded(bytes(data), index, position, time_s))

    def computed(self, c: Computed, retransmitted: bool = False) -> None:
        """Command ``c`` of the core; ``retransmitted``: a lock-step answer sent again (compared, as the trace
        holds it too, but hashed once, as the live runner hashes it)."""
        self.computed_fields((c.data, c.time_s, c.trigger_index, c.trigger_position, c.source, c.t_control_s),
                             retransmitted)

    def computed_fields(self, fields: ComputedFields, retransmitted: bool = False) -> None:
        """:meth:`computed` of a command's fields: its Computed is built only where one is needed (a recorded
        command waits for it, or it is given up on), as in a streamed replay nearly every command waits for its
        recorded twin, which comes next and is equal (:meth:`recorded_frame`)."""
        self.n_computed += 1
        if not retransmitted:
            self.sha256.update(fields[0])
        if self._recorded:
            self._pair(self._recorded.popleft(), Computed(*fields))
        else:
            self._computed.append(fields)
            if self.max_waiting is not None and len(self._computed) > self.max_waiting:
                self._give_up(None, Computed(*self._computed.popleft()))

    def _give_up(self, r: Recorded | None, c: Computed | None) -> None:
        """A command the other side has had no answer to for max_waiting commands: a mismatch now, so that a
        trace without commands (or a core stopped early) costs no memory; the pairs after it keep their order."""
        self._mismatch(self.compared + self.unpaired, r, c)
        self.unpaired += 1

    def _pair(self, r: Recorded, c: Computed) -> None:
        k = self.compared
        self.compared += 1
        equal = r.data == c.data or (self.tolerance_V > 0
                                     and commands_equal_within(self.core, r.data, c.data, self.tolerance_V))
        if self.on_pair is not None:
            self.on_pair(r, c, equal)
        if not equal:
            self._mismatch(k, r, c)

    def _mismatch(self, k: int, r: Recorded | None, c: Computed | None) -> None:
        self.mismatches += 1
        if self.first is None:
            self.first = self._describe(k, r, c)

    def summary(self) -> dict[str, Any]:
        """The counts and the first mismatch; the commands one side has and the other not count as mismatches."""
        k = self.compared + self.unpaired
        for r in self._recorded:
            self._mismatch(k, r, None)
            k += 1
        for c in self._computed:
            self._mismatch(k, None, Computed(*c))
            k += 1
        self._recorded.clear()
        self._computed.clear()
        return {"commands_recorded": self.n_recorded, "commands_computed": self.n_computed,
                "commands_compared": self.compared, "mismatches": self.mismatches, "first_mismatch": self.first,
                "tolerance_V": self.tolerance_V}

    def _describe(self, k: int, r: Recorded | None, c: Computed | None) -> dict[str, Any]:
        core = self.core
        out: dict[str, Any] = {"command_index": k}
        if r is None:
            out["reason"] = "the replayed core computed a command the trace does not have"
        elif c is None:
            out["reason"] = "the trace has a command the replayed core did not compute"
        else:
            out["reason"] = "payload differs"
        if r is not None:
            out.update({"frame_index": r.index, "position": f"{self.unit} {r.position}", "time_s": r.time_s - self.t0,
                        "expected": {**decoded_command(core, r.data), "data": r.data.hex()}})
        else:
            out.update({"frame_index": None, "position": None, "expected": None, "time_s": c.time_s - self.t0})
        if c is not None:
            out["computed"] = {**decoded_command(core, c.data), "data": c.data.hex()}
            out["computed_by"] = c.source
            if c.trigger_index is not None:
                out["trigger_frame_index"] = c.trigger_index
                out["trigger_position"] = f"{self.unit} {c.trigger_position}"
            if c.t_control_s is not None:
                out["t_control_s"] = c.t_control_s
        else:
            out["computed"] = None
        if r is not None and c is not None:
            e, c2 = out["expected"], out["computed"]
            if "error" not in e and "error" not in c2:
                out["difference_V"] = _command_V(core, c2) - _command_V(core, e)
        return out
