# The supply pressure drops to half (45 bar) from t = 3 s.
faults:
  - {at_s: 3.0, fault: supply_drop, fraction: 0.5}
