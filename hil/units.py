"""Unit factors for the edges where people read numbers (SI inside, everywhere else)."""

__all__ = ["BAR_Pa", "ms_beyond"]

BAR_Pa = 1e5
"""Pascal per bar: pressures are Pa inside; bar only in messages, tables and plots for people."""


def ms_beyond(value_s: float, limit_s: float) -> str:
    """``value_s`` in ms with as many decimals as it takes to read as more than ``limit_s`` (a gap of
    5.0004 ms against a 5 ms limit reads "5.0004 ms", never "5.0 ms")."""
    value_ms, limit_ms = value_s * 1e3, limit_s * 1e3
    for decimals in range(1, 7):
        text = f"{value_ms:.{decimals}f}"
        if float(text) > limit_ms:
            return f"{text} ms"
    return f"{value_ms:.6g} ms"
