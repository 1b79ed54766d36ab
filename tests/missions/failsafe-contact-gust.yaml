kind: mission
schema_version: 1
name: failsafe-contact-gust
description: >
  tests/test_failsafe_sitl.py::test_wall_too_close: failsafe-contact with the force limit raised to 12 N, so
  that a gust pushing the robot at the wall trips the duct-wall distance (d_safe) before the force limit.
limits:
  geofence: {min_m: [-1.5, -1.5, 0.0], max_m: [1.5, 1.5, 2.0]}
  max_contact_force_n: 12.0
wall:
  point_m: [0.55, 0.0, 0.0]
  normal: [-1.0, 0.0, 0.0]
steps:
  - takeoff: {altitude_m: 0.8}
  - approach_wall: {position_m: [0.55, 0.0, 0.89], standoff_m: 0.05, creep_speed_mps: 0.03}
  - contact: {force_n: 1.5, duration_s: 10.0}
  - retract: {distance_m: 0.2}
  - land
