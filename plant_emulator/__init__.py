"""Emulator of the VCCS plant (paper eqs (1)-(5)) with sensor and valve-amplifier models, playing the rig on a CAN bus."""

import hil  # noqa: F401  # first: hil/__init__ defers python-can's asammdf import (hil/lazy_mf4.py)
