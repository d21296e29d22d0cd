# The pressure transducer node reports OPEN_CIRCUIT (PressureState = 3) from t = 3 s for 0.5 s, while its
# readings stay plausible. Expected: sensor_status at the next CylinderPressures frame, the reason naming
# the frame, the signal, the raw value and its VAL_ name; zero command.
faults:
  - {at_s: 3.0, fault: sensor_health, frame: CylinderPressures, signal: PressureState, value: 3, duration_s: 0.5}
