# 100 EncoderPosition frames in a row lost at t = 3 s (100 ms > the 50 ms stale timeout of config/daemon.yaml).
# Expected: stale_encoder within stale_timeout_s + one period of the last frame, zero command.
faults:
  - {at_s: 3.0, fault: drop, frame: EncoderPosition, count: 100}
