# The rod-side transducer (p2) failed high (reads its 250 bar full scale) for 0.5 s from t = 3 s.
# Expected: pressure_limit (above limits.pressure_max_Pa, 200 bar) at the next encoder sample, zero command.
faults:
  - {at_s: 3.0, fault: pressure_high, sensor: p2, duration_s: 0.5}
