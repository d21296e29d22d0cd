# The encoder reading jumps by +5 mm at t = 3 s for 0.5 s (a slipped scale, a glitch in the
# read head). Expected: estimator_disagreement at the first sample after the jump, zero command.
faults:
  - {at_s: 3.0, fault: encoder_jump, offset_m: 0.005, duration_s: 0.5}
