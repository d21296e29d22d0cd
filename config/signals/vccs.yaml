# Signal map of dbc/vccs.dbc: which message and signal carries each quantity (hil/codec/signals.py).
# Read by both processes (`signals: vccs` in config/daemon.yaml and config/emulator.yaml).
# Each entry: {message, signal, scale, offset}; SI value = scale * DBC physical value + offset
# (scale 1 and offset 0 when not given).

# E2E (CRC-8 in byte 0 + alive counter, hil/codec/e2e.py): every message of this bus; a message not
# listed here has no CRC and no counter checked.
e2e:
  ValveCommand: {crc: Crc, counter: Counter}
  EncoderPosition: {crc: Crc, counter: Counter}
  CylinderPressures: {crc: Crc, counter: Counter}
  ValveStatus: {crc: Crc, counter: Counter}
  ControllerStatus: {crc: Crc, counter: Counter}

sensors:                             # encoder and transducers -> daemon
  position_m: {message: EncoderPosition, signal: Position}              # m on the wire, 1 um steps
  position_valid: {message: EncoderPosition, signal: PositionValid}
  sensor_error: {message: EncoderPosition, signal: SensorError}
  position_referenced: {message: EncoderPosition, signal: Referenced}
  encoder_counter: {message: EncoderPosition, signal: Counter}          # one period per step of it
  p1_Pa: {message: CylinderPressures, signal: P1, scale: 1.0e5}         # bar on the wire
  p2_Pa: {message: CylinderPressures, signal: P2, scale: 1.0e5}
  p1_valid: {message: CylinderPressures, signal: P1Valid}
  p2_valid: {message: CylinderPressures, signal: P2Valid}

health:                              # status signals of the sensor frames, each with its rule
  - {message: CylinderPressures, signal: PressureState, ok: OK}         # the node's diagnosis: 0 = OK

command:                             # daemon -> valve amplifier
  valve_V: {message: ValveCommand, signal: SpoolCommand}                # V on the wire
  enable: {message: ValveCommand, signal: Enable}
  encoder_counter_echo: {message: ValveCommand, signal: EncoderCounterEcho}

valve:                               # valve amplifier -> daemon
  spool_feedback_V: {message: ValveStatus, signal: SpoolFeedback}
  command_timeout: {message: ValveStatus, signal: CommandTimeout}
  command_invalid: {message: ValveStatus, signal: CommandInvalid}
  saturated: {message: ValveStatus, signal: Saturated}
  disabled: {message: ValveStatus, signal: Disabled}
  commands_rejected: {message: ValveStatus, signal: CommandsRejected}

status:                              # daemon -> all (the emulator's lock-step starts on it)
  lifecycle_state: {message: ControllerStatus, signal: LifecycleState}
  fault_code: {message: ControllerStatus, signal: FaultCode}
  tracking_error_m: {message: ControllerStatus, signal: TrackingError}
  overrun_count: {message: ControllerStatus, signal: OverrunCount}
