"""Reference x_d(t) of eq (35), and the smooth start the daemon needs on a real rig."""
from __future__ import annotations

import math

from hil.config import Trajectory

__all__ = ["Reference", "StopRamp"]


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


class StopRamp:
    """The reference brought to rest (``hil ctl stop``): from (x0, v0) at t0, the velocity fades out over T.

    With s = (t - t0)/T: v = v0*(1 - 3s^2 + 2s^3), x = x0 + v0*T*(s - s^3 + s^4/2).
    Position and velocity join the running reference without a step, the
    deceleration is zero at both ends and at most 1.5*|v0|/T, the motion never
    reverses, and the reference rests at x0 + v0*T/2.  Where that rest point
    would lie beyond ``[lo_m, hi_m]``, T is shortened so the ramp ends on the
    bound instead (the cylinder never coasts into the soft limits).
    """

    def __init__(self, *, t0_s: float, x0_m: float, v0_m_s: float, duration_s: float,
                 lo_m: float, hi_m: float) -> None:
        room_m = max(0.0, hi_m - x0_m if v0_m_s > 0 else x0_m - lo_m)
        if abs(v0_m_s) * duration_s > 2.0 * room_m:
            duration_s = 2.0 * room_m / abs(v0_m_s)
        self.t0_s, self.x0_m, self.v0_m_s, self.duration_s = t0_s, x0_m, v0_m_s, duration_s
        self.rest_m = x0_m + 0.5 * v0_m_s * duration_s

    @classmethod
    def from_reference(cls, reference: Reference | StopRamp, t_s: float, trajectory: Trajectory, *, duration_s: float,
                       limits_m: tuple[float, float]) -> StopRamp:
        """The operator's stop of ``reference`` at ``t_s``: the rest point stays inside the trajectory's own
        envelope and the soft limits ``limits_m`` (low, high)."""
        xd, dxd = reference.sample(t_s)
        lo = max(limits_m[0], min(trajectory.offset_m - trajectory.amplitude_m, xd))
        hi = min(limits_m[1], max(trajectory.offset_m + trajectory.amplitude_m, xd))
        return cls(t0_s=t_s, x0_m=xd, v0_m_s=dxd, duration_s=duration_s, lo_m=lo, hi_m=hi)

    @property
    def end_s(self) -> float:
        """When the reference is at rest (same time base as ``t0_s``)."""
        return self.t0_s + self.duration_s

    def sample(self, t_s: float) -> tuple[float, float]:
        """(x_d in m, dx_d/dt in m/s) at time t_s (the time base of the reference it replaces)."""
        if t_s >= self.end_s:
            return self.rest_m, 0.0
        s = max(0.0, t_s - self.t0_s) / self.duration_s
        s2 = s * s
        return (self.x0_m + self.v0_m_s * self.duration_s * (s - s2 * s + 0.5 * s2 * s2),
                self.v0_m_s * (1.0 - 3.0 * s2 + 2.0 * s2 * s))
