"""Sensor model of the emulator: what the rig's encoder and pressure transducers would report.

* Encoder: optional Gaussian noise (std ``encoder_noise_std_m``, default 0: an
  incremental encoder reads its count exactly, an analogue position
  transducer does not; a campaign draws it), then rounded to the nearest multiple of
  ``encoder_resolution_m`` (default 1 um).
* Pressure transducers: optional Gaussian noise (std ``pressure_noise_std_Pa``,
  default 0) drawn from the same ``random.Random(seed)`` -- seeded, so a run is
  reproducible; a noise of 0 draws nothing, so the other sensor's sequence stays
  as it was -- then rounded to the nearest multiple of ``pressure_resolution_Pa``
  (default 500 Pa = 0.005 bar) and clipped to the transducer range
  [0, ``pressure_full_scale_Pa``] (default 250 bar).

Rounding uses Python's ``round`` (ties to even), which only matters on exact ties.  When 1/resolution is an
integer (1e-6 m -> 1e6), the value is computed as counts / 1e6, so 0.1234567 m reads exactly 0.123457.
"""
from __future__ import annotations

import random
from dataclasses import dataclass

from hil.schema import NON_NEGATIVE, POSITIVE, check

__all__ = ["SensorModel", "SensorModelConfig"]


@dataclass(frozen=True)
class SensorModelConfig:
    """Resolution, noise and range of the emulated sensors (buildable by ``hil.schema.build``)."""

    encoder_resolution_m: float = check(POSITIVE, default=1e-6)
    encoder_noise_std_m: float = check(NON_NEGATIVE, default=0.0)
    pressure_resolution_Pa: float = check(POSITIVE, default=500.0)
    pressure_noise_std_Pa: float = check(NON_NEGATIVE, default=0.0)
    pressure_full_scale_Pa: float = check(POSITIVE, default=250e5)
    seed: int = check(NON_NEGATIVE, default=0)


def _quantiser(resolution: float):
    """A function rounding to the nearest multiple of ``resolution``, exact for 1/integer resolutions."""
    scale = 1.0 / resolution
    n = round(scale)
    if n >= 1 and abs(scale - n) <= 1e-9 * scale:
        n = float(n)
        return lambda value: round(value * n) / n
    if resolution == round(resolution):
        return lambda value: round(value / resolution) * resolution
    return lambda value: round(value * scale) / scale


class SensorModel:
    """Samples the plant state as the emulated sensors would: ``sample((x, v, p1, p2)) -> (x, p1, p2)``."""

    def __init__(self, config: SensorModelConfig | None = None) -> None:
        self.config = config or SensorModelConfig()
        self._q_x = _quantiser(self.config.encoder_resolution_m)
        self._q_p = _quantiser(self.config.pressure_resolution_Pa)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Restart the noise sequence (from ``config.seed`` unless ``seed`` is given)."""
        self._rng = random.Random(self.config.seed if seed is None else seed)

    def _position(self, x_m: float) -> float:
        std = self.config.encoder_noise_std_m
        if std > 0.0:
            x_m += self._rng.gauss(0.0, std)
        return self._q_x(x_m)

    def _pressure(self, p_Pa: float) -> float:
        std = self.config.pressure_noise_std_Pa
        if std > 0.0:
            p_Pa += self._rng.gauss(0.0, std)
        p_Pa = self._q_p(p_Pa)
        full = self.config.pressure_full_scale_Pa
        if p_Pa < 0.0:
            return 0.0
        if p_Pa > full:
            return full
        return p_Pa

    def sample(self, plant_state: tuple[float, ...]) -> tuple[float, float, float]:
        """(x in m, p1 in Pa, p2 in Pa) as measured, from the plant state (x, v, p1, p2)."""
        x, _v, p1, p2 = plant_state
        return self._position(x), self._pressure(p1), self._pressure(p2)
