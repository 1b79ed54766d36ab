# tests/test_failsafe_sitl.py::test_servo_hw_error: servo 2 reports Overload and turns its torque off,
# mid-contact.
kind: fault_schedule
schema_version: 1
name: fs-servo-overload
clock: first_contact
faults:
  - kind: servo_overload
    at_s: 2.5
    servo_id: 2
