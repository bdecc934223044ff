# The built-in demo: a car in a city grid, 400 s, ~3 km, stops at intersections.
# IMU + GPS + barometer + compass + odometer, at the rates of the paper's scenarios.
name: demo
seed: 1
route:
  duration_s: 400
  block_m: 180
  cruise_mps: 11
  stop_probability: 0.4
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
    cost: {power_w: 1.0, compute: 1.0}
  - id: gps
    type: gps
    rate_hz: 1
    latency_s: 0.0
    noise: {sigma_h: 2.0, sigma_v: 2.0}
    extrinsic: {translation: [0.5, 0.0, 1.2]}
    cost: {power_w: 1.5, compute: 0.5}
  - id: baro
    type: barometer
    rate_hz: 5
    noise: {sigma_m: 0.5, bias_prior_m: 5.0, bias_rw: 0.02}
    cost: {power_w: 0.1, compute: 0.2}
  - id: compass
    type: compass
    rate_hz: 1
    noise: {sigma_deg: 3.0}
    cost: {power_w: 0.1, compute: 0.2}
  - id: odom
    type: odometer
    rate_hz: 1
    noise: {sigma_mps: 0.1}
    cost: {power_w: 0.2, compute: 0.2}
