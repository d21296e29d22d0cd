# 5000 frames/s with the ID 0x7F0 (not in the DBC) for 0.5 s from t = 3 s. Expected: ride-through;
# the receive filters keep them out of the daemon (no reject counted, no sample lost).
faults:
  - {at_s: 3.0, fault: unknown_id_flood, arbitration_id: 0x7F0, rate_hz: 5000.0, duration_s: 0.5}
