# 20 EncoderPosition frames in a row lost at t = 3 s (20 ms > the 5 ms stale timeout).
# Expected: stale_encoder within stale_timeout_s + one period of the last frame, zero command.
faults:
  - {at_s: 3.0, fault: drop, frame: EncoderPosition, count: 20}
