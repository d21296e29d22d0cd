"""What a passive node learns from the bus (`hil monitor`): newest signals, frame timing, rejected frames.

Receive-only by construction: a :class:`BusWatch` gets frames handed in and has
no bus to send on, so it works beside a running daemon and changes nothing.
It decodes with its own :class:`~hil.codec.Codec`, so the E2E counter checks
count the gaps as this node sees them.  Frame timing uses each frame's
receive timestamp (kernel time on socketcan and udp_multicast) over a sliding
window of the newest ``window`` frames per message.

Reference = EncoderPosition.Position - ControllerStatus.TrackingError (the
daemon sends measured minus reference); both are the newest values, so the
reference shown is as old as the older of the two frames.
"""
from __future__ import annotations

from collections import deque
from enum import IntEnum
from typing import Any

import can
import numpy as np

from hil.codec import Codec
from hil.daemon.lifecycle import FaultCode, State

ENCODER, PRESSURES, VALVE_STATUS = "EncoderPosition", "CylinderPressures", "ValveStatus"
COMMAND, STATUS = "ValveCommand", "ControllerStatus"


class BusWatch:
    """The newest decoded signals of each DBC message, their arrival statistics and the decoder's rejects."""

    def __init__(self, codec: Codec, *, window: int = 2000) -> None:
        self.codec = codec
        self.latest: dict[str, dict[str, float]] = {}
        self.arrivals: dict[str, deque[float]] = {name: deque(maxlen=window) for name in codec.names}
        self.states_seen: list[str] = []   # lifecycle states in the order first seen
        self.faults_seen: list[str] = []   # fault codes in the order first seen

    def feed(self, msg: can.Message) -> None:
        """One received frame: decoded (or counted as rejected by the codec) and timed."""
        decoded = self.codec.decode(msg)
        if decoded is None:
            return
        name, sig = decoded
        self.latest[name] = sig
        self.arrivals[name].append(msg.timestamp)
        if name == STATUS:
            _note(self.states_seen, _enum_name(State, sig["LifecycleState"]))
            if sig["FaultCode"]:
                _note(self.faults_seen, _enum_name(FaultCode, sig["FaultCode"]))

    def snapshot(self) -> dict[str, Any]:
        """Everything known now, JSON-ready (SI values at the edges in mm, bar, V)."""
        enc, prs = self.latest.get(ENCODER), self.latest.get(PRESSURES)
        st, cmd, vs = self.latest.get(STATUS), self.latest.get(COMMAND), self.latest.get(VALVE_STATUS)
        x_mm = None if enc is None else round(enc["Position"] * 1e3, 4)
        e_mm = None if st is None else round(st["TrackingError"] * 1e3, 4)
        return {
            "controller": None if st is None else {
                "state": _enum_name(State, st["LifecycleState"]), "fault": _enum_name(FaultCode, st["FaultCode"]),
                "tracking_error_mm": e_mm, "overruns": int(st["OverrunCount"])},
            "states_seen": list(self.states_seen),
            "faults_seen": list(self.faults_seen),
            "position_mm": x_mm,
            "reference_mm": None if x_mm is None or e_mm is None else round(x_mm - e_mm, 4),
            "encoder": None if enc is None else {"valid": bool(enc["PositionValid"]), "referenced": bool(enc["Referenced"]),
                                                 "sensor_error": bool(enc["SensorError"])},
            "pressures": None if prs is None else {"p1_bar": prs["P1"], "p2_bar": prs["P2"],
                                                   "valid": bool(prs["P1Valid"] and prs["P2Valid"])},
            "command": None if cmd is None else {"spool_V": cmd["SpoolCommand"], "enable": bool(cmd["Enable"])},
            "valve": None if vs is None else {
                "spool_feedback_V": vs["SpoolFeedback"], "command_timeout": bool(vs["CommandTimeout"]),
                "command_invalid": bool(vs["CommandInvalid"]), "saturated": bool(vs["Saturated"]),
                "disabled": bool(vs["Disabled"]), "commands_rejected": int(vs["CommandsRejected"])},
            "frames": {name: self._timing(name) for name in self.codec.names},
            "rejected": {f"{m}/{r}": n for (m, r), n in sorted(self.codec.rejected.items())},
        }

    def _timing(self, name: str) -> dict[str, Any]:
        """Count, rate and inter-arrival percentiles over the window (None where too few frames)."""
        times = self.arrivals[name]
        out: dict[str, Any] = {"count": self.codec.accepted.get(name, 0), "rate_hz": None, "gap_ms": None}
        if len(times) >= 2:
            gaps_ms = np.diff(np.fromiter(times, float, len(times))) * 1e3
            span_s = times[-1] - times[0]
            out["rate_hz"] = round((len(times) - 1) / span_s, 1) if span_s > 0 else None
            p50, p99 = np.percentile(gaps_ms, (50, 99))
            out["gap_ms"] = {"p50": round(float(p50), 3), "p99": round(float(p99), 3),
                             "max": round(float(gaps_ms.max()), 3)}
        return out


def _note(seen: list[str], value: str) -> None:
    if value not in seen:
        seen.append(value)


def _enum_name(enum: type[IntEnum], value: float) -> str:
    """The lower-case name of a DBC value table entry; an unknown value is shown as a number."""
    try:
        return enum(int(value)).name.lower()
    except ValueError:
        return f"unknown ({int(value)})"
