# plant-emulator configuration: the "true" VCCS that the emulator plays on the bus.
# SI units inside (m, m/s, Pa, N, V, s). Numbers from the paper cite their source.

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
