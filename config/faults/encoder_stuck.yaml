# The encoder reading frozen at its value of t = 3 s for 0.5 s. Expected: tracking_error once the
# reference has moved limits.tracking_error_max_m (20 mm) away, zero command; latched after it moves again.
faults:
  - {at_s: 3.0, fault: encoder_stuck, duration_s: 0.5}
