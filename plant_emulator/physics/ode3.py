"""Fixed-step Bogacki-Shampine 3rd-order integrator (Simulink's "ode3", paper sec. 4).

Three stage evaluations per step, no error control (the embedded 2nd-order
estimate and its FSAL fourth stage are not needed for a fixed step):

    k1 = f(t,          y)
    k2 = f(t + h/2,    y + h/2 k1)
    k3 = f(t + 3h/4,   y + 3h/4 k2)
    y+ = y + h (2/9 k1 + 1/3 k2 + 4/9 k3)

The state is a tuple of plain floats; ``f(t, y)`` returns a tuple of the same
length.  Plain Python on purpose: for a 4-entry state numpy is several times
slower than tuple arithmetic.  This is the reference the compiled plant kernel
(:mod:`plant_emulator.physics.kernel`, the same formulas in the same order) is tested
against, and the integrator of the convergence-order tests.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

__all__ = ["Derivative", "ode3_step"]

Derivative = Callable[[float, tuple[float, ...]], Sequence[float]]


def ode3_step(f: Derivative, t: float, y: Sequence[float], h: float) -> tuple[float, ...]:
    """One Bogacki-Shampine step of size ``h`` from ``(t, y)``; returns the new state tuple."""
    k1 = f(t, tuple(y))
    a = 0.5 * h
    k2 = f(t + a, tuple([yi + a * ki for yi, ki in zip(y, k1)]))
    a = 0.75 * h
    k3 = f(t + a, tuple([yi + a * ki for yi, ki in zip(y, k2)]))
    w1, w2, w3 = h * (2.0 / 9.0), h * (1.0 / 3.0), h * (4.0 / 9.0)
    return tuple([yi + w1 * c1 + w2 * c2 + w3 * c3 for yi, c1, c2, c3 in zip(y, k1, k2, k3)])
