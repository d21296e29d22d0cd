"""The "true" valve-controlled asymmetric cylinder (VCCS) of the emulator: paper eqs (1)-(5).

State (x, v, p1, p2) in SI units (m, m/s, Pa, Pa); input u in volts (spool
proportional to u, assumption (4) of sec. 2), held constant over one step
(zero-order hold) and integrated with ``params.substeps`` fixed ode3 sub-steps.

Model, with p_r = 0 and C_e1 = C_e2 = 0 (sec. 2):

    V1/beta p1' = -A1 v - Ci (p1 - p2) + q1                       eq (1)
    V2/beta p2' =  A2 v + Ci (p1 - p2) - q2
    u >= 0:  q1 = kq u sqrt(p_s - p1),  q2 = kq u sqrt(p2)        eqs (2), (3)
    u <  0:  q1 = kq u sqrt(p1),        q2 = kq u sqrt(p_s - p2)
    m a = A1 p1 - A2 p2 - b v - f(t)                              eq (5) as printed

so eq (6) holds with d = -f/m (the paper writes d = f/m; the sign convention
of this project follows eq (5), see config/emulator.yaml).  The chamber volumes
come from ``CylinderGeometry.chamber_volumes_m3`` (V1 = V01 + A1 (x + offset),
V2 = V02 - A2 (x + offset)): read literally, eq (1)'s V1 = V01 + A1 x would reach
zero inside the +-0.3 m trajectory.

Two non-smooth effects are added so the emulator stays physical whatever the
controller commands:

* Pressures: the orifice roots are taken as sqrt(max(0, dp)) (no reverse flow
  through a metering edge whose pressure drop has the "wrong" sign), and after
  every sub-step p1 and p2 are clamped into [0, p_s] -- a simple cavitation
  (p >= 0) and relief-valve (p <= p_s) model.
* Mechanical end stops at ``geometry.stroke_min_m`` / ``stroke_max_m``: after
  every sub-step a position beyond a stop is put on the stop and a velocity
  pointing outward is zeroed (a perfectly inelastic impact); while on a stop,
  the derivative drops any outward acceleration, so an outward net force holds
  the piston against the stop instead of pushing it through.

Inside the stroke and with pressures in [0, p_s] neither effect is active and
``derivatives`` is exactly eqs (1)-(5).
"""
from __future__ import annotations

import math
from collections.abc import Callable

from hil.config import PlantParams
from plant_emulator.ode3 import ode3_step

State = tuple[float, float, float, float]


class Plant:
    """The physical plant: states ``x_m, v_m_s, p1_Pa, p2_Pa`` at time ``t_s``.

    ``disturbance`` is f(t) of eq (5) in N (a callable of t in s; None means 0).
    """

    def __init__(self, params: PlantParams, *,
                 disturbance: Callable[[float], float] | None = None) -> None:
        self.params = params
        self.disturbance = disturbance
        g = params.geometry
        self._A1 = g.area_cap_m2
        self._A2 = g.area_rod_m2
        self._ps = g.supply_pressure_Pa
        self._x_min = g.stroke_min_m
        self._x_max = g.stroke_max_m
        self._h = params.step_s / params.substeps
        self._n_sub = params.substeps
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the initial state of ``params`` (at rest) and t = 0."""
        p = self.params
        self.x_m = float(p.initial_position_m)
        self.v_m_s = 0.0
        self.p1_Pa = float(p.initial_p1_Pa)
        self.p2_Pa = float(p.initial_p2_Pa)
        self.t_s = 0.0
        self._n_steps = 0
        self._k_sub = 0                  # sub-steps done in the current step (substep())
        self._sub_u: float | None = None  # the input of the cached derivative of substep()
        self._sub_f: Callable[[float, State], State] | None = None

    @property
    def state(self) -> State:
        """(x in m, v in m/s, p1 in Pa, p2 in Pa)."""
        return (self.x_m, self.v_m_s, self.p1_Pa, self.p2_Pa)

    @property
    def load_force_N(self) -> float:
        """x3 of eq (6): the hydraulic force A1 p1 - A2 p2."""
        return self._A1 * self.p1_Pa - self._A2 * self.p2_Pa

    @property
    def theta(self) -> tuple[float, float, float, float, float, float]:
        """The true parameter vector of eq (6) (``PlantParams.theta``)."""
        return self.params.theta

    # ------------------------------------------------------------- dynamics
    @property
    def supply_pressure_Pa(self) -> float:
        """p_s now (the configured one unless a fault changed it)."""
        return self._ps

    def set_supply_pressure(self, p_Pa: float) -> None:
        """A new supply pressure p_s from the next sub-step on (a fault of the power unit)."""
        if not p_Pa > 0.0:
            raise ValueError(f"supply pressure must be positive, got {p_Pa!r} Pa")
        self._ps = float(p_Pa)
        self._sub_f = None  # the cached derivative holds the old p_s

    def set_disturbance(self, force_N: Callable[[float], float] | None) -> None:
        """A new f(t) of eq (5) in N from the next sub-step on (None: 0), e.g. a load step."""
        self.disturbance = force_N
        self._sub_f = None

    def _rhs(self, u_V: float) -> Callable[[float, State], State]:
        """The derivative f(t, state) for a held input u: a flat closure over precomputed constants."""
        p, g = self.params, self.params.geometry
        A1, A2, ps = g.area_cap_m2, g.area_rod_m2, self._ps
        V01 = g.volume_cap_0_m3 + A1 * g.volume_offset_m   # V1 = V01' + A1 x
        V02 = g.volume_rod_0_m3 - A2 * g.volume_offset_m   # V2 = V02' - A2 x
        beta, Ci = p.bulk_modulus_Pa, p.internal_leakage_m3_per_s_Pa
        inv_m, b = 1.0 / p.mass_kg, p.friction_N_s_per_m
        x_min, x_max = g.stroke_min_m, g.stroke_max_m
        kqu = p.flow_gain_m3_per_s_V_sqrtPa * u_V
        extend = u_V >= 0.0                                  # s(u) of eq (3)
        dist = self.disturbance
        sqrt = math.sqrt

        def f(t: float, y: State) -> State:
            x, v, p1, p2 = y
            if extend:   # P -> A (cap side), B -> T (rod side)
                d1 = ps - p1
                d2 = p2
            else:        # P -> B, A -> T
                d1 = p1
                d2 = ps - p2
            q1 = kqu * sqrt(d1) if d1 > 0.0 else 0.0
            q2 = kqu * sqrt(d2) if d2 > 0.0 else 0.0
            leak = Ci * (p1 - p2)
            dp1 = beta * (q1 - A1 * v - leak) / (V01 + A1 * x)
            dp2 = beta * (A2 * v + leak - q2) / (V02 - A2 * x)
            force = A1 * p1 - A2 * p2 - b * v
            if dist is not None:
                force -= dist(t)
            a = force * inv_m
            # End stops: no outward acceleration while on (or beyond) a stop.
            if x >= x_max:
                if v >= 0.0 and a > 0.0:
                    a = 0.0
            elif x <= x_min:
                if v <= 0.0 and a < 0.0:
                    a = 0.0
            return (v, a, dp1, dp2)

        return f

    def derivatives(self, t_s: float, state: State, u_V: float) -> State:
        """(x', v', p1', p2') at ``state`` and time ``t_s`` under input ``u_V`` (pure; no clamping)."""
        return self._rhs(u_V)(t_s, tuple(state))

    def step(self, u_V: float) -> None:
        """Advance by ``params.step_s``: ``substeps`` ode3 sub-steps with ``u_V`` held (zero-order hold).

        After each sub-step the pressures are clamped into [0, p_s] and the end
        stops are enforced (see the module docstring).
        """
        if self._k_sub:
            raise RuntimeError(f"step() in the middle of a step ({self._k_sub} of {self._n_sub} sub-steps done)")
        f = self._rhs(float(u_V))
        h, ps, x_min, x_max = self._h, self._ps, self._x_min, self._x_max
        t0 = self._n_steps * self.params.step_s
        y = (self.x_m, self.v_m_s, self.p1_Pa, self.p2_Pa)
        for k in range(self._n_sub):
            y = _constrain(ode3_step(f, t0 + k * h, y, h), x_min, x_max, ps)
        self.x_m, self.v_m_s, self.p1_Pa, self.p2_Pa = y
        self._n_steps += 1
        self.t_s = self._n_steps * self.params.step_s

    @property
    def substep_s(self) -> float:
        """The length of one sub-step: ``params.step_s / params.substeps``."""
        return self._h

    def substep(self, u_V: float) -> None:
        """Advance by one sub-step (``substep_s``) with ``u_V`` held.

        ``substeps`` calls of ``substep(u)`` with the same u give bit for bit the
        state of one ``step(u)`` (same stage times, same arithmetic, same clamps);
        the input may change from one sub-step to the next, which is how the
        emulator applies a command from the first sub-step after it arrived.
        ``t_s`` is the time at the end of the sub-step.
        """
        u_V = float(u_V)
        f = self._sub_f
        if f is None or u_V != self._sub_u:
            f = self._sub_f = self._rhs(u_V)
            self._sub_u = u_V
        h, ps = self._h, self._ps
        k = self._k_sub
        t = self._n_steps * self.params.step_s + k * h
        self.x_m, self.v_m_s, self.p1_Pa, self.p2_Pa = _constrain(
            ode3_step(f, t, (self.x_m, self.v_m_s, self.p1_Pa, self.p2_Pa), h), self._x_min, self._x_max, ps)
        k += 1
        if k == self._n_sub:
            self._n_steps += 1
            self._k_sub = 0
            self.t_s = self._n_steps * self.params.step_s
        else:
            self._k_sub = k
            self.t_s = self._n_steps * self.params.step_s + k * h


def _constrain(y: State, x_min: float, x_max: float, ps: float) -> State:
    """After a sub-step: the inelastic end stops and the pressure clamp into [0, p_s] (module docstring)."""
    x, v, p1, p2 = y
    if x >= x_max:
        x = x_max
        if v > 0.0:
            v = 0.0
    elif x <= x_min:
        x = x_min
        if v < 0.0:
            v = 0.0
    if p1 < 0.0:
        p1 = 0.0
    elif p1 > ps:
        p1 = ps
    if p2 < 0.0:
        p2 = 0.0
    elif p2 > ps:
        p2 = ps
    return x, v, p1, p2
