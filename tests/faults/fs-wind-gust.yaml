# tests/test_failsafe_sitl.py::test_wall_too_close: a 5 m/s gust towards the wall (+x) for 2 s,
# mid-contact, pushes the ducts inside d_safe.
kind: fault_schedule
schema_version: 1
name: fs-wind-gust
clock: first_contact
faults:
  - kind: wind_gust
    at_s: 2.5
    duration_s: 2.0
    velocity_mps: [5.0, 0.0, 0.0]
