kind: mission
schema_version: 1
name: failsafe-side-wall
description: >
  Failsafe SITL test (tests/test_failsafe_sitl.py::test_wall_too_close): hold beside a wall that runs
  along the flight direction, the left ducts 0.235 m from it (d_safe 0.215 m) and the tool far from it,
  while a sideways gust (tests/faults/fs-side-gust.yaml) pushes the ducts inside d_safe with nothing
  touching the wall; then land.
limits:
  geofence: {min_m: [-1.5, -1.5, 0.0], max_m: [1.5, 1.5, 2.0]}
wall:
  point_m: [0.0, 0.435, 0.0]
  normal: [0.0, -1.0, 0.0]
steps:
  - takeoff: {altitude_m: 0.8}
  - hold: {duration_s: 16.0}
  - land
