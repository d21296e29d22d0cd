"""Fixed-step Bogacki-Shampine 3rd-order integrator (Simulink's "ode3", paper sec. 4).

Three stage evaluations per step, no error control (the embedded 2nd-order
estimate and its FSAL fourth stage are not needed for a fixed step):

    k1 = f(t,          y)
    k2 = f(t + h/2,    y + h/2 k1)
    k3 = f(t + 3h/4,   y + 3h/4 k2)
    y+ = y + h (2/9 k1 + 1/3 k2 + 4/9 k3)

The state is a tuple of plain floats; ``f(t, y)`` returns a tuple of the same
length.  Plain Python on purpose: for a 4-entry state numpy is several times
slower than tuple arithmetic.  A 4-entry state (the plant) takes an unrolled
copy of the same formulas, which saves about two thirds of the overhead.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

Derivative = Callable[[float, tuple[float, ...]], Sequence[float]]


def ode3_step(f: Derivative, t: float, y: Sequence[float], h: float) -> tuple[float, ...]:
    """One Bogacki-Shampine step of size ``h`` from ``(t, y)``; returns the new state tuple."""
    if len(y) == 4:
        return _ode3_step4(f, t, y, h)
    k1 = f(t, tuple(y))
    a = 0.5 * h
    k2 = f(t + a, tuple([yi + a * ki for yi, ki in zip(y, k1)]))
    a = 0.75 * h
    k3 = f(t + a, tuple([yi + a * ki for yi, ki in zip(y, k2)]))
    w1, w2, w3 = h * (2.0 / 9.0), h * (1.0 / 3.0), h * (4.0 / 9.0)
    return tuple([yi + w1 * c1 + w2 * c2 + w3 * c3 for yi, c1, c2, c3 in zip(y, k1, k2, k3)])


def _ode3_step4(f: Derivative, t: float, y: Sequence[float], h: float) -> tuple[float, ...]:
    """The same step unrolled for a 4-entry state (the plant): ~3x less overhead than the loops."""
    y0, y1, y2, y3 = y
    a0, a1, a2, a3 = f(t, (y0, y1, y2, y3))
    c = 0.5 * h
    b0, b1, b2, b3 = f(t + c, (y0 + c * a0, y1 + c * a1, y2 + c * a2, y3 + c * a3))
    c = 0.75 * h
    c0, c1, c2, c3 = f(t + c, (y0 + c * b0, y1 + c * b1, y2 + c * b2, y3 + c * b3))
    w1, w2, w3 = h * (2.0 / 9.0), h * (1.0 / 3.0), h * (4.0 / 9.0)
    return (y0 + w1 * a0 + w2 * b0 + w3 * c0, y1 + w1 * a1 + w2 * b1 + w3 * c1,
            y2 + w1 * a2 + w2 * b2 + w3 * c2, y3 + w1 * a3 + w2 * b3 + w3 * c3)
