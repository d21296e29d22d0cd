# 10 CylinderPressures frames cut to DLC 7 from t = 3 s. Expected: dlc rejects; e2e_errors at the
# 5th, zero command (then stale_pressure would follow, but the first cause wins).
faults:
  - {at_s: 3.0, fault: dlc, frame: CylinderPressures, count: 10}
