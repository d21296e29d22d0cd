"""The emulator's one YAML file (``config/emulator.yaml``) as a checked, frozen :class:`EmulatorConfig`.

Same schema machinery and error style as the daemon (:mod:`hil.schema`,
``file: dotted.key: expected X, got Y``).  The plant and the disturbance are
the classes that `hil sim` reads from the same file (:mod:`hil.config`); the
sensors and the valve amplifier are the emulator's own models.

One seed source: the top-level ``seed`` seeds the sensor noise
(``sensors`` has no seed of its own; :meth:`EmulatorConfig.sensor_model_config`
puts it in).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator

from hil.config import Disturbance, PlantParams, RealtimeConfig
from hil.process_config import ProcessFiles, load_process_config
from hil.resources import DEFAULT_EMULATOR_CONFIG
from hil.codec import Codec
from hil.schema import NON_NEGATIVE, POSITIVE, ConfigError, between, check
from plant_emulator.physics.sensors import SensorModelConfig
from plant_emulator.physics.valve import ValveAmpConfig

__all__ = ["EmulatorConfig", "EmulatorTiming", "SensorSection", "load_emulator_config", "check_signal_map",
           "DEFAULT_EMULATOR_CONFIG"]

Problems = Iterator[tuple[str, str, Any]]

_MULTIPLE_TOL = 1e-9


def periods_in(value_s: float, period_s: float) -> int | None:
    """``value_s / period_s`` when it is a whole number >= 1 (to a 1e-9 relative tolerance), else None."""
    ratio = value_s / period_s
    n = round(ratio)
    return n if n >= 1 and abs(ratio - n) <= _MULTIPLE_TOL * max(1.0, ratio) else None


@dataclass(frozen=True)
class EmulatorTiming:
    """Section ``emulator``: publication periods and the lock-step protocol's wall-clock limits."""

    encoder_period_s: float = check(between(1e-4, 0.1), default=0.001)
    pressure_period_s: float = check(between(1e-4, 1.0), default=0.001)
    status_period_s: float = check(between(1e-4, 10.0), default=0.01)
    lockstep_resend_s: float = check(POSITIVE, default=10.0)
    startup_wait_s: float = check(POSITIVE, default=120.0)
    realtime: RealtimeConfig = RealtimeConfig()

    def validate(self) -> Problems:
        for name in ("pressure_period_s", "status_period_s"):
            if periods_in(getattr(self, name), self.encoder_period_s) is None:
                yield name, f"a whole multiple of encoder_period_s ({self.encoder_period_s:g})", getattr(self, name)

    @property
    def pressure_every(self) -> int:
        """Pressures are published at every n-th encoder instant."""
        return periods_in(self.pressure_period_s, self.encoder_period_s) or 1

    @property
    def status_every(self) -> int:
        """ValveStatus is published at every n-th encoder instant."""
        return periods_in(self.status_period_s, self.encoder_period_s) or 1


@dataclass(frozen=True)
class SensorSection:
    """Section ``sensors``: :class:`~plant_emulator.physics.sensors.SensorModelConfig` without its seed (top-level ``seed``)."""

    encoder_resolution_m: float = check(POSITIVE, default=SensorModelConfig.encoder_resolution_m)
    encoder_noise_std_m: float = check(NON_NEGATIVE, default=SensorModelConfig.encoder_noise_std_m)
    pressure_resolution_Pa: float = check(POSITIVE, default=SensorModelConfig.pressure_resolution_Pa)
    pressure_noise_std_Pa: float = check(NON_NEGATIVE, default=SensorModelConfig.pressure_noise_std_Pa)
    pressure_full_scale_Pa: float = check(POSITIVE, default=SensorModelConfig.pressure_full_scale_Pa)

    def model_config(self, seed: int) -> SensorModelConfig:
        return SensorModelConfig(**asdict(self), seed=seed)


@dataclass(frozen=True)
class EmulatorConfig(ProcessFiles):
    """Everything `plant-emulator` reads from its one YAML file.

    After :func:`load_emulator_config`, ``bus`` is the resolved profile (a mapping
    of ``can.Bus`` arguments) and ``source`` the file it came from.
    """

    dbc: str
    signals: Any                     # a SignalMap after load (hil/codec/signals.py), the daemon's map of the same DBC
    bus: Any
    plant: PlantParams
    disturbance: Disturbance
    lockstep: bool = False
    seed: int = check(NON_NEGATIVE, default=1)
    sensors: SensorSection = SensorSection()
    valve: ValveAmpConfig = ValveAmpConfig()
    emulator: EmulatorTiming = EmulatorTiming()
    #: fault scenario (plant_emulator.faults): a YAML file relative to this one, or the list of entries inline
    faults: Any = None
    source: str = ""

    def validate(self) -> Problems:
        if periods_in(self.emulator.encoder_period_s, self.plant.step_s) is None:
            yield ("emulator.encoder_period_s",
                   f"a whole multiple of plant.step_s ({self.plant.step_s:g})", self.emulator.encoder_period_s)
        if self.faults is not None and not isinstance(self.faults, (str, list)):
            yield "faults", "a scenario file (relative to this file) or a list of fault entries", self.faults
        if self.valve.u_max_V > 10.0:
            yield "valve.u_max_V", "a number <= 10 (the SpoolCommand range of the DBC)", self.valve.u_max_V

    @property
    def steps_per_period(self) -> int:
        """Plant steps (``plant.step_s``) per encoder period."""
        return periods_in(self.emulator.encoder_period_s, self.plant.step_s) or 1

    def sensor_model_config(self) -> SensorModelConfig:
        return self.sensors.model_config(self.seed)


def _on_grid(value: float, step: float) -> bool:
    """``value`` is a whole multiple of ``step`` (to 1e-6 of a step)."""
    n = value / step
    return abs(n - round(n)) <= 1e-6


def check_signal_map(cfg: EmulatorConfig, codec: Codec) -> None:
    """What the emulator needs of the signal map beyond the names: sensor steps the DBC carries exactly,
    and a status message to start lock-step on.  ConfigError otherwise."""
    smap = cfg.signals
    s = smap.sensors
    for key, ref, resolution in (("encoder_resolution_m", s.position_m, cfg.sensors.encoder_resolution_m),
                                 ("pressure_resolution_Pa", s.p1_Pa, cfg.sensors.pressure_resolution_Pa),
                                 ("pressure_resolution_Pa", s.p2_Pa, cfg.sensors.pressure_resolution_Pa)):
        sig = codec.message(ref.message).get_signal_by_name(ref.signal)
        step = abs(ref.scale * sig.scale)                  # SI per raw count
        zero = ref.to_si(sig.offset)                       # SI at raw count 0
        if not (resolution >= step * (1 - 1e-6) and _on_grid(resolution, step) and _on_grid(zero, step)):
            raise ConfigError(cfg.source, f"sensors.{key}",
                              f"a whole multiple of the step of {ref.message}.{ref.signal} ({step:g} SI units per "
                              f"count, zero at {zero:g}), so that each sensor value is one raw value", resolution)


def load_emulator_config(path: str | Path = DEFAULT_EMULATOR_CONFIG) -> EmulatorConfig:
    """Load and check the emulator's YAML file, with its bus profile resolved and its DBC present."""
    return load_process_config(EmulatorConfig, path)
