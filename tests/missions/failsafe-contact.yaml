kind: mission
schema_version: 1
name: failsafe-contact
description: >
  Failsafe SITL tests (tests/test_failsafe_sitl.py): take off, touch the wall gently (creep), regulate
  1.5 N on it for 10 s, long enough for a fault injected 2.5 s after the first touch (the fault schedules'
  first_contact clock), then back away and land.
limits:
  geofence: {min_m: [-1.5, -1.5, 0.0], max_m: [1.5, 1.5, 2.0]}
  max_contact_force_n: 5.0
wall:
  point_m: [0.55, 0.0, 0.0]
  normal: [-1.0, 0.0, 0.0]
steps:
  - takeoff: {altitude_m: 0.8}
  - approach_wall: {position_m: [0.55, 0.0, 0.89], standoff_m: 0.05, creep_speed_mps: 0.03}
  - contact: {force_n: 1.5, duration_s: 10.0}
  - retract: {distance_m: 0.2}
  - land
