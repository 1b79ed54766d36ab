# tests/test_failsafe_sitl.py::test_force_stale: the force sensor board is silent for 2 s, mid-contact.
kind: fault_schedule
schema_version: 1
name: fs-can-silence
clock: first_contact
faults:
  - kind: can_silence
    at_s: 2.5
    duration_s: 2.0
