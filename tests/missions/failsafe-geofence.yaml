kind: mission
schema_version: 1
name: failsafe-geofence
description: >
  Failsafe SITL test (tests/test_failsafe_sitl.py::test_geofence_breach), never to be flown: after take-off
  the platform is sent 0.5 m forward, out of its own geofence (x <= 0.25 m), which the supervisor must stop.
limits:
  geofence: {min_m: [-1.0, -1.0, 0.0], max_m: [0.25, 1.0, 2.0]}
  max_speed_mps: 0.5
steps:
  - takeoff: {altitude_m: 0.8}
  - goto_platform: {position_m: [0.5, 0.0, 1.07], tolerance_m: 0.05, timeout_s: 15.0}
  - land
