"""The command's rate limiter: a valve amplifier's ramp, in the daemon, so a start or a gap never kicks the spool."""
from __future__ import annotations

__all__ = ["RateLimiter"]


class RateLimiter:
    """Moves the command at most ``slew_V_per_s`` from the last one over the periods elapsed (V per step).

    ``run`` counts the steady steps (one period apart) it held back in a row: the supervisor's
    ``limits.command_slew_fault_steps`` judges it; ``limited_steps`` all it ever held back.
    """

    def __init__(self, slew_V_per_s: float, period_s: float) -> None:
        self._most_V_per_period = slew_V_per_s * period_s
        self.previous_V = 0.0   # the last command, V: where the next one starts from
        self.run = 0
        self.limited_steps = 0

    def reset(self) -> None:
        """The valve is at zero (going active): the next command ramps from there."""
        self.previous_V, self.run = 0.0, 0

    def limit(self, u_V: float, steps: int) -> float:
        """``u_V`` moved at most the slew over ``steps`` periods (one at least) from the last command."""
        previous = self.previous_V
        most = self._most_V_per_period * (steps if steps > 1 else 1)
        if u_V > previous + most:
            u_V = previous + most
        elif u_V < previous - most:
            u_V = previous - most
        else:
            self.run = 0
            self.previous_V = u_V
            return u_V
        self.limited_steps += 1
        # a steady step (one period since the last) counts towards the fault; the first step after going
        # active (0) or after a gap (several) is the limiter's own job: it ramps
        self.run = self.run + 1 if steps == 1 else 0
        self.previous_V = u_V
        return u_V
