# Signal map of dbc/rig_minimal.dbc (hil/codec/signals.py), read by daemon.yaml and emulator.yaml here.
# A lean protocol: alive counters without a CRC, a health byte healthy when 0, and no controller status
# and no valve feedback frame (lock-step then starts on the command alone: plant_emulator/loops.py).

e2e:
  SERVO_SET: {counter: SetAlive}       # 4-bit alive counter, no CRC: the daemon fills it, the servo checks it
  ENC_DATA: {counter: EncSeq}          # 8-bit sequence counter, no CRC: repeats and skips are rejected

sensors:
  position_m: {message: ENC_DATA, signal: EncPos}                  # m on the wire, 1 um steps
  encoder_counter: {message: ENC_DATA, signal: EncSeq}             # one period per step of it
  p1_Pa: {message: PRESS_DATA, signal: PCap, scale: 1.0e5}         # bar on the wire
  p2_Pa: {message: PRESS_DATA, signal: PRod, scale: 1.0e5}

health:
  - {message: PRESS_DATA, signal: PHealth, ok: 0}                  # healthy when 0, any other value a fault

command:                               # no encoder counter echo: a setpoint answers the newest sample
  valve_V: {message: SERVO_SET, signal: SetPoint}
  enable: {message: SERVO_SET, signal: SetEnable}
