kind: mission
schema_version: 1
name: failsafe-hover
description: >
  Failsafe SITL tests (tests/test_failsafe_sitl.py): take off and hold in OFFBOARD long enough for a fault
  injected 8 s into the world's time (OFFBOARD is reached about 6.3 s in), then land.
limits:
  geofence: {min_m: [-1.5, -1.5, 0.0], max_m: [1.5, 1.5, 2.0]}
steps:
  - takeoff: {altitude_m: 0.8}
  - hold: {duration_s: 16.0}
  - land
