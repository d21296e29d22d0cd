# A robust gain search (hil campaign config/campaigns/gain_search.yaml --out gain_search/ --workers 2): ARDSC's
# k1, k2 and k3 on a 3 x 3 x 3 grid about the tuned set (k1 50 1/s, k2 30 1/s, k3 0.015; README, "Beat the
# paper"), every candidate and the tuned set itself on the same 120 plants, drawn as config/campaigns/
# robustness.yaml draws them (mass, friction, bulk modulus, flow gain and leakage each within +-30 % of Table 1,
# the disturbance amplitude from 0 to 120 N, case 2), 15 s each like sec. 4, and the robust set beside them:
# 28 x 120 = 3,360 runs, 3-5 minutes on 2 workers here. Ranked by the 95th percentile of the steady error over
# the plants; the winner is written as gain_search/gain_set.yaml (a gain set for controller.gain_sets), the
# picture as gain_search/search.png.
# Run twice, before and after the robust set's commit 388b2be (the same 3,240 search rows to the bit): the
# winner k1 50, k2 45, k3 0.02 keeps p95 1.24 mm and 57.5 % of the plants inside +-0.5 mm, the tuned set 2.46 mm
# and 29.2 %; the grid's best lies on its edge (k2, k3 at their largest), and k1 70 with k2 45 fails on some
# plants (p95 5.9-9.2 mm, max up to 13.7 mm). Gains alone do not make the tuned set robust: its eq (7) bounds
# hold theta 3, 5 and 6 within about 0.2 % of sec. 4's estimates, which these plants leave by tens of %; the
# robust set, whose bounds hold the whole box, keeps all 120 plants inside (p95 0.113 mm, max 0.168 mm). The
# search to run next is about it (search: {gains: robust, ...}).
# The runs are offline and on time: the search knows nothing of a late command, which is what limits the tuned
# set on a computer that is not real-time (README). The winner, on Table 1's plant with the command 10 ms late
# (`hil sim --gains gain_search --delay-ms 10`): -0.33 .. +1.02 mm, the tuned set -0.13 .. +0.18 mm; so add a
# factor delay_periods: {choice: [0, 1, 2, ...]} to search for the margin too before a winner goes on a rig.
name: gain_search
config: ../daemon.yaml
plant_config: ../emulator.yaml
case: 2
duration_s: 15.0
plants: 120
seed: 20261223
sampling: latin_hypercube
factors:
  plant.mass_kg: {relative: [-0.3, 0.3]}
  plant.friction_N_s_per_m: {relative: [-0.3, 0.3]}
  plant.bulk_modulus_Pa: {relative: [-0.3, 0.3]}
  plant.flow_gain_m3_per_s_V_sqrtPa: {relative: [-0.3, 0.3]}
  plant.internal_leakage_m3_per_s_Pa: {relative: [-0.3, 0.3]}
  disturbance.amplitude_N: {uniform: [0.0, 120.0]}
laws:                       # run beside the search on the same plants: the set with eq (7) bounds over the box
  - {law: ardsc, gains: robust}
search:
  law: ardsc
  gains: tuned
  grid:
    k1_per_s: [35.0, 50.0, 70.0]
    k2_per_s: [20.0, 30.0, 45.0]
    k3_m_per_s_sqrtPa: [0.01, 0.015, 0.02]
  objective: {metric: steady_abs_max_mm, percentile: 95}
  name: gain_search
