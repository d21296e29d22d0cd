# The emulator process kills itself (SIGKILL) at t = 3 s. Expected: stale_encoder within
# stale_timeout_s + one period, zero command; the daemon ends at its --duration.
faults:
  - {at_s: 3.0, fault: exit}
