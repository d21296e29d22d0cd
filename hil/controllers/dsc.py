"""Robust dynamic surface control (RC) and its adaptive form (ARDSC), eqs (9)-(26).

Choices the paper leaves open, made here (see docs/control.md):

* Filters (11) and (15) are discretised exactly for a zero-order-held input:
  x_f <- x_d + (x_f - x_d)*exp(-T/tau).  Their derivatives are (x_d - x_f)/tau at
  the sampling instant, before the update; their initial conditions are (11), (15):
  x_f(0) = x_d(0) on the first step after reset().
* Robust terms, Bin Yao's smooth form.  With the uncertainty bound
  h2 = dth1*|x3d^a| + dth2*|x2| + D (dth = theta_max - theta_min, D of eq (8)),
  x3d^s2 = -h2^2/(4*eps2*theta1_min) * s2, which gives s2*x3d^s2 <= 0 and
  s2*(theta1*x3d^s2 + uncertain terms of (18)) <= eps2.  Likewise in (21), with
  h3 = (h1*dth3 + h2*dth6)*|x2| + (h1+h2)*dth4*|p1-p2| + dth5*G*|u_a|,
  u_s2 = -h3^2/(4*eps3*theta5_min*G) * s3.
* u = u_a + u_s1 + u_s2 needs G = h1*g1 + h2*g2, which depends on the sign of u
  (eq (6)).  Both branches are solved; the branch whose result has the sign it
  assumed is taken; when both are consistent the smaller |u| wins, when neither
  is, u = 0 (a narrow band around zero flow demand).
* The adaptation (23) is a forward-Euler step with the projection (25), stopped
  on the bounds (hil.controllers.projection.adapt).  The 6th entry of pi in (24)
  is -h2*x2*s3 (the paper prints -h2*s3, a typo: compare (21)).
* The chamber pressures p1, p2 of (20) and (24) are the measured ones (x31, x32).
"""
from __future__ import annotations

import math

from hil.config import Adaptation, CylinderGeometry, DscGains
from hil.controllers.base import Controller
from hil.controllers.projection import adapt


class DscController(Controller):
    """RC when ``adaptive`` is False (estimates fixed at theta_initial), ARDSC when True."""

    def __init__(self, gains: DscGains, geometry: CylinderGeometry, adaptation: Adaptation, *,
                 adaptive: bool, period_s: float, u_max_V: float) -> None:
        super().__init__(period_s=period_s, u_max_V=u_max_V)
        self.name = "ardsc" if adaptive else "rc"
        self.gains, self.geometry, self.adaptation, self.adaptive = gains, geometry, adaptation, adaptive
        self._lo = adaptation.theta_min
        self._hi = adaptation.theta_max
        self._dth = tuple(hi - lo for lo, hi in zip(self._lo, self._hi))
        self._gamma = adaptation.gamma
        self._decay2 = math.exp(-period_s / gains.tau2_s)
        self._decay3 = math.exp(-period_s / gains.tau3_s)
        self.reset()

    def reset(self) -> None:
        self._th = list(self.adaptation.theta_initial)
        self._x2f = self._x3f = 0.0
        self._started = False

    @property
    def theta_hat(self) -> tuple[float, ...]:
        return tuple(self._th)

    def step(self, x_m: float, v_m_s: float, p1_Pa: float, p2_Pa: float,
             xd_m: float, dxd_m_s: float) -> float:
        g, geo, th, dth = self.gains, self.geometry, self._th, self._dth
        th1, th2, th3, th4, th5, th6 = th
        th1_min, th5_min = self._lo[0], self._lo[4]
        a1, a2, ps = geo.area_cap_m2, geo.area_rod_m2, geo.supply_pressure_Pa

        # First surface and first filter, eqs (9)-(13).
        s1 = x_m - xd_m
        x2d = dxd_m_s - g.k1_per_s * s1
        if not self._started:
            self._x2f = x2d
        dx2f = (x2d - self._x2f) / g.tau2_s
        s2 = v_m_s - self._x2f

        # Second virtual control and second filter, eqs (14)-(17).
        x3da = (th2 * v_m_s + dx2f) / th1
        hb2 = dth[0] * abs(x3da) + dth[1] * abs(v_m_s) + g.disturbance_bound_m_s2
        x3d = x3da - (g.k2_per_s + hb2 * hb2 / (4.0 * g.eps2_m2_per_s3)) * s2 / th1_min
        if not self._started:
            self._x3f = x3d
            self._started = True
        dx3f = (x3d - self._x3f) / g.tau3_s
        s3 = a1 * p1_Pa - a2 * p2_Pa - self._x3f

        # Control input, eq (20), on both branches of s(u).
        xs = x_m + geo.volume_offset_m
        h1 = a1 / (geo.volume_cap_0_m3 + a1 * xs)
        h2 = a2 / (geo.volume_rod_0_m3 - a2 * xs)
        dp = p1_Pa - p2_Pa
        demand = (h1 * th3 + h2 * th6) * v_m_s + (h1 + h2) * th4 * dp + dx3f
        us1 = -g.k3_m_per_s_sqrtPa * s3 / th5_min
        hb3_known = (h1 * dth[2] + h2 * dth[5]) * abs(v_m_s) + (h1 + h2) * dth[3] * abs(dp)
        robust3 = s3 / (4.0 * g.eps3_N2_per_s * th5_min)
        u = 0.0
        u_abs = math.inf
        ua_used = gsum_used = 0.0
        for positive in (True, False):
            if positive:
                gsum = h1 * _sqrt_pos(ps - p1_Pa) + h2 * _sqrt_pos(p2_Pa)
            else:
                gsum = h1 * _sqrt_pos(p1_Pa) + h2 * _sqrt_pos(ps - p2_Pa)
            if gsum < 1e-9:
                continue
            ua = demand / (th5 * gsum)
            hb3 = hb3_known + dth[4] * gsum * abs(ua)
            cand = ua + us1 - hb3 * hb3 * robust3 / gsum
            if (cand >= 0.0) == positive and abs(cand) < u_abs:
                u, u_abs, ua_used, gsum_used = cand, abs(cand), ua, gsum

        # Adaptation, eqs (23)-(25).
        if self.adaptive:
            dt, gam, lo, hi = self.period_s, self._gamma, self._lo, self._hi
            pi = (x3da * s2, -v_m_s * s2, -h1 * v_m_s * s3, -(h1 + h2) * dp * s3,
                  gsum_used * ua_used * s3, -h2 * v_m_s * s3)
            for i in range(6):
                th[i] = adapt(th[i], gam[i] * pi[i], dt, lo[i], hi[i])

        self._x2f = x2d + (self._x2f - x2d) * self._decay2
        self._x3f = x3d + (self._x3f - x3d) * self._decay3
        return self.saturate(u)


def _sqrt_pos(value: float) -> float:
    return math.sqrt(value) if value > 0.0 else 0.0
