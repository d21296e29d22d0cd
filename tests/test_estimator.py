"""The daemon's velocity estimator (hil/control/estimator.py): steady on a steady stream, the gap's gain after a gap."""
from __future__ import annotations

import pytest

from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.control.estimator import VelocityEstimator

CFG = load_daemon_config(DEFAULT_DAEMON_CONFIG)
PERIOD_S = CFG.controller.period_s


def _estimator() -> VelocityEstimator:
    return VelocityEstimator.for_config(CFG.controller, CFG.estimator)


def _innovations(gaps: list[int], *, v_m_s: float = 0.37, a_m_s2: float = 3.0) -> list[float]:
    """The cylinder accelerating by ``a_m_s2`` that the model does not know (the force measured is the one
    that holds the velocity against the model's damping), sampled every period for 300 periods, then after
    each gap of ``gaps`` periods, then every period again: the innovations (m) of the samples after the
    first gap."""
    est = _estimator()
    theta1, theta2 = CFG.controller.adaptation.theta_initial[:2]
    k, out = 0, []
    pattern = [1] * 300 + gaps + [1] * 30
    for i, step in enumerate(pattern):
        k += step
        t = k * PERIOD_S
        holding_N = theta2 * (v_m_s + a_m_s2 * t) / theta1
        est.update(v_m_s * t + 0.5 * a_m_s2 * t * t, holding_N, step)
        if i >= 300:
            out.append(est.innovation_m)
    return out


def test_a_steady_stream_keeps_the_steady_gain():
    est = _estimator()
    for k in range(1000):
        est.update(1e-4 * k, 0.0, 1)
    assert est._P is None  # no covariance carried: the steady gain, the dozen operations of before


def test_after_a_gap_the_estimate_does_not_ring():
    """Gaps of 20, 2, 10 and 2 periods (a loaded machine, 0.37 m/s): with the one-period gain the velocity
    was corrected about k times too much after each, and the predictions rang to a millimetre and more
    (an estimator_disagreement fault; here -1.2, +6.3, -11.7 mm after the first); with the gap's gain the
    first is what the unknown acceleration moves the cylinder over 20 periods (0.6 mm, the force held over it
    adds a little), and the rest stay a fraction of it."""
    innovations = _innovations([20, 2, 10, 2], a_m_s2=3.0)
    assert abs(innovations[0]) < 1.2 * 0.5 * 3.0 * (20 * PERIOD_S) ** 2, innovations
    assert max(abs(i) for i in innovations[1:]) < 2.5e-4, innovations


@pytest.mark.parametrize("gap", [2, 5, 20])
def test_the_gain_after_a_gap_comes_back_to_the_steady_one(gap):
    est = _estimator()
    for k in range(300):
        est.update(1e-4 * k, 0.0, 1)
    est.update(1e-4 * (300 + gap), 0.0, gap)
    assert est._P is not None
    for k in range(1, 100):
        est.update(1e-4 * (300 + gap + k), 0.0, 1)
    assert est._P is None
