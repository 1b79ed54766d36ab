kind: campaign
schema_version: 1
name: nmpc-vs-clik-robustness
description: >
  NMPC against CLIK on the four-point tracking task, without wind (S3) and in the gusty 6 m/s fan (S4),
  over 50 wind/noise seeds with the plant's mass and inertia off by up to +-20 % (uniform), the same
  draws for both planners. 200 runs.
scenarios: [S3, S4]
planners: [nmpc, clik]
samples: 50
master_seed: 20240607
random:
  seed: {distribution: integers, low: 0, high: 2147483647}
  mass_scale: {distribution: uniform, low: 0.8, high: 1.2}
  inertia_scale: {distribution: uniform, low: 0.8, high: 1.2}
