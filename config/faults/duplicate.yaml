# Every EncoderPosition frame sent twice for 0.5 s from t = 3 s. Expected: each copy is
# rejected (counter_repeat); e2e_errors at the 5th reject (4 periods after the first), zero command.
faults:
  - {at_s: 3.0, fault: duplicate, frame: EncoderPosition, duration_s: 0.5}
