# A load step: f of eq (5) jumps by 2 kN at t = 3 s and stays.
faults:
  - {at_s: 3.0, fault: load_step, force_N: 2000.0}
