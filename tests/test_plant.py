"""The emulated VCCS against the paper's eqs (1)-(6), and its physics sanity (clamps, end stops)."""
from __future__ import annotations

import dataclasses
import math
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.config import Disturbance, PlantSection, load_section
from hil.resources import DEFAULT_EMULATOR_CONFIG
from hil import jit
from plant_emulator.physics import kernel
from plant_emulator.physics.ode3 import ode3_step
from plant_emulator.physics.plant import Plant

SEC = load_section(PlantSection, DEFAULT_EMULATOR_CONFIG, ("plant", "disturbance"))
PARAMS = SEC.plant
G = PARAMS.geometry
PS = G.supply_pressure_Pa
A1, A2 = G.area_cap_m2, G.area_rod_m2


def equilibrium_params(**kw):
    """At rest with no load and u = 0: A1 p1 = A2 p2 and p1 + p2 = p_s."""
    return dataclasses.replace(PARAMS, initial_p1_Pa=PS * A2 / (A1 + A2), initial_p2_Pa=PS * A1 / (A1 + A2), **kw)


def s(z):
    return 1.0 if z >= 0 else 0.0


def eq6(theta, t, state, u, f):
    """x2', x3' of eq (6), written out independently of the plant, with d = -f/m (eq (5) as printed)."""
    th1, th2, th3, th4, th5, th6 = theta
    x1, x2, p1, p2 = state
    x3 = A1 * p1 - A2 * p2
    V1 = G.volume_cap_0_m3 + A1 * (x1 + G.volume_offset_m)
    V2 = G.volume_rod_0_m3 - A2 * (x1 + G.volume_offset_m)
    h1, h2 = A1 / V1, A2 / V2
    g1 = s(u) * math.sqrt(PS - p1) + s(-u) * math.sqrt(p1)
    g2 = s(u) * math.sqrt(p2) + s(-u) * math.sqrt(PS - p2)
    d = -f(t) * th1
    terms2 = (th1 * x3, -th2 * x2, d)
    terms3 = (-(h1 * th3 + h2 * th6) * x2, -(h1 + h2) * th4 * (p1 - p2), (h1 * g1 + h2 * g2) * th5 * u)
    return terms2, terms3


def close(value, terms, rel=1e-9):
    """|value - sum(terms)| <= rel * sum|terms| (a relative tolerance that survives cancellation)."""
    return abs(value - math.fsum(terms)) <= rel * math.fsum(abs(z) for z in terms) + 1e-300


margin = 1e-6
states = st.tuples(
    st.floats(G.stroke_min_m + margin, G.stroke_max_m - margin),
    st.floats(-1.0, 1.0),
    st.floats(1.0, PS - 1.0),
    st.floats(1.0, PS - 1.0),
)
inputs = st.one_of(st.floats(-10.0, -1e-6), st.floats(1e-6, 10.0), st.just(0.0))


@settings(max_examples=400, deadline=None)
@given(state=states, u=inputs, t=st.floats(0.0, 20.0))
def test_derivatives_match_eq6(state, u, t):
    f = SEC.disturbance.force_N
    plant = Plant(PARAMS, disturbance=SEC.disturbance)
    before = plant.state
    xd, vd, p1d, p2d = plant.derivatives(t, state, u)
    assert plant.state == before                       # pure
    terms2, terms3 = eq6(PARAMS.theta, t, state, u, f)
    assert xd == state[1]
    assert close(vd, terms2), (vd, math.fsum(terms2))
    assert close(A1 * p1d - A2 * p2d, terms3), (A1 * p1d - A2 * p2d, math.fsum(terms3))


@settings(max_examples=200, deadline=None)
@given(state=states, u=inputs)
def test_pressure_derivatives_match_eq1_and_eq2(state, u):
    x, v, p1, p2 = state
    beta, ci, kq = PARAMS.bulk_modulus_Pa, PARAMS.internal_leakage_m3_per_s_Pa, PARAMS.flow_gain_m3_per_s_V_sqrtPa
    V1, V2 = G.chamber_volumes_m3(x)
    q1 = s(u) * kq * u * math.sqrt(PS - p1) + s(-u) * kq * u * math.sqrt(p1)
    q2 = s(u) * kq * u * math.sqrt(p2) + s(-u) * kq * u * math.sqrt(PS - p2)
    _, _, p1d, p2d = Plant(PARAMS).derivatives(0.0, state, u)
    assert close(p1d * V1 / beta, (-A1 * v, -ci * (p1 - p2), q1))
    assert close(p2d * V2 / beta, (A2 * v, ci * (p1 - p2), -q2))


def test_disturbance_sign_follows_eq5():
    """A1 p1 - A2 p2 = m a + b v + f: a positive f decelerates (d = -f/m)."""
    state = (0.0, 0.0, PARAMS.initial_p1_Pa, PARAMS.initial_p2_Pa)
    a0 = Plant(PARAMS).derivatives(0.0, state, 0.0)[1]
    a1 = Plant(PARAMS, disturbance=Disturbance(amplitude_N=0.0, frequency_Hz=0.0, offset_N=600.0)).derivatives(
        0.0, state, 0.0)[1]
    assert a1 - a0 == pytest.approx(-600.0 / PARAMS.mass_kg, rel=1e-12)


def test_state_attributes_reset_and_time():
    plant = Plant(PARAMS)
    assert plant.state == (PARAMS.initial_position_m, 0.0, PARAMS.initial_p1_Pa, PARAMS.initial_p2_Pa)
    assert plant.t_s == 0.0
    assert plant.theta == PARAMS.theta
    for _ in range(1000):
        plant.step(1.0)
    assert plant.t_s == pytest.approx(1000 * PARAMS.step_s, rel=1e-15)
    assert plant.state == (plant.x_m, plant.v_m_s, plant.p1_Pa, plant.p2_Pa)
    assert plant.load_force_N == pytest.approx(A1 * plant.p1_Pa - A2 * plant.p2_Pa, rel=1e-15)
    assert plant.x_m > 0.0
    plant.reset()
    assert plant.state == (PARAMS.initial_position_m, 0.0, PARAMS.initial_p1_Pa, PARAMS.initial_p2_Pa)
    assert plant.t_s == 0.0


def test_step_is_substeps_ode3_steps_with_u_held_bit_for_bit():
    """The compiled kernel equals the pure-Python reference ode3 over the derivatives, bit for bit.

    The disturbance varies in time, so this also pins the stage times t, t + h/2, t + 3h/4 of each sub-step.
    """
    plant = Plant(PARAMS, disturbance=SEC.disturbance)
    for _ in range(50):
        plant.step(3.0)
    for u in (-2.0, 0.0, 7.5):
        y, t0 = plant.state, plant.t_s
        h = PARAMS.step_s / PARAMS.substeps
        for k in range(PARAMS.substeps):
            y = ode3_step(lambda t, z: plant.derivatives(t, z, u), t0 + k * h, y, h)
        plant.step(u)
        assert plant.state == y


@pytest.mark.skipif(not jit.ENABLED, reason="VCCS_HIL_JIT=0: the kernels run as their Python source already")
def test_kernel_derivatives_equal_their_python_source():
    """numba compiles kernel.derivatives without fastmath: the same IEEE operations as the Python source."""
    c = kernel.parameters(PARAMS, SEC.disturbance)
    rng = random.Random(5)
    for _ in range(2000):
        args = (rng.uniform(0, 20), rng.uniform(-0.33, 0.33), rng.uniform(-1, 1), rng.uniform(-1e5, PS * 1.1),
                rng.uniform(-1e5, PS * 1.1), rng.choice([0.0, rng.uniform(-10, 10)]))
        assert kernel.derivatives(*args, c) == kernel.derivatives.py_func(*args, c)


def test_rest_stays_at_rest_with_u_zero():
    # Without leakage the closed valve holds the piston exactly.
    plant = Plant(equilibrium_params(internal_leakage_m3_per_s_Pa=0.0))
    for _ in range(5000):                                   # 5 s
        plant.step(0.0)
    x, v, p1, p2 = plant.state
    assert abs(x) < 1e-12 and abs(v) < 1e-12
    assert p1 == pytest.approx(PS * A2 / (A1 + A2), rel=1e-9)
    assert p2 == pytest.approx(PS * A1 / (A1 + A2), rel=1e-9)
    # With the Table 1 leakage it only creeps, at about Ci |p1 - p2| / A (a few um/s).
    plant = Plant(equilibrium_params())
    for _ in range(5000):
        plant.step(0.0)
    x, v, p1, p2 = plant.state
    creep = PARAMS.internal_leakage_m3_per_s_Pa * PS * abs(A1 - A2) / (A1 + A2) / A2   # m/s
    assert 0.0 <= x < creep * 5.0 and abs(v) < creep
    assert p1 == pytest.approx(PS * A2 / (A1 + A2), rel=1e-3)
    assert p2 == pytest.approx(PS * A1 / (A1 + A2), rel=1e-3)
    # The shipped (rounded) initial pressures are at rest to within a hair too.
    plant = Plant(PARAMS)
    for _ in range(1000):
        plant.step(0.0)
    assert abs(plant.x_m) < 1e-5 and abs(plant.v_m_s) < 1e-5


@pytest.mark.parametrize("u", [2.0, -2.0])
def test_positive_command_extends_negative_retracts(u):
    params = equilibrium_params()
    plant = Plant(params)
    plant.step(u)
    sign = 1.0 if u > 0 else -1.0
    assert sign * plant.v_m_s > 0.0
    assert sign * (plant.p1_Pa - params.initial_p1_Pa) > 0.0     # u > 0: p1 rises, p2 falls
    assert sign * (plant.p2_Pa - params.initial_p2_Pa) < 0.0
    for _ in range(200):
        plant.step(u)
    assert sign * plant.x_m > 0.0 and sign * plant.v_m_s > 0.0
    # steady extension speed near the no-load orifice speed, a sanity bound on kq
    assert abs(plant.v_m_s) < 2.0 * PARAMS.flow_gain_m3_per_s_V_sqrtPa * abs(u) * math.sqrt(PS) / A2


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_pressures_stay_physical_under_bang_bang(seed):
    rng = random.Random(seed)
    plant = Plant(PARAMS, disturbance=SEC.disturbance)
    u = 10.0
    hit_bounds = set()
    for k in range(3000):                                   # 3 s
        if k % rng.randint(5, 60) == 0:
            u = rng.choice([-10.0, 10.0, rng.uniform(-10.0, 10.0)])
        plant.step(u)
        x, v, p1, p2 = plant.state
        assert 0.0 <= p1 <= PS and 0.0 <= p2 <= PS, (k, plant.state)
        assert G.stroke_min_m <= x <= G.stroke_max_m, (k, plant.state)
        assert all(math.isfinite(z) for z in plant.state)
        hit_bounds.update(z for z in (p1, p2) if z in (0.0, PS))
    assert hit_bounds                                        # the clamps were exercised


def test_derivative_is_finite_outside_the_physical_pressure_range():
    d = Plant(PARAMS).derivatives(0.0, (0.0, 0.0, PS * 1.01, -1e3), 5.0)
    assert all(math.isfinite(z) for z in d)
    d = Plant(PARAMS).derivatives(0.0, (0.0, 0.0, -1e3, PS * 1.01), -5.0)
    assert all(math.isfinite(z) for z in d)


@pytest.mark.parametrize("u", [10.0, -10.0])
def test_end_stop_holds_under_full_command(u):
    plant = Plant(PARAMS, disturbance=SEC.disturbance)
    stop = G.stroke_max_m if u > 0 else G.stroke_min_m
    for _ in range(3000):
        plant.step(u)
        assert G.stroke_min_m <= plant.x_m <= G.stroke_max_m
    assert plant.x_m == stop and plant.v_m_s == 0.0
    for _ in range(500):                                      # stays there, pushed outward
        plant.step(u)
        assert plant.x_m == stop and plant.v_m_s == 0.0
    # on the stop, the outward net force does not accelerate it
    assert plant.derivatives(plant.t_s, plant.state, u)[1] == 0.0
    force_out = plant.load_force_N if u > 0 else -plant.load_force_N
    assert force_out > 0.0
    # and an inward command pulls it off the stop
    for _ in range(50):
        plant.step(-u)
    assert (plant.x_m < stop) if u > 0 else (plant.x_m > stop)


def test_impact_is_inelastic():
    params = dataclasses.replace(equilibrium_params(), initial_position_m=G.stroke_max_m - 1e-4)
    plant = Plant(params)
    for _ in range(100):
        plant.step(10.0)
    assert plant.x_m == G.stroke_max_m and plant.v_m_s == 0.0
