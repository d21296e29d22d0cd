# The EncoderPosition alive counter advancing by 2 per frame for 0.5 s from t = 3 s.
# Expected: counter_skip rejects; e2e_errors at the 5th, zero command.
faults:
  - {at_s: 3.0, fault: counter_skip, frame: EncoderPosition, duration_s: 0.5}
