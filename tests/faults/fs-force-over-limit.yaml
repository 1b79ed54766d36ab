# tests/test_failsafe_sitl.py::test_force_over_limit: 12 N more along the wall normal (the sensor's -x
# axis in contact) for 100 samples (0.2 s), mid-contact: above the mission's 5 N limit, within range.
kind: fault_schedule
schema_version: 1
name: fs-force-over-limit
clock: first_contact
faults:
  - kind: force_spike
    at_s: 2.5
    force_n: [-12.0, 0.0, 0.0]
    samples: 100
