# The emulator sends nothing for 0.5 s from t = 3 s, then resumes. Expected: stale_encoder within
# stale_timeout_s + one period, zero command; still latched after the frames come back.
faults:
  - {at_s: 3.0, fault: silence, duration_s: 0.5}
