"""Control laws: projection bounds, saturation, anti-windup, adaptation direction."""
from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil import jit
from hil.control import DscController, PidController, dsc, make_controller
from hil.control.projection import adapt, project
from hil.tools.sim import run_offline

finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e12, max_value=1e12)


@settings(max_examples=300, deadline=None)
@given(lo=st.floats(0.1, 10), width=st.floats(0.0, 10), start=st.floats(0, 1),
       rates=st.lists(finite, min_size=1, max_size=50), dt=st.floats(1e-6, 1.0))
def test_adapt_never_leaves_the_bounds(lo, width, start, rates, dt):
    hi = lo + width
    theta = lo + start * width
    for rate in rates:
        theta = adapt(theta, rate, dt, lo, hi)
        assert lo <= theta <= hi


@settings(max_examples=300, deadline=None)
@given(lo=st.floats(0.1, 10), width=st.floats(1e-3, 10), frac_hat=st.floats(0, 1), frac_true=st.floats(0, 1),
       rate=finite, on_bound=st.sampled_from([None, "lo", "hi"]))
def test_projection_property_26(lo, width, frac_hat, frac_true, rate, on_bound):
    """(26b) per entry with Gamma = 1: theta_tilde*(pi - Proj(pi)) <= 0 for every true theta in the set."""
    hi = lo + width
    hat = {"lo": lo, "hi": hi, None: lo + frac_hat * width}[on_bound]
    true = lo + frac_true * width
    assert (true - hat) * (rate - project(hat, rate, lo, hi)) <= 1e-12 * max(1.0, abs(rate))
    if on_bound == "hi" and rate > 0 or on_bound == "lo" and rate < 0:
        assert project(hat, rate, lo, hi) == 0.0
    elif on_bound is None and lo < hat < hi:
        assert project(hat, rate, lo, hi) == rate


def _ardsc(sim_config, gains="paper"):
    sim, _ = sim_config
    return make_controller(sim.controller, law="ardsc", gains=gains)


@settings(max_examples=200, deadline=None)
@given(steps=st.lists(st.tuples(st.floats(-0.4, 0.4), st.floats(-2, 2), st.floats(-1e6, 2e7),
                                st.floats(-1e6, 2e7), st.floats(-0.4, 0.4), st.floats(-2, 2)),
                      min_size=1, max_size=40))
def test_ardsc_estimates_stay_bounded_and_command_saturated(sim_config, steps):
    """Adversarial measurements (even unphysical pressures) keep every estimate in its bounds."""
    ctrl = _ardsc(sim_config)
    lo, hi = ctrl.adaptation.theta_min, ctrl.adaptation.theta_max
    for x, v, p1, p2, xd, dxd in steps:
        u = ctrl.step(x, v, p1, p2, xd, dxd)
        assert math.isfinite(u) and abs(u) <= ctrl.u_max_V
        assert all(a <= t <= b for a, t, b in zip(lo, ctrl.theta_hat, hi))


def test_rc_keeps_estimates_fixed(sim_config):
    sim, _ = sim_config
    rc = make_controller(sim.controller, law="rc")
    for k in range(100):
        rc.step(0.001 * k, 0.1, 3e6, 6e6, 0.0, 0.3)
    assert rc.theta_hat == sim.controller.adaptation.theta_initial


def test_dsc_command_sign_follows_demand(sim_config):
    """Behind the reference -> extend (u > 0); ahead -> retract (u < 0); filters start at their targets."""
    sim, _ = sim_config
    for law in ("rc", "ardsc"):
        ctrl = make_controller(sim.controller, law=law)
        assert ctrl.step(0.0, 0.0, 2.9593e6, 6.0407e6, 0.01, 0.0) > 0
        ctrl.reset()
        assert ctrl.step(0.0, 0.0, 2.9593e6, 6.0407e6, -0.01, 0.0) < 0


def test_reset_restarts_the_law(sim_config):
    ctrl = _ardsc(sim_config)
    first = [ctrl.step(0.0, 0.0, 3e6, 6e6, 0.001 * k, 0.3) for k in range(50)]
    ctrl.reset()
    again = [ctrl.step(0.0, 0.0, 3e6, 6e6, 0.001 * k, 0.3) for k in range(50)]
    assert first == again


def test_pid_anti_windup_holds_integrator_in_saturation(sim_config):
    sim, _ = sim_config
    pid = make_controller(sim.controller, law="pid")
    assert isinstance(pid, PidController)
    for _ in range(2000):  # 2 s, 1 m behind: saturated all along
        assert pid.step(0.0, 0.0, 0, 0, 1.0, 0.0) == pid.u_max_V
    # Error reverses: the command must leave saturation at once (no wound-up integrator).
    assert pid.step(0.0, 0.0, 0, 0, -0.02, 0.0) < 0


def test_unknown_law_and_kwargs_are_rejected(sim_config):
    sim, _ = sim_config
    with pytest.raises(ValueError, match="unknown control law 'lqr'"):
        make_controller(sim.controller, law="lqr")
    with pytest.raises(TypeError):
        DscController(sim.controller.gain_set().ardsc, sim.controller.geometry, sim.controller.adaptation,
                      adaptive=True, period_s=1e-3, u_max_V=10, gain=3)


def test_case1_estimates_of_theta1_and_theta2_move_toward_truth(sim_config):
    """Case 1 from theta1 = 0.0017 (sec. 4) and theta2 = 5.0 (off the true 5.25): both get closer."""
    sim, plant = sim_config
    adaptation = sim.controller.adaptation
    start = (0.0017, 5.0) + adaptation.theta_initial[2:]
    sim2 = replace(sim, controller=replace(sim.controller, adaptation=replace(adaptation, theta_initial=start)))
    rec = run_offline(sim2, plant, law="ardsc", case=1, duration_s=15.0)
    true = plant.plant.theta
    final = rec.theta_hat[-1]
    for i in (0, 1):
        assert abs(final[i] - true[i]) < 0.5 * abs(start[i] - true[i]), (i, start[i], final[i], true[i])


@pytest.mark.skipif(not jit.ENABLED, reason="VCCS_HIL_JIT=0: the kernels run as their Python source already")
@pytest.mark.parametrize("law", ["rc", "ardsc"])
def test_compiled_dsc_step_equals_its_python_source(sim_config, law):
    """hil.jit promises bit-for-bit results of the source: the compiled step against its py_func."""
    sim, plant = sim_config
    rec = run_offline(sim, plant, law="ardsc", case=2, duration_s=3.0)
    compiled = make_controller(sim.controller, law=law)
    state = list(compiled._state)
    dt = sim.controller.period_s
    for i in range(1, len(rec.t_s)):
        args = (rec.x_m[i], (rec.x_m[i] - rec.x_m[i - 1]) / dt, rec.p1_Pa[i], rec.p2_Pa[i], rec.xd_m[i],
                (rec.xd_m[i] - rec.xd_m[i - 1]) / dt)
        assert compiled.step(*args) == dsc._step.py_func(state, list(compiled._constants), *args)
        assert list(compiled._state) == state
