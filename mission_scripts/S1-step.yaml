kind: mission
schema_version: 1
name: S1-step
description: >
  The paper's step (S1) as a mission: take off, then an end-effector target 0.5 m ahead of where the
  tool hovers, held 12 s, then land.
limits:
  geofence: {min_m: [-1.0, -1.0, 0.0], max_m: [1.5, 1.0, 2.0]}
steps:
  - takeoff: {altitude_m: 1.0}
  - hold: {duration_s: 2.0}
  - goto_ee: {position_m: [0.894, 0.0, 1.09], tolerance_m: 0.02, hold_s: 12.0}
  - land
