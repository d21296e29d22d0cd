# Two EncoderPosition frames swapped at t = 3 s. Expected: ride-through; 3 frames rejected
# (counter_skip), counted, no fault.
faults:
  - {at_s: 3.0, fault: reorder, frame: EncoderPosition, count: 2}
