# The paper's robustness claim, tested (hil campaign config/campaigns/robustness.yaml --out robustness/):
# 1,000 plants with mass, friction, bulk modulus, flow gain and leakage each within +-30 % of Table 1 and the
# disturbance amplitude from 0 to 120 N (case 2's 0.4 Hz sine), each run with PID, RC and ARDSC (paper gains)
# and ARDSC with the tuned set, 15 s like sec. 4; and RC and ARDSC with the robust set (config/daemon.yaml:
# eq (7)'s bounds over this very box). `hil campaign report robustness/` gives the share of plants inside
# +-0.5 mm, the 95th percentile and the factor that hurts each law most.
name: robustness
config: ../daemon.yaml
plant_config: ../emulator.yaml
case: 2
duration_s: 15.0
plants: 1000
seed: 20261223
sampling: latin_hypercube
laws:
  - {law: pid, gains: paper}
  - {law: rc, gains: paper}
  - {law: ardsc, gains: paper}
  - {law: ardsc, gains: tuned}
  - {law: rc, gains: robust}
  - {law: ardsc, gains: robust}
factors:
  plant.mass_kg: {relative: [-0.3, 0.3]}
  plant.friction_N_s_per_m: {relative: [-0.3, 0.3]}
  plant.bulk_modulus_Pa: {relative: [-0.3, 0.3]}
  plant.flow_gain_m3_per_s_V_sqrtPa: {relative: [-0.3, 0.3]}
  plant.internal_leakage_m3_per_s_Pa: {relative: [-0.3, 0.3]}
  disturbance.amplitude_N: {uniform: [0.0, 120.0]}
