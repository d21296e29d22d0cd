# The cap-side transducer (p1) frozen at its reading of t = 3 s for 0.5 s: a plausible value, inside every
# range check, that no longer follows the load.
faults:
  - {at_s: 3.0, fault: pressure_stuck, sensor: p1, duration_s: 0.5}
