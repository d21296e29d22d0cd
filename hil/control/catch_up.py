"""The law across a gap: periods elapsed without a sample (lost frames, a late sender) stepped one by one."""
from __future__ import annotations

from collections.abc import Callable

__all__ = ["MAX_CATCH_UP_PERIODS", "step_through_gap"]

#: periods of a gap the law steps through (the last ones), at most, before the newest sample
MAX_CATCH_UP_PERIODS = 100


def step_through_gap(law_step: Callable[..., float], reference: Callable[[float], tuple[float, float]],
                     last: tuple[float, float], newest: tuple[float, float], p1_Pa: float, p2_Pa: float,
                     k0: int, steps: int, period_s: float) -> None:
    """Run the law once per elapsed period but the newest (its filters and adaptation assume one period a call),
    on the estimate (x in m, v in m/s) interpolated from ``last`` (the one it last stepped on) to ``newest``,
    with the reference of each period (``k0``: periods active before the gap); their commands are not sent.
    So the first step after a gap does not kick the command."""
    x0, v0 = last
    dx, dv = newest[0] - x0, newest[1] - v0
    skipped = min(steps, MAX_CATCH_UP_PERIODS) - 1
    for k in range(steps - skipped, steps):
        f = k / steps
        xd, dxd = reference((k0 + k) * period_s)
        law_step(x0 + f * dx, v0 + f * dv, p1_Pa, p2_Pa, xd, dxd)
