"""Emulator of the VCCS plant (paper eqs (1)-(5)) with sensor and valve-amplifier models, playing the rig on a CAN bus."""
