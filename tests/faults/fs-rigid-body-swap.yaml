# tests/test_failsafe_sitl.py::test_pose_jump: Motive fits the asset 0.6 m to the side, turned 30 deg, for
# 0.5 s, while the vehicle holds in OFFBOARD.
kind: fault_schedule
schema_version: 1
name: fs-rigid-body-swap
clock: first_arming
faults:
  - kind: rigid_body_swap
    at_s: 6.0
    duration_s: 0.5
    offset_m: [0.0, 0.6, 0.0]
    yaw_deg: 30.0
