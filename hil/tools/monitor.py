"""What a passive node learns from the bus (`hil monitor`): newest signals, frame timing, rejected frames.

Receive-only by construction: a :class:`BusWatch` gets frames handed in and has
no bus to send on, so it works beside a running daemon and changes nothing.
It decodes with its own :class:`~hil.codec.Codec`, so the E2E counter checks
count the gaps as this node sees them.  Inter-arrival times use each frame's
receive timestamp (kernel time on socketcan and udp_multicast) over a sliding
window of the newest ``window`` frames per message.  Rate and age use this
node's own clock (``clock``, monotonic): the rate counts the frames of the last
``RATE_WINDOW_S`` and so falls to 0 within that time once frames stop; the
age is the time since a message's last frame, and a message not seen for
``STALE_S`` is stale (rate 0), so a dead bus never looks alive.

Reference = position - the status frame's tracking error (the daemon sends
measured minus reference); both are the newest values, so the reference shown
is as old as the older of the two frames.
"""
from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from enum import IntEnum
from typing import Any

import can

from hil.codec import Codec
from hil.daemon.lifecycle import FaultCode, State
from hil.codec.signals import SignalMap, SignalRef, StatusSignals, ValveSignals
from hil.units import BAR_Pa

__all__ = ["RATE_WINDOW_S", "STALE_S", "BusWatch"]

RATE_WINDOW_S = 1.0   # the rate counts the frames received in this recent window
STALE_S = 1.0         # a message whose last frame is older than this is stale: rate 0



def _all_known(*flags: bool | None) -> bool | None:
    """All the flags the rig reports are set; None when it reports none of them."""
    known = [f for f in flags if f is not None]
    return all(known) if known else None

class BusWatch:
    """The newest decoded signals of each DBC message, their arrival statistics and the decoder's rejects.

    Which message and signal carries what, and in which unit, comes from the signal map
    (``signals:`` of the config, hil.codec.signals), as for the daemon: a rig's DBC needs no other code.
    """

    def __init__(self, codec: Codec, signals: SignalMap, *, window: int = 2000,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.codec, self.signals = codec, signals
        self.clock = clock
        self.latest: dict[str, dict[str, float]] = {}
        self.arrivals: dict[str, deque[float]] = {name: deque(maxlen=window) for name in codec.names}
        self.received: dict[str, deque[float]] = {name: deque(maxlen=window) for name in codec.names}  # our clock
        self.first_received: dict[str, float] = {}
        self.frames_fed = 0                # every frame handed in, rejected ones too
        self.states_seen: list[str] = []   # lifecycle states in the order first seen
        self.faults_seen: list[str] = []   # fault codes in the order first seen
        st = signals.status
        self._state_ref = st.lifecycle_state if st is not None else None
        self._fault_ref = st.fault_code if st is not None else None

    def feed(self, msg: can.Message) -> None:
        """One received frame: decoded (or counted as rejected by the codec) and timed."""
        self.frames_fed += 1
        decoded = self.codec.decode(msg)
        if decoded is None:
            return
        name, sig = decoded
        now = self.clock()
        self.latest[name] = sig
        self.arrivals[name].append(msg.timestamp)
        self.received[name].append(now)
        self.first_received.setdefault(name, now)
        state, fault = self._state_ref, self._fault_ref
        if state is not None and name == state.message:
            _note(self.states_seen, _enum_name(State, sig[state.signal]))
        if fault is not None and name == fault.message and sig[fault.signal]:
            _note(self.faults_seen, _enum_name(FaultCode, sig[fault.signal]))

    def _si(self, ref: SignalRef | None) -> float | None:
        """The newest value of a map entry in SI units; None when not mapped or not seen yet."""
        if ref is None:
            return None
        sig = self.latest.get(ref.message)
        return None if sig is None else ref.to_si(sig[ref.signal])

    def _flag(self, ref: SignalRef | None) -> bool | None:
        """A flag's newest value; None when the map has no such signal (the rig does not report it) or none seen."""
        value = self._si(ref)
        return None if value is None else bool(value)

    def snapshot(self) -> dict[str, Any]:
        """Everything known now, JSON-ready (SI values at the edges in mm, bar, V)."""
        m, si, flag = self.signals, self._si, self._flag
        sen, cmd = m.sensors, m.command
        st = m.status or StatusSignals()
        vs = m.valve or ValveSignals()
        seen = self.latest
        x = si(sen.position_m)
        e = si(st.tracking_error_m)
        state = si(st.lifecycle_state)
        x_mm = None if x is None else round(x * 1e3, 4)
        e_mm = None if e is None else round(e * 1e3, 4)
        p1, p2 = si(sen.p1_Pa), si(sen.p2_Pa)
        u = si(cmd.valve_V)
        valve_seen = m.valve_message is not None and m.valve_message in seen
        overruns = si(st.overrun_count)
        return {
            "controller": None if state is None else {
                "state": _enum_name(State, state), "fault": _enum_name(FaultCode, si(st.fault_code) or 0),
                "tracking_error_mm": e_mm, "overruns": None if overruns is None else int(overruns)},
            "states_seen": list(self.states_seen),
            "faults_seen": list(self.faults_seen),
            "position_mm": x_mm,
            "reference_mm": None if x_mm is None or e_mm is None else round(x_mm - e_mm, 4),
            "encoder": None if x is None else {"valid": flag(sen.position_valid),
                                               "referenced": flag(sen.position_referenced),
                                               "sensor_error": flag(sen.sensor_error)},
            "pressures": None if p1 is None or p2 is None else {
                "p1_bar": p1 / BAR_Pa, "p2_bar": p2 / BAR_Pa, "valid": _all_known(flag(sen.p1_valid),
                                                                           flag(sen.p2_valid))},
            "command": None if u is None else {"spool_V": u, "enable": flag(cmd.enable)},
            "valve": None if not valve_seen else {
                "spool_feedback_V": si(vs.spool_feedback_V), "command_timeout": flag(vs.command_timeout),
                "command_invalid": flag(vs.command_invalid), "saturated": flag(vs.saturated),
                "disabled": flag(vs.disabled),
                "commands_rejected": None if vs.commands_rejected is None else int(si(vs.commands_rejected))},
            "frames_received": self.frames_fed,
            "frames": {name: self._timing(name, self.clock()) for name in self.codec.names},
            "rejected": self.codec.rejected_counts(),
        }

    def _timing(self, name: str, now: float) -> dict[str, Any]:
        """Count, recent rate, age of the last frame and inter-arrival percentiles (None where too few frames).

        ``rate_hz``: frames of the last RATE_WINDOW_S per second (over the time since the first frame when
        the message began less than that ago); 0 and ``stale`` once the last frame is older than STALE_S.
        """
        times, local = self.arrivals[name], self.received[name]
        out: dict[str, Any] = {"count": self.codec.accepted.get(name, 0), "rate_hz": None, "age_ms": None,
                               "stale": None, "gap_ms": None}
        if local:
            age_s = max(0.0, now - local[-1])
            out["age_ms"] = round(age_s * 1e3, 1)
            out["stale"] = age_s > STALE_S
            out["rate_hz"] = 0.0 if out["stale"] else self._rate(name, now)
        if len(times) >= 2:
            import numpy as np  # here, not at import: `hil` loads every subcommand, and the daemon needs no numpy
            gaps_ms = np.diff(np.fromiter(times, float, len(times))) * 1e3
            p50, p99 = np.percentile(gaps_ms, (50, 99))
            out["gap_ms"] = {"p50": round(float(p50), 3), "p99": round(float(p99), 3),
                             "max": round(float(gaps_ms.max()), 3)}
        return out

    def _rate(self, name: str, now: float) -> float | None:
        local = self.received[name]
        since = now - RATE_WINDOW_S
        recent = 0
        for t in reversed(local):
            if t <= since:
                break
            recent += 1
        oldest = local[-recent] if recent else None
        if recent == len(local) and (self.first_received[name] > since or len(local) == local.maxlen):
            # the message began (or the window holds every frame seen) less than RATE_WINDOW_S ago
            span = now - oldest
            return round((recent - 1) / span, 1) if recent >= 2 and span > 0 else None
        return round(recent / RATE_WINDOW_S, 1)


def _note(seen: list[str], value: str) -> None:
    if value not in seen:
        seen.append(value)


def _enum_name(enum: type[IntEnum], value: float) -> str:
    """The lower-case name of a DBC value table entry; an unknown value is shown as a number."""
    try:
        return enum(int(value)).name.lower()
    except ValueError:
        return f"unknown ({int(value)})"
