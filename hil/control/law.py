"""The one interface every control law implements: reset, then one step per period.

The per-step path takes and returns plain floats: numpy is about 4x slower on
vectors of six, and the step runs 1000 times a second in the daemon.
"""
from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from typing import Any

__all__ = ["Controller"]


class Controller(ABC):
    """A control law: measurement and reference in, valve command (V) out."""

    name: str = ""
    gains: Any  # the law's gains, a frozen dataclass of hil.config (PidGains, DscGains)

    def __init__(self, *, period_s: float, u_max_V: float) -> None:
        if period_s <= 0 or u_max_V <= 0:
            raise ValueError(f"period_s and u_max_V must be positive, got {period_s}, {u_max_V}")
        self.period_s = period_s
        self.u_max_V = u_max_V

    @abstractmethod
    def reset(self) -> None:
        """Forget all internal state; the next step starts the law afresh (filters take their initial conditions)."""

    @abstractmethod
    def step(self, x_m: float, v_m_s: float, p1_Pa: float, p2_Pa: float,
             xd_m: float, dxd_m_s: float) -> float:
        """One control period: position, velocity, chamber pressures and the reference -> command in V.

        The result is already saturated to +-u_max_V.
        """

    @property
    def theta_hat(self) -> tuple[float, ...]:
        """Current parameter estimates of eq (6); empty for laws that have none."""
        return ()

    @property
    def parameters(self) -> dict[str, float]:
        """The gains in force, by field name (each carries its unit in the name)."""
        return dataclasses.asdict(self.gains)

    def set_parameter(self, name: str, value: float) -> None:
        """Change one gain from the next step on (the internal state is kept: hil.daemon.tuning ramps a change,
        calling this every period, so the names are listed only for an unknown one)."""
        try:
            self.gains = dataclasses.replace(self.gains, **{name: value})
        except TypeError:  # replace() passes an unknown name on to the dataclass's __init__, which refuses it
            names = [f.name for f in dataclasses.fields(self.gains)]
            if name in names:
                raise
            raise KeyError(f"{self.name} has no gain {name!r}: one of {', '.join(names)}") from None
        self._gains_changed()

    def _gains_changed(self) -> None:
        """Hook: a law that keeps derived constants of its gains recomputes them here."""

    def saturate(self, u_V: float) -> float:
        u_max = self.u_max_V
        return u_max if u_V > u_max else -u_max if u_V < -u_max else u_V
