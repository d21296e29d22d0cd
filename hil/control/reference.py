"""The reference x_d(t) of a profile (eq (35) by default), and the smooth start and stop the daemon needs on a rig."""
from __future__ import annotations

from hil.control.profiles import Profile

__all__ = ["Reference", "StopRamp"]


class Reference:
    """x_d(t) and dx_d/dt(t): a profile (eq (35) by default, hil.control.profiles) blended in from a start
    position over ``ramp_s``.

    A real cylinder starts wherever it stands, at rest, while eq (35) starts at 0 m
    with 0.377 m/s.  Over the first ``ramp_s`` the reference is
    x0 + (x_d(t) - x0)*sigma(t/ramp_s) with sigma the quintic smoothstep, so position,
    velocity and acceleration of the reference start at (x0, 0, 0) and join the profile
    without a step.  ``ramp_s = 0`` gives the profile itself (the paper's offline runs).
    """

    def __init__(self, profile: Profile, *, start_m: float = 0.0, ramp_s: float) -> None:
        self.profile = profile
        self._base = profile.sample
        self.ramp_s = ramp_s
        self.start_m = start_m

    def sample(self, t_s: float) -> tuple[float, float]:
        """(x_d in m, dx_d/dt in m/s) at time t_s since the start."""
        xd, dxd = self._base(t_s)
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
    def from_reference(cls, reference: Reference | StopRamp, t_s: float, envelope_m: tuple[float, float], *,
                       duration_s: float, limits_m: tuple[float, float]) -> StopRamp:
        """The operator's stop of ``reference`` at ``t_s``: the rest point stays inside the profile's own
        ``envelope_m`` and the soft limits ``limits_m`` (low, high)."""
        xd, dxd = reference.sample(t_s)
        lo = max(limits_m[0], min(envelope_m[0], xd))
        hi = min(limits_m[1], max(envelope_m[1], xd))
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
