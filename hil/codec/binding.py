"""The signal map bound to a codec: each quantity as the plain keys and factors both sides' per-frame paths use.

The daemon (:class:`hil.daemon.core.DaemonCore`) and the emulator's bus link
(:class:`plant_emulator.link.BusLink`) read and write the same named quantities
from opposite ends of the bus.  Both take them from one :class:`SignalBinding`, made
once from the map and the codec, so a change of the map's shape is made here alone.
"""
from __future__ import annotations

from typing import NamedTuple

from hil.codec.codec import Codec
from hil.codec.signals import HealthRule, SignalMap, SignalRef

__all__ = ["Chamber", "HealthCheck", "Scaled", "SignalBinding"]


class Scaled(NamedTuple):
    """A signal carrying an SI quantity: SI = scale * (DBC physical value) + offset."""

    signal: str
    scale: float
    offset: float


class Chamber(NamedTuple):
    """One chamber pressure in its frame: which chamber (0 = cap side p1, 1 = rod side p2), its signal, its valid flag."""

    index: int
    signal: str
    scale: float
    offset: float
    valid: str | None


class HealthCheck(NamedTuple):
    """A sensor frame's status signal bound: healthy raw values (or None) or fault bits, and the names of values."""

    signal: str
    ok: frozenset[int] | None     # healthy raw values; None: fault_mask decides
    fault_mask: int
    healthy: int                  # what a healthy sensor sends (the emulator's value)
    names: dict[int, str]         # VAL_ names of the raw values (may be empty)
    rule: str                     # the rule, for a person: "healthy when 0 (OK)", "fault bits 0x0c"

    def bad(self, raw: int) -> bool:
        return raw not in self.ok if self.ok is not None else bool(raw & self.fault_mask)

    def reason(self, message: str, raw: int) -> str:
        """The fault message of a bad reading."""
        name = self.names.get(raw)
        return f"{message}.{self.signal} = {raw}{f' ({name})' if name else ''}: {self.rule}"


def _health(rule: HealthRule, codec: Codec) -> HealthCheck:
    choices = codec.message(rule.message).get_signal_by_name(rule.signal).choices or {}
    names = {int(k): str(v) for k, v in choices.items()}
    by_name = {v: k for k, v in names.items()}
    if rule.fault_mask is not None:
        return HealthCheck(rule.signal, None, rule.fault_mask, 0, names, f"fault bits {rule.fault_mask:#04x}")
    ok = [v if isinstance(v, int) else by_name[v] for v in rule.ok_values]
    shown = ", ".join(f"{v} ({names[v]})" if v in names else str(v) for v in ok)
    return HealthCheck(rule.signal, frozenset(ok), 0, ok[0], names, f"healthy when {shown}")


def _scaled(ref: SignalRef) -> Scaled:
    return Scaled(ref.signal, ref.scale, ref.offset)


def _name(ref: SignalRef | None) -> str | None:
    return ref.signal if ref is not None else None


class SignalBinding:
    """Which frame and signal carries each quantity, with its factors, and the frames' (ID, extended) keys.

    Flags, counters and states (``*_valid``, ``enable``, ``lifecycle_state``, ...) are signal names, None
    where the map has no such signal; quantities with units are :class:`Scaled`.
    """

    def __init__(self, smap: SignalMap, codec: Codec) -> None:
        self.map = smap
        s, c, v, st = smap.sensors, smap.command, smap.valve, smap.status
        self.encoder_message, self.command_message = smap.encoder_message, smap.command_message
        self.pressure_messages = smap.pressure_messages
        self.valve_message, self.status_message = smap.valve_message, smap.status_message
        # encoder frame
        self.position = _scaled(s.position_m)
        self.position_valid, self.position_referenced = _name(s.position_valid), _name(s.position_referenced)
        self.sensor_error, self.encoder_counter = _name(s.sensor_error), _name(s.encoder_counter)
        self.counter_modulus = smap.counter_modulus(codec)
        e2e = smap.e2e.get(self.encoder_message)
        #: the encoder's sequence counter is its E2E alive counter (the codec fills and checks it)
        self.counter_is_e2e = self.encoder_counter is not None and e2e is not None and e2e.counter == self.encoder_counter
        # pressure frames, each with its chambers
        chambers: dict[str, list[Chamber]] = {name: [] for name in self.pressure_messages}
        for i, (p, valid) in enumerate(((s.p1_Pa, s.p1_valid), (s.p2_Pa, s.p2_valid))):
            chambers[p.message].append(Chamber(i, p.signal, p.scale, p.offset, _name(valid)))
        self.pressure_frames: dict[str, tuple[Chamber, ...]] = {name: tuple(ch) for name, ch in chambers.items()}
        #: the status signals of each sensor frame with their rules (the map's health section)
        health: dict[str, list[HealthCheck]] = {}
        for rule in smap.health:
            health.setdefault(rule.message, []).append(_health(rule, codec))
        self.health: dict[str, tuple[HealthCheck, ...]] = {name: tuple(h) for name, h in health.items()}
        # command frame
        self.valve_V = _scaled(c.valve_V)
        self.enable, self.encoder_counter_echo = _name(c.enable), _name(c.encoder_counter_echo)
        # valve amplifier's status frame
        fb = v.spool_feedback_V if v else None
        self.spool_feedback: tuple[str, Scaled] | None = (fb.message, _scaled(fb)) if fb else None
        self.command_timeout = v.command_timeout if v else None   # a SignalRef: the daemon checks its message
        self.command_invalid, self.saturated, self.disabled, self.commands_rejected = (
            _name(getattr(v, k)) if v else None for k in ("command_invalid", "saturated", "disabled", "commands_rejected"))
        self.commands_rejected_modulus = int(self.signal_range(codec, v.commands_rejected)[1]) + 1 \
            if v and v.commands_rejected else 1
        # controller's status frame
        self.lifecycle_state = _name(st.lifecycle_state) if st else None
        self.fault_code = _name(st.fault_code) if st else None
        self.tracking_error = st.tracking_error_m if st else None
        self.tracking_error_range_m = self.signal_range(codec, self.tracking_error) if self.tracking_error else None
        self.overrun_count = _name(st.overrun_count) if st else None
        self.overrun_max = int(self.signal_range(codec, st.overrun_count)[1]) if st and st.overrun_count else None
        # frame keys
        sensors = [self.encoder_message, *self.pressure_messages]
        self.sensor_keys = {codec.key(n) for n in sensors}
        #: what the daemon reads: the sensor frames and the valve's status
        self.daemon_receives = [codec.key(n) for n in sensors + ([self.valve_message] if self.valve_message else [])]
        #: what the emulator reads: the command and the controller's status
        self.emulator_receives = [codec.key(n) for n in (self.command_message, self.status_message) if n is not None]

    @staticmethod
    def signal_range(codec: Codec, ref: SignalRef) -> tuple[float, float]:
        """What ``ref``'s signal can carry, in SI (low, high): the codec's own physical limits, mapped."""
        a, b = (ref.to_si(x) for x in codec.signal_range(ref.message, ref.signal))
        return (a, b) if a <= b else (b, a)
