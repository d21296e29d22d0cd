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
  on the bounds (hil.control.projection.adapt).  The 6th entry of pi in (24)
  is -h2*x2*s3 (the paper prints -h2*s3, a typo: compare (21)).
* The chamber pressures p1, p2 of (20) and (24) are the measured ones (x31, x32).
"""
from __future__ import annotations

import math

from typing import Any

from hil.config import Adaptation, CylinderGeometry, DscGains
from hil.control.law import Controller
from hil.control.projection import adapt
from hil.jit import array, kernel

__all__ = ["C_A1", "C_A2", "C_ADAPTIVE", "C_D", "C_DECAY2", "C_DECAY3", "C_DT", "C_DTH", "C_EPS2", "C_EPS3",
           "C_GAMMA", "C_HI", "C_K1", "C_K2", "C_K3", "C_LO", "C_OFFSET", "C_PS", "C_TAU2", "C_TAU3", "C_U_MAX",
           "C_V01", "C_V02", "S_STARTED", "S_X2F", "S_X3F", "DscController"]

# Indices of the state array (estimates theta_1..6, the two filter states, "started").
S_X2F, S_X3F, S_STARTED = 6, 7, 8
# Indices of the constant array; 16.. hold dth (6), gamma (6), theta_min (6), theta_max (6).
(C_K1, C_K2, C_K3, C_TAU2, C_TAU3, C_EPS2, C_EPS3, C_D, C_A1, C_A2, C_PS, C_OFFSET, C_V01, C_V02, C_DECAY2,
 C_DECAY3) = range(16)
C_DTH, C_GAMMA, C_LO, C_HI = 16, 22, 28, 34
C_DT, C_ADAPTIVE, C_U_MAX = 40, 41, 42


class DscController(Controller):
    """RC when ``adaptive`` is False (estimates fixed at theta_initial), ARDSC when True.

    The arithmetic of one step is a kernel (:mod:`hil.jit`): compiled, 1.1 us instead of the 8 us of
    CPython, in the daemon's frame-to-command latency path; bit for bit the result of its source.
    """

    def __init__(self, gains: DscGains, geometry: CylinderGeometry, adaptation: Adaptation, *,
                 adaptive: bool, period_s: float, u_max_V: float) -> None:
        super().__init__(period_s=period_s, u_max_V=u_max_V)
        self.name = "ardsc" if adaptive else "rc"
        self.gains, self.geometry, self.adaptation, self.adaptive = gains, geometry, adaptation, adaptive
        geo = geometry
        lo, hi = adaptation.theta_min, adaptation.theta_max
        self._constants = array([
            *[0.0] * 8, geo.area_cap_m2, geo.area_rod_m2, geo.supply_pressure_Pa,
            geo.volume_offset_m, geo.volume_cap_0_m3, geo.volume_rod_0_m3, 0.0, 0.0,
            *(b - a for a, b in zip(lo, hi)), *adaptation.gamma, *lo, *hi,
            period_s, 1.0 if adaptive else 0.0, u_max_V])
        self._gains_changed()
        self._state = array([0.0] * 9)
        self.reset()
        _step(array([*adaptation.theta_initial, 0.0, 0.0, 0.0]), self._constants, 0.0, 0.0, 1.0e6, 1.0e6, 0.0,
              0.0)  # compile (or load the cached code) now, not in the first control period

    def _gains_changed(self) -> None:
        """The gains' entries of the constant array, and the filters' decay per period from tau2, tau3."""
        g, c = self.gains, self._constants
        for i, value in enumerate((g.k1_per_s, g.k2_per_s, g.k3_m_per_s_sqrtPa, g.tau2_s, g.tau3_s, g.eps2_m2_per_s3,
                                   g.eps3_N2_per_s, g.disturbance_bound_m_s2)):
            c[C_K1 + i] = value
        c[C_DECAY2], c[C_DECAY3] = math.exp(-self.period_s / g.tau2_s), math.exp(-self.period_s / g.tau3_s)

    def reset(self) -> None:
        st = self._state
        for i, theta in enumerate(self.adaptation.theta_initial):
            st[i] = theta
        st[S_X2F] = st[S_X3F] = st[S_STARTED] = 0.0

    @property
    def theta_hat(self) -> tuple[float, ...]:
        return tuple(float(theta) for theta in self._state[:6])

    def step(self, x_m: float, v_m_s: float, p1_Pa: float, p2_Pa: float,
             xd_m: float, dxd_m_s: float) -> float:
        return _step(self._state, self._constants, x_m, v_m_s, p1_Pa, p2_Pa, xd_m, dxd_m_s)


@kernel
def _sqrt_pos(value: float) -> float:
    return math.sqrt(value) if value > 0.0 else 0.0


@kernel
def _step(st: Any, c: Any, x_m: float, v_m_s: float, p1_Pa: float, p2_Pa: float,
          xd_m: float, dxd_m_s: float) -> float:
    """One step of eqs (9)-(26) on the state array ``st`` (updated in place); returns u in V, saturated."""
    th1, th2, th3, th4, th5, th6 = st[0], st[1], st[2], st[3], st[4], st[5]
    th1_min, th5_min = c[C_LO], c[C_LO + 4]
    a1, a2, ps = c[C_A1], c[C_A2], c[C_PS]
    started = st[S_STARTED] != 0.0

    # First surface and first filter, eqs (9)-(13).
    s1 = x_m - xd_m
    x2d = dxd_m_s - c[C_K1] * s1
    if not started:
        st[S_X2F] = x2d
    dx2f = (x2d - st[S_X2F]) / c[C_TAU2]
    s2 = v_m_s - st[S_X2F]

    # Second virtual control and second filter, eqs (14)-(17).
    x3da = (th2 * v_m_s + dx2f) / th1
    hb2 = c[C_DTH] * abs(x3da) + c[C_DTH + 1] * abs(v_m_s) + c[C_D]
    x3d = x3da - (c[C_K2] + hb2 * hb2 / (4.0 * c[C_EPS2])) * s2 / th1_min
    if not started:
        st[S_X3F] = x3d
        st[S_STARTED] = 1.0
    dx3f = (x3d - st[S_X3F]) / c[C_TAU3]
    s3 = a1 * p1_Pa - a2 * p2_Pa - st[S_X3F]

    # Control input, eq (20), on both branches of s(u).
    xs = x_m + c[C_OFFSET]
    h1 = a1 / (c[C_V01] + a1 * xs)
    h2 = a2 / (c[C_V02] - a2 * xs)
    dp = p1_Pa - p2_Pa
    demand = (h1 * th3 + h2 * th6) * v_m_s + (h1 + h2) * th4 * dp + dx3f
    us1 = -c[C_K3] * s3 / th5_min
    hb3_known = (h1 * c[C_DTH + 2] + h2 * c[C_DTH + 5]) * abs(v_m_s) + (h1 + h2) * c[C_DTH + 3] * abs(dp)
    robust3 = s3 / (4.0 * c[C_EPS3] * th5_min)
    u = 0.0
    u_abs = math.inf
    ua_used = gsum_used = 0.0
    for branch in range(2):
        positive = branch == 0
        if positive:
            gsum = h1 * _sqrt_pos(ps - p1_Pa) + h2 * _sqrt_pos(p2_Pa)
        else:
            gsum = h1 * _sqrt_pos(p1_Pa) + h2 * _sqrt_pos(ps - p2_Pa)
        if gsum < 1e-9:
            continue
        ua = demand / (th5 * gsum)
        hb3 = hb3_known + c[C_DTH + 4] * gsum * abs(ua)
        cand = ua + us1 - hb3 * hb3 * robust3 / gsum
        if (cand >= 0.0) == positive and abs(cand) < u_abs:
            u, u_abs, ua_used, gsum_used = cand, abs(cand), ua, gsum

    # Adaptation, eqs (23)-(25).
    if c[C_ADAPTIVE] != 0.0:
        dt = c[C_DT]
        pi = (x3da * s2, -v_m_s * s2, -h1 * v_m_s * s3, -(h1 + h2) * dp * s3,
              gsum_used * ua_used * s3, -h2 * v_m_s * s3)
        for i in range(6):
            st[i] = adapt(st[i], c[C_GAMMA + i] * pi[i], dt, c[C_LO + i], c[C_HI + i])

    st[S_X2F] = x2d + (st[S_X2F] - x2d) * c[C_DECAY2]
    st[S_X3F] = x3d + (st[S_X3F] - x3d) * c[C_DECAY3]
    u_max = c[C_U_MAX]
    return u_max if u > u_max else -u_max if u < -u_max else u
