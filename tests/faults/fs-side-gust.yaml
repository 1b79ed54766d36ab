# tests/test_failsafe_sitl.py::test_wall_too_close: a gust towards the side wall (+y) while the vehicle
# holds beside it (tests/missions/failsafe-side-wall.yaml), pushing the ducts inside d_safe (measured: a
# 6 m/s gust moved them 1.6 cm, not enough from 0.235 m).
kind: fault_schedule
schema_version: 1
name: fs-side-gust
clock: first_arming
faults:
  - kind: wind_gust
    at_s: 6.0
    duration_s: 2.0
    velocity_mps: [0.0, 8.0, 0.0]
