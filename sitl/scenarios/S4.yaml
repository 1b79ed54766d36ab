kind: scenario
schema_version: 1
name: S4
description: >
  S3 in the paper's 6 m/s fan (Section 6.2.1, Table 6): along -x, 4 m/s mean with Dryden turbulence
  (sigma 1 m/s, length scale 2 m) and 2 m/s 1-cos gusts lasting 1 s every 5 s (peaks near 6-7 m/s).
duration_s: 40.0
world:
  wind:
    mean_mps: [-4.0, 0.0, 0.0]
    turbulence: {sigma_mps: 1.0, length_scale_m: 2.0}
    gusts: {amplitude_mps: 2.0, duration_s: 1.0, period_s: 5.0, first_at_s: 2.0}
companion:
  planner: nmpc
  targets:
    - {t_s: 0.0, ee_offset_m: [0.5, 0.0, 0.0]}
    - {t_s: 10.0, ee_offset_m: [0.5, 0.0, 0.3]}
    - {t_s: 20.0, ee_offset_m: [0.0, 0.0, 0.3]}
    - {t_s: 30.0, ee_offset_m: [0.0, 0.0, 0.0]}
