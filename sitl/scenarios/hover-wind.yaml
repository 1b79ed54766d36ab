kind: scenario
schema_version: 1
name: hover-wind
description: >
  Hover in the S4 wind: a fan ahead of the robot blowing along -x, 4 m/s mean with Dryden turbulence
  (sigma 1 m/s, length scale 2 m) and 2 m/s 1-cos gusts lasting 1 s every 5 s, so that the wind peaks
  near 6-7 m/s as the paper's 6 m/s fan.
duration_s: 20.0
world:
  wind:
    mean_mps: [-4.0, 0.0, 0.0]
    turbulence: {sigma_mps: 1.0, length_scale_m: 2.0}
    gusts: {amplitude_mps: 2.0, duration_s: 1.0, period_s: 5.0, first_at_s: 2.0}
