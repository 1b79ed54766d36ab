kind: scenario
schema_version: 1
name: wall-hover
description: >
  Hover with the front duct centres 0.25 m from a vertical wall ahead (the wall at x = 0.45 m, the
  ducts at x = 0.20 m). The wall-effect moment of E28 pitches the platform towards the wall; the
  flight controller must hold its attitude and position against it. The tool stays 5.6 cm clear.
duration_s: 15.0
world:
  wall:
    enabled: true
    point_m: [0.45, 0.0, 0.0]
    normal: [-1.0, 0.0, 0.0]
