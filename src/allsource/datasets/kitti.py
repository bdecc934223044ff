"""KITTI raw 2011_10_03_drive_0027 (= odometry sequence 00): IMU + GPS.

Sources
- gtsam wheel `Data/KittiEquivBiasedImu.txt` (+ `_metadata.txt`): OXTS IMU,
  ~100 Hz, `time dt ax ay az gx gy gz`, IMU frame x forward, y left, z up
  (= our body frame; the metadata's body->IMU pose is the identity).
- gtsam wheel `Data/KittiGps_converted.txt`: OXTS position, ~1 Hz, in a local
  metric frame (taken as our navigation frame).
- `kitti00/KITTI_00_gt.txt` (+ `_times.txt`, `calibration.txt`): odometry
  ground truth, poses of cam0 in the first cam0 frame.

Protocol of gtsam's examples/IMUKittiExampleGPS.py: the first state at GPS
epoch `first_gps` (a prior at that fix), a GPS fix used at every epoch i
with i % gps_skip == 0, sigma sqrt(0.07) m; the other fixes are held out for
evaluation (Dataset.extra["heldout"]). IMU noise from the metadata file.
The example leaves the initial rotation free (zero precision) and the
velocity at 0 +- 1000 m/s, which makes its first linear systems singular;
here the rotation starts level (roll, pitch from the first second of
accelerometer data) with the yaw of the line between the first two *used*
fixes (sigma 20 deg), the velocity along it at their mean speed (sigma
5 m/s). No held-out fix enters the estimate.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..measurement import Measurement
from ..rig import parse_rig
from .base import Dataset, GroundTruth
from .paths import gtsam_data_dir, require, shared_data_dir

# Clock offset: ground-truth time 0 is OXTS time KITTI_T0 (seconds of day).
# Found by minimising the SE(3)-aligned distance between the GPS fixes and
# the IMU positions of the ground truth over offsets 46530..46540 s in 1 ms
# steps (tests/test_datasets.py checks it stays the best offset).
KITTI_T0 = 46534.938


def read_imu(path: Path) -> np.ndarray:
    """Rows t, dt, ax, ay, az, gx, gy, gz."""
    d = np.loadtxt(require(path, "KITTI IMU"), skiprows=1, ndmin=2)
    if d.shape[1] != 8:
        raise ValueError(f"{path}: expected 8 columns (time dt accel gyro), found {d.shape[1]}")
    return d


def read_imu_metadata(path: Path) -> dict[str, float]:
    lines = require(path, "KITTI IMU metadata").read_text().split("\n")
    names, vals = lines[0].split(), [float(x) for x in lines[1].split()]
    if len(names) != len(vals):
        raise ValueError(f"{path}: {len(names)} names but {len(vals)} values")
    return dict(zip(names, vals))


def read_gps(path: Path) -> np.ndarray:
    """Rows t, x, y, z."""
    d = np.loadtxt(require(path, "KITTI GPS"), delimiter=",", skiprows=1, ndmin=2)
    if d.shape[1] != 4:
        raise ValueError(f"{path}: expected 4 columns (time x y z), found {d.shape[1]}")
    return d


def read_calibration(path: Path) -> np.ndarray:
    """4x4 pose of the IMU in the cam0 frame (T_cam0_imu)."""
    vals: dict[str, np.ndarray] = {}
    for line in require(path, "KITTI calibration").read_text().splitlines():
        if ":" in line and not line.startswith("#"):
            k, v = line.split(":", 1)
            vals[k.strip()] = np.array([float(x) for x in v.split()])

    def T(name):
        M = np.eye(4)
        M[:3, :3] = vals[f"{name}_R"].reshape(3, 3)
        M[:3, 3] = vals[f"{name}_T"]
        return M

    try:
        return T("velo_to_cam") @ T("imu_to_velo")
    except KeyError as e:
        raise ValueError(f"{path}: missing {e}") from None


def read_ground_truth(gt_path: Path, times_path: Path, calib_path: Path, t0: float = KITTI_T0):
    """IMU poses (t, p, R) in the first cam0 frame, on the OXTS clock."""
    P = np.loadtxt(require(gt_path, "KITTI ground truth"), ndmin=2)
    t = np.loadtxt(require(times_path, "KITTI ground-truth times"), ndmin=1)
    if P.shape[1] != 12 or len(P) != len(t):
        raise ValueError(f"{gt_path}: expected N x 12 poses matching {len(t)} times, got {P.shape}")
    T_wc = np.tile(np.eye(4), (len(P), 1, 1))
    T_wc[:, :3, :] = P.reshape(-1, 3, 4)
    T_wi = T_wc @ read_calibration(calib_path)
    return t + t0, T_wi[:, :3, 3], T_wi[:, :3, :3]


def _level_rpy(acc: np.ndarray) -> tuple[float, float]:
    """Roll and pitch from the mean specific force (body at rest or cruising)."""
    f = acc.mean(axis=0)
    roll = math.atan2(f[1], f[2])
    pitch = math.atan2(-f[0], math.hypot(f[1], f[2]))
    return roll, pitch


def load_kitti(gtsam_dir: str | Path | None = None, shared_dir: str | Path | None = None,
               gps_skip: int = 10, first_gps: int = 1, gps_sigma: float = math.sqrt(0.07),
               duration_s: float | None = None, imu_noise: dict | None = None) -> Dataset:
    """KITTI 00 IMU + GPS with the protocol of gtsam's IMUKittiExampleGPS.

    `duration_s` keeps only a prefix (from the first state) for quick tests;
    `imu_noise` overrides entries of the IMU noise taken from the metadata
    (e.g. {"accel_noise_density": 0.02, "gyro_noise_density": 0.001}).
    """
    g = Path(gtsam_dir) if gtsam_dir else gtsam_data_dir()
    s = (Path(shared_dir) if shared_dir else shared_data_dir()) / "kitti00"
    meta = read_imu_metadata(g / "KittiEquivBiasedImu_metadata.txt")
    imu = read_imu(g / "KittiEquivBiasedImu.txt")
    gps = read_gps(g / "KittiGps_converted.txt")
    if not 0 <= first_gps < len(gps) - 2 * gps_skip or gps_skip < 1:
        raise ValueError(f"first_gps={first_gps}, gps_skip={gps_skip} leave no used fixes "
                         f"among {len(gps)}")
    if any(abs(meta[k]) > 1e-12 for k in ("BodyPtx", "BodyPty", "BodyPtz", "BodyPrx", "BodyPry", "BodyPrz")):
        raise ValueError("KITTI metadata: the body->IMU pose is not the identity")

    t_start = gps[first_gps, 0]
    t_end = gps[-1, 0] if duration_s is None else t_start + duration_s
    idx = np.arange(len(gps))
    used = (idx % gps_skip == 0) & (idx > first_gps) & (gps[:, 0] <= t_end + 1e-9)
    held = (idx % gps_skip != 0) & (idx > first_gps) & (gps[:, 0] <= t_end + 1e-9)

    if not used.any():
        raise ValueError(f"KITTI: no GPS fix is used within duration_s={duration_s} "
                         f"(the first used fix is epoch {gps_skip * (first_gps // gps_skip + 1)})")
    # the yaw of the first two used fixes starts the heading; the accelerometer the tilt
    i1 = int(np.nonzero(used)[0][0])
    d = gps[i1, 1:3] - gps[first_gps, 1:3]
    yaw = math.atan2(d[1], d[0])
    speed = float(np.linalg.norm(d) / (gps[i1, 0] - t_start))
    near = (imu[:, 0] >= t_start) & (imu[:, 0] < t_start + 1.0)
    roll, pitch = _level_rpy(imu[near, 2:5])

    ms: list[Measurement] = []
    # from the last sample at or before the first state (held from t_start on)
    k0 = max(int(np.searchsorted(imu[:, 0], t_start, side="right")) - 1, 0)
    keep = (np.arange(len(imu)) >= k0) & (imu[:, 0] <= t_end + 0.5)
    for row in imu[keep]:
        ms.append(Measurement.make("imu", max(row[0], t_start), row[2:8]))
    for row in gps[used]:
        ms.append(Measurement.make("gps", row[0], row[1:4]))
    ms.sort(key=lambda m: (m.t_arrival, m.sensor_id))

    acc_bias_rw = meta["AccelerometerBiasSigma"] / math.sqrt(meta["AverageDeltaT"])
    gyr_bias_rw = meta["GyroscopeBiasSigma"] / math.sqrt(meta["AverageDeltaT"])
    rig = parse_rig({
        "name": "kitti00_imu_gps",
        "estimator": {"output_rate_hz": 1.0, "state_interval_s": 1.0, "max_delay_s": 30.0,
                      "factorization": "QR"},
        "initial": {"t": float(t_start), "position": [float(x) for x in gps[first_gps, 1:4]],
                    "rpy_deg": [math.degrees(roll), math.degrees(pitch), math.degrees(yaw)],
                    "velocity": [speed * math.cos(yaw), speed * math.sin(yaw), 0.0],
                    "position_sigma_m": float(gps_sigma), "rotation_sigma_deg": 20.0,
                    "velocity_sigma_mps": 5.0, "accel_bias_sigma": 0.1, "gyro_bias_sigma": 5e-5},
        "sensors": [
            # latency 2 samples: a state made at an update time must wait for
            # the sample after it, else its segment falls back to constant velocity
            {"id": "imu", "type": "imu", "rate_hz": 1.0 / meta["AverageDeltaT"],
             "latency_s": 2 * meta["AverageDeltaT"],
             "noise": {"accel_noise_density": meta["AccelerometerSigma"],
                       "gyro_noise_density": meta["GyroscopeSigma"],
                       "accel_bias_rw": acc_bias_rw, "gyro_bias_rw": gyr_bias_rw,
                       "integration_sigma": max(meta["IntegrationSigma"], 1e-4),
                       "gravity": 9.8, "max_gap_s": 0.1, **(imu_noise or {})}},
            {"id": "gps", "type": "gps", "rate_hz": 1.0 / gps_skip,
             "noise": {"sigma_h": float(gps_sigma), "sigma_v": float(gps_sigma)}},
        ],
    }, "kitti00")

    t_gt, p_gt, R_gt = read_ground_truth(s / "KITTI_00_gt.txt", s / "KITTI_00_gt_times.txt",
                                         s / "calibration.txt")
    in_span = (t_gt >= t_start - 1.0) & (t_gt <= t_end + 1.0)
    truth = GroundTruth(t_gt[in_span], p_gt[in_span], R_gt[in_span],
                        frame="IMU pose in the first cam0 frame (KITTI odometry 00)", same_frame=False)
    return Dataset("kitti00", rig, ms, truth, notes=[
        f"GPS fix every {gps_skip}th epoch used ({int(used.sum())} fixes), "
        f"{int(held.sum())} held out; sigma {gps_sigma:.3f} m",
        f"initial yaw {math.degrees(yaw):.1f} deg from fixes {first_gps} and {i1}",
    ], extra={"heldout": (gps[held, 0], gps[held, 1:4]), "used": (gps[used, 0], gps[used, 1:4])})
