# 16 runs: the demo (400 s) on seeds 1-8, with its five sensors and with IMU + GPS alone.
#   allsource batch examples/batch/demo16.yaml --out out/demo16
name: demo, 8 seeds x 2 sensor sets
settings:
  time_limit_s: 600
inputs:
  - scenario: demo
    seeds: 1-8
variants:
  sensors:
    - [imu, gps, baro, compass, odom]
    - [imu, gps]
