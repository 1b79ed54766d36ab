kind: mission
schema_version: 1
name: S3-four-point
description: >
  The paper's four-point tracking (S3) as a mission: after take-off, end-effector targets at
  (0.5, 0, 0), (0.5, 0, 0.3), (0, 0, 0.3) and (0, 0, 0) from where the tool hovers, 10 s each.
limits:
  geofence: {min_m: [-1.0, -1.0, 0.0], max_m: [1.5, 1.0, 2.2]}
steps:
  - takeoff: {altitude_m: 1.0}
  - goto_ee: {position_m: [0.894, 0.0, 1.09], hold_s: 10.0}
  - goto_ee: {position_m: [0.894, 0.0, 1.39], hold_s: 10.0}
  - goto_ee: {position_m: [0.394, 0.0, 1.39], hold_s: 10.0}
  - goto_ee: {position_m: [0.394, 0.0, 1.09], hold_s: 10.0}
  - land
