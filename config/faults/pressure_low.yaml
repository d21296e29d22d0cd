# The cap-side transducer (p1) failed low (reads 0) for 0.5 s from t = 3 s.
faults:
  - {at_s: 3.0, fault: pressure_low, sensor: p1, duration_s: 0.5}
