kind: mission
schema_version: 1
name: S2-contact
description: >
  The paper's contact (S2) as a mission: a vertical wall 0.5 m ahead of the hovering tool, the tool
  pressed 0.02 m behind its surface with the admittance complying, held 15 s; then back away and land.
limits:
  geofence: {min_m: [-1.0, -1.0, 0.0], max_m: [1.2, 1.0, 2.0]}
  max_contact_force_n: 5.0
wall:
  point_m: [0.894, 0.0, 0.0]
  normal: [-1.0, 0.0, 0.0]
steps:
  - takeoff: {altitude_m: 1.0}
  - approach_wall: {position_m: [0.894, 0.0, 1.09]}
  - contact: {displacement_m: 0.02, duration_s: 15.0}
  - retract: {distance_m: 0.2}
  - land
