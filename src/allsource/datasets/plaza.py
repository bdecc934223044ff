"""Plaza 1 and 2 (Djugash & Singh, CMU; GTSAM's copy): a wheeled robot with
dead-reckoning odometry and radio ranges to 4 beacons at known positions.

Sources (gtsam wheel `Data/`): `PlazaN_DR.txt` rows `t, d_distance,
d_heading` (the increment since the previous row), `PlazaN_TD.txt` rows `t,
sender, beacon, range` (m), `PlazaN_.mat` with `GT` (t, x, y, theta) and `TL`
(beacon id, x, y). The beacons' frame is our navigation frame (z = 0 for
the robot and the beacons), so no alignment is needed to evaluate.

Motion model without an IMU: the estimator's constant-velocity process
model between states, plus the wheel odometry as a relative-pose
measurement (sensor type `lidar2d`: value [t_prev, dx, dy, dyaw], planar).
Why a relative pose rather than an odometer speed: the odometry reports
*both* the distance travelled and the heading change, and a between-factor
uses both; a speed factor would drop the heading change and leave yaw to
the constant-velocity random walk, which the ranges alone observe poorly.
The odometry is composed (midpoint rule) between consecutive state epochs:
the range times, plus an epoch at least every `odo_interval_s` when no
range comes, so one state per range reading rather than one per odometry
row.

The constant-velocity model's rotation random walk would pull every turn
towards zero, so it is made loose (45 deg/sqrt(s)): the odometry sets the
yaw; roll and pitch are held level by a zero roll/pitch pseudo-measurement
(`level`, type `inclinometer`, 1 deg): the plaza is flat and the data are 2D.

Ranges (type `ranging`: [range_m, beacon_x, beacon_y, beacon_z]) read long,
and in proportion to the distance: on Plaza 1 range = 1.069 * true + 0.03 m
(least squares over all ranges; the excess is +0.6 m below 10 m and +3.5 m
beyond 40 m, with 0.6-0.8 m scatter), so a constant bias is the wrong model.
`range_calibration`: "fit" (the default) fits range = scale * true + offset
over the first `calib_ranges` ranges against the ground truth (a one-off
calibration of the radios, as the data README suggests) and corrects every
range as (range - offset) / scale; a (scale, offset) pair uses those; None
uses the raw ranges. Dataset.extra["t_calib_end"] is the end of the
calibration segment, so errors can be reported after it as well.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import numpy as np

from ..measurement import Measurement
from ..rig import parse_rig
from .base import Dataset, GroundTruth
from .paths import gtsam_data_dir, require


def read_plaza(which: int, gtsam_dir: str | Path | None = None):
    """(DR (N,3), TD (M,4), GT (K,4), beacons {id: (x, y)})."""
    import scipy.io as sio
    if which not in (1, 2):
        raise ValueError(f"Plaza data set {which!r}: 1 or 2")
    g = Path(gtsam_dir) if gtsam_dir else gtsam_data_dir()
    dr = np.loadtxt(require(g / f"Plaza{which}_DR.txt", "Plaza odometry"), ndmin=2)
    td = np.loadtxt(require(g / f"Plaza{which}_TD.txt", "Plaza ranges"), ndmin=2)
    mat = sio.loadmat(require(g / f"Plaza{which}_.mat", "Plaza ground truth"))
    if dr.shape[1] != 3 or td.shape[1] != 4:
        raise ValueError(f"Plaza{which}: DR needs 3 columns and TD 4, got {dr.shape}, {td.shape}")
    for k in ("GT", "TL"):
        if k not in mat:
            raise ValueError(f"Plaza{which}_.mat: no {k!r} array")
    gt = np.asarray(mat["GT"], float)
    beacons = {int(r[0]): (float(r[1]), float(r[2])) for r in np.asarray(mat["TL"], float)}
    return dr, td, gt, beacons


def compose_odometry(dr: np.ndarray, epochs: np.ndarray) -> np.ndarray:
    """Planar relative poses [dx, dy, dyaw] between consecutive epochs from
    the odometry increments (a row's increment spreads uniformly over the
    interval since the previous row; midpoint rule for the translation)."""
    t = dr[:, 0]
    t_prev = np.r_[t[0] - (t[1] - t[0] if len(t) > 1 else 0.1), t[:-1]]
    # cumulative pose of the odometry at each row time (in the odometry's own frame)
    th = np.r_[0.0, np.cumsum(dr[:, 2])]
    mid = th[:-1] + dr[:, 2] / 2
    x = np.r_[0.0, np.cumsum(dr[:, 1] * np.cos(mid))]
    y = np.r_[0.0, np.cumsum(dr[:, 1] * np.sin(mid))]
    tt = np.r_[t_prev[0], t]

    def pose_at(tq):
        tq = np.clip(tq, tt[0], tt[-1])
        return np.interp(tq, tt, x), np.interp(tq, tt, y), np.interp(tq, tt, th)

    xa, ya, tha = pose_at(epochs[:-1])
    xb, yb, thb = pose_at(epochs[1:])
    c, s = np.cos(tha), np.sin(tha)
    dx, dy = xb - xa, yb - ya
    return np.column_stack([c * dx + s * dy, -s * dx + c * dy, thb - tha])


def _epochs(t_ranges: np.ndarray, t0: float, t1: float, max_interval: float) -> np.ndarray:
    base = np.unique(np.r_[t0, t_ranges[(t_ranges > t0) & (t_ranges <= t1)], t1])
    out = [base[0]]
    for tb in base[1:]:
        while tb - out[-1] > max_interval:
            out.append(out[-1] + max_interval)
        if tb - out[-1] > 1e-3:  # ranges closer than 1 ms share an epoch
            out.append(tb)
    return np.asarray(out)


def load_plaza(which: int = 1, gtsam_dir: str | Path | None = None,
               range_calibration: Literal["fit"] | tuple[float, float] | None = "fit",
               calib_ranges: int = 400,
               robust: str | None = None, range_sigma_m: float = 1.0,
               odo_interval_s: float = 1.0, duration_s: float | None = None,
               sensors: tuple[str, ...] = ("odometry", "ranges")) -> Dataset:
    """Plaza `which` (1 or 2). `robust` names a robust loss for the ranges
    (e.g. "huber", "cauchy"; threshold 1.345 sigma for Huber, 2.385 otherwise)."""
    bad = set(sensors) - {"odometry", "ranges"}
    if bad:
        raise ValueError(f"Plaza: unknown sensors {sorted(bad)} (known: odometry, ranges)")
    dr, td, gt, beacons = read_plaza(which, gtsam_dir)
    unknown = set(np.unique(td[:, 2]).astype(int)) - set(beacons)
    if unknown:
        raise ValueError(f"Plaza{which}: ranges to beacons {sorted(unknown)} that TL does not list")
    # the robot's forward axis: Plaza 2's GT theta points backwards (its motion is
    # along theta + pi); detect it from the ground-truth motion direction
    vx, vy = np.gradient(gt[:, 1], gt[:, 0]), np.gradient(gt[:, 2], gt[:, 0])
    moving = np.hypot(vx, vy) > 0.3
    flip = np.median(np.abs(np.angle(np.exp(1j * (np.arctan2(vy, vx) - gt[:, 3])))[moving])) > math.pi / 2
    yaw_gt = gt[:, 3] + (math.pi if flip else 0.0)

    t0 = float(max(gt[0, 0], dr[0, 0] - 0.2))
    t1 = float(min(gt[-1, 0], dr[-1, 0])) if duration_s is None else t0 + duration_s
    sel = (td[:, 0] > t0) & (td[:, 0] <= t1)
    td = td[sel]

    # range calibration (affine)
    def true_range(rows):
        px, py = np.interp(rows[:, 0], gt[:, 0], gt[:, 1]), np.interp(rows[:, 0], gt[:, 0], gt[:, 2])
        b = np.array([beacons[int(k)] for k in rows[:, 2]])
        return np.hypot(px - b[:, 0], py - b[:, 1])

    n_cal = min(calib_ranges, len(td))
    if range_calibration == "fit":
        if n_cal < 10:
            raise ValueError(f"Plaza{which}: only {n_cal} ranges to calibrate the ranges")
        A = np.column_stack([true_range(td[:n_cal]), np.ones(n_cal)])
        scale, offset = (float(x) for x in np.linalg.lstsq(A, td[:n_cal, 3], rcond=None)[0])
    elif range_calibration is None:
        scale, offset = 1.0, 0.0
    else:
        scale, offset = (float(x) for x in range_calibration)
    if not scale > 0:
        raise ValueError(f"Plaza{which}: range scale {scale} must be positive")
    t_calib_end = float(td[n_cal - 1, 0]) if range_calibration == "fit" and n_cal else t0

    ms: list[Measurement] = []
    if "ranges" in sensors:
        for r in td:
            bx, by = beacons[int(r[2])]
            ms.append(Measurement.make("ranges", r[0], [max((r[3] - offset) / scale, 0.0), bx, by, 0.0]))
    if "odometry" in sensors:
        ep = _epochs(td[:, 0] if "ranges" in sensors else np.empty(0), t0, t1, odo_interval_s)
        rel = compose_odometry(dr, ep)
        for ta, tb, d in zip(ep[:-1], ep[1:], rel):
            ms.append(Measurement.make("odometry", tb, [ta, d[0], d[1], d[2]]))
            ms.append(Measurement.make("level", tb, [0.0, 0.0]))
    ms.sort(key=lambda m: (m.t_arrival, m.sensor_id))

    rob = None
    if robust:
        rob = {"kind": robust, "threshold": 1.345 if robust == "huber" else 2.385}
    # odometry noise per epoch (~1 s, ~1 m at walking speed): a few cm and a fraction of a degree
    rig = parse_rig({
        "name": f"plaza{which}",
        "estimator": {"output_rate_hz": 1.0, "state_interval_s": odo_interval_s + 0.5,
                      "max_delay_s": 30.0, "cv_accel_sigma": 0.5, "cv_rot_sigma_deg": 45.0},
        "initial": {"t": t0, "position": [float(np.interp(t0, gt[:, 0], gt[:, 1])),
                                          float(np.interp(t0, gt[:, 0], gt[:, 2])), 0.0],
                    "rpy_deg": [0.0, 0.0, math.degrees(float(np.interp(t0, gt[:, 0], np.unwrap(yaw_gt))))],
                    "velocity": [0.0, 0.0, 0.0], "position_sigma_m": 0.1, "rotation_sigma_deg": 2.0,
                    "velocity_sigma_mps": 1.0},
        "sensors": [s for s in [
            {"id": "odometry", "type": "lidar2d", "rate_hz": 1.0 / odo_interval_s,
             "noise": {"sigma_xy_m": 0.05, "sigma_yaw_deg": 0.5}} if "odometry" in sensors else None,
            # the robot drives on the plaza's flat ground: a roll = pitch = 0
            # pseudo-measurement (planar-motion constraint, not a sensor) at each epoch
            {"id": "level", "type": "inclinometer", "rate_hz": 1.0 / odo_interval_s,
             "noise": {"sigma_deg": 1.0}, "cost": {"power_w": 0.0, "compute": 0.0}}
            if "odometry" in sensors else None,
            {"id": "ranges", "type": "ranging", "rate_hz": len(td) / max(t1 - t0, 1e-9),
             "noise": {"sigma_m": range_sigma_m}, "robust": rob} if "ranges" in sensors else None,
        ] if s is not None],
    }, f"plaza{which}")

    from scipy.spatial.transform import Rotation
    keep = (gt[:, 0] >= t0) & (gt[:, 0] <= t1)
    truth = GroundTruth(gt[keep, 0], np.column_stack([gt[keep, 1:3], np.zeros(keep.sum())]),
                        Rotation.from_euler("z", yaw_gt[keep][:, None]).as_matrix(),
                        frame="robot in the beacons' frame (x, y, yaw of its forward axis)",
                        same_frame=True)
    return Dataset(f"plaza{which}", rig, ms, truth, notes=[
        f"ranges corrected as (r - {offset:.3f}) / {scale:.4f}"
        + (f" (fit over the first {n_cal} ranges)" if range_calibration == "fit" else ""),
        "odometry composed between range epochs (lidar2d relative pose)",
        *(["ground-truth theta + pi taken as the forward heading"] if flip else []),
    ], extra={"range_scale": scale, "range_offset_m": offset, "t_calib_end": t_calib_end, "flip": bool(flip)})
