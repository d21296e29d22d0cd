"""Reference x_d(t) of eq (35), and the smooth start the daemon needs on a real rig."""
from __future__ import annotations

import math

from hil.config import Trajectory


class Reference:
    """x_d(t) and dx_d/dt(t): eq (35) blended in from a start position over ``ramp_s``.

    A real cylinder starts wherever it stands, at rest, while eq (35) starts at 0 m
    with 0.377 m/s.  Over the first ``ramp_s`` the reference is
    x0 + (x_d(t) - x0)*sigma(t/ramp_s) with sigma the quintic smoothstep, so position,
    velocity and acceleration of the reference start at (x0, 0, 0) and join eq (35)
    without a step.  ``ramp_s = 0`` gives eq (35) itself (the paper's offline runs).
    """

    def __init__(self, trajectory: Trajectory, *, start_m: float = 0.0, ramp_s: float | None = None) -> None:
        self.amplitude_m = trajectory.amplitude_m
        self.omega_rad_s = 2.0 * math.pi * trajectory.frequency_Hz
        self.offset_m = trajectory.offset_m
        self.ramp_s = trajectory.ramp_s if ramp_s is None else ramp_s
        self.start_m = start_m

    def sample(self, t_s: float) -> tuple[float, float]:
        """(x_d in m, dx_d/dt in m/s) at time t_s since the start."""
        wt = self.omega_rad_s * t_s
        xd = self.offset_m + self.amplitude_m * math.sin(wt)
        dxd = self.amplitude_m * self.omega_rad_s * math.cos(wt)
        if t_s >= self.ramp_s:
            return xd, dxd
        if t_s <= 0.0:
            return self.start_m, 0.0
        r = t_s / self.ramp_s
        sigma = r * r * r * (10.0 - 15.0 * r + 6.0 * r * r)
        dsigma = 30.0 * r * r * (1.0 - r) * (1.0 - r) / self.ramp_s
        gap = xd - self.start_m
        return self.start_m + gap * sigma, dxd * sigma + gap * dsigma
