kind: campaign
schema_version: 1
name: nmpc-weights
description: >
  Sensitivity of the NMPC to its tracking weight W1, wall-effect weight W3 and prediction horizon Np
  around the paper's Table 3 (W1 = diag(4,4,4), W3 = 10000, Np = 10), on S3 (four-point tracking, no
  wind). Terminal weights Ws1 and Ws3 stay at Table 3's values. 3 x 3 x 3 grid points, 3 seeds each:
  81 runs.
scenarios: [S3]
planners: [nmpc]
samples: 3
master_seed: 20240608
grid:
  nmpc.w1_tracking: [2.0, 4.0, 8.0]
  nmpc.w3_wall_effect: [1000.0, 10000.0, 100000.0]
  nmpc.prediction_horizon_steps: [6, 10, 14]
random:
  seed: {distribution: integers, low: 0, high: 2147483647}
