"""Valve-amplifier model of the emulator: command watchdog, saturation and spool lag.

The paper takes the spool as proportional to u (assumption (4), sec. 2); the
default ``spool_time_constant_s = 0`` keeps it so.  A positive time constant T
adds a first-order lag, discretised exactly for a target held over dt:
``spool += (1 - exp(-dt/T)) * (target - spool)``.

Time is always passed in (``now_s``), never read from a clock, so the model is
deterministic and testable.

Behaviour:

* ``command(u, now)`` is a valid command received at ``now``: it enables the
  amplifier, sets the target to u saturated to +-``u_max_V`` (``saturated`` tells
  whether it was clipped), arms the watchdog and clears ``timed_out``.  A
  non-finite u is not a valid command and is ignored.
* ``update(now, dt)`` returns the spool signal in V after ``dt``; if the last
  valid command is older than ``command_timeout_s`` at ``now`` (strictly, with a
  1 ns round-off tolerance), the target goes to 0 and ``timed_out`` is set
  (until the next valid command); ``enabled`` stays true.
* ``disable(now)`` drops the target to 0 and disarms the watchdog; the spool
  returns to centre through the same lag.  The next valid command enables again.
  Before the first command the amplifier is disabled (spool 0, watchdog unarmed).
* ``hold(True)`` (a stuck spool, injected by plant_emulator.faults) freezes the
  spool where it is, or at ``at_V``: commands, disable and watchdog change nothing
  until ``hold(False)``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from hil.schema import NON_NEGATIVE, POSITIVE, check

__all__ = ["ValveAmp", "ValveAmpConfig"]

# Tolerance of the watchdog comparison: a command exactly command_timeout_s old is
# still valid even when the time stamps carry float round-off (1.0 + 20*0.001 - 1.0 > 0.02).
_TIME_EPS_S = 1e-9


@dataclass(frozen=True)
class ValveAmpConfig:
    """Spool lag (0 = none, the paper's assumption (4)), output saturation and command watchdog."""

    spool_time_constant_s: float = check(NON_NEGATIVE, default=0.0)
    u_max_V: float = check(POSITIVE, default=10.0)
    command_timeout_s: float = check(POSITIVE, default=0.02)


class ValveAmp:
    """A valve amplifier fed by bus commands; see the module docstring."""

    def __init__(self, config: ValveAmpConfig | None = None) -> None:
        self.config = config or ValveAmpConfig()
        self._alpha_dt: float | None = None
        self._alpha = 1.0
        self.reset()

    def reset(self) -> None:
        """Disabled, spool centred, no command seen."""
        self._enabled = False
        self._timed_out = False
        self._saturated = False
        self._target_V = 0.0
        self._spool_V = 0.0
        self._last_command_s: float | None = None
        self._held = False

    # ------------------------------------------------------------- inputs
    def command(self, u_V: float, now_s: float) -> None:
        """A valid command ``u_V`` received at ``now_s`` (non-finite values are ignored)."""
        u_V = float(u_V)
        if not math.isfinite(u_V):
            return
        u_max = self.config.u_max_V
        self._saturated = abs(u_V) > u_max
        self._target_V = max(-u_max, min(u_max, u_V))
        self._last_command_s = now_s
        self._enabled = True
        self._timed_out = False

    def disable(self, now_s: float) -> None:
        """Amplifier disabled at ``now_s``: target 0, watchdog disarmed."""
        self._enabled = False
        self._saturated = False
        self._target_V = 0.0
        self._last_command_s = None

    def update(self, now_s: float, dt_s: float) -> float:
        """Advance the spool by ``dt_s`` to time ``now_s``; returns the spool signal in V."""
        if self._held:
            return self._spool_V
        if (self._enabled and not self._timed_out and self._last_command_s is not None
                and now_s - self._last_command_s > self.config.command_timeout_s + _TIME_EPS_S):
            self._timed_out = True
            self._saturated = False
            self._target_V = 0.0
        T = self.config.spool_time_constant_s
        if T <= 0.0:
            self._spool_V = self._target_V
        else:
            if dt_s != self._alpha_dt:
                self._alpha_dt = dt_s
                self._alpha = -math.expm1(-dt_s / T) if dt_s > 0.0 else 0.0
            self._spool_V += self._alpha * (self._target_V - self._spool_V)
        return self._spool_V

    def hold(self, stuck: bool, at_V: float | None = None) -> None:
        """A stuck spool (a fault): while held it stays where it is (or at ``at_V``, in V) whatever the commands
        and the watchdog."""
        self._held = stuck
        if stuck and at_V is not None:
            self._spool_V = float(at_V)

    # -------------------------------------------------------------- flags
    @property
    def spool_V(self) -> float:
        """The spool signal after the last ``update``, in V."""
        return self._spool_V

    @property
    def last_command_s(self) -> float | None:
        """When the last valid command arrived (emulator time, s); None before the first or after a disable."""
        return self._last_command_s

    @property
    def timed_out(self) -> bool:
        return self._timed_out

    @property
    def saturated(self) -> bool:
        return self._saturated

    @property
    def enabled(self) -> bool:
        return self._enabled
