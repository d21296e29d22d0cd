"""The fault injector: applies a scenario's entries to the emulator's physics and frames at their instants.

Cost when nothing is active: :meth:`FaultInjector.sample` is called once per published instant and returns
after one integer comparison until the next scheduled change; the frame hook of
:class:`~plant_emulator.link.BusLink` is installed only while a frame fault is active.
"""
from __future__ import annotations

import logging
import math
import os
import random
import signal
from collections import deque
from collections.abc import Callable
from typing import Any

import can

from hil.codec.binding import SignalBinding
from hil.codec.codec import FD_LENGTHS
from hil.schema import ConfigError
from plant_emulator.faults.scenario import (
    CounterRepeat, CounterSkip, CrcCorrupt, Delay, Duplicate, EncoderJump, EncoderNoise, EncoderStuck, Exit,
    FaultEntry, FrameFault, LoadStep, PressureHigh, PressureLow, PressureNoise, PressureStuck, Reorder, SENSOR_FAULTS,
    Scenario, SensorHealth, Silence, SupplyDrop, UnknownIdFlood, ValveStuck, WrongDlc,
)

__all__ = ["FaultInjector"]

log = logging.getLogger(__name__)


Transmit = Callable[[can.Message], None]


class _Active:
    """One entry while it acts: its schedule, frames left, and its state (held frames, stuck value)."""

    __slots__ = ("entry", "record", "end_step", "left", "frame_id", "value", "held", "owed")

    def __init__(self, entry: FaultEntry, record: dict[str, Any], end_step: int | None, frame_id: int | None) -> None:
        self.entry, self.record, self.end_step, self.frame_id = entry, record, end_step, frame_id
        self.left = getattr(entry, "count", None)
        self.value: float | None = getattr(entry, "value_m", getattr(entry, "value_Pa", None))  # stuck sensors
        self.held: deque[tuple[int, can.Message]] = deque()
        self.owed = 0.0  # flood: frames due but not yet sent (fractions carry over)


class FaultInjector:
    """Applies a :class:`Scenario` to one emulator: its plant core (sensors, plant, valve) and its bus link.

    :meth:`attach` hooks it in; from then on :meth:`sample` (called by
    ``PlantCore.sample`` once per published instant k) starts and ends the
    entries and alters the sensor readings, the frame hook alters the frames,
    and :meth:`observe` watches what the controller answers (the first zero or
    disabled ValveCommand after the first injection, the first non-zero
    FaultCode in ControllerStatus), all on the link's monotonic clock.
    """

    def __init__(self, scenario: Scenario, *, codec: Any, signals: Any, period_s: float, seed: int,
                 full_scale_Pa: float, closed_loop_clock: bool = True) -> None:
        for i, entry in enumerate(scenario.entries):
            if isinstance(entry, UnknownIdFlood) and codec.name_of(entry.arbitration_id) != "unknown":
                raise ConfigError(scenario.source, f"faults[{i}].arbitration_id",
                                  "an 11-bit ID that is not in the DBC", hex(entry.arbitration_id))
        status = signals.status
        self._fault_code = status.fault_code if status is not None else None  # None: this DBC has none
        fault_code = self._fault_code
        choices = (codec.message(fault_code.message).get_signal_by_name(fault_code.signal).choices or {}
                   if fault_code is not None else {})
        self._fault_names = {int(k): str(v) for k, v in choices.items()}
        sent = set(signals.pressure_messages) | {signals.encoder_message} | (
            {signals.valve_message} if signals.valve_message else set())
        for i, entry in enumerate(scenario.entries):
            if isinstance(entry, FrameFault) and entry.frame not in sent:
                raise ConfigError(scenario.source, f"faults[{i}].frame",
                                  f"a frame the emulator sends ({', '.join(sorted(sent))})", entry.frame)
        health = {(name, h.signal) for name, checks in SignalBinding(signals, codec).health.items() for h in checks}
        for i, entry in enumerate(scenario.entries):
            if isinstance(entry, SensorHealth) and (entry.frame, entry.signal) not in health:
                raise ConfigError(scenario.source, f"faults[{i}].signal",
                                  "a status signal of the signal map's health section (" +
                                  (", ".join(f"{m}.{sig}" for m, sig in sorted(health)) or "it has none") + ")",
                                  f"{entry.frame}.{entry.signal}")
        for i, entry in enumerate(scenario.entries):
            needs = ("alive counter" if isinstance(entry, (CounterRepeat, CounterSkip)) and
                     not codec.has_counter(entry.frame) else
                     "E2E CRC" if isinstance(entry, CrcCorrupt) and not codec.has_crc(entry.frame) else None)
            if needs is not None:
                raise ConfigError(scenario.source, f"faults[{i}].fault",
                                  f"a fault the frame can carry: {entry.frame} has no {needs} in the signal map's "
                                  f"e2e section", entry.fault)
        for i, entry in enumerate(scenario.entries):
            if isinstance(entry, PressureStuck) and entry.value_Pa is not None and entry.value_Pa > full_scale_Pa:
                raise ConfigError(scenario.source, f"faults[{i}].value_Pa",
                                  f"a reading within the transducer's 0..{full_scale_Pa:g} Pa", entry.value_Pa)
        self.scenario = scenario
        self.period_s = period_s
        self.full_scale_Pa = full_scale_Pa
        self._rng = random.Random(seed)
        order = sorted(range(len(scenario.entries)), key=lambda i: scenario.entries[i].at_s)
        self._pending = deque((self._step_of(scenario.entries[i].at_s), i) for i in order)
        #: the emulator instant from which ``at_s`` counts: the one the first enabled command answered (None:
        #: not yet; nothing is scheduled before), or 0 without the closed-loop clock
        self.origin_step: int | None = None
        self._active: list[_Active] = []
        self._frame: list[_Active] = []    # active frame faults (the link's hook runs while there are any)
        self._instant: list[_Active] = []  # active sensor faults and floods (run once per instant)
        self._next_step = math.inf
        if not closed_loop_clock:
            self._start_clock(0)
        self.injected: list[dict[str, Any]] = []
        self.first_injection_ns: int | None = None
        self.first_injection_step: int | None = None
        self.first_zero_command_ns: int | None = None
        self.first_zero_command_step: int | None = None
        self.first_status_fault: dict[str, Any] | None = None
        self.core: Any = None
        self.link: Any = None

    def _step_of(self, t_s: float) -> int:
        return max(0, math.ceil(t_s / self.period_s - 1e-9))

    def _start_clock(self, k: int) -> None:
        """The schedule's t = 0 is emulator instant k: every pending entry moves there."""
        self.origin_step = k
        self._pending = deque((step + k, i) for step, i in self._pending)
        self._next_step = self._pending[0][0] if self._pending else math.inf
        if self.scenario.entries:
            log.info("fault schedule starts at t = %.3f s (emulator time): the controller's first enabled command",
                     k * self.period_s)

    def attach(self, core: Any, link: Any) -> None:
        """Hook into a PlantCore (plant_emulator.physics.core) and a BusLink (plant_emulator.link)."""
        u_max = core.valve.config.u_max_V
        for i, entry in enumerate(self.scenario.entries):
            if isinstance(entry, ValveStuck) and entry.value_V is not None and abs(entry.value_V) > u_max:
                raise ConfigError(self.scenario.source, f"faults[{i}].value_V",
                                  f"a spool signal within +-{u_max:g} V (valve.u_max_V)", entry.value_V)
        self.core, self.link = core, link
        core.faults = self
        link.observer = self.observe
        self._supply_Pa = core.plant.supply_pressure_Pa
        self._load_offset_N = core.plant.load_offset_N

    # ---------------------------------------------------------- schedule
    def sample(self, k: int, reading: tuple[float, float, float]) -> tuple[float, float, float]:
        """Instant k's sensor reading (x m, p1 Pa, p2 Pa), altered by the active sensor faults."""
        if k >= self._next_step:
            self._advance(k)
        if not self._instant:
            return reading
        x, p1, p2 = reading
        for a in self._instant:
            e = a.entry
            if isinstance(e, EncoderStuck):
                if a.value is None:
                    a.value = x
                x = a.value
            elif isinstance(e, EncoderJump):
                x += e.offset_m
            elif isinstance(e, EncoderNoise):
                x += self._rng.gauss(0.0, e.std_m)
            elif isinstance(e, PressureNoise):
                p1 = min(max(p1 + self._rng.gauss(0.0, e.std_Pa), 0.0), self.full_scale_Pa)
                p2 = min(max(p2 + self._rng.gauss(0.0, e.std_Pa), 0.0), self.full_scale_Pa)
            elif isinstance(e, (PressureLow, PressureHigh, PressureStuck)):
                if isinstance(e, PressureStuck):
                    if a.value is None:
                        a.value = p1 if e.sensor == "p1" else p2
                    value = a.value
                else:
                    value = 0.0 if isinstance(e, PressureLow) else self.full_scale_Pa
                p1, p2 = (value, p2) if e.sensor == "p1" else (p1, value)
            else:  # UnknownIdFlood
                self._flood(a)
        return x, p1, p2

    def _advance(self, k: int) -> None:
        for a in [a for a in self._active if a.end_step is not None and a.end_step <= k]:
            self._end(a, k)
        while self._pending and self._pending[0][0] <= k:
            _, i = self._pending.popleft()
            self._start(self.scenario.entries[i], k)
        due = [a.end_step for a in self._active if a.end_step is not None]
        if self._pending:
            due.append(self._pending[0][0])
        self._next_step = min(due, default=math.inf)

    def _start(self, e: FaultEntry, k: int) -> None:
        t_ns = self.link.clock()
        if self.first_injection_ns is None:
            self.first_injection_ns, self.first_injection_step = t_ns, k
        record = {"fault": e.fault, **e.params(), "at_s": e.at_s, "duration_s": e.duration_s,
                  "t_emulator_s": round(k * self.period_s, 9),
                  "t_closed_loop_s": round((k - self.origin_step) * self.period_s, 9), "t_monotonic_s": t_ns * 1e-9,
                  "ended_t_emulator_s": None}
        self.injected.append(record)
        log.warning("fault injected at t = %.3f s: %s %s", k * self.period_s, e.fault, e.params() or "")
        if isinstance(e, Exit):
            for handler in logging.getLogger().handlers:
                handler.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        end = None if e.duration_s is None else k + max(1, round(e.duration_s / self.period_s))
        frame_id = self.link.codec.frame_id(e.frame) if isinstance(e, FrameFault) else None
        a = _Active(e, record, end, frame_id)
        self._active.append(a)
        plant = self.core.plant
        if isinstance(e, SupplyDrop):
            plant.set_supply_pressure(self._supply_Pa * e.fraction)
        elif isinstance(e, LoadStep):
            plant.set_load_offset(self._load_offset_N + e.force_N)
        elif isinstance(e, ValveStuck):
            self.core.valve.hold(True, at_V=e.value_V)
        elif isinstance(e, SensorHealth):
            self.link.set_health(e.frame, e.signal, e.value)
        elif isinstance(e, (FrameFault, Silence)):
            self._frame.append(a)
            self.link.frame_hook = self._on_frame
        elif isinstance(e, (*SENSOR_FAULTS, UnknownIdFlood)):
            self._instant.append(a)

    def _end(self, a: _Active, k: int) -> None:
        e = a.entry
        self._active.remove(a)
        a.record["ended_t_emulator_s"] = round(k * self.period_s, 9)
        log.warning("fault ended at t = %.3f s: %s", k * self.period_s, e.fault)
        plant = self.core.plant
        if isinstance(e, SupplyDrop):
            plant.set_supply_pressure(self._supply_Pa)
        elif isinstance(e, LoadStep):
            plant.set_load_offset(self._load_offset_N)
        elif isinstance(e, ValveStuck):
            self.core.valve.hold(False)
        elif isinstance(e, SensorHealth):
            self.link.set_health(e.frame, e.signal, None)
        elif a in self._frame:
            self._frame.remove(a)
            if not self._frame:
                self.link.frame_hook = None
            while a.held:  # delayed or reordered frames still owed go out now, in order
                self.link.transmit(a.held.popleft()[1])
        elif a in self._instant:
            self._instant.remove(a)

    # ------------------------------------------------------------- frames
    def _on_frame(self, msg: can.Message, transmit: Transmit) -> None:
        """The link's send hook while a frame fault is active: the first matching fault alters ``msg``."""
        k = self.core.steps
        for a in self._frame:
            if a.frame_id is not None and a.frame_id != msg.arbitration_id:
                continue
            e = a.entry
            if isinstance(e, Delay):
                a.held.append((k + e.periods, msg))
                while a.held and a.held[0][0] <= k:
                    transmit(a.held.popleft()[1])
            elif isinstance(e, Duplicate):
                transmit(msg)
                transmit(msg)
            elif isinstance(e, Reorder):
                if a.held:
                    transmit(msg)
                    transmit(a.held.popleft()[1])
                else:
                    a.held.append((k, msg))
            elif isinstance(e, (CrcCorrupt, CounterRepeat, CounterSkip, WrongDlc)):
                transmit(self._mangled(a, msg))
            # Drop, Silence: nothing goes out
            if a.left is not None:
                a.left -= 1
                if a.left <= 0:
                    self._end(a, k)
            return
        transmit(msg)

    def _mangled(self, a: _Active, msg: can.Message) -> can.Message:
        e, data = a.entry, bytearray(msg.data)
        if isinstance(e, CrcCorrupt):
            data[self.link.codec.crc_byte(self.link.codec.name_of(msg.arbitration_id, msg.is_extended_id))] ^= 0xFF
        elif isinstance(e, WrongDlc):  # the last byte cut; a CAN FD frame to the next length it can have
            data = data[:-1] if not msg.is_fd else data[:max(n for n in FD_LENGTHS if n < len(data))]
        else:  # the alive counter where the message's E2E profile has it, with the CRC that goes with it
            codec = self.link.codec
            counter = codec.counter_in(msg)
            if isinstance(e, CounterRepeat):  # stuck at the value of the frame before the fault
                if a.value is None:
                    a.value = counter - 1
                new = int(a.value)
            else:                              # each frame one value further ahead: it advances by 2
                a.value = 1 if a.value is None else a.value + 1
                new = counter + int(a.value)
            data = codec.resealed(msg, new)   # the counter modulo its modulus
        return can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                           dlc=len(data), data=data, is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch, is_rx=False)

    def _flood(self, a: _Active) -> None:
        e = a.entry
        a.owed += e.rate_hz * self.period_s
        while a.owed >= 1.0:
            a.owed -= 1.0
            self.link.transmit(can.Message(arbitration_id=e.arbitration_id, is_extended_id=False, dlc=8,
                                           data=bytes(8), is_rx=False))

    # -------------------------------------------------------------- watch
    def observe(self, rx: Any) -> None:
        """An accepted frame from the controller (a plant_emulator.link.Received): note the first zero
        or disabled command and the first fault code, through the signal map."""
        link, t_ns = self.link, rx.t_ns
        if self.origin_step is None:
            if rx.name == link.command_message and link.command_of(rx)[0]:
                self._start_clock(self.core.steps)
            return
        if self.first_injection_ns is None:
            return
        if rx.name == link.command_message:
            enabled, u_V = link.command_of(rx)
            if self.first_zero_command_ns is None and (not enabled or u_V == 0.0):
                self.first_zero_command_ns, self.first_zero_command_step = t_ns, self.core.steps
        elif self._fault_code is not None and rx.name == self._fault_code.message and self.first_status_fault is None:
            code = int(rx.signals[self._fault_code.signal])
            if code:
                self.first_status_fault = {"code": self._fault_names.get(code, str(code)), "t_monotonic_s": t_ns * 1e-9,
                                           "after_injection_ms": round((t_ns - self.first_injection_ns) * 1e-6, 3)}

    def summary(self) -> dict[str, Any]:
        """The injections in order, and the controller's answer as the emulator saw it."""
        zero, step = self.first_zero_command_ns, self.first_zero_command_step
        return {"scenario": self.scenario.source, "injected": self.injected,
                # emulator time of the schedule's t = 0 (None: no enabled command came, nothing was injected)
                "clock_origin_t_emulator_s": None if self.origin_step is None
                else round(self.origin_step * self.period_s, 9),
                # monotonic (wall) time, and emulator time (periods: deterministic in lock-step)
                "zero_command_after_ms": None if zero is None else round((zero - self.first_injection_ns) * 1e-6, 3),
                "zero_command_after_sim_ms": None if step is None
                else round((step - self.first_injection_step) * self.period_s * 1e3, 6),
                "status_fault": self.first_status_fault}
