"""Faults injected by the emulator, scripted in time: the scenario file and its entries.

Why here: a HIL rig is where the daemon's fail-safe reactions are rehearsed, and
the emulator is the one place that can make a sensor lie, a frame go missing or
the plant change under the controller's feet.

A scenario is a YAML mapping with one key ``faults``: a list of entries
``{at_s, fault, duration_s?, ...params}`` on the closed loop's clock: emulator
periods (``steps * encoder_period_s``, simulated time in lock-step, so a
lock-step fault run is deterministic) counted from the instant the controller's
first enabled command answered.  So "3 s into the experiment" means that on a
loaded machine too, where the daemon may come up seconds after the emulator
(``FaultInjector(closed_loop_clock=False)`` counts from instant 0 instead, for
tests that drive the emulator by hand).  ``at_s`` is rounded up to the next encoder instant; an entry
lasts ``duration_s`` (rounded to whole periods), or for frame faults ``count``
affected frames, or, with neither, until the end of the run.  The catalogue
(parameters in SI units, docs/reliability.md has an example of each):

=================  =======  =====================================================
fault              level    parameters (default)
=================  =======  =====================================================
drop               frame    frame (EncoderPosition), count
delay              frame    frame, count, periods (each frame sent k periods late)
duplicate          frame    frame, count (each frame sent twice)
reorder            frame    frame, count (frames swapped in pairs)
crc                frame    frame, count (CRC byte inverted)
counter_repeat     frame    frame, count (alive counter of the previous frame)
counter_skip       frame    frame, count (alive counter one ahead)
dlc                frame    frame, count (last data byte cut: DLC 7)
unknown_id_flood   frame    rate_hz, arbitration_id (0x7F0, not in the DBC)
silence            frame    - (no frame at all)
exit               process  - (the emulator kills itself with SIGKILL)
encoder_stuck      sensor   value_m (the reading at the onset)
encoder_jump       sensor   offset_m
encoder_noise      sensor   std_m (Gaussian, seeded by the emulator's seed)
pressure_low       sensor   sensor (p1 or p2): reads 0
pressure_high      sensor   sensor: reads the transducer full scale
pressure_stuck     sensor   sensor, value_Pa (the reading at the onset): a plausible value that does not move
pressure_noise     sensor   std_Pa, on both transducers
supply_drop        plant    fraction (of the configured supply pressure)
load_step          plant    force_N (added to f(t) of eq (5))
valve_stuck        plant    value_V (where the spool is): spool held there, commands ignored
=================  =======  =====================================================

The injector that applies them is :mod:`plant_emulator.faults.injector`.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal


from hil.schema import NON_NEGATIVE, NOTHING, POSITIVE, ConfigError, Raw, between, build, check, load_yaml

__all__ = ["FAULTS", "FaultEntry", "Scenario", "load_scenario", "parse_scenario", "configured_scenario"]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------- the entries

@dataclass(frozen=True, kw_only=True)
class FaultEntry:
    """What every entry has: when it starts and how long it lasts (None: until the end of the run)."""

    at_s: float = check(NON_NEGATIVE)
    duration_s: float | None = check(POSITIVE, default=None)

    @property
    def fault(self) -> str:
        return _NAMES[type(self)]

    def params(self) -> dict[str, Any]:
        """The entry's own parameters (for the log and the summary)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if f.name not in ("at_s", "duration_s") and getattr(self, f.name) is not None}


@dataclass(frozen=True, kw_only=True)
class FrameFault(FaultEntry):
    """A fault on the frames of one message, after encoding; ``count``: frames affected, then it ends."""

    frame: str = "EncoderPosition"   # a message the emulator sends, by its DBC name (checked against the signal map)
    count: int | None = check(between(1, 10**9), default=None)


def _plain(base: type[FaultEntry], name: str, doc: str) -> type[FaultEntry]:
    """A fault with no parameters of its own: what it does is all in its name (FaultInjector acts on it)."""
    return type(name, (base,), {"__doc__": doc, "__module__": __name__, "__slots__": ()})


Drop = _plain(FrameFault, "Drop", "The frames are not sent.")
Duplicate = _plain(FrameFault, "Duplicate", "Each frame is sent twice.")
Reorder = _plain(FrameFault, "Reorder", "The frames are swapped in pairs.")
CrcCorrupt = _plain(FrameFault, "CrcCorrupt", "The CRC byte is inverted.")
CounterRepeat = _plain(FrameFault, "CounterRepeat", "The alive counter stuck at the value of the frame before.")
CounterSkip = _plain(FrameFault, "CounterSkip", "The alive counter advancing by 2 per frame.")
WrongDlc = _plain(FrameFault, "WrongDlc", "The last data byte cut off: DLC 7.")
Silence = _plain(FaultEntry, "Silence", "No frame at all.")
Exit = _plain(FaultEntry, "Exit", "The emulator process kills itself (SIGKILL).")


@dataclass(frozen=True, kw_only=True)
class Delay(FrameFault):
    periods: int = check(between(1, 10**6), default=2)


@dataclass(frozen=True, kw_only=True)
class UnknownIdFlood(FaultEntry):
    rate_hz: float = check(between(1.0, 1e5), default=2000.0)
    arbitration_id: int = check(between(0, 0x7FF), default=0x7F0)


@dataclass(frozen=True, kw_only=True)
class EncoderStuck(FaultEntry):
    value_m: float | None = check(default=None)


@dataclass(frozen=True, kw_only=True)
class EncoderJump(FaultEntry):
    offset_m: float = check(between(-1.0, 1.0))


@dataclass(frozen=True, kw_only=True)
class EncoderNoise(FaultEntry):
    std_m: float = check(POSITIVE)


@dataclass(frozen=True, kw_only=True)
class PressureLow(FaultEntry):
    sensor: Literal["p1", "p2"] = "p1"


@dataclass(frozen=True, kw_only=True)
class PressureHigh(FaultEntry):
    sensor: Literal["p1", "p2"] = "p1"


@dataclass(frozen=True, kw_only=True)
class PressureStuck(FaultEntry):
    """A transducer frozen at a plausible reading: no range check can see it, only its model of the load can."""

    sensor: Literal["p1", "p2"] = "p1"
    value_Pa: float | None = check(between(0.0, 1e9), default=None)  # None: the reading at the onset


@dataclass(frozen=True, kw_only=True)
class PressureNoise(FaultEntry):
    std_Pa: float = check(POSITIVE)


@dataclass(frozen=True, kw_only=True)
class SupplyDrop(FaultEntry):
    fraction: float = check(between(0.01, 1.0), default=0.5)


@dataclass(frozen=True, kw_only=True)
class LoadStep(FaultEntry):
    force_N: float = check(between(-1e6, 1e6), default=2000.0)


@dataclass(frozen=True, kw_only=True)
class ValveStuck(FaultEntry):
    """The spool held at ``value_V`` (None: where it is at the onset); commands, disable and watchdog ignored."""

    value_V: float | None = check(between(-1e3, 1e3), default=None)  # within valve.u_max_V: FaultInjector.attach


@dataclass(frozen=True, kw_only=True)
class SensorHealth(FaultEntry):
    """A sensor reporting a fault of its own: the status signal ``frame.signal`` of the signal map's health section
    sends the raw ``value`` (e.g. a transducer's overrange code) while the readings stay plausible."""

    frame: str = "CylinderPressures"
    signal: str = "PressureState"
    value: int = check(between(0, 2**32 - 1), default=1)


FAULTS: dict[str, type[FaultEntry]] = {
    "drop": Drop, "delay": Delay, "duplicate": Duplicate, "reorder": Reorder, "crc": CrcCorrupt,
    "counter_repeat": CounterRepeat, "counter_skip": CounterSkip, "dlc": WrongDlc,
    "unknown_id_flood": UnknownIdFlood, "silence": Silence, "exit": Exit,
    "encoder_stuck": EncoderStuck, "encoder_jump": EncoderJump, "encoder_noise": EncoderNoise,
    "pressure_low": PressureLow, "pressure_high": PressureHigh, "pressure_stuck": PressureStuck,
    "pressure_noise": PressureNoise,
    "supply_drop": SupplyDrop, "load_step": LoadStep, "valve_stuck": ValveStuck, "sensor_health": SensorHealth,
}
_NAMES = {cls: name for name, cls in FAULTS.items()}
SENSOR_FAULTS = (EncoderStuck, EncoderJump, EncoderNoise, PressureLow, PressureHigh, PressureStuck, PressureNoise)


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """The checked entries, in the order of the file, and where they came from."""

    entries: tuple[FaultEntry, ...]
    source: str


def parse_scenario(items: Any, file: str | Path, key: str = "faults") -> Scenario:
    """Entries from a YAML list; a ConfigError names the file, ``faults[i].key`` and what was expected."""
    if not isinstance(items, list):
        raise ConfigError(file, key, "a list of fault entries {at_s, fault, duration_s?, ...}", items)
    entries = []
    for i, item in enumerate(items):
        where = f"{key}[{i}]"
        if not isinstance(item, dict):
            raise ConfigError(file, where, "a mapping {at_s, fault, ...}", item)
        kind = item.get("fault")
        if kind not in FAULTS:
            raise ConfigError(file, f"{where}.fault", "one of " + ", ".join(FAULTS),
                              NOTHING if kind is None else kind)
        entries.append(build(FAULTS[kind], {k: v for k, v in item.items() if k != "fault"}, file, where))
    return Scenario(entries=tuple(entries), source=str(file))


def load_scenario(path: str | Path) -> Scenario:
    """A scenario file: a mapping with the one key ``faults`` (a list of entries)."""
    data = load_yaml(path)
    for name in data:
        if name != "faults":
            raise ConfigError(path, str(name), "the one key faults (a list of entries)", Raw("an unknown key"))
    if "faults" not in data:
        raise ConfigError(path, "faults", "this key to be set", NOTHING)
    return parse_scenario(data["faults"], path)


def configured_scenario(faults: Any, source: str | Path) -> Scenario | None:
    """The emulator config's ``faults`` key: None, a file relative to the config file, or inline entries."""
    if faults is None:
        return None
    if isinstance(faults, str):
        return load_scenario(Path(source).parent / faults)
    return parse_scenario(faults, source)


# --------------------------------------------------------------- the injector


