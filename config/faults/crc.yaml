# 10 EncoderPosition frames with an inverted CRC byte from t = 3 s. Expected: e2e_errors at the
# 5th (daemon.e2e_fault_count) reject, 4 periods after the first, zero command.
faults:
  - {at_s: 3.0, fault: crc, frame: EncoderPosition, count: 10}
