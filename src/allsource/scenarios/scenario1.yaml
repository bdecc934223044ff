# The paper's Scenario 1 (section V-A) on the simulator: initial constrained
# optimal selection among 7 sensors (5 types) on a car in a city that stops
# often. 420 s; 100 Hz IMU, three 4 Hz monocular cameras (front, left, right),
# 1 Hz 2D lidar, 1 Hz compass, 10 Hz 3-axis magnetometer (map matching: 20
# candidate peaks per fix, one true; fixes only inside the mapped regions,
# about half of the drive, given below as the magnetometer's dropouts).
# Availability never changes, so `schedule` is empty: selection runs once,
# on the first 20 s. Costs are per sensor (W, compute units) for the budgets.
name: scenario1
seed: 21
route:
  duration_s: 420
  block_m: 180
  cruise_mps: 9.5
  stop_probability: 0.5
origin: {lat_deg: 40.3487, lon_deg: -74.6590, alt_m: 30.0}
estimator:
  output_rate_hz: 1.0
  state_interval_s: 1.0
  # live: a 5 s window; the cameras' states and landmarks are most of it (10 s: the same
  # RMS, 1.3x the update time; 3 s: worse in both, docs/benchmarks.md)
  lag_s: 5.0
  relinearize_skip: 1
  # with the default 1 m the cameras' projections stay linearized where a pose
  # was first put, and one sensor more or less moved the 420 s RMS by 0.3 m
  # (seed 21: all 7 1.24 m, without the compass 0.94 m; at 0.3 m / 0.01 rad
  # 1.07 and 1.07, at 0.1 m 1.06 and 1.06, for 1.1x and 7x the run time)
  relinearize_translation_m: 0.3
  relinearize_rotation_rad: 0.01
  # the newest state eliminated last: its covariance is read from the root clique (6-9 ms a
  # read in the smoother's order, whose root holds the landmarks the update observed), and
  # Cholesky holds (it failed twice in 420 s of seed 21 in the smoother's order). Seeds 21-23,
  # 420 s: update p50 and run CPU 0.65-0.66x, the same RMS to 1 % (docs/benchmarks.md)
  fixed_lag_order: states_last
  factorization: CHOLESKY
initial:
  position_sigma_m: 0.5
  rotation_sigma_deg: 1.0   # "known" initial pose: roll/pitch from gravity, heading to about a degree
  velocity_sigma_mps: 0.05
  accel_bias_sigma: 0.02
  gyro_bias_sigma: 5.0e-5
schedule: {}
sensors:
  - id: imu
    type: imu
    rate_hz: 100
    noise: {accel_noise_density: 0.005, gyro_noise_density: 1.0e-4, accel_bias_rw: 1.0e-4, gyro_bias_rw: 1.0e-6}
    cost: {power_w: 1.0, compute: 1.0}
  - &cam
    id: cam_front
    type: camera
    rate_hz: 4
    noise: {sigma: 1.0}
    extrinsic: {translation: [1.5, 0.0, 1.3], rpy_deg: [-90, 0, -90]}
    params: &camparams
      units: pixels
      intrinsics: {fx: 400, fy: 400, cx: 320, cy: 240}
      image_size: [640, 480]
      # min_mature 30 and keyframe_min_features 0 (frames within the budget may be skipped too):
      # the figures of docs/selection.md were measured with them; the defaults (the budget of
      # 100 for both) are more accurate on the cameras scenario (CHANGELOG.md, measurement history).
      # Real time with three cameras at 1 Hz (docs/benchmarks.md): 20 features a frame, two
      # frames a second, 20 landmark variables per camera in the window
      selection: {enabled: true, max_stage1: 100, min_mature: 30, keyframe_min_features: 0,
                  max_total: 20, keyframe_min_interval_s: 0.5}
      maturity: {max_landmarks: 20}
    cost: {power_w: 2.0, compute: 5.0}
  - <<: *cam
    id: cam_left
    extrinsic: {translation: [0.5, 0.8, 1.3], rpy_deg: [-90, 0, 0]}
  - <<: *cam
    id: cam_right
    extrinsic: {translation: [0.5, -0.8, 1.3], rpy_deg: [-90, 0, 180]}
  - id: lidar2d
    type: lidar2d
    rate_hz: 1
    noise: {sigma_xy_m: 0.1, sigma_yaw_deg: 0.2}
    extrinsic: {translation: [1.0, 0.0, 1.8]}
    cost: {power_w: 8.0, compute: 2.0}
  - id: compass
    type: compass
    rate_hz: 1
    noise: {sigma_deg: 2.0}
    cost: {power_w: 0.1, compute: 0.1}
  - id: mag
    type: magnetometer
    rate_hz: 10
    noise: {sigma_h: 10.0, sigma_v: 10.0, max_peaks: 20}   # 10 Hz fixes of one anomaly map are correlated: not 3 m each
    cost: {power_w: 0.2, compute: 1.0}
    sim:
      truth: {n_peaks: 20, spread_m: 200.0, spread_v_m: 5.0}
      dropouts: [[60, 120], [180, 240], [300, 360]]
