# The valve spool stuck at +2 V (a quarter open) at t = 3 s for 0.5 s: the cylinder runs away whatever the
# controller commands.
faults:
  - {at_s: 3.0, fault: valve_stuck, value_V: 2.0, duration_s: 0.5}
