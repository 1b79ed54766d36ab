# tests/test_failsafe_sitl.py::test_body_swap: Motive gives the robot's label to the static reference
# body on the floor (and the robot's markers to the reference's label) for 0.5 s, while the vehicle holds
# in OFFBOARD.
kind: fault_schedule
schema_version: 1
name: fs-body-swap
clock: first_arming
faults:
  - kind: rigid_body_swap
    at_s: 6.0
    duration_s: 0.5
    with_body_id: 2
