kind: scenario
schema_version: 1
name: S5
description: >
  S2 made hardware-like (Section 6.2.2): a noisier force sensor and mocap with more latency, IMU
  biases, light turbulence and a plant that is 5 % heavier with 3 % weaker rotors than the model, so the
  platform floats about its hover point as the paper's real one did.
duration_s: 15.0
world:
  wall:
    enabled: true
    point_m: [0.894, 0.0, 0.0]
    normal: [-1.0, 0.0, 0.0]
  wind:
    turbulence: {sigma_mps: 0.3, length_scale_m: 2.0}
  sensors:
    mocap: {latency_s: 0.02, position_noise_m: 0.001, attitude_noise_deg: 0.2, dropout_probability: 0.01}
    imu: {gyro_bias_walk_radps_per_sqrt_s: 0.0005, accel_bias_walk_mps2_per_sqrt_s: 0.005}
    force: {force_noise_n: 0.05}
  mismatch: {mass_scale: 1.05, thrust_scale: 0.97}
companion:
  planner: nmpc
  admittance_enabled: true
  targets:
    - {t_s: 0.0, ee_offset_m: [0.52, 0.0, 0.0]}
