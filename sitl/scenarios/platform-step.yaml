kind: scenario
schema_version: 1
name: platform-step
description: >
  A 0.5 m forward step of the platform position setpoint at t = 1 s, arm held at q0. The flight
  controller's position loop alone shapes the response (no planner).
duration_s: 10.0
companion:
  program:
    - {t_s: 0.0}
    - {t_s: 1.0, platform_offset_m: [0.5, 0.0, 0.0]}
