kind: scenario
schema_version: 1
name: S2-no-admittance
description: >
  The paper's contact (Section 5.2, Figs. 11-14): a vertical wall 0.5 m ahead of the end effector, the
  target 0.02 m behind the wall, held 15 s, without the admittance controller: the contact force and the joints oscillate.
duration_s: 15.0
world:
  wall:
    enabled: true
    point_m: [0.894, 0.0, 0.0]    # 0.5 m ahead of the tool at q0 (x = 0.394 m with the platform at the origin)
    normal: [-1.0, 0.0, 0.0]
companion:
  planner: nmpc
  admittance_enabled: false
  targets:
    - {t_s: 0.0, ee_offset_m: [0.52, 0.0, 0.0]}
