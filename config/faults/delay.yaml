# Every EncoderPosition frame sent 2 periods (2 ms) late for 0.5 s from t = 3 s, then the held
# frames go out at once. Expected: ride-through (the gap stays below the 5 ms stale timeout).
faults:
  - {at_s: 3.0, fault: delay, frame: EncoderPosition, periods: 2, duration_s: 0.5}
