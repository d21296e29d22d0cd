# plant-emulator configuration: the "true" VCCS that the emulator plays on the bus.
# SI units inside (m, m/s, Pa, N, V, s). Numbers from the paper cite their source.

dbc: ../dbc/vccs.dbc                 # relative to this file
signals: vccs                        # the signal map: a name in config/signals/, a YAML path or a mapping
bus: udp_multicast                   # a profile in config/bus/ (udp_multicast, vcan, can0, virtual, env), a YAML path, or a mapping
lockstep: false                      # true (or --lockstep): advance one period per matching ValveCommand, deterministic
seed: 1                              # the one seed of the emulator (sensor noise); --seed N overrides
# faults: faults/encoder_jump.yaml  # a fault scenario (relative to this file) or a list of entries; --faults FILE overrides

plant:
  geometry:
    supply_pressure_Pa: 9.0e6        # p_s, Table 1 (tank pressure p_r = 0, sec. 2)
    area_cap_m2: 3.117e-3            # A1, Table 1 (non-rod side)
    area_rod_m2: 1.527e-3            # A2, Table 1 (rod side)
    volume_cap_0_m3: 0.8e-3          # V01, Table 1
    volume_rod_0_m3: 1.88e-3         # V02, Table 1
    # Pitfall: read literally, V1 = V01 + A1*x is zero at x = -0.257 m, inside the
    # +-0.3 m trajectory of eq (35). We measure the chamber volumes from full
    # retraction: V1 = V01 + A1*(x + 0.3), V2 = V02 - A2*(x + 0.3), so V01 and V02
    # are the dead volumes at x = -0.3 m and both chambers stay positive
    # (V1 >= 0.74e-3 m^3, V2 >= 0.93e-3 m^3 over the stroke below).
    volume_offset_m: 0.3
    # Mechanical end stops: +-0.32 m leaves 20 mm past the +-0.3 m reference.
    stroke_min_m: -0.32
    stroke_max_m: 0.32
  mass_kg: 600.0                     # m, Table 1
  friction_N_s_per_m: 3150.0         # b, Table 1
  bulk_modulus_Pa: 200.0e6           # beta_e, Table 1
  internal_leakage_m3_per_s_Pa: 1.0e-15   # C_i, Table 1 (C_e1 = C_e2 = 0, sec. 2)
  flow_gain_m3_per_s_V_sqrtPa: 1.019e-7  # k_q, Table 1, eq (4); u in volts
  initial_position_m: 0.0            # x_d(0) = 0, eq (35)
  # At rest with no load: A1*p1 = A2*p2 and p1 + p2 = p_s.
  initial_p1_Pa: 2.9593e6            # p_s*A2/(A1+A2)
  initial_p2_Pa: 6.0407e6            # p_s*A1/(A1+A2)
  step_s: 0.001                      # 1 ms fixed step, as the paper's ode3 (sec. 4)
  substeps: 4                        # ode3 sub-steps per step (0.25 ms each)

# f(t) of eq (5), eq (35): 60 sin(0.8*pi*t) N (case 2). `--case 1` sets the amplitude to 0.
# Sign: eq (5) as printed, A1 p1 - A2 p2 = m a + b v + f, so d = -f/m in eq (6).
disturbance:
  amplitude_N: 60.0
  frequency_Hz: 0.4

# What the rig's sensors would report (plant_emulator/physics/sensors.py). The noise is seeded by `seed` above.
sensors:
  encoder_resolution_m: 1.0e-6       # 1 um, the Position scale of dbc/vccs.dbc
  encoder_noise_std_m: 0.0           # Gaussian, before quantisation; 0: an incremental encoder counts exactly
  pressure_resolution_Pa: 500.0      # 0.005 bar, the P1/P2 scale of dbc/vccs.dbc
  pressure_noise_std_Pa: 0.0         # Gaussian, before quantisation; e.g. 2000.0 for a noisy transducer
  pressure_full_scale_Pa: 250.0e5    # 250 bar transducer range (and DBC maximum)

# The valve amplifier (plant_emulator/physics/valve.py).
valve:
  spool_time_constant_s: 0.0         # 0: spool proportional to u, assumption (4) of sec. 2
  u_max_V: 10.0                      # output saturation (SpoolCommand range of the DBC)
  command_timeout_s: 0.1             # no valid ValveCommand this long -> spool to 0, CommandTimeout = 1. As long
                                     # as the daemon's stall_timeout_s (config/daemon.yaml): this profile runs on an
                                     # ordinary computer, whose stalls of 20-40 ms zeroed a 20 ms amplifier's spool
                                     # (excursions of 2-8 mm); a rig's amplifier: config/rig_example/emulator.yaml

# Bus timing of the emulator.
emulator:
  encoder_period_s: 0.001            # one plant instant per period: CylinderPressures, then EncoderPosition
  pressure_period_s: 0.001           # a whole multiple of encoder_period_s
  status_period_s: 0.01              # ValveStatus at 100 Hz (simulated time in lock-step)
  lockstep_resend_s: 10.0            # lock-step: no matching command this long (wall time) -> publish the instant again
                                     # (a liveness backstop: a run with resends is not bit-identical; counted in the summary)
  startup_wait_s: 120.0              # lock-step: wait this long (wall time) for a ControllerStatus, else exit 4
  realtime:                          # as the daemon's (config/daemon.yaml): the plant must keep time too
    sched_fifo_priority: 80
    lock_memory: true
    cpu_affinity: []
    gc_freeze: true
