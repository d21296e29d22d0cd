# An acceptance test of the position loop (hil test config/sequences/acceptance.yaml --out report/):
# hold, three steps of different size, a chirp 0.2-20 Hz, the paper's sine for 2 cycles, a recorded drive
# cycle (drive_cycle.csv beside this file), hold. Where a segment starts elsewhere than the last one
# ended, a minimum-jerk move of transition_s joins them. Criteria per segment (hil/tools/sequence.py).
name: acceptance
transition_s: 1.0
segments:
  - {kind: hold, duration_s: 1.0}
  - kind: steps                         # 5 mm, 20 mm and 50 mm
    name: "steps 5 / 20 / 50 mm"
    levels_m: [0.0, 0.005, 0.025, -0.025]
    hold_s: 1.5
    transition_s: 0.5
    pass: {overshoot_pct_max: 5.0, settling_s_max: 0.8, steady_error_mm_max: 0.05}
  - kind: chirp
    name: "chirp 0.2-20 Hz, 0.5 mm"
    amplitude_m: 0.0005
    f0_Hz: 0.2
    f1_Hz: 20.0
    duration_s: 30.0
    sweep: logarithmic
    taper_s: 1.0
    pass: {bandwidth_Hz_min: 8.0}
  - kind: sine
    name: "eq (35) for 2 cycles"
    amplitude_m: 0.3
    frequency_Hz: 0.2
    cycles: 2
    taper_s: 2.0
    pass: {max_error_mm: 1.0, rms_mm_max: 0.5}
  - kind: file
    name: "drive cycle (CSV)"
    path: drive_cycle.csv
    pass: {max_error_mm: 0.5}
  - {kind: hold, duration_s: 1.0}
