# A wheeled ground robot on a grid of paths, 300 s: IMU + GPS + planar wheel odometry,
# the odometer twice (10 Hz and 100 Hz) to compare its cost across rates
# (`allsource bench --scenario ground_robot --sensors imu,gps,wheel10` / `...,wheel100`).
name: ground_robot
seed: 1
route:
  duration_s: 300
  block_m: 40
  cruise_mps: 2
  stop_probability: 0.3
origin: {lat_deg: 40.3487, lon_deg: -74.6590, alt_m: 30.0}
estimator:
  output_rate_hz: 1.0
  state_interval_s: 1.0
initial:
  position_sigma_m: 0.5
  rotation_sigma_deg: 0.1
  velocity_sigma_mps: 0.05
  accel_bias_sigma: 0.02
  gyro_bias_sigma: 5.0e-5
sensors:
  - id: imu
    type: imu
    rate_hz: 100
    noise: {accel_noise_density: 0.005, gyro_noise_density: 1.0e-4, accel_bias_rw: 1.0e-4, gyro_bias_rw: 1.0e-6}
  - id: gps
    type: gps
    rate_hz: 1
    noise: {sigma_h: 2.0, sigma_v: 2.0}
    extrinsic: {translation: [0.1, 0.0, 0.4]}
  - id: wheel10
    type: planar_odometer
    rate_hz: 10
    noise: {sigma_v_mps: 0.05, sigma_wz_radps: 0.01}
  - id: wheel100
    type: planar_odometer
    rate_hz: 100
    noise: {sigma_v_mps: 0.05, sigma_wz_radps: 0.01}
