# Signal map of dbc/vccs_fd.dbc (hil/codec/signals.py): config/signals/vccs.yaml with the encoder and the
# chamber pressures in one CAN FD frame, SensorFrame (16 bytes): one sensor frame a period instead of two.

e2e:
  ValveCommand: {crc: Crc, counter: Counter}
  SensorFrame: {crc: Crc, counter: Counter}
  ValveStatus: {crc: Crc, counter: Counter}
  ControllerStatus: {crc: Crc, counter: Counter}

sensors:                             # encoder and transducers -> daemon, all in SensorFrame
  position_m: {message: SensorFrame, signal: Position}                  # m on the wire, 1 um steps
  position_valid: {message: SensorFrame, signal: PositionValid}
  sensor_error: {message: SensorFrame, signal: SensorError}
  position_referenced: {message: SensorFrame, signal: Referenced}
  encoder_counter: {message: SensorFrame, signal: Counter}              # one period per step of it
  p1_Pa: {message: SensorFrame, signal: P1, scale: 1.0e5}               # bar on the wire
  p2_Pa: {message: SensorFrame, signal: P2, scale: 1.0e5}
  p1_valid: {message: SensorFrame, signal: P1Valid}
  p2_valid: {message: SensorFrame, signal: P2Valid}

health:
  - {message: SensorFrame, signal: PressureState, ok: OK}

command:                             # daemon -> valve amplifier
  valve_V: {message: ValveCommand, signal: SpoolCommand}
  enable: {message: ValveCommand, signal: Enable}
  encoder_counter_echo: {message: ValveCommand, signal: EncoderCounterEcho}

valve:                               # valve amplifier -> daemon
  spool_feedback_V: {message: ValveStatus, signal: SpoolFeedback}
  command_timeout: {message: ValveStatus, signal: CommandTimeout}
  command_invalid: {message: ValveStatus, signal: CommandInvalid}
  saturated: {message: ValveStatus, signal: Saturated}
  disabled: {message: ValveStatus, signal: Disabled}
  commands_rejected: {message: ValveStatus, signal: CommandsRejected}

status:                              # daemon -> all
  lifecycle_state: {message: ControllerStatus, signal: LifecycleState}
  fault_code: {message: ControllerStatus, signal: FaultCode}
  tracking_error_m: {message: ControllerStatus, signal: TrackingError}
  overrun_count: {message: ControllerStatus, signal: OverrunCount}
