"""The plant emulator on the bus: the VCCS, its valve amplifier and its sensors, as CAN nodes.

Frame and signal names below are those of ``dbc/vccs.dbc``; which frames they
are on another bus is the config's signal map (:mod:`hil.codec.signals`).

One concept per class:

* :class:`PlantCore` - the physics on emulator time (seconds since instant 0):
  plant (ode3 sub-steps), valve amplifier and sensor model.  No bus, no clock;
  commands come in with their arrival time and apply from the first sub-step
  that starts at or after it (lazy integration: a period is integrated when
  its end is reached, with the valve state valid in each sub-step).
* :class:`LatencyTracker` - sample-to-command latency: when each
  EncoderPosition frame was sent, keyed by its alive counter, and a histogram
  of the time until a valid ValveCommand echoed that counter.
* :class:`BusLink` - the frames: encodes and sends CylinderPressures,
  EncoderPosition and ValveStatus, receives and decodes ValveCommand and
  ControllerStatus, counts what went over the bus.
* :class:`RealtimeLoop` - absolute 1 ms deadlines on ``time.perf_counter_ns``;
  waiting for commands in ``bus.recv(timeout=remaining)`` is the sleep.
* :class:`LockstepLoop` - one period per matching ValveCommand; all emulated
  time is simulated time (steps * period), so runs are reproducible.
* :class:`Emulator` - builds the above from an :class:`EmulatorConfig`, runs
  one mode, writes the summary; with a fault scenario, a
  :class:`~plant_emulator.faults.FaultInjector` hooked into PlantCore.sample
  (sensors, plant) and BusLink (frames) while its faults are active.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import can

from hil.transport.bus import BusError, open_bus
from hil.transport.malformed import MalformedFrame, log_malformed
from hil.codec import Codec
from hil.config import Disturbance
from hil.codec.e2e import AliveCounter
from hil.jit import array
from hil.metrics import DurationHistogram
from hil.realtime import restore_scheduler
from hil.codec.binding import SignalBinding
from hil.codec.signals import SignalMap
from plant_emulator.config import EmulatorConfig, check_signal_map
from plant_emulator.faults import FaultInjector, Scenario
from plant_emulator.physics.plant import Plant
from plant_emulator.physics.sensors import SensorModel
from plant_emulator.physics.valve import ValveAmp

__all__ = ["PlantCore", "LatencyTracker", "BusLink", "Received", "RealtimeLoop", "LockstepLoop",
           "RunStats", "Emulator", "StartupTimeout"]

log = logging.getLogger(__name__)

Clock = Callable[[], int]


class StartupTimeout(RuntimeError):
    """Lock-step: no ControllerStatus frame arrived within ``startup_wait_s``."""


# ---------------------------------------------------------------------- physics

class PlantCore:
    """Plant, valve amplifier and sensors, advanced one encoder period at a time.

    Time ``t_s`` is emulator time in seconds since instant 0: instant k is at
    ``k * period_s``.  :meth:`command` queues a command with its arrival time;
    :meth:`advance` integrates the next period sub-step by sub-step and applies
    each queued command from the first sub-step whose start time is >= its
    arrival time (a command arriving after the last sub-step of the period has
    started waits for the next period).  The valve amplifier sees the same
    times, so its command watchdog runs on emulator time.
    """

    def __init__(self, cfg: EmulatorConfig, disturbance: Disturbance | None = None) -> None:
        self.cfg = cfg
        self.disturbance = cfg.disturbance if disturbance is None else disturbance
        d = self.disturbance
        # f(t) = 0 (case 1) is no disturbance at all: the same numbers, 12 sin() calls per period less
        self.plant = Plant(cfg.plant, disturbance=d)
        self.valve = ValveAmp(cfg.valve)
        self.sensors = SensorModel(cfg.sensor_model_config())
        self.period_s = cfg.emulator.encoder_period_s
        self.substep_s = self.plant.substep_s
        self.substeps_per_period = cfg.steps_per_period * cfg.plant.substeps
        self._n_sub = cfg.plant.substeps
        self._inputs = array([0.0] * self._n_sub)  # valve output of each sub-step of the plant step being collected
        self.steps = 0
        self.valve_timeouts = 0
        self._pending: deque[tuple[float, bool, float]] = deque()
        #: a plant_emulator.faults.FaultInjector (FaultInjector.attach sets it), or None: no faults, no cost
        self.faults: Any = None

    @property
    def t_s(self) -> float:
        """Emulator time of the current instant: ``steps * period_s``."""
        return self.steps * self.period_s

    def command(self, t_s: float, enable: bool, u_V: float) -> None:
        """A valid ValveCommand that arrived at emulator time ``t_s`` (applied by :meth:`advance`)."""
        self._pending.append((t_s, enable, u_V))

    def advance(self) -> None:
        """Integrate one period: each sub-step with the valve output valid at its start."""
        pending, valve, update = self._pending, self.valve, self.valve.update
        h, n_sub, inputs, plant = self.substep_s, self._n_sub, self._inputs, self.plant
        t0 = self.t_s
        timed_out = valve.timed_out
        for j in range(self.substeps_per_period):
            s = t0 + j * h
            while pending and pending[0][0] <= s:
                t_cmd, enable, u = pending.popleft()
                if enable:
                    valve.command(u, t_cmd)
                else:
                    valve.disable(t_cmd)
                timed_out = valve.timed_out
            # the valve does not depend on the plant state: collect a step's inputs, integrate them at once
            inputs[j % n_sub] = update(s, h)
            if j % n_sub == n_sub - 1:
                plant.step_with_inputs(inputs)
            if valve.timed_out != timed_out:
                timed_out = not timed_out
                if timed_out:
                    self.valve_timeouts += 1
                    log.debug("valve command timeout at t = %.4f s", s)
        self.steps += 1

    def sample(self) -> tuple[float, float, float]:
        """What the sensors read now: (x in m, p1 in Pa, p2 in Pa), through the injected faults if any."""
        faults = self.faults
        if faults is None:
            return self.sensors.sample(self.plant.state)
        return faults.sample(self.steps, self.sensors.sample(self.plant.state))

    def zero_valve(self) -> None:
        """Shutdown: disable the amplifier (spool target 0) and drop queued commands."""
        self._pending.clear()
        self.valve.disable(self.t_s)

    def final_state(self) -> dict[str, float]:
        p = self.plant
        return {"x_m": p.x_m, "v_m_s": p.v_m_s, "p1_Pa": p.p1_Pa, "p2_Pa": p.p2_Pa, "spool_V": self.valve.spool_V}


# ---------------------------------------------------------------------- latency

class LatencyTracker:
    """Sample-to-command latency over the bus, from the EncoderCounterEcho of each ValveCommand.

    :meth:`sent` stores the send time of the EncoderPosition frame with alive
    counter c (one slot per counter value); :meth:`answered` records
    ``now - sent[c]`` for the first valid command echoing c, in a
    :class:`~hil.metrics.DurationHistogram` of 1 us bins up to ``histogram_us``
    (constant memory however long the run).
    """

    def __init__(self, slots: int = 16, histogram_us: int = 100_000) -> None:
        self._sent_ns: list[int | None] = [None] * slots
        self._answered = [True] * slots
        self._latency = DurationHistogram(max_us=histogram_us)

    @property
    def n(self) -> int:
        return self._latency.n

    def sent(self, counter: int, t_ns: int) -> None:
        self._sent_ns[counter] = t_ns
        self._answered[counter] = False

    def answered(self, echo: int, t_ns: int) -> bool:
        """A valid command echoing ``echo`` arrived at ``t_ns``; True when it was recorded."""
        if not 0 <= echo < len(self._sent_ns) or self._answered[echo]:
            return False
        sent = self._sent_ns[echo]
        if sent is None:
            return False
        self._answered[echo] = True
        self._latency.record(max(t_ns - sent, 0) * 1e-9)
        return True

    def summary(self) -> dict[str, Any]:
        """p50, p99, p99.9, max, mean in us and n; the figures are null (JSON) without samples."""
        s = self._latency.summary()
        return s if s["n"] else {**dict.fromkeys(s, None), "n": 0}


# -------------------------------------------------------------------------- bus

@dataclass(frozen=True, slots=True)
class Received:
    """An accepted frame: message name, physical signals, perf_counter_ns when recv returned it."""

    name: str
    signals: Mapping[str, float]
    t_ns: int


class BusLink:
    """The emulator's frames on one bus: what it sends, what it receives, and the counts of both.

    Which frames and signals, and their units, come from the signal map
    (:mod:`hil.codec.signals`), read once here into keys, factors and one reusable
    dict of values per frame.  Physical values are clamped to the DBC range
    before encoding (the codec refuses out-of-range values).  A command frame
    the codec rejects (CRC, alive counter, ...) is what the amplifier reports
    as CommandInvalid (until the next valve status frame) and counts in
    CommandsRejected.

    The encoder frame's sequence number (:attr:`encoder_counter`) is its alive
    counter on the wire: filled by the codec when it is the message's E2E
    counter, else by this class; with no counter in the map, a count kept
    here (mod 16) that never goes on the bus.  A command answers the encoder
    frame its echo names; without an echo in the map, the newest one.
    """

    def __init__(self, codec: Codec, bus: can.BusABC, signals: SignalMap, *, clock: Clock = time.perf_counter_ns,
                 stop: threading.Event | None = None, recorder: Any = None) -> None:
        self.codec = codec
        self.bus = bus
        #: a hil.trace.recorder.TraceRecorder (or None): every frame sent (tx) and received (rx), a queue put each
        self.recorder = recorder
        self.clock = clock
        self.stop = stop
        b = self.binding = SignalBinding(signals, codec)
        self.encoder_message, self.command_message = b.encoder_message, b.command_message
        self.status_message = b.status_message      # the controller's, received
        self.valve_message = b.valve_message        # the amplifier's, sent (None: not on this bus)
        tx = [*b.pressure_messages, self.encoder_message] + ([self.valve_message] if self.valve_message else [])
        self.sent: dict[str, int] = dict.fromkeys(tx, 0)
        self.commands_rejected = 0
        #: False while a late real-time loop catches up: the instants it passes are built (counters advance)
        #: but not sent, as frames lost on the wire; counted by message in :attr:`unpublished`
        self.publishing = True
        self.unpublished: dict[str, int] = dict.fromkeys(tx, 0)
        self.malformed = 0  # received units that were no CAN frame (hil.transport.malformed.MalformedFrame)
        self._queue_empty = False  # the last receive found nothing queued (or the bus failed): drain() ends
        self.command_invalid = False
        #: sequence number (alive counter) of the last encoder frame sent (None before the first)
        self.encoder_counter: int | None = None
        self._cmd_key = codec.key(self.command_message)
        self._limits = {name: {s.name: codec.signal_range(name, s.name) for s in codec.message(name).signals}
                        for name in tx}
        # encoder frame: position, fixed status flags, the counter (codec, here, or off the wire)
        self._position = b.position
        flags = ((b.position_valid, 1), (b.position_referenced, 1), (b.sensor_error, 0))
        self._encoder_values: dict[str, float] = {key: value for key, value in flags if key is not None}
        self._codec_counter = b.counter_is_e2e
        self._counter_key = None if b.counter_is_e2e else b.encoder_counter
        modulus = b.counter_modulus or 16
        self._sequence = AliveCounter(modulus=modulus)
        self.latency = LatencyTracker(slots=modulus)
        # pressure frames: (message, its reusable values, its chambers as (signal, 0 = p1 / 1 = p2, scale, offset))
        self._pressure_plans = tuple(
            (name, {ch.valid: 1 for ch in chambers if ch.valid is not None},
             tuple((ch.signal, ch.index, ch.scale, ch.offset) for ch in chambers))
            for name, chambers in b.pressure_frames.items())
        # valve status frame: the spool feedback (signal, scale, offset) and the flags' signals (None: not in the map)
        self._feedback = b.spool_feedback[1] if b.spool_feedback else None
        self._timeout = b.command_timeout.signal if b.command_timeout else None
        self._invalid, self._saturated, self._disabled = b.command_invalid, b.saturated, b.disabled
        self._rejected, self._rejected_modulus = b.commands_rejected, b.commands_rejected_modulus
        self._valve_values: dict[str, float] = {}
        # command frame: (valve signal, scale, offset), enable and echo signals (None: not in the map)
        self._command = b.valve_V
        self._enable, self._echo = b.enable, b.encoder_counter_echo
        #: set by a FaultInjector while a frame fault is active: hook(msg, transmit) sends what it decides
        self.frame_hook: Callable[[can.Message, Callable[[can.Message], None]], None] | None = None
        #: set by a FaultInjector: observer(received) of every accepted frame received
        self.observer: Callable[[Received], None] | None = None
        self.signals = signals

    @staticmethod
    def receive_filters(codec: Codec, signals: SignalMap) -> list[tuple[int, bool]]:
        """(arbitration ID, extended) of exactly the frames the emulator reads: the command and the status."""
        return SignalBinding(signals, codec).emulator_receives

    def _clamped(self, name: str, signals: dict[str, float]) -> dict[str, float]:
        limits = self._limits[name]
        for key, value in signals.items():
            lo, hi = limits[key]
            if not value >= lo:          # also NaN
                signals[key] = lo
            elif value > hi:
                signals[key] = hi
        return signals

    def _out(self, name: str, msg: can.Message) -> None:
        """Send frame ``msg`` of message ``name`` and count it, or count it unpublished (catching up)."""
        if not self.publishing:
            self.unpublished[name] += 1
            return
        self._send(msg)
        self.sent[name] += 1

    def _send(self, msg: can.Message) -> None:
        hook = self.frame_hook
        if hook is None:
            self.transmit(msg)
        else:
            hook(msg, self.transmit)

    def transmit(self, msg: can.Message) -> None:
        """Put one frame on the bus (and in the recording); the frame hook's way out."""
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            raise BusError(f"cannot send on the CAN bus: {exc}") from exc
        if self.recorder is not None:
            self.recorder.tx(msg)

    # ------------------------------------------------------------------ send

    def send_pressures(self, p1_Pa: float, p2_Pa: float) -> None:
        """The pressure frame(s): both chambers in one message, or one message each."""
        for name, values, chambers in self._pressure_plans:
            for key, i, scale, offset in chambers:
                values[key] = ((p2_Pa if i else p1_Pa) - offset) / scale
            self._out(name, self.codec.encode(name, self._clamped(name, values)))

    def send_encoder(self, x_m: float) -> int:
        """Send the encoder frame; returns its sequence number (what a command answering it echoes)."""
        name, values = self.encoder_message, self._encoder_values
        key, scale, offset = self._position
        values[key] = (x_m - offset) / scale
        if not self._codec_counter:
            counter = self._sequence.next()
            if self._counter_key is not None:
                values[self._counter_key] = counter
        msg = self.codec.encode(name, self._clamped(name, values))
        if self._codec_counter:
            counter = self.codec.sent_counter(msg)
        if self.publishing:  # a frame built while catching up is never answered: no latency slot for it
            self.latency.sent(counter, self.clock())
        self._out(name, msg)
        self.encoder_counter = counter
        return counter

    def send_status(self, valve: ValveAmp) -> None:
        """The valve amplifier's status frame (nothing where the map has none)."""
        name = self.valve_message
        if name is None:
            return
        values = self._valve_values
        if self._feedback is not None:
            key, scale, offset = self._feedback
            values[key] = (valve.spool_V - offset) / scale
        for key, flag in ((self._timeout, valve.timed_out), (self._invalid, self.command_invalid),
                          (self._saturated, valve.saturated), (self._disabled, not valve.enabled)):
            if key is not None:
                values[key] = int(flag)
        if self._rejected is not None:
            values[self._rejected] = self.commands_rejected % self._rejected_modulus
        self._out(name, self.codec.encode(name, self._clamped(name, values)))
        self.command_invalid = False

    # --------------------------------------------------------------- receive

    def receive(self, timeout_s: float) -> Received | None:
        """Wait up to ``timeout_s`` for one frame; the accepted frame, or None (timeout, rejected, signal)."""
        try:
            msg = self.bus.recv(timeout=timeout_s if timeout_s > 0.0 else 0.0)
        except InterruptedError:
            return None
        except MalformedFrame as exc:  # garbage on an IP transport: counted and dropped, the bus works
            self.malformed += 1
            log_malformed(log, self.malformed, exc)
            return None
        except (can.CanError, OSError) as exc:
            if self.stop is not None and self.stop.is_set():
                self._queue_empty = True
                return None  # a signal ended the wait
            raise BusError(f"cannot receive from the CAN bus: {exc}") from exc
        if msg is None:
            self._queue_empty = True
            return None
        t_ns = self.clock()
        if self.recorder is not None:
            self.recorder.rx(msg)
        decoded = self.codec.decode(msg)
        if decoded is None:
            if (msg.arbitration_id, bool(msg.is_extended_id)) == self._cmd_key:
                self.commands_rejected += 1
                self.command_invalid = True
            return None
        name, signals = decoded
        if name == self.command_message:
            echo = self.echo(signals)
            self.latency.answered(self.encoder_counter if echo is None else echo, t_ns)
        rx = Received(name, signals, t_ns)
        if self.observer is not None:
            self.observer(rx)
        return rx

    def drain(self, max_frames: int = 10_000) -> int:
        """Read the frames already queued when the loop stopped, without waiting; how many were read.

        A controller that stopped just before this emulator left its last
        frames (the disable, its final status) in the receive queue; read,
        recorded and counted as any other, so that the summary's received
        counts are what the controller sent even when this process was
        starved of CPU at the end.  They no longer move the plant.
        """
        self._queue_empty = False
        read = 0
        while read < max_frames:
            self.receive(0.0)
            if self._queue_empty:
                break
            read += 1
        return read

    def command(self, rx: Received) -> tuple[bool, float]:
        """(enable, u in V) of a received command frame (enabled when the map has no enable signal)."""
        sig = rx.signals
        key, scale, offset = self._command
        return (self._enable is None or sig[self._enable] >= 0.5), float(sig[key] * scale + offset)

    def echo(self, signals: Mapping[str, float]) -> int | None:
        """The encoder sequence number a command answers; None without an echo in the map (the newest)."""
        return int(signals[self._echo]) if self._echo is not None else None

    # --------------------------------------------------------------- summary

    def frame_counts(self) -> dict[str, Any]:
        rx = (self.command_message, self.status_message)
        received = {n: self.codec.accepted.get(n, 0) for n in rx if n is not None}
        received.update({n: c for n, c in self.codec.accepted.items() if c and n not in received})
        return {"sent": dict(self.sent), "received": received,
                "unpublished": {n: c for n, c in self.unpublished.items() if c},
                "rejected": self.codec.rejected_counts()
                | ({"unknown/malformed": self.malformed} if self.malformed else {})}


# ------------------------------------------------------------------------ loops

@dataclass
class RunStats:
    """What a loop counts besides frames."""

    stale_commands: int = 0
    resends: int = 0
    late_periods: int = 0
    max_lateness_ns: int = 0
    stalls: int = 0  # wake-ups a period or more late (real time), each caught up


class RealtimeLoop:
    """Absolute deadlines every ``encoder_period_s`` on the monotonic clock.

    At each deadline the period that just ended is integrated with the
    commands that arrived in it, then the new instant is published
    (CylinderPressures, EncoderPosition, ValveStatus when due).  Between
    deadlines ``bus.recv(timeout=remaining)`` waits for commands; that is the
    only sleep.  If the loop wakes more than a period late (its host did not
    run it: a stall), every missed period is integrated (a real plant does not
    stop), the frames of the instants it passed are built but not sent (their
    alive counters advance, as for frames lost on the wire: the daemon sees a
    counter step of the periods skipped, what a rig shows after lost frames),
    only the newest instant is published, and the unpublished instants count
    as late_periods.
    """

    def __init__(self, core: PlantCore, link: BusLink, stop: threading.Event, *,
                 duration_s: float | None = None, clock: Clock = time.perf_counter_ns) -> None:
        self.core, self.link, self.stop, self.clock = core, link, stop, clock
        self.duration_s = duration_s
        self.stats = RunStats()
        timing = core.cfg.emulator
        self._pressure_every = timing.pressure_every
        self._status_every = timing.status_every
        self.t0_ns: int | None = None

    def _publish(self) -> None:
        core, link = self.core, self.link
        k = core.steps
        x, p1, p2 = core.sample()
        if k % self._pressure_every == 0:
            link.send_pressures(p1, p2)
        link.send_encoder(x)
        if k % self._status_every == 0:
            link.send_status(core.valve)

    def run(self) -> RunStats:
        core, link, stop, clock, stats = self.core, self.link, self.stop, self.clock, self.stats
        period_ns = round(core.period_s * 1e9)
        duration_ns = None if self.duration_s is None else round(self.duration_s * 1e9)
        t0 = self.t0_ns = clock()
        self._publish()
        deadline = t0 + period_ns
        while not stop.is_set():
            now = clock()
            if now < deadline:
                rx = link.receive((deadline - now) * 1e-9)
                if rx is not None and rx.name == link.command_message:
                    enable, u = link.command(rx)
                    core.command((rx.t_ns - t0) * 1e-9, enable, u)
                continue
            late = now - deadline
            behind = late // period_ns           # further deadlines that passed meanwhile
            if behind:
                link.publishing = False
                try:
                    for _ in range(behind):
                        core.advance()
                        self._publish()
                finally:
                    link.publishing = True
                stats.late_periods += behind
                stats.stalls += 1
                log.debug("%d period(s) late at t = %.3f s", behind, core.t_s)
            core.advance()
            if late > stats.max_lateness_ns:
                stats.max_lateness_ns = late
            self._publish()
            deadline = t0 + (core.steps + 1) * period_ns
            if duration_ns is not None and now - t0 >= duration_ns:
                break
        return stats


class LockstepLoop:
    """One period per matching ValveCommand; emulated time is simulated time.

    1. Wait (wall time, up to ``startup_wait_s``) for a ControllerStatus frame,
       then publish instant 0.
    2. A ValveCommand whose EncoderCounterEcho is the counter of the last
       EncoderPosition sent is applied at the current instant (Enable 1:
       command, 0: disable), the plant advances exactly one period, and the new
       instant is published: ValveStatus when due (every status_period of
       simulated time), CylinderPressures (when due), EncoderPosition.  Any
       other echo is a stale command: ignored and counted.  Where the signal
       map has no echo, every command matches (the daemon sends one per
       encoder frame; a stale one cannot be told apart).
    3. No matching command within ``lockstep_resend_s`` of wall time: the
       current instant is published again (same values, new counters) and
       counted as a resend.
    """

    #: longest single wait in recv, so that a stop request is seen promptly
    WAIT_SLICE_S = 0.05

    def __init__(self, core: PlantCore, link: BusLink, stop: threading.Event, *,
                 duration_s: float | None = None, clock: Clock = time.perf_counter_ns) -> None:
        self.core, self.link, self.stop, self.clock = core, link, stop, clock
        timing = core.cfg.emulator
        self.target_steps = None if duration_s is None else max(0, math.ceil(duration_s / core.period_s - 1e-9))
        self.stats = RunStats()
        self._pressure_every = timing.pressure_every
        self._status_every = timing.status_every
        self._resend_ns = round(timing.lockstep_resend_s * 1e9)
        self._startup_ns = round(timing.startup_wait_s * 1e9)
        self._sample: tuple[float, float, float] | None = None
        self.controller_seen = False

    def _wait_for_controller(self) -> bool:
        """True once a ControllerStatus arrived; False when stopped; StartupTimeout after startup_wait_s."""
        clock, link = self.clock, self.link
        give_up = clock() + self._startup_ns
        log.info("lock-step: waiting up to %g s for a %s frame", self.core.cfg.emulator.startup_wait_s,
                 link.status_message)
        while not self.stop.is_set():
            left = give_up - clock()
            if left <= 0:
                raise StartupTimeout(
                    f"lock-step: no {link.status_message} frame from a controller within "
                    f"{self.core.cfg.emulator.startup_wait_s:g} s (emulator.startup_wait_s); is `hil run` "
                    f"running on the same bus?")
            rx = link.receive(min(left * 1e-9, self.WAIT_SLICE_S))
            if rx is not None and rx.name == link.status_message:
                self.controller_seen = True
                log.info("lock-step: controller seen, publishing instant 0")
                return True
        return False

    def _publish(self) -> None:
        core, link = self.core, self.link
        k = core.steps
        self._sample = x, p1, p2 = core.sample()
        if k % self._status_every == 0:
            link.send_status(core.valve)
        if k % self._pressure_every == 0:
            link.send_pressures(p1, p2)
        link.send_encoder(x)

    def _republish(self) -> None:
        x, p1, p2 = self._sample
        self.link.send_pressures(p1, p2)
        self.link.send_encoder(x)

    def run(self) -> RunStats:
        core, link, stop, clock, stats = self.core, self.link, self.stop, self.clock, self.stats
        if self.target_steps == 0 or not self._wait_for_controller():
            return stats
        self._publish()
        last_pub = clock()
        while not stop.is_set() and (self.target_steps is None or core.steps < self.target_steps):
            now = clock()
            resend_at = last_pub + self._resend_ns
            if now >= resend_at:
                stats.resends += 1
                log.warning("lock-step: no matching %s for %g s, publishing instant %d again",
                            link.command_message, self._resend_ns * 1e-9, core.steps)
                self._republish()
                last_pub = clock()
                continue
            rx = link.receive(min((resend_at - now) * 1e-9, self.WAIT_SLICE_S))
            if rx is None or rx.name != link.command_message:
                continue
            enable, u = link.command(rx)
            echo = link.echo(rx.signals)
            if echo is not None and echo != link.encoder_counter:
                stats.stale_commands += 1
                if not enable:  # a disable is honoured whatever instant it answers (safe state first)
                    core.command(core.t_s, False, 0.0)
                continue
            core.command(core.t_s, enable, u)
            core.advance()
            self._publish()
            last_pub = clock()
        return stats


# --------------------------------------------------------------------- emulator

class Emulator:
    """The emulator process's work: physics, bus and one loop, and the summary of the run.

    ``bus``: an open ``can.BusABC`` to use (then the caller shuts it down); by
    default the bus is opened from ``cfg.bus`` with receive filters for
    exactly ValveCommand and ControllerStatus, and shut down at the end.
    ``recorder``: a :class:`hil.trace.recorder.TraceRecorder` that gets every
    frame sent and received (the caller closes it after :meth:`run`).
    ``faults``: a scenario to inject (:mod:`plant_emulator.faults`); its
    injections and the controller's answer go into the summary's ``faults``.
    """

    def __init__(self, cfg: EmulatorConfig, *, disturbance: Disturbance | None = None,
                 bus: can.BusABC | None = None, codec: Codec | None = None,
                 stop: threading.Event | None = None, recorder: Any = None, faults: Scenario | None = None) -> None:
        self.cfg = cfg
        self.mode = "lockstep" if cfg.lockstep else "realtime"
        self.stop = stop or threading.Event()
        self.codec = codec or cfg.make_codec()
        check_signal_map(cfg, self.codec)
        self.core = PlantCore(cfg, disturbance)
        self.injector = None if faults is None else FaultInjector(
            faults, codec=self.codec, signals=cfg.signals, period_s=self.core.period_s, seed=cfg.seed,
            full_scale_Pa=cfg.sensors.pressure_full_scale_Pa)
        self._own_bus = bus is None
        self.bus = open_bus(cfg.bus, BusLink.receive_filters(self.codec, cfg.signals)) if bus is None else bus
        self.link = BusLink(self.codec, self.bus, cfg.signals, stop=self.stop, recorder=recorder)
        if self.injector is not None:
            self.injector.attach(self.core, self.link)
        self.loop: RealtimeLoop | LockstepLoop | None = None
        self.summary: dict[str, Any] | None = None
        self.realtime: dict[str, object] = {}  # what hil.realtime granted (the CLI applies it), for the summary

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Run until stopped (``stop.set()``) or ``duration_s`` (simulated in lock-step, wall in real time).

        Returns the summary; raises StartupTimeout (lock-step, no controller) or
        BusError.  The valve is zeroed and the bus shut down in every case.
        """
        loop_cls = LockstepLoop if self.cfg.lockstep else RealtimeLoop
        self.loop = loop = loop_cls(self.core, self.link, self.stop, duration_s=duration_s)
        log.info("%s emulator on %s, period %g s%s", self.mode, self.cfg.bus, self.core.period_s,
                 f", for {duration_s:g} s" if duration_s is not None else "")
        wall0, cpu0 = time.perf_counter(), time.process_time()
        drained = 0
        try:
            loop.run()
            drained = self.link.drain()
        finally:
            restore_scheduler()
            wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
            final = self.core.final_state()
            self._shutdown()
            self.summary = self._summary(wall_s, cpu_s, final, drained)
        log.info("stopped after %d steps (%.3f s simulated, %.3f s wall, %.1f %% CPU)",
                 self.core.steps, self.core.t_s, wall_s, self.summary["cpu_pct"])
        return self.summary

    def _shutdown(self) -> None:
        self.core.zero_valve()
        try:
            if self.link.sent[self.link.encoder_message]:
                self.link.send_status(self.core.valve)   # tell the controller the amplifier is off
        except BusError as exc:
            log.debug("final ValveStatus not sent: %s", exc)
        if self._own_bus:
            try:
                self.bus.shutdown()
            except Exception as exc:  # noqa: BLE001 - shutting down, nothing left to do about it
                log.debug("bus shutdown: %s", exc)

    def _summary(self, wall_s: float, cpu_s: float, final_state: dict[str, float], drained: int) -> dict[str, Any]:
        stats = self.loop.stats if self.loop is not None else RunStats()
        return {
            "role": "emulator",
            "mode": self.mode,
            "steps": self.core.steps,
            "sim_time_s": round(self.core.t_s, 9),
            "wall_s": round(wall_s, 6),
            "cpu_s": round(cpu_s, 6),
            "cpu_pct": round(100.0 * cpu_s / wall_s, 2) if wall_s > 0 else 0.0,
            "frames": self.link.frame_counts(),
            "frames_read_at_stop": drained,  # queued when the loop stopped (BusLink.drain), in frames' counts
            "stale_commands": stats.stale_commands,
            "resends": stats.resends,
            "late_periods": stats.late_periods,
            "stalls": {"count": stats.stalls, "longest_ms": round(stats.max_lateness_ns * 1e-6, 3) if stats.stalls else None},
            "max_lateness_us": round(stats.max_lateness_ns / 1000.0, 1),
            "valve_timeouts": self.core.valve_timeouts,
            "e2e_latency_us": self.link.latency.summary(),
            "final_state": final_state,
            "realtime": self.realtime,
            "faults": self.injector.summary() if self.injector is not None else None,
        }
