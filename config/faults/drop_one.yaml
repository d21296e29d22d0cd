# One EncoderPosition frame lost at t = 3 s. Expected: ride-through; the next frame is rejected
# (counter_skip), 2 samples counted missed, no fault.
faults:
  - {at_s: 3.0, fault: drop, frame: EncoderPosition, count: 1}
