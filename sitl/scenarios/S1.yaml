kind: scenario
schema_version: 1
name: S1
description: >
  The paper's step (Section 5.1, Figs. 7-10): hover at the q0 posture, then an end-effector target
  0.5 m ahead of its start, held 12 s.
duration_s: 12.0
companion:
  planner: nmpc
  targets:
    - {t_s: 0.0, ee_offset_m: [0.5, 0.0, 0.0]}
