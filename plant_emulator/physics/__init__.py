"""The plant's physics: cylinder and chambers (eqs (1)-(6)), valve amplifier, sensors, the integrator."""
