# hil run configuration: the controller daemon. SI units inside.

dbc: ../dbc/vccs.dbc                 # relative to this file
signals: vccs                        # the signal map: a name in config/signals/, a YAML path or a mapping
bus: udp_multicast                   # a profile in config/bus/ (vcan, can0, udp_multicast, virtual, env) or a mapping
lockstep: false                      # true: the emulator advances one period per command (deterministic runs)

daemon:
  trigger: sensor                    # sensor: step on each encoder frame (latest pressures); timer: absolute deadlines
  # Timing bounds of this profile: the daemon against the emulator on an ordinary computer (a desktop,
  # a laptop, a CI runner, a cloud VM: no PREEMPT_RT, a hypervisor that takes the CPU away for a few ms a
  # few times a minute; `hil doctor` measures it). A rig keeps strict bounds: config/rig_example/daemon.yaml,
  # both side by side with the figures behind them in docs/reliability.md ("Timing profiles").
  stale_timeout_s: 0.05              # no encoder or pressure frame *arrived* for this long -> fault (rig: 0.005)
  stall_detect_s: 0.002              # a frame that waited this long in the socket: the daemon was not scheduled
  stall_timeout_s: 0.1               # the daemon itself not scheduled this long -> scheduling_stall fault (rig: 0.005)
  valve_command_timeout_s: 0.1       # the amplifier's own timeout: the emulator's valve.command_timeout_s (rig: its amplifier's, 0.02)
  e2e_max_counter_delta: 14          # alive counter steps up to 14 accepted: frames lost in an emulator stall
                                     # (it catches up), a swapped frame (a step of 15) still rejected (rig: 1)
  lockstep_stale_timeout_s: 30.0     # the same in lock-step (wall time; a VM under load can stall for seconds)
  startup_timeout_s: 10.0            # no sensor frame at all this long after start -> fault
  status_period_s: 0.01              # ControllerStatus at 100 Hz
  auto_start: true                   # go active once the sensors are fresh (false: wait for `hil ctl arm` and `hil ctl start`)
  listen_only: false                 # true: open the bus, decode and check the sensors, send nothing at all
  activate_after_frames: 20          # fresh encoder frames seen in inactive before going active
  e2e_fault_count: 5                 # this many rejected sensor frames ...
  e2e_fault_window_s: 1.0            # ... within this window -> fault
  control_socket: ""                 # `hil ctl` socket (AF_UNIX, mode 0660), e.g. /run/vccs-hil/control.sock; "": none
  stop_ramp_s: 0.5                   # `hil ctl stop`: reference to rest over this time, then zero valve
  realtime:
    sched_fifo_priority: 80          # 0: do not ask for SCHED_FIFO
    lock_memory: true                # mlockall(MCL_CURRENT | MCL_FUTURE)
    cpu_affinity: []                 # e.g. [1]; empty: leave as is
    gc_freeze: true                  # gc.freeze() + gc.disable() after start-up

# Velocity from the encoder: steady-state Kalman filter on (x, v) driven by the measured
# pressure force (docs/control.md, "Velocity estimate").
estimator:
  accel_noise_m_s2: 2.0
  position_noise_m: 5.0e-7           # 1 um quantisation: 1e-6/sqrt(12) = 2.9e-7 m, with margin

limits:
  position_min_m: -0.31              # soft stroke limits inside the +-0.32 m end stops
  position_max_m: 0.31
  pressure_max_Pa: 2.0e7             # 200 bar: above the 90 bar supply means a sensor fault
  command_max_V: 10.0                # the law computed a command beyond this (or NaN) -> command_limit fault
  command_slew_V_per_s: 5000.0       # rate limiter, 5 V per 1 ms period: a start or a gap ramps (as an amplifier)
  command_slew_fault_steps: 3        # the limiter engaged this many steady steps running -> command_slew fault
  tracking_error_max_m: 0.02         # |x - x_d| beyond 20 mm while active -> fault (PID runs at about 7 mm)
  estimator_disagreement_max_m: 0.001  # encoder sample beyond 1 mm from the estimator's prediction: a jump
  spool_feedback_error_max_V: 1.0    # ValveStatus.SpoolFeedback this far from the command, 2 frames running: valve fault

controller:
  law: ardsc                         # pid | rc | ardsc
  gains: paper                       # a name in gain_sets below; `--gains NAME` overrides
  period_s: 0.001                    # 1 ms, the paper's step (sec. 4)
  u_max_V: 10.0                      # valve input range +-10 V
  # Known geometry (data sheet). Same convention as the emulator: volumes from full retraction.
  geometry:
    supply_pressure_Pa: 9.0e6        # p_s, Table 1
    area_cap_m2: 3.117e-3            # A1, Table 1
    area_rod_m2: 1.527e-3            # A2, Table 1
    volume_cap_0_m3: 0.8e-3          # V01, Table 1
    volume_rod_0_m3: 1.88e-3         # V02, Table 1
    volume_offset_m: 0.3             # see config/emulator.yaml: V1 = V01 + A1*(x + 0.3)
    stroke_min_m: -0.32
    stroke_max_m: 0.32
  adaptation:
    # theta = [1/m, b/m, beta*A1, beta*Ci, beta*kq, beta*A2], eq (6).
    # Initial estimates theta_i0, sec. 4.
    theta_initial: [0.0017, 5.25, 6.2345e5, 2.0e-7, 20.3791, 3.0536e5]
    # Bounds, sec. 4, except a typo there: theta1min = theta1max = 0.0015 and
    # theta2min = theta2max = 5.15 hold neither the true values (1/600, 5.25) nor the
    # initial estimates (0.0017, 5.25); widened to [0.0015, 0.0019] and [4.5, 6.0].
    theta_min: [0.0015, 4.5, 6.23e5, 1.5e-7, 20.37, 3.05e5]
    theta_max: [0.0019, 6.0, 6.24e5, 2.5e-7, 20.39, 3.06e5]
    gamma: [1.0e-6, 100.0, 100.0, 1.0e-16, 1.0e-7, 100.0]   # Gamma of eq (23), diagonal (docs/control.md)
  gain_sets:
    # "paper": the paper gives no gains; these put RC and ARDSC inside its bands (sec. 4)
    # with gentle feedback (no valve saturation even at the start) and a hand-tuned PID
    # of the paper's order of error (several mm).
    paper:
      pid: {kp_V_per_m: 300.0, ki_V_per_m_s: 1000.0, kd_V_s_per_m: 20.0}
      rc: &paper_dsc
        k1_per_s: 20.0
        k2_per_s: 40.0
        k3_m_per_s_sqrtPa: 0.01
        tau2_s: 0.01
        tau3_s: 0.01
        eps2_m2_per_s3: 1.0
        eps3_N2_per_s: 1.0e5
        disturbance_bound_m_s2: 0.2   # D of eq (8): |f|/m = 60/600 = 0.1 m/s^2 with margin
      ardsc: *paper_dsc
    # "tuned": beats the paper (README, "Beat the paper"): a band 4x narrower, and more margin for a
    # late command: with 10 ms of transport delay +-0.18 mm (paper set +-0.64 mm; `hil sim --delay-ms 10`).
    # Faster s1 (k1), softer s2 (k2) and a short tau2 shrink the error; a long tau3 and a
    # moderate k3 keep the pressure loop slow enough for a computer that is not real-time.
    tuned:
      pid: {kp_V_per_m: 500.0, ki_V_per_m_s: 3000.0, kd_V_s_per_m: 50.0}
      rc: &tuned_dsc
        k1_per_s: 50.0
        k2_per_s: 30.0
        k3_m_per_s_sqrtPa: 0.015
        tau2_s: 0.004
        tau3_s: 0.02
        eps2_m2_per_s3: 1.0
        eps3_N2_per_s: 1.0e5
        disturbance_bound_m_s2: 0.2
      ardsc: *tuned_dsc
    # "robust": for a rig known only within +-30 % (mass, friction, bulk modulus, flow gain, leakage; the
    # campaign config/campaigns/robustness.yaml): eq (7)'s bounds hold that whole box, so the estimates may go
    # where the plant is; the robust terms grow with the bounds' widths (dth^2), so eps2/eps3 rise and k3 falls
    # with theta5_min (the s3 pole k3 G theta5/theta5_min where the tuned set has it). Over the campaign's
    # 1,000 plants ARDSC stays inside +-0.5 mm on every one (docs/control.md, "Robustness"). Only the ratio
    # theta5/theta3 = kq/A1 is identifiable on a tracking run (beta scales theta3, theta5, theta6 alike): theta3
    # and theta6 adapt slowly (Gamma 1), theta5 ten times faster than the sec. 4 rate. Less delay margin than
    # "tuned" on light plants: with a 10 ms late command its mass estimate may run to its bound.
    robust:
      pid: {kp_V_per_m: 500.0, ki_V_per_m_s: 3000.0, kd_V_s_per_m: 50.0}
      rc: &robust_dsc
        k1_per_s: 50.0
        k2_per_s: 30.0
        k3_m_per_s_sqrtPa: 0.0075     # 0.015 x 9.98 / 20.37 (theta5_min, tuned -> robust)
        tau2_s: 0.004
        tau3_s: 0.02
        eps2_m2_per_s3: 10.0          # dth1, dth2 ~3x wider: h2^2 ~10x
        eps3_N2_per_s: 1.0e10         # 1e5 chatters on the valve's rails with these bounds
        disturbance_bound_m_s2: 0.3   # D of eq (8): 120 N / 420 kg = 0.29 m/s^2 (the campaign's worst)
      ardsc: *robust_dsc
      adaptation:
        theta_initial: [0.0017, 5.25, 6.2345e5, 2.0e-7, 20.3791, 3.0536e5]   # sec. 4, as above
        # the range of each theta_i over m, b, beta, Ci, kq each +-30 % of Table 1, rounded outward:
        # 1/m: 1/780..1/420; b/m: 2205/780..4095/420; beta A1, beta A2: beta 140..260 MPa; beta Ci, beta kq: 0.49..1.69 x
        theta_min: [1.28e-3, 2.82, 4.36e5, 9.7e-8, 9.98, 2.13e5]
        theta_max: [2.39e-3, 9.76, 8.11e5, 3.39e-7, 34.45, 3.98e5]
        gamma: [1.0e-6, 1000.0, 1.0, 1.0e-16, 1.0e-6, 1.0]
  # gains a person may change on the running daemon (hil ctl list / get / set), each within [min, max]; a
  # change ramps in over ramp_s while active (no jump in the command) and is recorded (replay follows it)
  tuning:
    ramp_s: 0.5
    parameters:
      law.kp_V_per_m: {min: 0.0, max: 2000.0}
      law.ki_V_per_m_s: {min: 0.0, max: 10000.0}
      law.kd_V_s_per_m: {min: 0.0, max: 200.0}
      law.k1_per_s: {min: 5.0, max: 100.0}
      law.k2_per_s: {min: 5.0, max: 100.0}
      law.k3_m_per_s_sqrtPa: {min: 0.001, max: 0.05}

# x_d(t) of eq (35): 0.3 sin(0.4*pi*t) m.
trajectory:
  amplitude_m: 0.3
  frequency_Hz: 0.2
  ramp_s: 2.0                        # daemon only: smooth ramp from the current position onto x_d
  # profile: another reference instead of the sine (hil/control/profiles.py), checked before anything moves
  # against the soft limits and the speed and acceleration the valve and the supply allow; e.g.
  #   profile: {kind: steps, levels_m: [0.0, 0.05, -0.05, 0.0], hold_s: 1.5, transition_s: 0.5}
  #   profile: {kind: ramp, points_m: [0.0, 0.2, -0.1], speed_m_s: 0.1, accel_m_s2: 0.5, hold_s: 1.0}
  #   profile: {kind: multisine, amplitudes_m: [0.05, 0.01], frequencies_Hz: [0.2, 2.0]}
  #   profile: {kind: chirp, amplitude_m: 0.01, f0_Hz: 0.1, f1_Hz: 5.0, duration_s: 20.0, sweep: logarithmic}
  #   profile: {kind: file, path: drive_cycle.csv}   # columns time_s,position_m[,velocity_m_s], relative to this file
