kind: mission
schema_version: 1
name: sitl-demo
description: >
  The over-the-wire demonstration: take off, fly the tool through the S3 four points, touch the wall
  (the S2 contact, shortened), back away and land.
limits:
  geofence: {min_m: [-1.0, -1.0, 0.0], max_m: [1.5, 1.0, 2.2]}
  max_contact_force_n: 5.0
wall:
  point_m: [1.2, 0.0, 0.0]
  normal: [-1.0, 0.0, 0.0]
steps:
  - takeoff: {altitude_m: 1.0}
  - goto_ee: {position_m: [0.894, 0.0, 1.09], hold_s: 3.0}
  - goto_ee: {position_m: [0.894, 0.0, 1.39], hold_s: 3.0}
  - goto_ee: {position_m: [0.394, 0.0, 1.39], hold_s: 3.0}
  - goto_ee: {position_m: [0.394, 0.0, 1.09], hold_s: 3.0}
  - approach_wall: {position_m: [1.2, 0.0, 1.09]}
  - contact: {displacement_m: 0.02, duration_s: 5.0}
  - retract: {distance_m: 0.3}
  - land
