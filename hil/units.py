"""Unit factors for the edges where people read numbers (SI inside, everywhere else)."""

BAR_Pa = 1e5
"""Pascal per bar: pressures are Pa inside; bar only in messages, tables and plots for people."""
