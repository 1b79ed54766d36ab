kind: scenario
schema_version: 1
name: arm-swing
description: >
  While hovering, joints 2 and 3 swing through 30 degrees in 0.5 s (minimum-jerk) and back 3 s later:
  the arm's reaction disturbs the platform, which must recover.
duration_s: 10.0
companion:
  program:
    - {t_s: 0.0}
    - {t_s: 2.0, joints_deg: [0.0, 120.0, -60.0, 0.0], ramp_s: 0.5}
    - {t_s: 5.0, joints_deg: [0.0, 90.0, -90.0, 0.0], ramp_s: 0.5}
