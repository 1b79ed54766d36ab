# tests/test_failsafe_sitl.py::test_offboard_dropped: nothing from the companion reaches the autopilot for
# 2 s (its telemetry still flows), so its own offboard-loss failsafe takes the vehicle out of OFFBOARD.
kind: fault_schedule
schema_version: 1
name: fs-offboard-loss
clock: first_arming
faults:
  - kind: mavlink_loss
    at_s: 6.0
    duration_s: 2.0
    p_in: 1.0
    p_out: 0.0
