"""The emulator's frames on the bus: pressures, encoder and valve status out; command and controller status in.

Frame and signal names below are those of ``dbc/vccs.dbc``; which frames they are on another bus is
the config's signal map, bound once (:class:`hil.codec.binding.SignalBinding`).

* :class:`BusLink` - encodes and sends CylinderPressures, EncoderPosition and ValveStatus, receives and
  decodes ValveCommand and ControllerStatus, counts what went over the bus.
* :class:`LatencyTracker` - sample-to-command latency: when each EncoderPosition frame was sent, keyed by
  its alive counter, and a histogram of the time until a valid ValveCommand echoed that counter.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import can

from hil.transport.bus import BusError
from hil.transport.malformed import MalformedFrame, log_malformed
from hil.codec import Codec
from hil.codec.e2e import AliveCounter
from hil.metrics import DurationHistogram
from hil.codec.binding import SignalBinding
from hil.codec.signals import SignalMap
from plant_emulator.physics.valve import ValveAmp

__all__ = ["BusLink", "Clock", "LatencyTracker", "Received"]

log = logging.getLogger(__name__)


Clock = Callable[[], int]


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
                 stop: threading.Event | None = None, recorder: Any = None, lockstep: bool = False) -> None:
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
        #: the last frame built of each message, as built (before a fault hook): what lock-step sends again
        self.last_frames: dict[str, can.Message] = {}
        #: lock-step: command frames byte for byte the last accepted one: a lock-step controller answering an
        #: instant sent again retransmits its answer (hil.daemon.core); not decoded twice, never a rejection. In
        #: real time a frame sent again is what the alive counter is for: a repeat, rejected as any amplifier does
        self.lockstep = lockstep
        self.command_retransmissions = 0
        self._last_command_data: bytearray | None = None
        self.malformed = 0  # received units that were no CAN frame (hil.transport.malformed.MalformedFrame)
        self._queue_empty = False  # the last receive found nothing queued (or the bus failed): drain() ends
        self.command_invalid = False
        #: sequence number (alive counter) of the last encoder frame sent (None before the first)
        self.encoder_counter: int | None = None
        #: the last encoder frame put on the bus, as a fault hook left it (its counter may not be encoder_counter)
        self.wire_encoder: can.Message | None = None
        self._cmd_key = codec.key(self.command_message)
        self._encoder_key = codec.key(self.encoder_message)
        self._limits = {name: {s.name: codec.signal_range(name, s.name) for s in codec.message(name).signals}
                        for name in tx}
        # encoder frame: position, fixed status flags, the counter (codec, here, or off the wire)
        self._position = b.position
        flags = ((b.position_valid, 1), (b.position_referenced, 1), (b.sensor_error, 0))
        self._encoder_values: dict[str, float] = {key: value for key, value in flags if key is not None}
        self._encoder_values.update({h.signal: h.healthy for h in b.health.get(self.encoder_message, ())})
        self._codec_counter = b.counter_is_e2e
        self._counter_key = None if b.counter_is_e2e else b.encoder_counter
        modulus = b.counter_modulus or 16
        self._sequence = AliveCounter(modulus=modulus)
        self.latency = LatencyTracker(slots=modulus)
        # pressure frames: (message, its reusable values, its chambers as (signal, 0 = p1 / 1 = p2, scale, offset))
        # a pressure message that is the encoder frame itself (one CAN FD frame) shares its values and goes out
        # with the encoder (send_encoder), not on its own
        self._pressure_plans = tuple(
            (name, self._merged(self._encoder_values if name == self.encoder_message else {}, {
                **{ch.valid: 1 for ch in chambers if ch.valid is not None},
                **{h.signal: h.healthy for h in b.health.get(name, ())}}),
             tuple((ch.signal, ch.index, ch.scale, ch.offset) for ch in chambers))
            for name, chambers in b.pressure_frames.items())
        #: the pressure messages sent on their own (those not riding in the encoder frame)
        self.pressure_frames_apart = tuple(n for n in b.pressure_messages if n != self.encoder_message)
        #: the reusable values of each sensor frame, by message: where a status signal is set (set_health)
        self._sensor_values = {self.encoder_message: self._encoder_values,
                               **{name: values for name, values, _ in self._pressure_plans}}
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
        self.last_frames[name] = msg
        if not self.publishing:
            self.unpublished[name] += 1
            return
        self._send(msg)
        self.sent[name] += 1

    def resend(self, name: str) -> None:
        """Send the last frame of ``name`` again, byte for byte (lock-step asking for the instant's answer again:
        the same alive counter, so a receiver that had it sees a repeat, one that lost it the frame it missed)."""
        self._send(self.last_frames[name])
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
        if (msg.arbitration_id, bool(msg.is_extended_id)) == self._encoder_key and not msg.is_error_frame:
            self.wire_encoder = msg
        if self.recorder is not None:
            self.recorder.tx(msg)

    def wire_counter(self) -> int | None:
        """The counter the last encoder frame on the bus carried (a fault may have changed it: a daemon that
        answers what it received echoes this one); None without one or with no counter in the map."""
        msg = self.wire_encoder
        if msg is None or (not self._codec_counter and self._counter_key is None):
            return None
        if self._codec_counter:
            return self.codec.counter_in(msg)
        try:
            sig = self.codec.message(self.encoder_message).decode(bytes(msg.data), decode_choices=False)
        except Exception:  # noqa: BLE001 - a frame a fault cut short carries no counter
            return None
        return int(sig[self._counter_key]) if self._counter_key in sig else None

    def set_health(self, message: str, signal: str, raw: int | None) -> None:
        """Send ``raw`` in the status signal ``message.signal`` of the map's health section from the next frame
        on (a transducer reporting a fault); None: its healthy value again."""
        check = next(h for h in self.binding.health[message] if h.signal == signal)
        self._sensor_values[message][signal] = check.healthy if raw is None else raw

    # ------------------------------------------------------------------ send

    @staticmethod
    def _merged(into: dict[str, float], values: dict[str, float]) -> dict[str, float]:
        into.update(values)
        return into

    def send_pressures(self, p1_Pa: float, p2_Pa: float) -> None:
        """The pressure frame(s): both chambers in one message, or one message each; in the encoder frame's
        values when they ride in it (sent by the next :meth:`send_encoder`)."""
        for name, values, chambers in self._pressure_plans:
            for key, i, scale, offset in chambers:
                values[key] = ((p2_Pa if i else p1_Pa) - offset) / scale
            if name != self.encoder_message:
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
        self.wire_encoder = None  # this instant's frame, once on the wire (a fault may drop it): not the last one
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
        is_command = (msg.arbitration_id, bool(msg.is_extended_id)) == self._cmd_key
        if is_command and self.lockstep and msg.data == self._last_command_data and not msg.is_error_frame:
            self.command_retransmissions += 1
            return None
        decoded = self.codec.decode(msg)
        if decoded is None:
            if is_command:
                self.commands_rejected += 1
                self.command_invalid = True
            return None
        name, signals = decoded
        if name == self.command_message:
            self._last_command_data = msg.data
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

    def command_of(self, rx: Received) -> tuple[bool, float]:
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
