"""EuRoC V1_01_easy, first 30 s: IMU + monocular feature tracks (the gtsam
wheel's Data/eqvio_processed_30s.csv), ATE against the Vicon ground truth
(../shared/data/euroc_v101/V101_gt.txt) after SE(3) alignment.

    allsource experiment euroc-vio [--frame-step 4] [--imu-only]

The file is read by datasets/euroc.py: IMU rows -> `imu` readings
[ax ay az gx gy gz], feature rows -> `cam0` readings [track_id, u, v] in
normalised coordinates; the camera extrinsic (T_ci: camera pose in the IMU
frame) and the noise come from the file's `meta` rows.
"""

from __future__ import annotations

import math
from pathlib import Path

import gtsam
import numpy as np

from allsource.datasets.euroc import read_eqvio, read_ground_truth
from allsource.datasets.euroc import standstill_end as initial_standstill
from allsource.measurement import Measurement
from allsource.rig import parse_rig

# ADIS16448 figures from the EuRoC sensor sheet, inflated x2 for unmodelled effects
_IMU_NOISE = {"accel_noise_density": 4.0e-3, "gyro_noise_density": 3.4e-4,
              "accel_bias_rw": 6.0e-3, "gyro_bias_rw": 4.0e-5}


def default_paths() -> tuple[Path, Path]:
    from allsource.datasets.paths import gtsam_data_dir, shared_data_dir
    return (gtsam_data_dir() / "eqvio_processed_30s.csv",
            shared_data_dir() / "euroc_v101" / "V101_gt.txt")


def make_rig(meta: dict, t0_rel: float, p0, R0, v0, maturity: dict | None = None,
             selection: dict | None = None):
    q = [float(meta[f"T_ci_q{c}"]) for c in "wxyz"]
    ypr = gtsam.Rot3.Quaternion(*q).ypr()
    sigma = math.sqrt(float(meta.get("eqf.measurement_noise_variance_norm", 2e-5)))
    r = gtsam.Rot3(R0).ypr()
    rig = {
        "name": "euroc_v101_eqvio",
        # tight relinearization: a room-sized scene, projections are far from linear in translation
        "estimator": {"output_rate_hz": 1.0, "state_interval_s": 0.5, "relinearize_skip": 1,
                      "relinearize_translation_m": 0.02, "relinearize_rotation_rad": 0.005,
                      "relinearize_velocity_mps": 0.05, "relinearize_other": 0.02, "max_delay_s": 5.0},
        "initial": {"t": t0_rel, "position": [float(x) for x in p0],
                    "rpy_deg": [math.degrees(r[2]), math.degrees(r[1]), math.degrees(r[0])],
                    "velocity": [float(x) for x in v0], "position_sigma_m": 0.01,
                    "rotation_sigma_deg": 0.5, "velocity_sigma_mps": 0.05,
                    "accel_bias_sigma": 0.2, "gyro_bias_sigma": 0.1},
        "sensors": [
            {"id": "imu", "type": "imu", "rate_hz": 200, "noise": dict(_IMU_NOISE)},
            {"id": "cam0", "type": "camera", "rate_hz": 20, "noise": {"sigma": sigma},
             "robust": {"kind": "huber", "threshold": 2.0},
             "extrinsic": {"translation": [float(meta[f"T_ci_t{c}"]) for c in "xyz"],
                           "rpy_deg": [math.degrees(ypr[2]), math.degrees(ypr[1]), math.degrees(ypr[0])]},
             "params": {"units": "normalized", "maturity": maturity or {}, "selection": selection or {}}},
        ],
    }
    return parse_rig(rig, "EuRoC eqvio")


def run(features_csv=None, gt_path=None, sensors=("imu", "cam0"), maturity=None, selection=None,
        static_init: bool = True, frame_step: int = 1) -> dict:
    """frame_step > 1 keeps every n-th camera frame (a faster run)."""
    from allsource.estimator import Estimator
    from allsource.evaluation.align import ate
    fc, gp = default_paths()
    features_csv = Path(features_csv or fc)
    gt_path = Path(gt_path or gp)
    meta, ms, t0 = read_eqvio(features_csv)
    t_still, bg = initial_standstill(ms) if static_init else (ms[0].t_valid, None)
    if bg is not None:  # a calibrated front end: gyro readings with the standstill bias removed
        ms = [Measurement(m.sensor_id, m.t_valid, m.t_arrival, np.r_[m.value[:3], m.value[3:] - bg])
              if m.sensor_id == "imu" else m for m in ms]
    tg, pg, Rg = read_ground_truth(gt_path)
    tg = tg - t0
    # start at the first camera frame after the standstill
    t_start = min(m.t_valid for m in ms if m.t_valid >= t_still and m.sensor_id == "cam0") \
        if "cam0" in sensors else t_still
    ms = [m for m in ms if m.t_valid >= t_start]
    # the known initial state (paper: initial pose known): ground truth at the first reading
    k = int(np.argmin(np.abs(tg - t_start)))
    v0 = (pg[min(k + 2, len(tg) - 1)] - pg[max(k - 2, 0)]) / (tg[min(k + 2, len(tg) - 1)] - tg[max(k - 2, 0)])
    # the first state at the first reading itself: a state microseconds from it would make an
    # IMU segment too short to be well conditioned (ground truth and readings differ by microseconds)
    rig = make_rig(meta, t_start, pg[k], Rg[k], v0, maturity, selection).with_sensors(sensors)
    keep = set(sensors)
    ms = [m for m in ms if m.sensor_id in keep]
    if frame_step > 1:
        frames = sorted({m.t_valid for m in ms if m.sensor_id == "cam0"})
        kept = set(frames[::frame_step])
        ms = [m for m in ms if m.sensor_id != "cam0" or m.t_valid in kept]
    est = Estimator(rig)
    sols = [s for s in est.run(ms) if s is not None]
    tr = est.trajectory()
    t_est = np.array([x[0] for x in tr])
    p_est = np.array([x[1].translation() for x in tr])
    res, _, _ = ate(t_est, p_est, tg, pg, align="se3", max_diff=0.006)
    rt, _, _ = ate([s.t for s in sols], [s.pose.translation() for s in sols], tg, pg, align="se3",
                   max_diff=0.006)
    cam = est.plugins.get("cam0")
    return {"ate_smoothed_rms_m": res.rms_m, "ate_smoothed_max_m": res.max_m, "n_pairs": res.n,
            "ate_realtime_rms_m": rt.rms_m, "alignment": res.alignment,
            "stages": dict(cam.engine.stage_counts) if cam is not None else None,
            "rejections": {f"{a}: {b}": n for (a, b), n in est.rejections.items()},
            "duration_s": float(t_est[-1] - t_est[0]),
            "static_gyro_bias": None if bg is None else [float(x) for x in bg],
            "t_start_s": float(t_start)}
