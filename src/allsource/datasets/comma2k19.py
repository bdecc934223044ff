"""comma2k19 example segment: IMU, magnetometer, CAN speed, u-blox fixes.

Folder layout (`comma2k19_example1/`): each file is a `.npy` array without
extension; `processed_log/<group>/<name>/{t,value}` on the phone's boot
clock; `global_pose/frame_*` the camera's ECEF pose at 20 Hz from comma's own
optimiser (not independent of these sensors).

Frames: the device is forward-right-down (FRD); our body frame is the same
device in forward-left-up (FLU), x_flu = diag(1, -1, -1) x_frd. The
navigation frame is ENU at the first u-blox fix.

Time of validity of a u-blox fix: its UTC time tag mapped to the boot clock
through `global_pose/frame_gps_times` (the same clock the pose uses), plus
`fix_delay_s`: the position of the u-blox solution lags its tag by 0.12 s on
this log (the delay that minimises the fixes' distance to the reference; the
fix-only baseline uses the same times, so the comparison is fair).

Magnetometer -> compass: tilt-compensated magnetic heading (roll and pitch
from the accelerometer, 1 s moving mean); the car's body field is far larger
than the Earth's (the calibrated vector reads about (21, -26, -26) uT where
the Earth's field is about (23, 5, 42) uT at this heading), and the car drives
straight north for the whole minute, so no hard-iron fit is possible. The
converter calibrates the heading offset (declination + hard iron at this
heading + mounting) against the u-blox course over ground during the first
`mag_cal_s` seconds (speed > 5 m/s) and only the fixes' course, never the
reference: a standard GNSS compass swing. The compass sigma is the spread
of that calibration.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..geodesy import enu_from_ecef_rotation
from ..measurement import Measurement
from ..rig import parse_rig
from .base import Dataset, GroundTruth
from .paths import require, shared_data_dir

FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])
GPS_UNIX_OFFSET_S = 315964800.0  # 1980-01-06 in unix seconds
GPS_LEAP_S = 18.0                # GPS - UTC in 2018


def _load(folder: Path, rel: str) -> tuple[np.ndarray, np.ndarray]:
    t = np.load(require(folder / rel / "t", f"comma2k19 {rel}/t"), allow_pickle=False)
    v = np.load(require(folder / rel / "value", f"comma2k19 {rel}/value"), allow_pickle=False)
    if len(t) != len(v):
        raise ValueError(f"{folder / rel}: {len(t)} times but {len(v)} values")
    return np.asarray(t, float), np.asarray(v, float)


def _np(folder: Path, rel: str) -> np.ndarray:
    return np.load(require(folder / rel, f"comma2k19 {rel}"), allow_pickle=False)


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    q = np.asarray(q, float)
    return Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()


def _moving_mean(t, x, window_s):
    """Mean of x over [t - window, t] (causal, so it uses no future data)."""
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    i0 = np.searchsorted(t, t - window_s, side="left")
    i1 = np.arange(1, len(t) + 1)
    return (c[i1] - c[i0]) / (i1 - i0)[:, None]


def magnetic_heading(mag_frd: np.ndarray, acc_frd: np.ndarray) -> np.ndarray:
    """Heading (rad, from north, clockwise) of the device x axis from the
    magnetometer, levelled with the accelerometer's gravity direction."""
    g = -acc_frd / np.linalg.norm(acc_frd, axis=1)[:, None]  # down, in the device frame
    roll = np.arctan2(g[:, 1], g[:, 2])
    pitch = -np.arcsin(np.clip(g[:, 0], -1, 1))
    mx, my, mz = mag_frd.T
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    bx = mx * cp + my * sr * sp + mz * cr * sp
    by = my * cr - mz * sr
    return np.arctan2(-by, bx)


def _resampled(t, x, t_out, in_run):
    """(t_valid, t_arrival, value) of x linearly interpolated at t_out, or the
    raw samples when t_out is None."""
    if t_out is None:
        return [(t[i], t[i], x[i]) for i in np.nonzero(in_run(t))[0]]
    k = np.searchsorted(t, t_out, side="left")
    ok = (k > 0) & (k < len(t))
    out = []
    for tq, kk in zip(t_out[ok], k[ok]):
        w = (tq - t[kk - 1]) / (t[kk] - t[kk - 1])
        out.append((tq, t[kk], (1 - w) * x[kk - 1] + w * x[kk]))
    return out


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def load_comma2k19(shared_dir: str | Path | None = None, folder: str | Path | None = None,
                   fix_delay_s: float = 0.12, mag_cal_s: float = 10.0,
                   sensors: tuple[str, ...] = ("imu", "gnss", "speed", "compass"),
                   duration_s: float | None = None, resample: bool = True) -> Dataset:
    root = Path(folder) if folder else (Path(shared_dir) if shared_dir else shared_data_dir()) / "comma2k19_example1"
    pl = root / "processed_log"
    ta, acc = _load(pl, "IMU/accelerometer")
    tg, gyr = _load(pl, "IMU/gyro")
    tm, mag = _load(pl, "IMU/magnetometer")
    ts, spd = _load(pl, "CAN/speed")
    tu, ub = _load(pl, "GNSS/live_gnss_ublox")
    ft = _np(root, "global_pose/frame_times")
    fgps = _np(root, "global_pose/frame_gps_times")
    fpos = _np(root, "global_pose/frame_positions")
    fori = _np(root, "global_pose/frame_orientations")
    if len(ta) != len(tg) or np.max(np.abs(ta - tg)) > 1e-6:
        raise ValueError(f"{pl}: accelerometer and gyro samples are not paired")
    if ub.ndim != 2 or ub.shape[1] < 6:
        raise ValueError(f"{pl}/GNSS/live_gnss_ublox: expected (N, 6) lat lon speed utc alt bearing")
    spd = spd.reshape(-1)
    import pymap3d as pm

    # fix time of validity: UTC tag -> GPS time of week -> boot clock (+ the solution's lag)
    tow = (ub[:, 3] / 1000.0 - GPS_UNIX_OFFSET_S + GPS_LEAP_S) % (7 * 86400.0)
    if np.ptp(fgps[:, 1] - ft) > 1e-3:
        raise ValueError("global_pose: the GPS-time / boot-time offset is not constant")
    t_fix = tow - float(np.median(fgps[:, 1] - ft)) + fix_delay_s
    good = np.isfinite(ub[:, :5]).all(axis=1) & (t_fix <= tu + 1e-6) & (t_fix > tu - 1.0)
    tu, ub, t_fix = tu[good], ub[good], t_fix[good]
    lat0, lon0, h0 = float(ub[0, 0]), float(ub[0, 1]), float(ub[0, 4])
    e, n, u = pm.geodetic2enu(ub[:, 0], ub[:, 1], ub[:, 4], lat0, lon0, h0)
    fix_enu = np.column_stack([e, n, u])

    t_start = float(t_fix[0])
    t_end = float(min(ta[-1], ft[-1])) if duration_s is None else t_start + duration_s
    in_run = lambda t: (t >= t_start) & (t <= t_end)  # noqa: E731

    # compass: magnetic heading, offset calibrated against the fixes' course
    acc_lp = _moving_mean(ta, acc, 1.0)
    acc_at_mag = np.column_stack([np.interp(tm, ta, acc_lp[:, i]) for i in range(3)])
    psi_mag = magnetic_heading(mag, acc_at_mag)
    cog = np.radians(ub[:, 5])
    cal = (t_fix <= t_start + mag_cal_s) & (ub[:, 2] > 5.0)
    if cal.sum() < 5:
        raise ValueError(f"comma2k19: fewer than 5 moving fixes in the first {mag_cal_s} s "
                         f"to calibrate the compass")
    psi_at_fix = np.interp(t_fix[cal], tm, np.unwrap(psi_mag))
    d = _wrap(cog[cal] - psi_at_fix)
    offset = float(np.arctan2(np.mean(np.sin(d)), np.mean(np.cos(d))))
    compass_sigma_deg = max(float(np.degrees(np.std(_wrap(d - offset)))), 1.0) * 2.0
    yaw_mag = _wrap(np.pi / 2 - (psi_mag + offset))

    ms: list[Measurement] = []
    if "imu" in sensors:
        k0 = max(int(np.searchsorted(ta, t_start, side="right")) - 1, 0)
        for i in range(k0, len(ta)):
            if ta[i] > t_end + 0.5:
                break
            ms.append(Measurement.make("imu", max(ta[i], t_start),
                                       np.r_[FRD_TO_FLU @ acc[i], FRD_TO_FLU @ gyr[i]]))
    if "gnss" in sensors:
        for i in np.nonzero(in_run(t_fix))[0]:
            ms.append(Measurement.make("gnss", t_fix[i], fix_enu[i], t_arrival=tu[i]))
    # speed (83 Hz) and compass (10 Hz) are resampled at the fix times so that
    # every state carries all three (one state per fix instead of ~100 a second);
    # each resampled reading arrives with the raw sample after its time
    t_out = t_fix[in_run(t_fix)] if resample else None
    if "gnss_speed" in sensors:  # the receiver's Doppler ground speed, at the fix time
        for i in np.nonzero(in_run(t_fix))[0]:
            ms.append(Measurement.make("gnss_speed", t_fix[i], [ub[i, 2]], t_arrival=tu[i]))
    if "speed" in sensors:
        for tv, ta_, v in _resampled(ts, spd[:, None], t_out, in_run):
            ms.append(Measurement.make("speed", tv, v, t_arrival=ta_))
    if "compass" in sensors:
        yaw_u = np.unwrap(yaw_mag)[:, None]
        for tv, ta_, v in _resampled(tm, yaw_u, t_out, in_run):
            ms.append(Measurement.make("compass", tv, _wrap(v), t_arrival=ta_))
    ms.sort(key=lambda m: (m.t_arrival, m.t_valid, m.sensor_id))

    # initial state: tilt from the accelerometer, yaw and velocity from the first fix's course
    f0 = FRD_TO_FLU @ acc_lp[int(np.searchsorted(ta, t_start))]
    roll0 = math.atan2(f0[1], f0[2])
    pitch0 = math.atan2(-f0[0], math.hypot(f0[1], f0[2]))
    yaw0 = math.pi / 2 - float(cog[0])
    v0 = float(ub[0, 2])
    fix_latency = float(np.max(tu - t_fix))
    all_sensors = {
        "imu": {"id": "imu", "type": "imu", "rate_hz": 104.0, "latency_s": 0.03,
                "noise": {"accel_noise_density": 0.05, "gyro_noise_density": 0.002,
                          "accel_bias_rw": 0.005, "gyro_bias_rw": 5e-5, "max_gap_s": 0.1}},
        "gnss": {"id": "gnss", "type": "gps", "rate_hz": 10.0, "latency_s": round(fix_latency + 0.01, 3),
                 # the fix stream carries no accuracy figure: isotropic 0.5 m. (A 1 m
                 # vertical guess left the 3D fused error equal to the fixes' own.)
                 "noise": {"sigma_h": 0.5, "sigma_v": 0.5}},
        "gnss_speed": {"id": "gnss_speed", "type": "odometer", "rate_hz": 10.0,
                       "latency_s": round(fix_latency + 0.01, 3), "noise": {"sigma_mps": 0.05}},
        "speed": {"id": "speed", "type": "odometer", "rate_hz": 10.0 if resample else 83.0,
                  "latency_s": 0.11, "noise": {"sigma_mps": 0.2}},
        "compass": {"id": "compass", "type": "compass", "rate_hz": 10.0, "latency_s": 0.11,
                    "noise": {"sigma_deg": round(compass_sigma_deg, 2)}},
    }
    unknown = set(sensors) - set(all_sensors)
    if unknown:
        raise ValueError(f"comma2k19: unknown sensors {sorted(unknown)} (known: {sorted(all_sensors)})")
    rig = parse_rig({
        "name": "comma2k19_example1",
        "origin": {"lat_deg": lat0, "lon_deg": lon0, "alt_m": h0},
        "estimator": {"output_rate_hz": 2.0, "state_interval_s": 0.5, "max_delay_s": 5.0},
        "initial": {"t": t_start, "position": [float(x) for x in fix_enu[0]],
                    "rpy_deg": [math.degrees(roll0), math.degrees(pitch0), math.degrees(yaw0)],
                    "velocity": [v0 * math.cos(yaw0), v0 * math.sin(yaw0), 0.0],
                    "position_sigma_m": 1.0, "rotation_sigma_deg": 5.0, "velocity_sigma_mps": 0.5,
                    "accel_bias_sigma": 0.2, "gyro_bias_sigma": 0.005},
        "sensors": [all_sensors[s] for s in all_sensors if s in sensors],
    }, "comma2k19")

    # reference: camera pose in ENU (device FRD -> our FLU body)
    e, n, u = pm.ecef2enu(fpos[:, 0], fpos[:, 1], fpos[:, 2], lat0, lon0, h0)
    R_enu = enu_from_ecef_rotation(lat0, lon0) @ quat_wxyz_to_matrix(fori) @ FRD_TO_FLU
    sel = (ft >= t_start - 0.5) & (ft <= t_end + 0.5)
    truth = GroundTruth(ft[sel], np.column_stack([e, n, u])[sel], R_enu[sel],
                        frame="comma global_pose camera (FLU) in ENU at the first fix", same_frame=True)
    fix_sel = in_run(t_fix)
    return Dataset("comma2k19", rig, ms, truth, notes=[
        f"u-blox fix time = UTC tag + {fix_delay_s} s; arrival up to {fix_latency:.3f} s later",
        f"compass offset {math.degrees(offset):.1f} deg from {int(cal.sum())} fixes' course, "
        f"sigma {compass_sigma_deg:.2f} deg",
    ], extra={"fixes": (t_fix[fix_sel], fix_enu[fix_sel]), "compass_offset_deg": math.degrees(offset)})
