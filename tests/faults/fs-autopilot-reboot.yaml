# tests/test_failsafe_sitl.py::test_fc_heartbeat_lost: the autopilot's MAVLink side is silent for 3.5 s
# (more than fc_heartbeat_timeout_s, 2.5 s) while the vehicle holds in OFFBOARD.
kind: fault_schedule
schema_version: 1
name: fs-autopilot-reboot
clock: first_arming
faults:
  - kind: autopilot_reboot
    at_s: 6.0
    duration_s: 3.5
