"""The discontinuous projection of eq (25) and its discrete-time use in eq (23).

Kernels (hil.jit) because the ARDSC step calls them from its own kernel; callable from Python as they are.
"""
from __future__ import annotations

from hil.jit import kernel

__all__ = ["adapt", "project"]


@kernel
def project(theta_hat: float, rate: float, theta_min: float, theta_max: float) -> float:
    """Proj of eq (25): stop adapting outward once an estimate sits on its bound."""
    if theta_hat >= theta_max and rate > 0.0:
        return 0.0
    if theta_hat <= theta_min and rate < 0.0:
        return 0.0
    return rate


@kernel
def adapt(theta_hat: float, rate: float, dt_s: float, theta_min: float, theta_max: float) -> float:
    """One forward-Euler step of eq (23) with eq (25), kept inside [theta_min, theta_max].

    An Euler step from inside the set can overshoot a bound; the continuous
    projection would have stopped on it, so the step stops on it too.  This
    keeps property (26a), theta_min <= theta_hat <= theta_max, exactly.
    Strictly inside the set eq (25) passes the rate as it is: no call there (the law's Python runs this six
    times a period, and a call costs more than the step).
    """
    if theta_min < theta_hat < theta_max:
        value = theta_hat + dt_s * rate
    else:
        value = theta_hat + dt_s * project(theta_hat, rate, theta_min, theta_max)
    return theta_max if value > theta_max else theta_min if value < theta_min else value
