# The valve spool sticks where it is at t = 3 s for 0.5 s (commands ignored).
faults:
  - {at_s: 3.0, fault: valve_stuck, duration_s: 0.5}
