"""Convergence order of the fixed-step Bogacki-Shampine integrator (ode3), alone and on the plant."""
from __future__ import annotations

import dataclasses
import math

import pytest

from hil.config import PlantSection, load_section
from hil.resources import DEFAULT_EMULATOR_CONFIG
from plant_emulator.physics.ode3 import ode3_step
from plant_emulator.physics.plant import Plant


def integrate(f, y0, t_end, n):
    h = t_end / n
    y = tuple(y0)
    for k in range(n):
        y = ode3_step(f, k * h, y, h)
    return y


def orders(errors):
    return [math.log2(a / b) for a, b in zip(errors, errors[1:])]


def test_one_step_matches_the_butcher_tableau():
    # y' = t + y: the three stages evaluated by hand
    f = lambda t, y: (t + y[0],)
    t, y, h = 0.3, 1.2, 0.1
    k1 = t + y
    k2 = t + h / 2 + y + h / 2 * k1
    k3 = t + 3 * h / 4 + y + 3 * h / 4 * k2
    expected = y + h * (2 * k1 + 3 * k2 + 4 * k3) / 9
    assert ode3_step(f, t, (y,), h)[0] == pytest.approx(expected, rel=1e-15)


def test_third_order_on_forced_decay():
    # y' = -y + sin t, y(0) = 1: y = 1.5 e^-t + (sin t - cos t)/2
    f = lambda t, y: (-y[0] + math.sin(t),)
    t_end = 5.0
    exact = 1.5 * math.exp(-t_end) + 0.5 * (math.sin(t_end) - math.cos(t_end))
    errors = [abs(integrate(f, (1.0,), t_end, n)[0] - exact) for n in (25, 50, 100, 200)]
    for p in orders(errors):
        assert 2.8 <= p <= 3.2, (errors, orders(errors))


def test_third_order_on_linear_oscillator():
    # x'' = -w^2 x, x(0) = 1, v(0) = 0 (generic path, 2 states)
    w = 2.0
    f = lambda t, y: (y[1], -w * w * y[0])
    t_end = 3.0
    exact = (math.cos(w * t_end), -w * math.sin(w * t_end))
    errors = []
    for n in (40, 80, 160, 320):
        y = integrate(f, (1.0, 0.0), t_end, n)
        errors.append(math.hypot(y[0] - exact[0], y[1] - exact[1]))
    for p in orders(errors):
        assert 2.8 <= p <= 3.2, (errors, orders(errors))


def test_four_state_fast_path_equals_generic_path():
    # Two uncoupled problems in one 4-state vector, against the same integrated 2 + 2 separately.
    f4 = lambda t, y: (y[1], -4.0 * y[0] + math.sin(t), -y[2] + math.cos(3 * t), y[2] - 0.5 * y[3])
    fa = lambda t, y: (y[1], -4.0 * y[0] + math.sin(t))
    fb = lambda t, y: (-y[0] + math.cos(3 * t), y[0] - 0.5 * y[1])
    y4 = integrate(f4, (1.0, 0.5, -0.3, 2.0), 2.0, 37)
    ya = integrate(fa, (1.0, 0.5), 2.0, 37)
    yb = integrate(fb, (-0.3, 2.0), 2.0, 37)
    assert y4 == pytest.approx(ya + yb, rel=1e-14, abs=1e-15)
    # and the 4-state path is 3rd order too
    ref = integrate(f4, (1.0, 0.5, -0.3, 2.0), 2.0, 20000)
    errors = [max(abs(a - b) for a, b in zip(integrate(f4, (1.0, 0.5, -0.3, 2.0), 2.0, n), ref))
              for n in (25, 50, 100)]
    for p in orders(errors):
        assert 2.8 <= p <= 3.2, (errors, orders(errors))


def test_third_order_on_the_plant_self_convergence():
    """Small u, smooth disturbance, no stop or clamp active: ode3 sub-step refinement converges at order 3."""
    sec = load_section(PlantSection, DEFAULT_EMULATOR_CONFIG, ("plant", "disturbance"))
    base = dataclasses.replace(sec.plant, step_s=0.01)   # 10 ms steps, h = 2.5 ms .. 0.31 ms: asymptotic, above round-off
    ps = base.geometry.supply_pressure_Pa

    def run(substeps):
        plant = Plant(dataclasses.replace(base, substeps=substeps), disturbance=sec.disturbance)
        for k in range(30):                               # 0.3 s, u piecewise constant per step
            plant.step(0.5 + 0.3 * math.sin(0.2 * k))
        return plant.state

    ref = run(1024)
    assert all(0.05 * ps < p < 0.95 * ps for p in ref[2:])          # the clamps never acted
    assert base.geometry.stroke_min_m < ref[0] < base.geometry.stroke_max_m
    scale = (0.01, 0.1, ps, ps)                                      # m, m/s, Pa, Pa
    errors = [max(abs(a - b) / s for a, b, s in zip(run(n), ref, scale)) for n in (4, 8, 16, 32)]
    obs = orders(errors)
    for p in obs:
        assert 2.8 <= p <= 3.2, (errors, obs)
