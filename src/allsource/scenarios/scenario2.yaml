# The paper's Scenario 2 (section V-B) on the simulator: plug-and-play
# navigation, 11 sensors of 9 types that come and go, at most 9 online at once.
# 426 s; 100 Hz IMU, 1 Hz GNSS pseudo-range and 1 Hz delta-range from a single
# satellite each (sharing the receiver clock), three 4 Hz cameras (A, B, C),
# 1 Hz compass, 10 Hz magnetometer (20 map peaks per fix), 1 Hz ranging device
# (one beacon), 25 Hz barometer, 1 Hz odometer. `schedule` is the availability
# (online windows, s; a stand-in for the paper's Fig. 9): 8 sensors at the
# start, 9 from 60 s, 8 from 110 s, 9 from 120 s (ranging hands over to
# camera C at 250 s), 8 after 300 s. Edit it to try other schedules.
name: scenario2
seed: 22
route:
  duration_s: 426
  block_m: 150
  cruise_mps: 5.5
  stop_probability: 0.6
  stop_s: [5.0, 14.0]
origin: {lat_deg: 40.3487, lon_deg: -74.6590, alt_m: 30.0}
estimator:
  output_rate_hz: 1.0
  state_interval_s: 1.0
  relinearize_skip: 1
  # as in scenario1.yaml: with the default 1 m, cameras' projections stay
  # linearized where a pose was first put, and the RMS swings with the subset
  relinearize_translation_m: 0.3
  relinearize_rotation_rad: 0.01
initial:
  position_sigma_m: 0.5
  rotation_sigma_deg: 0.1
  velocity_sigma_mps: 0.05
  accel_bias_sigma: 0.02
  gyro_bias_sigma: 5.0e-5
schedule:
  imu: [[0, 426]]
  pseudorange: [[0, 426]]
  cam_a: [[0, 426]]
  mag: [[0, 300]]
  compass: [[0, 426]]
  ranging: [[60, 250]]
  baro: [[0, 426]]
  odom: [[0, 426]]
  cam_b: [[120, 426]]
  delta_range: [[0, 110]]
  cam_c: [[250, 426]]
sensors:
  - id: imu
    type: imu
    rate_hz: 100
    noise: {accel_noise_density: 0.005, gyro_noise_density: 1.0e-4, accel_bias_rw: 1.0e-4, gyro_bias_rw: 1.0e-6}
    cost: {power_w: 1.0, compute: 1.0}
  - id: pseudorange
    type: pseudorange
    rate_hz: 1
    noise: {sigma_m: 3.0, clock_bias_prior_m: 100.0, clock_drift_prior_mps: 1.0}
    robust: {kind: huber, threshold: 2.0}
    cost: {power_w: 1.5, compute: 0.5}
    sim: {truth: {satellites: 1}}
  - &cam
    id: cam_a
    type: camera
    rate_hz: 4
    noise: {sigma: 1.0}
    extrinsic: {translation: [1.5, 0.0, 1.3], rpy_deg: [-90, 0, -90]}
    params:
      units: pixels
      intrinsics: {fx: 400, fy: 400, cx: 320, cy: 240}
      image_size: [640, 480]
      selection: {enabled: true, max_stage1: 100, min_mature: 30, keyframe_min_features: 0}   # as scenario1.yaml
    cost: {power_w: 2.0, compute: 5.0}
  - id: mag
    type: magnetometer
    rate_hz: 10
    # as in scenario1.yaml: 10 m per fix (10 Hz fixes of one anomaly map are
    # correlated), and fixes only inside the mapped regions, about half of its
    # online time. With 3 m and no gaps it was 11x more informative than in
    # Scenario 1: the RMS was 0.47 m (the paper: 6.7 m) and the 9th sensor
    # moved it by 1 %, less than one draw does
    noise: {sigma_h: 10.0, sigma_v: 10.0, max_peaks: 20}
    cost: {power_w: 0.2, compute: 1.0}
    sim:
      truth: {n_peaks: 20, spread_m: 200.0, spread_v_m: 5.0}
      dropouts: [[60, 120], [180, 240]]
  - id: compass
    type: compass
    rate_hz: 1
    noise: {sigma_deg: 2.0}
    cost: {power_w: 0.1, compute: 0.1}
  - id: ranging
    type: ranging
    rate_hz: 1
    noise: {sigma_m: 0.5}
    cost: {power_w: 0.5, compute: 0.2}
    sim: {truth: {beacons: [[300.0, 300.0, 20.0]]}}
  - id: baro
    type: barometer
    rate_hz: 25
    noise: {sigma_m: 0.5, bias_prior_m: 5.0, bias_rw: 0.02}
    cost: {power_w: 0.1, compute: 0.2}
  - id: odom
    type: odometer
    rate_hz: 1
    noise: {sigma_mps: 0.1}
    cost: {power_w: 0.2, compute: 0.2}
  - <<: *cam
    id: cam_b
    extrinsic: {translation: [0.5, 0.8, 1.3], rpy_deg: [-90, 0, 0]}
  - id: delta_range
    type: delta_range
    rate_hz: 1
    noise: {sigma_mps: 0.05}
    params: {clock: pseudorange}
    cost: {power_w: 0.5, compute: 0.3}
    sim: {truth: {satellites: 1}}
  - <<: *cam
    id: cam_c
    extrinsic: {translation: [0.5, -0.8, 1.3], rpy_deg: [-90, 0, 180]}
