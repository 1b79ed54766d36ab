# tests/test_failsafe_sitl.py::test_force_saturated and ::test_force_error: 40 N along the sensor's z axis
# (beyond its 35 N range; tangential to the wall, so not a contact force) for 50 samples (0.1 s),
# mid-contact. The board flags the saturation in its status word (ADC check too high, bit 15).
kind: fault_schedule
schema_version: 1
name: fs-force-saturation
clock: first_contact
faults:
  - kind: force_spike
    at_s: 2.5
    force_n: [0.0, 0.0, 40.0]
    samples: 50
