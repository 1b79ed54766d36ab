kind: scenario
schema_version: 1
name: S3
description: >
  The paper's four-point tracking experiment (Section 6.2.1, Table 6), no wind: end-effector targets
  relative to the start (0.5, 0, 0), (0.5, 0, 0.3), (0, 0, 0.3), (0, 0, 0), 10 s each.
duration_s: 40.0
companion:
  planner: nmpc
  targets:
    - {t_s: 0.0, ee_offset_m: [0.5, 0.0, 0.0]}
    - {t_s: 10.0, ee_offset_m: [0.5, 0.0, 0.3]}
    - {t_s: 20.0, ee_offset_m: [0.0, 0.0, 0.3]}
    - {t_s: 30.0, ee_offset_m: [0.0, 0.0, 0.0]}
