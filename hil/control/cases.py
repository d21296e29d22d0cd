"""The paper's two simulation cases (sec. 4)."""
from __future__ import annotations

from dataclasses import replace

from hil.config import Disturbance

__all__ = ["CASES", "disturbance_for_case"]

CASES = {
    1: "case 1: no unknown disturbance, f(t) = 0 (sec. 4)",
    2: "case 2: unknown disturbance f(t) = 60 sin(0.8 pi t) N (eq (35))",
}


def disturbance_for_case(case: int, configured: Disturbance) -> Disturbance:
    """Case 1 switches the configured disturbance off; case 2 uses it as configured (eq (35))."""
    if case not in CASES:
        raise ValueError(f"unknown case {case}: expected 1 or 2")
    return replace(configured, amplitude_N=0.0, offset_N=0.0) if case == 1 else configured
