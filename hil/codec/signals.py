"""The signal map: which DBC message and signal carries each quantity the daemon and the emulator exchange.

Why: a rig's DBC may differ from ``dbc/vccs.dbc`` in every way (IDs, names,
byte order, scaling, units, E2E); the map makes that a YAML change.  Both
processes read the same map (``signals:`` in their config file: a YAML file
relative to the config file, or an inline mapping), so the emulator encodes
the sensor frames that the daemon decodes and decodes the command it encodes.

Conversion (one rule for every entry)::

    SI value = scale * DBC physical value + offset      (scale default 1, offset 0)

so a DBC position in encoder counts of 0.5 um with zero at -0.32 m takes
``scale: 5.0e-7, offset: -0.32`` (m), a pressure in bar ``scale: 1.0e5`` (Pa),
in MPa ``scale: 1.0e6``, in 16-bit ADC counts of a 4-20 mA transducer a
Pa/count ``scale`` and an ``offset`` (Pa at count 0), a valve command in
percent of full spool ``scale: 0.1`` (V, 100 % = 10 V), in mA V/mA.  Flags
and counts (valid bits, counters, lifecycle state) are used as they are.

Sections (each entry ``{message: NAME, signal: NAME, scale: S, offset: O}``):

``sensors`` (rig -> daemon)
    ``position_m``, ``p1_Pa``, ``p2_Pa`` required; ``position_valid``,
    ``sensor_error``, ``position_referenced``, ``encoder_counter``,
    ``p1_valid``, ``p2_valid`` optional.  The position entries share one
    message (the encoder frame, one control step each); p1 and p2 may sit in
    one message or in two.  Without ``encoder_counter`` every encoder frame is
    one period.
``command`` (daemon -> valve amplifier), one message
    ``valve_V`` required; ``enable`` and ``encoder_counter_echo`` optional.
    The echo (the counter of the encoder frame a command answers) lets the
    emulator match commands in lock-step and measure sample -> command
    latency; without it a command answers the newest encoder frame.
``valve`` (amplifier -> daemon), optional, one message
    ``spool_feedback_V``, ``command_timeout``, ``command_invalid``,
    ``saturated``, ``disabled``, ``commands_rejected``, all optional.
``status`` (daemon -> anyone), optional, one message
    ``lifecycle_state``, ``fault_code``, ``tracking_error_m``,
    ``overrun_count``, all optional.  Lock-step needs it: the emulator starts
    when it sees this message (checked at the emulator's start-up).
``health``, optional
    a list of status signals of the sensor frames, each with its rule:
    ``{message, signal, ok: 0}`` (healthy at that raw value), ``ok: [0, 1]``
    or ``ok: OK`` (a VAL_ name of the DBC), or ``fault_mask: 0x0C`` (each set
    bit a fault).  Any other reading is a ``sensor_status`` fault naming the
    frame, the signal, the raw value and its VAL_ name.  The emulator sends the
    healthy value (the first ``ok``, or 0).
``e2e``
    message name -> its E2E profile (:mod:`hil.codec.e2e`): ``{crc: NAME,
    counter: NAME}`` (CRC-8 and alive counter), ``{counter: NAME}`` (the
    counter alone: the sender fills it, the receiver rejects a repeat or a
    skip) or ``{crc: NAME}`` (the CRC alone); the CRC fills one whole byte,
    any byte of the frame; ``algorithm: crc8_sae_j1850`` (default) or
    ``crc8h2f``; ``data_id: 0x1234`` (16 bits in the CRC instead of the
    arbitration ID).  Every message not named has E2E off.

Checked once at start-up (:meth:`SignalMap.check`): every named message and
signal exists in the DBC (else a :class:`~hil.schema.ConfigError` naming the
key and listing what the DBC has), each section's entries share their
message, each frame has one sender (the daemon's command and status frames
are no sensor or valve frame, and not each other), one signal carries one
quantity, the counter and its echo are unsigned integers that fit each other.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Iterable
from typing import Any

import cantools

from hil.codec.codec import Codec
from hil.codec.e2e import CRC8_ALGORITHMS, E2EProfile
from hil.schema import NOTHING, ConfigError, Raw, between, build, check, load_yaml
from hil.resources import CONFIG_DIR

__all__ = ["SignalRef", "E2ESignals", "HealthRule", "SensorSignals", "CommandSignals", "ValveSignals", "StatusSignals",
           "SignalMap", "load_signal_map", "map_names", "MAP_DIR"]

_NONZERO = ("a non-zero number", lambda v: v != 0)

#: Entries used as they are on the wire (flags, counters, states): no scale or offset in the map.
AS_IS = frozenset({"position_valid", "sensor_error", "position_referenced", "encoder_counter", "p1_valid", "p2_valid",
                   "enable", "encoder_counter_echo", "command_timeout", "command_invalid", "saturated", "disabled",
                   "commands_rejected", "lifecycle_state", "fault_code", "overrun_count"})


@dataclass(frozen=True)
class SignalRef:
    """One quantity on the bus: SI value = scale * (DBC physical value) + offset."""

    message: str
    signal: str
    scale: float = check(_NONZERO, default=1.0)
    offset: float = 0.0

    def to_si(self, dbc_value: float) -> float:
        return self.scale * dbc_value + self.offset

    def to_dbc(self, si_value: float) -> float:
        return (si_value - self.offset) / self.scale


@dataclass(frozen=True)
class E2ESignals:
    """One E2E-protected message's profile: its alive counter and CRC-8 signals (either may be left out: a
    rig's frame with a counter alone still has its repeats and losses caught, one with a CRC alone its
    corruption), the CRC's algorithm and its Data ID (default: the arbitration ID)."""

    counter: str | None = None
    crc: str | None = None
    algorithm: str = check(("one of " + ", ".join(CRC8_ALGORITHMS), lambda v: v in CRC8_ALGORITHMS),
                           default="crc8_sae_j1850")
    data_id: int | None = check(between(0, 0xFFFF), default=None)

    def validate(self) -> Iterable[tuple[str, str, Any]]:
        if self.counter is None and self.crc is None:
            yield "counter", "an alive counter signal, a CRC signal or both", NOTHING

    @property
    def profile(self) -> E2EProfile:
        return E2EProfile(self.crc, self.counter, self.algorithm, self.data_id)


@dataclass(frozen=True)
class HealthRule:
    """A status signal of a sensor frame and the rule that says it is healthy: ``ok``, the raw value (or the DBC
    VAL_ name) or a list of those that mean healthy, or ``fault_mask``, the bits that each mean a fault.  Any
    other reading is a ``sensor_status`` fault that names the frame, the signal, the raw value and its name."""

    message: str
    signal: str
    ok: Any = None                 # int | str | list of them (checked in validate)
    fault_mask: int | None = check(("a mask > 0", lambda v: v > 0), default=None)

    def validate(self) -> Iterable[tuple[str, str, Any]]:
        if (self.ok is None) == (self.fault_mask is None):
            yield "ok", "either ok (the healthy raw value, VAL_ name, or a list of them) or fault_mask", \
                Raw("both" if self.ok is not None else "neither")
        values = self.ok if isinstance(self.ok, list) else [self.ok] if self.ok is not None else []
        if isinstance(self.ok, list) and not values:
            yield "ok", "at least one healthy value", self.ok
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, str)):
                yield "ok", "raw integers or VAL_ names of the signal", v

    @property
    def ok_values(self) -> tuple[int | str, ...]:
        return tuple(self.ok) if isinstance(self.ok, list) else (self.ok,) if self.ok is not None else ()


@dataclass(frozen=True)
class SensorSignals:
    """Encoder and chamber pressures: what the daemon reads every period."""

    position_m: SignalRef
    p1_Pa: SignalRef
    p2_Pa: SignalRef
    position_valid: SignalRef | None = None
    sensor_error: SignalRef | None = None
    position_referenced: SignalRef | None = None
    encoder_counter: SignalRef | None = None
    p1_valid: SignalRef | None = None
    p2_valid: SignalRef | None = None


@dataclass(frozen=True)
class CommandSignals:
    """The valve command frame the daemon sends every period."""

    valve_V: SignalRef
    enable: SignalRef | None = None
    encoder_counter_echo: SignalRef | None = None


@dataclass(frozen=True)
class ValveSignals:
    """The valve amplifier's feedback frame."""

    spool_feedback_V: SignalRef | None = None
    command_timeout: SignalRef | None = None
    command_invalid: SignalRef | None = None
    saturated: SignalRef | None = None
    disabled: SignalRef | None = None
    commands_rejected: SignalRef | None = None


@dataclass(frozen=True)
class StatusSignals:
    """The controller's status frame: lifecycle, fault and loop diagnostics."""

    lifecycle_state: SignalRef | None = None
    fault_code: SignalRef | None = None
    tracking_error_m: SignalRef | None = None
    overrun_count: SignalRef | None = None


def _refs(section: Any) -> dict[str, SignalRef]:
    """The entries of a section that are set, by field name."""
    if section is None:
        return {}
    return {f.name: getattr(section, f.name) for f in dataclasses.fields(section)
            if getattr(section, f.name) is not None}


@dataclass(frozen=True)
class SignalMap:
    """The whole map (see the module docstring).

    ``source`` (the file it came from) and ``key`` (its place in that file,
    "" for a file of its own) are set by :func:`load_signal_map`, for errors.
    """

    sensors: SensorSignals
    command: CommandSignals
    valve: ValveSignals | None = None
    status: StatusSignals | None = None
    e2e: dict[str, E2ESignals] = dataclasses.field(default_factory=dict)
    health: tuple[HealthRule, ...] = ()
    source: str = dataclasses.field(default="", init=False, compare=False)
    key: str = dataclasses.field(default="", init=False, compare=False)

    # ------------------------------------------------------------ messages
    @property
    def encoder_message(self) -> str:
        return self.sensors.position_m.message

    @property
    def pressure_messages(self) -> tuple[str, ...]:
        """The message(s) carrying p1 and p2: one, or two when each chamber has its own."""
        return tuple(dict.fromkeys((self.sensors.p1_Pa.message, self.sensors.p2_Pa.message)))

    @property
    def command_message(self) -> str:
        return self.command.valve_V.message

    @property
    def valve_message(self) -> str | None:
        refs = _refs(self.valve)
        return next(iter(refs.values())).message if refs else None

    @property
    def status_message(self) -> str | None:
        refs = _refs(self.status)
        return next(iter(refs.values())).message if refs else None

    def codec_e2e(self, message_names: Iterable[str]) -> dict[str, bool | E2EProfile]:
        """The ``e2e`` argument of :class:`hil.codec.Codec`: the messages of ``e2e`` on, every other one off."""
        out: dict[str, bool | E2EProfile] = dict.fromkeys(message_names, False)
        out.update({name: e.profile for name, e in self.e2e.items()})
        return out

    def make_codec(self, dbc_path: str | Path, *, max_counter_delta: int = 1) -> Codec:
        """The codec of ``dbc_path`` with this map's E2E settings (the map checked against the DBC first);
        ``max_counter_delta``: the receiver's AUTOSAR MaxDeltaCounter."""
        db = cantools.database.load_file(str(dbc_path), database_format="dbc", strict=True)
        self.check(db, dbc_path)
        names = [m.name for m in db.messages]
        try:
            return Codec(dbc_path, e2e=self.codec_e2e(names), max_counter_delta=max_counter_delta, database=db)
        except ValueError as exc:
            Codec(dbc_path, e2e=dict.fromkeys(names, False), database=db)  # raises if the DBC itself is the trouble
            raise ConfigError(self.source, self._key("e2e"), "alive counter (and CRC) signals the codec can use",
                              Raw(str(exc))) from None

    # -------------------------------------------------------------- checks
    def _key(self, *parts: str) -> str:
        """The dotted key of an entry, in the file the map came from."""
        return ".".join(p for p in (self.key, *parts) if p)

    def check(self, db: cantools.database.Database, dbc_path: str | Path) -> None:
        """Every name against the DBC ``db`` (loaded from ``dbc_path``); ConfigError at the first problem."""
        messages = {m.name: m for m in db.messages}
        known = ", ".join(sorted(messages))

        def message_of(key: str, name: str) -> cantools.database.Message:
            if name not in messages:
                raise ConfigError(self.source, key, f"a message of {dbc_path} ({known})", name)
            return messages[name]

        def signal_of(key: str, ref: SignalRef) -> cantools.database.Signal:
            m = message_of(f"{key}.message", ref.message)
            sig = {s.name: s for s in m.signals}
            if ref.signal not in sig:
                raise ConfigError(self.source, f"{key}.signal",
                                  f"a signal of {ref.message} in {dbc_path} ({', '.join(sig)})", ref.signal)
            return sig[ref.signal]

        sections = {"sensors": self.sensors, "command": self.command, "valve": self.valve, "status": self.status}
        for section_name, section in sections.items():
            for name, ref in _refs(section).items():
                signal_of(self._key(section_name, name), ref)
        for name, e in self.e2e.items():
            m = message_of(self._key("e2e", name), name)
            sig = {s.name for s in m.signals}
            for what in ("crc", "counter"):
                if getattr(e, what) is not None and getattr(e, what) not in sig:
                    raise ConfigError(self.source, self._key("e2e", name, what),
                                      f"a signal of {name} in {dbc_path} ({', '.join(sorted(sig))})", getattr(e, what))

        s = self.sensors
        groups = {  # entries that must share one frame: (section, {name: ref})
            "encoder": ("sensors", {k: v for k, v in _refs(s).items() if not k.startswith(("p1", "p2"))}),
            "p1": ("sensors", {k: v for k, v in _refs(s).items() if k.startswith("p1")}),
            "p2": ("sensors", {k: v for k, v in _refs(s).items() if k.startswith("p2")}),
            "command": ("command", _refs(self.command)),
            "valve": ("valve", _refs(self.valve)),
            "status": ("status", _refs(self.status)),
        }
        for section, refs in groups.values():
            first_name, first = next(iter(refs.items()), (None, None))
            for name, ref in refs.items():
                if ref.message != first.message:
                    raise ConfigError(self.source, self._key(section, name, "message"),
                                      f"the message of {section}.{first_name} ({first.message}): these share a frame",
                                      ref.message)

        self._check_senders(groups)
        for section, refs in groups.values():
            for name, ref in refs.items():
                if name in AS_IS and (ref.scale, ref.offset) != (1.0, 0.0):
                    raise ConfigError(self.source, self._key(section, name), "no scale or offset: flags, counters "
                                      "and states are used as they are", f"scale {ref.scale:g}, offset {ref.offset:g}")
        counter, echo = s.encoder_counter, self.command.encoder_counter_echo
        for key, ref in (("sensors.encoder_counter", counter), ("command.encoder_counter_echo", echo)):
            if ref is None:
                continue
            sig = signal_of(self._key(key), ref)
            if sig.is_signed or (sig.scale, sig.offset) != (1, 0):
                raise ConfigError(self.source, self._key(key), "an unscaled unsigned integer signal", ref.signal)
        if echo is not None:
            if counter is None:
                raise ConfigError(self.source, self._key("sensors.encoder_counter"),
                                  "the encoder's alive counter (command.encoder_counter_echo echoes it)", NOTHING)
            if signal_of("", echo).length < signal_of("", counter).length:
                raise ConfigError(self.source, self._key("command.encoder_counter_echo"),
                                  f"a signal at least as wide as {counter.message}.{counter.signal}", echo.signal)
        used: dict[tuple[str, str], str] = {}
        for section_name, section in sections.items():
            for name, ref in _refs(section).items():
                key = self._key(section_name, name)
                other = used.setdefault((ref.message, ref.signal), key)
                if other != key:  # one signal, two meanings: what one side writes the other reads as something else
                    raise ConfigError(self.source, key, f"a signal no other quantity uses ({ref.message}.{ref.signal} "
                                      f"is already {other})", ref.signal)
        sensor_frames = {self.encoder_message, *self.pressure_messages}
        for i, rule in enumerate(self.health):
            key = self._key(f"health[{i}]")
            if rule.message not in sensor_frames:
                raise ConfigError(self.source, f"{key}.message",
                                  f"a sensor frame ({', '.join(sorted(sensor_frames))}): the rig sends health signals",
                                  rule.message)
            sig = signal_of(key, SignalRef(rule.message, rule.signal))
            if sig.is_signed or (sig.scale, sig.offset) != (1, 0):
                raise ConfigError(self.source, f"{key}.signal", "an unscaled unsigned integer signal (a raw status)",
                                  rule.signal)
            other = used.setdefault((rule.message, rule.signal), key)
            if other != key:
                raise ConfigError(self.source, f"{key}.signal", f"a signal no other quantity uses ({rule.message}."
                                  f"{rule.signal} is already {other})", rule.signal)
            names = {str(v): int(k) for k, v in (sig.choices or {}).items()}
            for v in rule.ok_values:
                if isinstance(v, str) and v not in names:
                    raise ConfigError(self.source, f"{key}.ok", f"a raw value or a VAL_ name of {rule.message}."
                                      f"{rule.signal} ({', '.join(sorted(names, key=names.get)) or 'it has none'})", v)
                if isinstance(v, int) and not 0 <= v < 1 << sig.length:
                    raise ConfigError(self.source, f"{key}.ok", f"a raw value of the {sig.length}-bit signal", v)
            if rule.fault_mask is not None and rule.fault_mask >= 1 << sig.length:
                raise ConfigError(self.source, f"{key}.fault_mask", f"bits of the {sig.length}-bit signal",
                                  rule.fault_mask)

    def _check_senders(self, groups: dict[str, tuple[str, dict[str, SignalRef]]]) -> None:
        """Each frame has one sender: the daemon sends the command and the status frame, the rig the sensor and
        valve frames.  A section on a frame of the other side (or status on the command frame) would have two
        senders of one ID: the daemon's frames of it would overwrite, or be taken for, the other's."""
        senders = {"encoder": "the rig", "p1": "the rig", "p2": "the rig", "valve": "the rig",
                   "command": "the daemon", "status": "the daemon"}
        owner: dict[str, str] = {}  # message -> the group that first placed an entry on it
        for group in ("encoder", "p1", "p2", "valve", "command", "status"):
            section, refs = groups[group]
            if not refs:
                continue
            name, ref = next(iter(refs.items()))
            first = owner.setdefault(ref.message, group)
            shared_ok = first == group or {first, group} <= {"encoder", "p1", "p2"}  # sensors may share a frame
            if not shared_ok:
                raise ConfigError(self.source, self._key(section, name, "message"),
                                  f"a message of its own: {ref.message} is already the {first} frame, which "
                                  f"{senders[first]} sends ({section} is sent by {senders[group]})", ref.message)

    def counter_modulus(self, codec: Codec) -> int | None:
        """Number of values of the encoder's alive counter; None without one."""
        c = self.sensors.encoder_counter
        if c is None:
            return None
        return 1 << codec.message(c.message).get_signal_by_name(c.signal).length



#: Shipped maps, by name (``signals: vccs`` is ``config/signals/vccs.yaml``).
MAP_DIR = CONFIG_DIR / "signals"


def map_names() -> list[str]:
    return sorted(p.stem for p in MAP_DIR.glob("*.yaml"))


def load_signal_map(value: Any, file: str | Path, key: str = "signals") -> SignalMap:
    """A signal map from a config value: a shipped map's name, a YAML file (relative to ``file``), or a mapping."""
    if isinstance(value, str):
        path = MAP_DIR / f"{value}.yaml"
        if not path.is_file():
            path = Path(value) if Path(value).is_absolute() else Path(file).parent / value
        if not path.is_file() or path.suffix not in (".yaml", ".yml"):
            raise ConfigError(file, key, "a shipped signal map (" + ", ".join(map_names()) +
                              "), a YAML file relative to the config file, or a mapping", value)
        source, key, data = path, "", load_yaml(path)
    elif isinstance(value, dict):
        source, data = file, value
    else:
        raise ConfigError(file, key, "a signal map name, a YAML file or a mapping", value)
    smap = build(SignalMap, data, source, key)
    object.__setattr__(smap, "source", str(source))  # not YAML keys (init=False): where the map came from
    object.__setattr__(smap, "key", key)
    return smap
