# Signal map of dbc/rig_minimal_fd.dbc (hil/codec/signals.py): config/rig_minimal/signals.yaml with the encoder,
# the pressures and the health byte in one CAN FD frame, SENSE_DATA; the setpoint a classical frame.

e2e:
  SERVO_SET: {counter: SetAlive}       # 4-bit alive counter, no CRC
  SENSE_DATA: {counter: EncSeq}        # 8-bit sequence counter, no CRC

sensors:
  position_m: {message: SENSE_DATA, signal: EncPos}                # m on the wire, 1 um steps
  encoder_counter: {message: SENSE_DATA, signal: EncSeq}
  p1_Pa: {message: SENSE_DATA, signal: PCap, scale: 1.0e5}         # bar on the wire
  p2_Pa: {message: SENSE_DATA, signal: PRod, scale: 1.0e5}

health:
  - {message: SENSE_DATA, signal: PHealth, ok: HEALTHY}

command:                               # no echo: a setpoint answers the newest sample
  valve_V: {message: SERVO_SET, signal: SetPoint}
  enable: {message: SERVO_SET, signal: SetEnable}
