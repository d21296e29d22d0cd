"""PID position control, the paper's baseline (sec. 4, cases 1 and 2)."""
from __future__ import annotations

from hil.config import PidGains
from hil.control.law import Controller

__all__ = ["PidController"]


class PidController(Controller):
    """u = kp*e + ki*int(e dt) + kd*(dx_d/dt - v), e = x_d - x.

    The derivative acts on the velocity error (measured or estimated velocity), so
    a reference step gives no derivative kick.  Anti-windup by conditional
    integration: while the command is saturated and the error drives it further
    into saturation, the integrator holds.
    """

    name = "pid"

    def __init__(self, gains: PidGains, *, period_s: float, u_max_V: float) -> None:
        super().__init__(period_s=period_s, u_max_V=u_max_V)
        self.gains = gains
        self._integral_V = 0.0

    def reset(self) -> None:
        self._integral_V = 0.0

    def step(self, x_m: float, v_m_s: float, p1_Pa: float, p2_Pa: float,
             xd_m: float, dxd_m_s: float) -> float:
        g = self.gains
        e = xd_m - x_m
        u_pd = g.kp_V_per_m * e + g.kd_V_s_per_m * (dxd_m_s - v_m_s)
        u = u_pd + self._integral_V
        integral = self._integral_V + g.ki_V_per_m_s * e * self.period_s
        winding_up = (u >= self.u_max_V and e > 0) or (u <= -self.u_max_V and e < 0)
        if not winding_up:
            self._integral_V = integral
        return self.saturate(u)
