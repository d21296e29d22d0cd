"""The daemon's read side beside the encoder: the chamber pressures and the valve's spool feedback as the
signal map names them, when they arrived, and what the frames' own status flags say (ros2_control's state
interfaces).  No control here: each method returns the fault its frame shows, and the core latches it."""
from __future__ import annotations

from hil.codec.binding import Chamber, SignalBinding
from hil.daemon.lifecycle import FaultCode
from hil.daemon.supervisor import Fault

__all__ = ["SensorInputs"]


class SensorInputs:
    """The newest pressures (Pa) and spool feedback (V) decoded from their frames, with their arrival times."""

    def __init__(self, binding: SignalBinding) -> None:
        #: {message: its chambers}: the frames that carry a pressure (one chamber or both)
        self.pressure_frames: dict[str, tuple[Chamber, ...]] = binding.pressure_frames
        self.pressure_names = "/".join(self.pressure_frames)  # for a person: "CylinderPressures" or "P1/P2"
        #: {message: its status signals with their rules} (the map's health section)
        self.health_checks = binding.health
        fb = binding.spool_feedback
        self.feedback_message = fb[0] if fb else None
        self._feedback = fb[1] if fb else None
        timeout = binding.command_timeout  # the amplifier's own timeout counts only when it comes with the feedback
        self._valve_timeout = timeout.signal if timeout is not None and fb is not None \
            and timeout.message == fb[0] else None
        self.p1_Pa = self.p2_Pa = 0.0
        #: when both chambers were last fresh (the older of the two arrivals), None before both arrived
        self.pressure_time_s: float | None = None
        self.chamber_time_s: list[float | None] = [None, None]
        self.spool_feedback_V = 0.0
        self.valve_timeouts_seen = 0  # valve status frames reporting the amplifier's own command timeout

    def health(self, name: str, sig: dict[str, float]) -> Fault | None:
        """The status signals of a sensor frame against their rules: the first bad one is a sensor_status
        fault naming frame, signal, raw value and its VAL_ name."""
        for h in self.health_checks.get(name, ()):
            raw = int(sig[h.signal])
            if h.bad(raw):
                return FaultCode.SENSOR_STATUS, h.reason(name, raw)
        return None

    def pressures(self, name: str, chambers: tuple[Chamber, ...], sig: dict[str, float], now_s: float) -> Fault | None:
        """A pressure frame arrived at ``now_s``: its chambers' values in Pa (taken even when flagged invalid:
        the fault says so), and the first chamber flagged invalid as a sensor_status fault."""
        fault = None
        times = self.chamber_time_s
        for i, key, scale, offset, valid in chambers:
            if valid is not None and not sig[valid] and fault is None:
                fault = FaultCode.SENSOR_STATUS, f"{name}: {valid} = 0"
            if i:
                self.p2_Pa = sig[key] * scale + offset
            else:
                self.p1_Pa = sig[key] * scale + offset
            times[i] = now_s
        t1, t2 = times
        if t1 is not None and t2 is not None:
            self.pressure_time_s = t1 if t1 < t2 else t2
        return fault

    def arrival_s(self, name: str) -> float | None:
        """When the last frame of pressure message ``name`` arrived (its first chamber's time), None if never."""
        chambers = self.pressure_frames.get(name)
        return self.chamber_time_s[chambers[0][0]] if chambers else None

    def spool(self, sig: dict[str, float]) -> bool:
        """A valve status frame: the spool feedback in V; True when the amplifier reports that it zeroed the
        spool itself (no command within its own timeout): not a stuck valve, the daemon's own bounds (stale,
        stall) say whether the gap was a fault."""
        key, scale, offset = self._feedback
        self.spool_feedback_V = sig[key] * scale + offset
        if self._valve_timeout is not None and sig[self._valve_timeout]:
            self.valve_timeouts_seen += 1
            return True
        return False
