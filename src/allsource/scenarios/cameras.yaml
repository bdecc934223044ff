# Three 4 Hz monocular cameras (front, left, right) on the city car, with the
# 100 Hz IMU: the camera part of the paper's Scenario 1 (Fig. 8). Camera frame:
# z optical axis, x right, y down; extrinsic = camera pose in the body frame
# (x forward, y left, z up). Selection caps stage-1 features at 100 per camera.
name: cameras
seed: 11
route:
  duration_s: 180
  block_m: 180
  cruise_mps: 11
  stop_probability: 0.5
origin: {lat_deg: 40.3487, lon_deg: -74.6590, alt_m: 30.0}
estimator:
  output_rate_hz: 1.0
  state_interval_s: 1.0
  relinearize_skip: 1   # vision needs tight relinearization: translation enters projections nonlinearly
  relinearize_translation_m: 0.1
  relinearize_rotation_rad: 0.01
  relinearize_velocity_mps: 0.1
  relinearize_other: 0.1
  # the refreshed window stays well conditioned: Cholesky takes half of QR's time (QR
  # redoes an update Cholesky fails, for that window only; docs/cameras.md)
  factorization: CHOLESKY
  # the newest pose's covariance from the window eliminated again with the landmarks first:
  # GTSAM's marginal goes through a Bayes-tree root of hundreds of landmarks at a stop
  # (docs/cameras.md)
  covariance_readout: window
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
      selection: {enabled: true, max_stage1: 100}
      # stages 1-2: with IMU + cameras alone no landmark's marginal reaches stage 3's 5 cm (the
      # initial 0.5 m prior is in it), and its marginal checks cost 7 % of the run (seed 20, 60 s)
      maturity: {stages: 2}
    cost: {power_w: 2.0, compute: 5.0}
    sim:
      truth: {landmarks_per_m: 5.0, tracks_moving: 90, tracks_stopped: 260}
  - <<: *cam
    id: cam_left
    extrinsic: {translation: [0.5, 0.8, 1.3], rpy_deg: [-90, 0, 0]}
  - <<: *cam
    id: cam_right
    extrinsic: {translation: [0.5, -0.8, 1.3], rpy_deg: [-90, 0, 180]}
