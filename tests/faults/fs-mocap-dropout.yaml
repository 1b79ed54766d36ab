# tests/test_failsafe_sitl.py::test_mocap_stale: the mocap stream stops for 1 s, mid-contact.
kind: fault_schedule
schema_version: 1
name: fs-mocap-dropout
clock: first_contact
faults:
  - kind: mocap_dropout
    at_s: 2.5
    duration_s: 1.0
