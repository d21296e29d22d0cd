# Every EncoderPosition frame sent 10 periods (10 ms) late from t = 3 s for 0.5 s.
# Expected: stale_encoder (a 10 ms gap > 5 ms) within stale_timeout_s + one period, zero command.
faults:
  - {at_s: 3.0, fault: delay, frame: EncoderPosition, periods: 10, duration_s: 0.5}
