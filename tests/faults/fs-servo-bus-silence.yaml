# tests/test_failsafe_sitl.py::test_servo_bus_timeout: the whole servo bus is silent for 1 s (a cable
# pulled), mid-contact.
kind: fault_schedule
schema_version: 1
name: fs-servo-bus-silence
clock: first_contact
faults:
  - kind: servo_silence
    at_s: 2.5
    duration_s: 1.0
