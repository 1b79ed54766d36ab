# tests/test_failsafe_sitl.py::test_pose_jump_in_contact: Motive fits the asset 0.6 m to the side, turned
# 30 deg, for 0.5 s, mid-contact (found by the soak: the re-acquired pose, forwarded as vision, flew the
# vehicle 0.6 m sideways and turned it; the ducts came to 0.18 m of the wall).
kind: fault_schedule
schema_version: 1
name: fs-rigid-body-swap-contact
clock: first_contact
faults:
  - kind: rigid_body_swap
    at_s: 2.5
    duration_s: 0.5
    offset_m: [0.0, 0.6, 0.0]
    yaw_deg: 30.0
