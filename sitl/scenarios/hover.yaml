kind: scenario
schema_version: 1
name: hover
description: >
  Hover 1.0 m above the floor with the arm at its home posture q0, in still air, holding a fixed
  reference. The plant, the flight controller and the arm loop must hold everything still.
duration_s: 20.0
