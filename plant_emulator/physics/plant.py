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
from typing import Any

from hil.config import Disturbance, PlantParams
from hil.jit import array
from plant_emulator.physics import kernel

__all__ = ["Plant", "State"]

State = tuple[float, float, float, float]


class Plant:
    """The physical plant: states ``x_m, v_m_s, p1_Pa, p2_Pa`` at time ``t_s``.

    ``disturbance`` is f(t) of eq (5) in N (None means 0).  The integration runs
    in :mod:`plant_emulator.physics.kernel` (compiled); :attr:`parameters` is its
    parameter array, which a fault scenario may change between steps.
    """

    def __init__(self, params: PlantParams, *, disturbance: Disturbance | None = None) -> None:
        self.params = params
        self.disturbance = disturbance
        self.parameters = kernel.parameters(params, disturbance)
        g = params.geometry
        self._A1 = g.area_cap_m2
        self._A2 = g.area_rod_m2
        self._h = params.step_s / params.substeps
        self._n_sub = params.substeps
        self._y = array([0.0] * 4)
        self._inputs = array([0.0] * params.substeps)  # the held input of each sub-step of one step()
        self.reset()
        # compile (or load the cached code) both kernels now, not in the first period of a loop: the sub-step
        # kernel on a scratch copy of the state, so the plant stays at its initial state
        self.derivatives(0.0, self.state, 0.0)
        kernel.substeps(array(list(self._y)), self.parameters, 0.0, self._h, self._inputs, self._n_sub)

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the initial state of ``params`` (at rest) and t = 0."""
        p = self.params
        y = self._y
        y[0], y[1], y[2], y[3] = p.initial_position_m, 0.0, p.initial_p1_Pa, p.initial_p2_Pa
        self.t_s = 0.0
        self._n_steps = 0

    @property
    def state(self) -> State:
        """(x in m, v in m/s, p1 in Pa, p2 in Pa)."""
        y = self._y
        return float(y[0]), float(y[1]), float(y[2]), float(y[3])

    x_m = property(lambda self: float(self._y[0]), doc="Piston position in m (0 at mid-stroke).")
    v_m_s = property(lambda self: float(self._y[1]), doc="Piston velocity in m/s.")
    p1_Pa = property(lambda self: float(self._y[2]), doc="Cap-side chamber pressure in Pa.")
    p2_Pa = property(lambda self: float(self._y[3]), doc="Rod-side chamber pressure in Pa.")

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
        return float(self.parameters[kernel.C_PS])

    def set_supply_pressure(self, p_Pa: float) -> None:
        """A new supply pressure p_s from the next sub-step on (a fault of the power unit)."""
        if not p_Pa > 0.0:
            raise ValueError(f"supply pressure must be positive, got {p_Pa!r} Pa")
        self.parameters[kernel.C_PS] = float(p_Pa)

    @property
    def load_offset_N(self) -> float:
        """The constant part of f(t) of eq (5) now (the configured offset unless a fault added a load step)."""
        return float(self.parameters[kernel.C_OFFSET])

    def set_load_offset(self, offset_N: float) -> None:
        """A new constant part of f(t) of eq (5) in N from the next sub-step on, e.g. a load step."""
        self.parameters[kernel.C_OFFSET] = float(offset_N)

    def disturbance_N(self, t_s: float) -> float:
        """f(t) of eq (5) in N as the integration uses it now."""
        c = self.parameters
        return float(c[kernel.C_AMPLITUDE] * math.sin(c[kernel.C_OMEGA] * t_s + c[kernel.C_PHASE]) + c[kernel.C_OFFSET])

    def derivatives(self, t_s: float, state: State, u_V: float) -> State:
        """(x', v', p1', p2') at ``state`` and time ``t_s`` under input ``u_V`` (pure; no clamping)."""
        x, v, p1, p2 = state
        return kernel.derivatives(float(t_s), float(x), float(v), float(p1), float(p2), float(u_V), self.parameters)

    def step(self, u_V: float) -> None:
        """Advance by ``params.step_s``: ``substeps`` ode3 sub-steps with ``u_V`` held (zero-order hold).

        After each sub-step the pressures are clamped into [0, p_s] and the end
        stops are enforced (see the module docstring).
        """
        inputs = self._inputs
        for k in range(self._n_sub):
            inputs[k] = u_V
        self.step_with_inputs(inputs)

    @property
    def substep_s(self) -> float:
        """The length of one sub-step: ``params.step_s / params.substeps``."""
        return self._h

    def step_with_inputs(self, inputs: Any) -> None:
        """Advance by one step, sub-step k with ``inputs[k]`` held (``substeps`` entries, a hil.jit array).

        The input may change from one sub-step to the next: that is how the
        emulator applies a command from the first sub-step after it arrived.
        """
        kernel.substeps(self._y, self.parameters, self._n_steps * self.params.step_s, self._h, inputs, self._n_sub)
        self._n_steps += 1
        self.t_s = self._n_steps * self.params.step_s
