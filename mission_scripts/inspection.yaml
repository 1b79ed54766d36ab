kind: mission
schema_version: 1
name: inspection
description: >
  Inspection demo: take off, touch three points on a wall, each at its own requested force (the
  admittance in force set-point mode), back away after each, come home and land.
limits:
  geofence: {min_m: [-1.0, -1.5, 0.0], max_m: [1.5, 1.5, 2.2]}
  max_speed_mps: 0.8
  max_contact_force_n: 4.0
wall:
  point_m: [1.2, 0.0, 0.0]   # the wall's surface, 1.2 m ahead of the take-off point
  normal: [-1.0, 0.0, 0.0]   # facing the robot
steps:
  - takeoff: {altitude_m: 1.0}
  - approach_wall: {position_m: [1.2, 0.0, 1.05]}
  - contact: {force_n: 1.0, duration_s: 4.0}
  - retract: {distance_m: 0.15}
  - approach_wall: {position_m: [1.2, 0.3, 1.05]}
  - contact: {force_n: 1.5, duration_s: 4.0}
  - retract: {distance_m: 0.15}
  - approach_wall: {position_m: [1.2, -0.3, 1.15]}
  - contact: {force_n: 2.0, duration_s: 4.0}
  - retract: {distance_m: 0.3}
  - return_home
  - land
