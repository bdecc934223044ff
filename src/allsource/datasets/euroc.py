"""EuRoC V1_01_easy, first 30 s (the gtsam wheel's `Data/eqvio_processed_30s.csv`),
ground truth `../shared/data/euroc_v101/V101_gt.txt` (TUM, Vicon body, same clock).

The CSV holds three kinds of rows (`row_type`):
- `meta`: key/value pairs: `measurement_space` (must be `normalized`), `t0_abs`,
  camera intrinsics `camera_fx/fy/cx/cy` (pixels), the camera-IMU extrinsic
  `T_ci_t{x,y,z}`, `T_ci_q{w,x,y,z}` (pose of the camera in the IMU frame:
  its translation and rotation equal EuRoC's cam0 T_BS), the feature noise
  `eqf.measurement_noise_variance_norm`;
- `imu`: `t_abs`, gyro `gx gy gz` (rad/s), accelerometer `ax ay az` (m/s^2),
  200 Hz, in the IMU (body) frame;
- `vision_feature`: `t_abs`, `frame_idx`, `landmark_id`, `u_norm`, `v_norm`
  (normalised image coordinates), 20 Hz.

Measurements: `imu` [ax, ay, az, gx, gy, gz]; `cam0` (type `camera`)
[track_id, u, v] in normalised coordinates, the intrinsics and units in the
camera's `params`, the extrinsic from T_ci. Times are relative to `t0_abs`
(Dataset.extra["t0_abs"]); the ground truth is shifted by the same amount.
The initial state is the ground truth at the first reading (the paper
assumes the initial pose known); the truth frame is Vicon's, so evaluation
aligns with SE(3).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Literal

import numpy as np

from ..measurement import Measurement, sort_by_arrival
from ..rig import parse_rig
from .base import Dataset, GroundTruth
from .paths import gtsam_data_dir, require, shared_data_dir

# ADIS16448 datasheet figures, inflated x2 for unmodelled effects
IMU_NOISE = {"accel_noise_density": 4.0e-3, "gyro_noise_density": 3.4e-4,
             "accel_bias_rw": 6.0e-3, "gyro_bias_rw": 4.0e-5}


def read_eqvio(path: str | Path) -> tuple[dict[str, str], list[Measurement], float]:
    """(meta, measurements with times relative to t0_abs, t0_abs)."""
    path = require(Path(path), "EuRoC feature file")
    meta: dict[str, str] = {}
    rows: list[dict] = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        need = {"row_type", "t_abs", "landmark_id", "u_norm", "v_norm", "key", "value",
                "gx", "gy", "gz", "ax", "ay", "az"}
        missing = need - set(reader.fieldnames or [])
        if missing:
            raise ValueError(f"{path}: missing columns {sorted(missing)}")
        for row in reader:
            kind = row["row_type"]
            if kind == "meta":
                meta[row["key"]] = row["value"]
            elif kind in ("imu", "vision_feature"):
                rows.append(row)
    if meta.get("measurement_space", "normalized") != "normalized":
        raise ValueError(f"{path}: measurement_space {meta['measurement_space']!r}; only normalized is supported")
    if not rows:
        raise ValueError(f"{path}: no imu or vision_feature rows")
    t0 = float(meta.get("t0_abs", rows[0]["t_abs"]))
    ms: list[Measurement] = []
    bad = 0
    for row in rows:
        try:
            t = float(row["t_abs"]) - t0
            if row["row_type"] == "imu":
                ms.append(Measurement.make("imu", t, [float(row[k]) for k in ("ax", "ay", "az", "gx", "gy", "gz")]))
            else:
                ms.append(Measurement.make("cam0", t, [int(row["landmark_id"]), float(row["u_norm"]),
                                                       float(row["v_norm"])]))
        except ValueError:
            bad += 1
    if bad:
        meta["_rows_skipped"] = str(bad)
    return meta, sort_by_arrival(ms), t0


def read_ground_truth(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from ..trajectory_io import read_tum
    return read_tum(require(Path(path), "EuRoC ground truth"))


def standstill_end(ms: list[Measurement], window_s: float = 0.5, gyro_std: float = 0.1,
                   accel_std: float = 0.5) -> tuple[float, np.ndarray | None]:
    """(end time, mean gyro) of the standstill a recording starts with, from the
    IMU alone: the run of consecutive `window_s` windows from the first sample
    in which every gyro axis and the accelerometer norm vary less than the
    thresholds (a grounded drone's rotors still shake it). (first time, None)
    when it does not start with at least two still windows. Same rule as the
    camera experiment's (benchmarks/experiments/euroc_vio.py)."""
    imu = np.array([[m.t_valid, *m.value] for m in ms if m.sensor_id == "imu"])
    if len(imu) < 20:
        return (ms[0].t_valid if ms else 0.0), None
    t0 = t = imu[0, 0]
    while True:
        w = imu[(imu[:, 0] >= t) & (imu[:, 0] < t + window_s)]
        still = (len(w) >= 10 and np.std(w[:, 4:7], axis=0).max() <= gyro_std
                 and np.std(np.linalg.norm(w[:, 1:4], axis=1)) <= accel_std)
        if not still:
            break
        t += window_s
    if t - t0 < 2 * window_s:
        return float(t0), None
    return float(t), imu[imu[:, 0] < t, 4:7].mean(axis=0)


def camera_config(meta: dict[str, str], sensor_id: str = "cam0", maturity: dict | None = None,
                  selection: dict | None = None) -> dict:
    """The rig entry of the camera from the file's meta rows."""
    from scipy.spatial.transform import Rotation
    try:
        q = [float(meta[f"T_ci_q{c}"]) for c in "xyzw"]
        t = [float(meta[f"T_ci_t{c}"]) for c in "xyz"]
        K = {k: float(meta[f"camera_{k}"]) for k in ("fx", "fy", "cx", "cy")}
    except KeyError as e:
        raise ValueError(f"EuRoC meta rows lack {e}") from None
    # rig extrinsic: roll-pitch-yaw with R = Rz(yaw) Ry(pitch) Rx(roll)
    yaw, pitch, roll = Rotation.from_quat(q).as_euler("ZYX", degrees=True)
    sigma = math.sqrt(float(meta.get("eqf.measurement_noise_variance_norm", 2e-5)))
    return {"id": sensor_id, "type": "camera", "rate_hz": 20.0, "noise": {"sigma": sigma},
            "robust": {"kind": "huber", "threshold": 2.0},
            "extrinsic": {"translation": t, "rpy_deg": [float(roll), float(pitch), float(yaw)]},
            "params": {"units": "normalized", "intrinsics": K,
                       "maturity": maturity or {}, "selection": selection or {}}}


def load_euroc(gtsam_dir: str | Path | None = None, shared_dir: str | Path | None = None,
               features_csv: str | Path | None = None, gt_path: str | Path | None = None,
               sensors: tuple[str, ...] = ("imu", "cam0"), maturity: dict | None = None,
               selection: dict | None = None, duration_s: float | None = None,
               start: Literal["first", "after_standstill"] = "first", frame_step: int = 1) -> Dataset:
    """`start="after_standstill"`: the camera issue's protocol: begin at the first
    camera frame after the initial standstill, with the standstill's mean gyro
    removed from the IMU readings (a calibrated front end; a monocular camera
    sees no parallax while still and cannot stop the velocity drift).
    `frame_step` keeps every n-th camera frame (the paper's cameras run at 4 Hz)."""
    if start not in ("first", "after_standstill"):
        raise ValueError(f"start={start!r}: 'first' or 'after_standstill'")
    if frame_step < 1:
        raise ValueError(f"frame_step={frame_step} must be >= 1")
    fc = Path(features_csv) if features_csv else (Path(gtsam_dir) if gtsam_dir else gtsam_data_dir()) / "eqvio_processed_30s.csv"
    gp = Path(gt_path) if gt_path else (Path(shared_dir) if shared_dir else shared_data_dir()) / "euroc_v101" / "V101_gt.txt"
    meta, ms, t0 = read_eqvio(fc)
    tg, pg, Rg = read_ground_truth(gp)
    tg = tg - t0
    t_start = ms[0].t_valid
    gyro_bias = None
    if start == "after_standstill":
        t_still, gyro_bias = standstill_end(ms)
        if gyro_bias is not None:
            ms = [Measurement(m.sensor_id, m.t_valid, m.t_arrival, np.r_[m.value[:3], m.value[3:] - gyro_bias])
                  if m.sensor_id == "imu" else m for m in ms]
        cams = [m.t_valid for m in ms if m.sensor_id == "cam0" and m.t_valid >= t_still]
        t_start = min(cams) if cams and "cam0" in sensors else t_still
        ms = [m for m in ms if m.t_valid >= t_start]
    if frame_step > 1:
        frames = sorted({m.t_valid for m in ms if m.sensor_id == "cam0"})
        kept = set(frames[::frame_step])
        ms = [m for m in ms if m.sensor_id != "cam0" or m.t_valid in kept]
    if duration_s is not None:
        ms = [m for m in ms if m.t_valid <= t_start + duration_s]
    keep = set(sensors)
    ms = [m for m in ms if m.sensor_id in keep]
    k = int(np.argmin(np.abs(tg - t_start)))
    if abs(tg[k] - t_start) > 0.05:
        raise ValueError(f"{gp}: no ground truth within 50 ms of the first reading")
    a, b = max(k - 2, 0), min(k + 2, len(tg) - 1)
    v0 = (pg[b] - pg[a]) / (tg[b] - tg[a])
    from scipy.spatial.transform import Rotation
    yaw, pitch, roll = Rotation.from_matrix(Rg[k]).as_euler("ZYX", degrees=True)
    sensor_cfg = {
        "imu": {"id": "imu", "type": "imu", "rate_hz": 200.0, "noise": dict(IMU_NOISE)},
        "cam0": camera_config(meta, "cam0", maturity, selection),
    }
    rig = parse_rig({
        "name": "euroc_v101_30s",
        # tight relinearization: a room-sized scene, projections are far from linear in translation
        "estimator": {"output_rate_hz": 1.0, "state_interval_s": 0.5, "relinearize_skip": 1,
                      "relinearize_translation_m": 0.02, "relinearize_rotation_rad": 0.005,
                      "relinearize_velocity_mps": 0.05, "relinearize_other": 0.02, "max_delay_s": 5.0},
        "initial": {"t": float(t_start), "position": [float(x) for x in pg[k]],
                    "rpy_deg": [float(roll), float(pitch), float(yaw)],
                    "velocity": [float(x) for x in v0], "position_sigma_m": 0.01,
                    "rotation_sigma_deg": 0.5, "velocity_sigma_mps": 0.05,
                    "accel_bias_sigma": 0.2, "gyro_bias_sigma": 0.1},
        "sensors": [sensor_cfg[s] for s in sensor_cfg if s in keep],
    }, "EuRoC eqvio")
    t_end = ms[-1].t_valid if ms else t_start
    sel = (tg >= t_start - 0.1) & (tg <= t_end + 0.1)
    truth = GroundTruth(tg[sel], pg[sel], Rg[sel], frame="Vicon body pose (EuRoC state ground truth)",
                        same_frame=False)
    n_tracks = len({int(m.value[0]) for m in ms if m.sensor_id == "cam0"})
    return Dataset("euroc_v101", rig, ms, truth, notes=[
        f"{sum(m.sensor_id == 'imu' for m in ms)} IMU samples, "
        f"{sum(m.sensor_id == 'cam0' for m in ms)} feature observations of {n_tracks} tracks",
        "times relative to t0_abs; initial state from the ground truth",
        *([f"start after the {t_start:.2f} s standstill, its mean gyro {np.round(gyro_bias, 4).tolist()} "
           "rad/s removed"] if gyro_bias is not None else []),
        *([f"every {frame_step}th camera frame"] if frame_step > 1 else []),
    ], extra={"t0_abs": t0, "meta": meta, "gyro_bias": gyro_bias})
