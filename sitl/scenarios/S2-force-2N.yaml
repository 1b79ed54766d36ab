kind: scenario
schema_version: 1
name: S2-force-2N
description: >
  The paper's contact (Section 5.2, Figs. 11-14): a vertical wall 0.5 m ahead of the end effector, the
  target 0.02 m behind the wall, held 15 s, with the admittance in force set-point mode (BEYOND the paper): regulate the contact force to 2 N.
duration_s: 15.0
world:
  wall:
    enabled: true
    point_m: [0.894, 0.0, 0.0]    # 0.5 m ahead of the tool at q0 (x = 0.394 m with the platform at the origin)
    normal: [-1.0, 0.0, 0.0]
companion:
  planner: nmpc
  admittance_enabled: true
  admittance:
    force_setpoint_n: 2.0
  targets:
    - {t_s: 0.0, ee_offset_m: [0.52, 0.0, 0.0]}
