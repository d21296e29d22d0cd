"""The plant's hot loop, compiled (hil.jit, numba): eqs (1)-(5) and the ode3 sub-steps.

Why compiled: the emulator integrates 4 sub-steps of 3 stage evaluations every
1 ms period; in CPython that is the largest share of the emulator's CPU and of
the lock-step round trip (the figures: docs/performance.md).  Compiled
(``numba.njit``, no fastmath, so every operation is the IEEE one CPython does,
in the same order), it gives bit for bit the state of the pure-Python
reference (:func:`plant_emulator.physics.ode3.ode3_step` over :func:`derivatives`;
tests/test_plant.py checks it).

The parameters travel as one float64 array (indices ``C_*`` below) that the
caller may change between calls: a fault scenario lowers the supply pressure or
adds a load force by writing into it.
"""
from __future__ import annotations

import math

from typing import Any

from hil.config import Disturbance, PlantParams
from hil.jit import array, kernel

__all__ = ["C_A1", "C_A2", "C_AMPLITUDE", "C_B", "C_BETA", "C_CI", "C_INV_M", "C_KQ", "C_OFFSET", "C_OMEGA",
           "C_PHASE", "C_PS", "C_V01", "C_V02", "C_X_MAX", "C_X_MIN", "N_PARAMETERS", "derivatives", "parameters",
           "substeps"]

# Indices into the parameter array of :func:`parameters`.
C_PS, C_A1, C_A2, C_V01, C_V02, C_BETA, C_CI, C_INV_M, C_B, C_X_MIN, C_X_MAX, C_KQ = range(12)
C_AMPLITUDE, C_OMEGA, C_PHASE, C_OFFSET = range(12, 16)
N_PARAMETERS = 16


def parameters(params: PlantParams, disturbance: Disturbance | None) -> Any:
    """The parameter array of the kernel (indices ``C_*``) for ``params`` and f(t) of eq (5) (None: f = 0)."""
    g = params.geometry
    c = [0.0] * N_PARAMETERS
    c[C_PS], c[C_A1], c[C_A2] = g.supply_pressure_Pa, g.area_cap_m2, g.area_rod_m2
    # V1 = V01 + A1 (x + offset) = (V01 + A1 offset) + A1 x, likewise V2 (module docstring of plant.py)
    c[C_V01] = g.volume_cap_0_m3 + g.area_cap_m2 * g.volume_offset_m
    c[C_V02] = g.volume_rod_0_m3 - g.area_rod_m2 * g.volume_offset_m
    c[C_BETA], c[C_CI] = params.bulk_modulus_Pa, params.internal_leakage_m3_per_s_Pa
    c[C_INV_M], c[C_B] = 1.0 / params.mass_kg, params.friction_N_s_per_m
    c[C_X_MIN], c[C_X_MAX] = g.stroke_min_m, g.stroke_max_m
    c[C_KQ] = params.flow_gain_m3_per_s_V_sqrtPa
    if disturbance is not None:
        c[C_AMPLITUDE], c[C_PHASE], c[C_OFFSET] = disturbance.amplitude_N, disturbance.phase_rad, disturbance.offset_N
        c[C_OMEGA] = 2.0 * math.pi * disturbance.frequency_Hz   # as Disturbance.force_N computes it
    return array(c)


@kernel
def derivatives(t: float, x: float, v: float, p1: float, p2: float, u: float,
                c: Any) -> tuple[float, float, float, float]:
    """(x', v', p1', p2') of eqs (1)-(5) at time t under input u (V); end stops hold outward acceleration."""
    ps, a1, a2 = c[C_PS], c[C_A1], c[C_A2]
    kqu = c[C_KQ] * u
    if u >= 0.0:   # s(u) of eq (3): P -> A (cap side), B -> T (rod side)
        d1 = ps - p1
        d2 = p2
    else:          # P -> B, A -> T
        d1 = p1
        d2 = ps - p2
    q1 = kqu * math.sqrt(d1) if d1 > 0.0 else 0.0
    q2 = kqu * math.sqrt(d2) if d2 > 0.0 else 0.0
    leak = c[C_CI] * (p1 - p2)
    beta = c[C_BETA]
    dp1 = beta * (q1 - a1 * v - leak) / (c[C_V01] + a1 * x)
    dp2 = beta * (a2 * v + leak - q2) / (c[C_V02] - a2 * x)
    force = a1 * p1 - a2 * p2 - c[C_B] * v
    force -= c[C_AMPLITUDE] * math.sin(c[C_OMEGA] * t + c[C_PHASE]) + c[C_OFFSET]
    a = force * c[C_INV_M]
    if x >= c[C_X_MAX]:
        if v >= 0.0 and a > 0.0:
            a = 0.0
    elif x <= c[C_X_MIN]:
        if v <= 0.0 and a < 0.0:
            a = 0.0
    return v, a, dp1, dp2


@kernel
def substeps(y: Any, c: Any, t0: float, h: float, inputs: Any, n: int) -> None:
    """Advance ``y = [x, v, p1, p2]`` in place by n ode3 sub-steps of h from t0, sub-step k with inputs[k].

    After each sub-step the end stops and the pressure clamp into [0, p_s] apply
    (plant.py's module docstring).
    """
    x, v, p1, p2 = y[0], y[1], y[2], y[3]
    w1, w2, w3 = h * (2.0 / 9.0), h * (1.0 / 3.0), h * (4.0 / 9.0)
    ha, hb = 0.5 * h, 0.75 * h
    ps, x_min, x_max = c[C_PS], c[C_X_MIN], c[C_X_MAX]
    for k in range(n):
        t, u = t0 + k * h, inputs[k]
        a0, a1, a2, a3 = derivatives(t, x, v, p1, p2, u, c)
        b0, b1, b2, b3 = derivatives(t + ha, x + ha * a0, v + ha * a1, p1 + ha * a2, p2 + ha * a3, u, c)
        e0, e1, e2, e3 = derivatives(t + hb, x + hb * b0, v + hb * b1, p1 + hb * b2, p2 + hb * b3, u, c)
        x = x + w1 * a0 + w2 * b0 + w3 * e0
        v = v + w1 * a1 + w2 * b1 + w3 * e1
        p1 = p1 + w1 * a2 + w2 * b2 + w3 * e2
        p2 = p2 + w1 * a3 + w2 * b3 + w3 * e3
        if x >= x_max:
            x = x_max
            if v > 0.0:
                v = 0.0
        elif x <= x_min:
            x = x_min
            if v < 0.0:
                v = 0.0
        p1 = 0.0 if p1 < 0.0 else ps if p1 > ps else p1
        p2 = 0.0 if p2 < 0.0 else ps if p2 > ps else p2
    y[0], y[1], y[2], y[3] = x, v, p1, p2
