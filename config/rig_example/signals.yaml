# Signal map of dbc/rig_example.dbc (hil/codec/signals.py), read by daemon.yaml and emulator.yaml here.
# Each entry: {message, signal, scale, offset}; SI value = scale * DBC physical value + offset.

# E2E (CRC-8 in byte 0 + alive counter, hil/codec/e2e.py) on three frames, with this rig's own signal
# names; RigPressCap, RIG_AMP_FB and RIG_CTRL_STAT have neither and are taken as they come.
e2e:
  RIG_CMD: {crc: CMD_CRC, counter: CMD_ALIVE}
  RIG_ENC_POS: {crc: ENC_CHK, counter: ENC_SEQ}
  RIG_P_ROD: {crc: RodCrc, counter: RodAlive}        # an 8-bit counter (0..255)

sensors:
  # counts of 0.5 um from full retraction: x [m] = 5e-7 * counts - 0.32
  position_m: {message: RIG_ENC_POS, signal: ENC_COUNTS, scale: 5.0e-7, offset: -0.32}
  position_valid: {message: RIG_ENC_POS, signal: ENC_POS_OK}
  position_referenced: {message: RIG_ENC_POS, signal: ENC_REF}
  sensor_error: {message: RIG_ENC_POS, signal: ENC_FAULT}
  encoder_counter: {message: RIG_ENC_POS, signal: ENC_SEQ}
  # 4-20 mA on a 16-bit ADC: 12500 counts = 4 mA = 0 Pa, 62500 counts = 20 mA = 250e5 Pa:
  # p1 [Pa] = 500 * counts - 6.25e6
  p1_Pa: {message: RigPressCap, signal: CapAdc, scale: 500.0, offset: -6.25e6}
  p1_valid: {message: RigPressCap, signal: CapAdcOk}
  p2_Pa: {message: RIG_P_ROD, signal: RodPressure, scale: 1.0e6}          # MPa
  p2_valid: {message: RIG_P_ROD, signal: RodOk}

command:
  valve_V: {message: RIG_CMD, signal: SpoolDemand, scale: 0.1}            # percent: 100 % = 10 V
  enable: {message: RIG_CMD, signal: AmpEnable}
  encoder_counter_echo: {message: RIG_CMD, signal: CMD_ECHO}

valve:                                # no "invalid", "saturated" or "rejected" on this amplifier
  spool_feedback_V: {message: RIG_AMP_FB, signal: CoilCurrent, scale: 0.25}   # mA: 40 mA = 10 V
  command_timeout: {message: RIG_AMP_FB, signal: AmpTimeout}
  disabled: {message: RIG_AMP_FB, signal: AmpOff}

status:                               # no tracking error or overrun count in this frame
  lifecycle_state: {message: RIG_CTRL_STAT, signal: CtrlState}
  fault_code: {message: RIG_CTRL_STAT, signal: CtrlFault}
