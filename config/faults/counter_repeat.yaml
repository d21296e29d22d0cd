# The EncoderPosition alive counter stuck (the value of the frame before) for 0.5 s from t = 3 s.
# Expected: counter_repeat rejects; e2e_errors at the 5th, zero command.
faults:
  - {at_s: 3.0, fault: counter_repeat, frame: EncoderPosition, duration_s: 0.5}
