# The valve spool sticks where it is at t = 3 s (commands ignored).
faults:
  - {at_s: 3.0, fault: valve_stuck}
