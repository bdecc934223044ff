"""Simulator models of the aiding sensors beyond the first five: GNSS
pseudo-range and delta-range, TDOA, ranging, 2D lidar, laser 3D planes,
map-matching magnetometer, inclinometer. Same options as the others (rate,
noise from the rig, latency, dropouts, `sim.truth` for type-specific truth).

Stand-ins, documented because they are simplifications:
- GNSS: a circular-orbit constellation (24 satellites, 6 planes at 55 deg
  inclination, orbit radius 26,560 km, i.e. ~20,200 km altitude, period
  half a sidereal day) around a spherical Earth, expressed directly in the
  local ENU frame of the origin (latitude from the rig's origin, 45 deg
  without one). The Earth does not rotate under it, so there is no Sagnac
  term to correct: a real source must apply it when it converts ECEF
  satellite positions (geodesy.py). No ionosphere/troposphere,
  no satellite clock error (taken as corrected). The receiver clock is a
  two-state random process (bias, drift) started from the clock sensor's
  priors (clock_bias_prior_m, clock_drift_prior_mps) and driven by its
  noise figures; it is shared by the pseudo-range sensor and every
  delta-range sensor whose `params.clock` names it (seeded by the clock
  sensor id and the route, so both models see the same clock). A
  delta-range sensor with a lever arm also reports the true body angular
  rate (for w x arm).
  sim.truth: satellites (int: the N highest visible at each epoch, default
  8; or a list of satellite numbers 0..23), elevation_mask_deg (10),
  outlier_rate / outlier_m [lo, hi] (that fraction of the readings, exactly,
  gets a positive NLOS delay lo..hi on the range).
- TDOA and ranging: beacons at sim.truth.beacons (default four at the
  corners of a 1 km square around the origin, 20 m up), within
  sim.truth.max_range_m (5 km); TDOA pairs every beacon with the first.
  Outliers as for GNSS.
- 2D lidar: scan-to-scan planar motion of the sensor, one reading per pair
  of consecutive scans (none across a dropout longer than 1.5 periods).
- Planes: the facades of the city blocks of the route (sim.truth.block_m,
  default 180, street_half_width_m 10), seen within max_range_m (40) from
  the street side; vertical planes only, so they say nothing about altitude.
- Magnetometer: n_peaks (20) candidates per reading, the true one (with
  probability p_true, default 1) at the true sensor position plus the peak
  noise, the others uniform within +-spread_m (200) horizontally and
  +-spread_v_m (5) vertically around it, in random order.
- Inclinometer: the true roll and pitch of the sensor frame plus noise.
- GPS (the model of sim/sensor_models.py, wrapped here): sim.truth
  outlier_rate / outlier_m [lo, hi] moves that fraction of fixes (exactly,
  rounded) lo..hi
  metres in a random direction (multipath); without outlier_rate the
  readings are exactly those of the plain model.
"""

from __future__ import annotations

import math
import zlib
from functools import lru_cache

import gtsam
import numpy as np

from ..measurement import Measurement
from .sensor_models import _MODELS, _emit, _noise, sample_times, sensor_model

# ------------------------------------------------------------------ GNSS constellation
EARTH_RADIUS_M = 6_371_000.0
ORBIT_RADIUS_M = 26_560_000.0
ORBIT_PERIOD_S = 43_082.0
N_PLANES, PER_PLANE, INCLINATION_DEG = 6, 4, 55.0
C_LIGHT = 299_792_458.0


def _lat_deg(rig) -> float:
    return rig.origin.lat_deg if rig is not None and rig.origin is not None else 45.0


def constellation(t: float, lat_deg: float = 45.0):
    """Positions and velocities (24, 3) of the satellites in the ENU frame of the origin."""
    n = 2 * math.pi / ORBIT_PERIOD_S
    inc = math.radians(INCLINATION_DEG)
    pos, vel = [], []
    for pl in range(N_PLANES):
        raan = 2 * math.pi * pl / N_PLANES
        xp = np.array([math.cos(raan), math.sin(raan), 0.0])
        yp = np.array([-math.sin(raan) * math.cos(inc), math.cos(raan) * math.cos(inc), math.sin(inc)])
        for k in range(PER_PLANE):
            u = 2 * math.pi * k / PER_PLANE + pl * math.pi / 12 + n * t
            pos.append(ORBIT_RADIUS_M * (math.cos(u) * xp + math.sin(u) * yp))
            vel.append(ORBIT_RADIUS_M * n * (-math.sin(u) * xp + math.cos(u) * yp))
    phi = math.radians(lat_deg)
    # equatorial frame (x to the origin's meridian, z to the pole) -> ENU at the origin
    R = np.array([[0.0, 1.0, 0.0],
                  [-math.sin(phi), 0.0, math.cos(phi)],
                  [math.cos(phi), 0.0, math.sin(phi)]])
    o = EARTH_RADIUS_M * np.array([math.cos(phi), 0.0, math.sin(phi)])
    return (np.asarray(pos) - o) @ R.T, np.asarray(vel) @ R.T


def elevations_deg(sat_pos: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Elevation above the local horizontal (ENU up) at p; flat Earth over the scenario area."""
    d = sat_pos - p
    return np.degrees(np.arcsin(d[:, 2] / np.linalg.norm(d, axis=1)))


def _pick_satellites(sat_pos, p, choice, mask_deg) -> list[int]:
    el = elevations_deg(sat_pos, p)
    visible = [i for i in np.argsort(-el) if el[i] > mask_deg]
    if isinstance(choice, int):
        return visible[:choice]
    return [int(i) for i in choice if int(i) in visible]


# ------------------------------------------------------------------ receiver clock
class ClockTruth:
    """A realisation of the two-state clock on a 0.1 s grid: bias (m), drift (m/s)."""

    def __init__(self, t0, t1, bias_rw, drift_rw, bias0_sigma, drift0_sigma, seed):
        rng = np.random.default_rng(seed)
        dt = 0.1
        self.t = np.arange(t0 - dt, t1 + 2 * dt, dt)
        n = len(self.t)
        d = rng.normal(0.0, drift0_sigma) + np.concatenate([[0.0], np.cumsum(rng.normal(0, drift_rw * math.sqrt(dt), n - 1))])
        b = rng.normal(0.0, bias0_sigma) + np.concatenate([[0.0], np.cumsum(d[:-1] * dt)]) \
            + np.concatenate([[0.0], np.cumsum(rng.normal(0, bias_rw * math.sqrt(dt), n - 1))])
        self.b, self.d = b, d

    def bias(self, t):
        return np.interp(t, self.t, self.b)

    def drift(self, t):
        return np.interp(t, self.t, self.d)


@lru_cache(maxsize=16)
def _clock_cached(clock_id, t0, t1, bias_rw, drift_rw, b0, d0, route_seed) -> ClockTruth:
    return ClockTruth(t0, t1, bias_rw, drift_rw, b0, d0, [zlib.crc32(clock_id.encode()), route_seed])


def clock_truth(truth, clock_cfg) -> ClockTruth:
    """The receiver clock, drawn from the clock sensor's own priors and noise
    (so the estimator's clock model is the true one)."""
    n = _noise(clock_cfg)
    route_seed = zlib.crc32(np.ascontiguousarray(truth.p[::100]).tobytes())
    return _clock_cached(clock_cfg.id, float(truth.t[0]), float(truth.t[-1]), n.clock_bias_rw,
                         n.clock_drift_rw, n.clock_bias_prior_m, n.clock_drift_prior_mps, route_seed)


def _clock_sensor(cfg, rig):
    cid = (cfg.params or {}).get("clock")
    if cid is not None:
        try:
            c = rig.sensor(cid)
            if c.type == "pseudorange":
                return c
        except KeyError:
            pass
    return cfg


# ------------------------------------------------------------------ helpers
def _pick(n: int, rate: float, rng) -> np.ndarray:
    """Exactly round(rate * n) of n readings, at random."""
    hit = np.zeros(n, bool)
    k = int(round(rate * n))
    if k:
        hit[rng.choice(n, size=min(k, n), replace=False)] = True
    return hit


def _outliers(n: int, sim, rng, positive=True) -> np.ndarray:
    """Offsets for a scalar measurement: outlier_rate of them in outlier_m [lo, hi]."""
    rate = float(sim.truth.get("outlier_rate", 0.0))
    out = np.zeros(n)
    if rate <= 0 or n == 0:
        return out
    lo, hi = sim.truth.get("outlier_m", (50.0, 500.0))
    hit = _pick(n, rate, rng)
    mag = rng.uniform(lo, hi, n)
    sign = np.ones(n) if positive else rng.choice([-1.0, 1.0], n)
    out[hit] = (mag * sign)[hit]
    return out


def add_position_outliers(measurements: list[Measurement], sensor_id: str, rate: float,
                          lo: float, hi: float, rng: np.random.Generator) -> tuple[list[Measurement], int]:
    """Move round(rate * n) of a position sensor's n readings (value[:3]) lo..hi
    metres in a random direction (e.g. GPS multipath). Returns the new list
    and the number corrupted."""
    idx = [i for i, m in enumerate(measurements) if m.sensor_id == sensor_id]
    hit = _pick(len(idx), rate, rng)
    out = list(measurements)
    for i in np.asarray(idx)[hit]:
        m = out[i]
        d = rng.normal(size=3)
        v = m.value.copy()
        v[:3] += d / np.linalg.norm(d) * rng.uniform(lo, hi)
        out[i] = Measurement(m.sensor_id, m.t_valid, m.t_arrival, v, m.covariance)
    return out, int(hit.sum())


def _sensor_pose(truth, cfg, t):
    R, p, v = truth.at(t)
    T_bs = cfg.extrinsic.pose3()
    return R, p, v, R @ T_bs.rotation().matrix(), p + R @ np.asarray(T_bs.translation())


def _gyro(truth, t):
    k = int(np.clip(np.searchsorted(truth.t, t, side="right") - 1, 0, len(truth.t) - 1))
    return truth.gyro[k]


def _beacons(sim):
    b = sim.truth.get("beacons")
    if b is None:
        b = [[-500.0, -500.0, 20.0], [500.0, -500.0, 20.0], [500.0, 500.0, 20.0], [-500.0, 500.0, 20.0]]
    return np.asarray(b, float).reshape(-1, 3)


# ------------------------------------------------------------------ GNSS
def _gnss_epochs(truth, cfg, sim, rig):
    """(t, p_antenna, R, v, sat ids, sat positions, sat velocities) per epoch."""
    t = sample_times(truth, cfg, sim)
    arm = np.asarray(cfg.extrinsic.translation, float)
    choice = sim.truth.get("satellites", 8)
    mask = float(sim.truth.get("elevation_mask_deg", 10.0))
    lat = _lat_deg(rig)
    for ti in t:
        R, p, v = truth.at(ti)
        pa = p + R @ arm
        sp, sv = constellation(ti, lat)
        ids = _pick_satellites(sp, pa, choice, mask)
        yield ti, pa, R, v, ids, sp, sv


@sensor_model("pseudorange")
def _pseudorange(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    clock = clock_truth(truth, cfg)
    ts, vals = [], []
    for ti, pa, _, _, ids, sp, _ in _gnss_epochs(truth, cfg, sim, rig):
        for i in ids:
            rho = np.linalg.norm(sp[i] - pa) + clock.bias(ti) + rng.normal(0, n.sigma_m)
            ts.append(ti)
            vals.append(np.r_[rho, sp[i]])
    vals = np.asarray(vals).reshape(-1, 4)
    vals[:, 0] += _outliers(len(vals), sim, rng)
    return _emit(cfg, sim, rng, np.asarray(ts), vals)


@sensor_model("delta_range")
def _delta_range(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    clock = clock_truth(truth, _clock_sensor(cfg, rig))
    R_arm = np.asarray(cfg.extrinsic.translation, float)
    with_rate = bool(np.any(R_arm != 0))
    ts, vals = [], []
    for ti, pa, R, v, ids, sp, sv in _gnss_epochs(truth, cfg, sim, rig):
        va = v + R @ np.cross(_gyro(truth, ti), R_arm)
        for i in ids:
            u = (sp[i] - pa) / np.linalg.norm(sp[i] - pa)
            rate = u @ (sv[i] - va) + clock.drift(ti) + rng.normal(0, n.sigma_mps)
            ts.append(ti)
            # with a lever arm the front end passes the gyro rate along (for w x arm)
            vals.append(np.r_[rate, sp[i], sv[i], _gyro(truth, ti)] if with_rate else np.r_[rate, sp[i], sv[i]])
    return _emit(cfg, sim, rng, np.asarray(ts), np.asarray(vals).reshape(-1, 10 if with_rate else 7))


# ------------------------------------------------------------------ beacons
@sensor_model("ranging")
def _ranging(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    beacons = _beacons(sim)
    max_r = float(sim.truth.get("max_range_m", 5000.0))
    ts, vals = [], []
    for ti in sample_times(truth, cfg, sim):
        ps = _sensor_pose(truth, cfg, ti)[4]
        for b in beacons:
            r = np.linalg.norm(b - ps)
            if r <= max_r:
                ts.append(ti)
                vals.append(np.r_[r + rng.normal(0, n.sigma_m), b])
    vals = np.asarray(vals).reshape(-1, 4)
    vals[:, 0] += _outliers(len(vals), sim, rng)
    return _emit(cfg, sim, rng, np.asarray(ts), vals)


@sensor_model("tdoa")
def _tdoa(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    beacons = _beacons(sim)
    if len(beacons) < 2:
        raise ValueError(f"TDOA sensor {cfg.id!r}: needs at least two beacons")
    max_r = float(sim.truth.get("max_range_m", 5000.0))
    arm = np.asarray(cfg.extrinsic.translation, float)
    ts, vals = [], []
    for ti in sample_times(truth, cfg, sim):
        R, p, _ = truth.at(ti)
        pa = p + R @ arm
        r = np.linalg.norm(beacons - pa, axis=1)
        if r[0] > max_r:
            continue
        for k in range(1, len(beacons)):
            if r[k] <= max_r:
                ts.append(ti)
                vals.append(np.r_[r[0] - r[k] + rng.normal(0, n.sigma_m), beacons[0], beacons[k]])
    vals = np.asarray(vals).reshape(-1, 7)
    vals[:, 0] += _outliers(len(vals), sim, rng, positive=False)
    return _emit(cfg, sim, rng, np.asarray(ts), vals)


# ------------------------------------------------------------------ lidar 2D, planes
def _planar_state(truth, cfg, t):
    _, _, _, Rs, ps = _sensor_pose(truth, cfg, t)
    return ps[:2], math.atan2(Rs[1, 0], Rs[0, 0])


@sensor_model("lidar2d")
def _lidar2d(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    t = sample_times(truth, cfg, sim)
    ts, vals = [], []
    for a, b in zip(t[:-1], t[1:]):
        if b - a > 1.5 / cfg.rate_hz:
            continue
        xa, ya = _planar_state(truth, cfg, a)
        xb, yb = _planar_state(truth, cfg, b)
        c, s = math.cos(ya), math.sin(ya)
        d = np.array([[c, s], [-s, c]]) @ (xb - xa)
        dyaw = (yb - ya + math.pi) % (2 * math.pi) - math.pi
        ts.append(b)
        vals.append([a, *(d + rng.normal(0, n.sigma_xy_m, 2)), dyaw + rng.normal(0, math.radians(n.sigma_yaw_deg))])
    return _emit(cfg, sim, rng, np.asarray(ts), np.asarray(vals).reshape(-1, 4))


def _facades_near(p, block, half_w, max_range):
    """(id, unit normal, d) of facades within max_range of p whose outside faces p."""
    out = []
    i0, j0 = int(math.floor(p[0] / block)), int(math.floor(p[1] / block))
    for i in range(i0 - 1, i0 + 2):
        for j in range(j0 - 1, j0 + 2):
            x0, x1 = i * block + half_w, (i + 1) * block - half_w
            y0, y1 = j * block + half_w, (j + 1) * block - half_w
            sides = [(0, np.array([-1.0, 0, 0]), x0, (y0, y1)), (1, np.array([1.0, 0, 0]), x1, (y0, y1)),
                     (2, np.array([0, -1.0, 0]), y0, (x0, x1)), (3, np.array([0, 1.0, 0]), y1, (x0, x1))]
            for k, nrm, c, (lo, hi) in sides:
                ax = 0 if k < 2 else 1
                dist = (p[ax] - c) * nrm[ax]          # distance in front of the facade
                along = p[1 - ax]
                gap = max(lo - along, 0.0, along - hi)
                if dist > 0 and math.hypot(dist, gap) <= max_range:
                    pid = ((i + 1000) * 4000 + (j + 1000)) * 4 + k
                    out.append((pid, nrm, -c * nrm[ax]))  # n . x + d = 0 on the facade
    return out


@sensor_model("planes")
def _planes(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    block = float(sim.truth.get("block_m", 180.0))
    half_w = float(sim.truth.get("street_half_width_m", 10.0))
    max_r = float(sim.truth.get("max_range_m", 40.0))
    T_bs = cfg.extrinsic.pose3()
    ts, vals = [], []
    for ti in sample_times(truth, cfg, sim):
        R, p, _ = truth.at(ti)
        T_ns = gtsam.Pose3(gtsam.Rot3(R), p).compose(T_bs)
        for pid, nrm, d in _facades_near(T_ns.translation(), block, half_w, max_r):
            z = gtsam.OrientedPlane3(gtsam.Unit3(nrm), d).transform(T_ns)
            nz = gtsam.Rot3.Expmap(rng.normal(0, math.radians(n.sigma_normal_deg), 3)).matrix() @ z.normal().point3()
            ts.append(ti)
            vals.append([pid, *nz, z.distance() + rng.normal(0, n.sigma_d_m)])
    return _emit(cfg, sim, rng, np.asarray(ts), np.asarray(vals).reshape(-1, 5))


# ------------------------------------------------------------------ magnetometer, inclinometer
@sensor_model("magnetometer")
def _magnetometer(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    k = int(sim.truth.get("n_peaks", 20))
    spread = float(sim.truth.get("spread_m", 200.0))
    spread_v = float(sim.truth.get("spread_v_m", 5.0))
    p_true = float(sim.truth.get("p_true", 1.0))
    sig = np.array([n.sigma_h, n.sigma_h, n.sigma_v or n.sigma_h])
    ts, vals = [], []
    for ti in sample_times(truth, cfg, sim):
        ps = _sensor_pose(truth, cfg, ti)[4]
        peaks = ps + rng.uniform(-1, 1, (k, 3)) * np.array([spread, spread, spread_v])
        if rng.random() < p_true:
            peaks[0] = ps + rng.normal(0, 1, 3) * sig
        ts.append(ti)
        vals.append(peaks[rng.permutation(k)].reshape(-1))
    return _emit(cfg, sim, rng, np.asarray(ts), np.asarray(vals).reshape(len(ts), 3 * k))


@sensor_model("inclinometer")
def _inclinometer(truth, cfg, sim, rig, rng):
    n = _noise(cfg)
    ts = sample_times(truth, cfg, sim)
    vals = []
    for ti in ts:
        Rs = _sensor_pose(truth, cfg, ti)[3]
        ypr = gtsam.Rot3(Rs).ypr()
        vals.append([ypr[2] + rng.normal(0, math.radians(n.sigma_deg)),
                     ypr[1] + rng.normal(0, math.radians(n.sigma_deg))])
    return _emit(cfg, sim, rng, ts, np.asarray(vals).reshape(-1, 2))


# ------------------------------------------------------------------ GPS outliers
_plain_gps = _MODELS["gps"]


@sensor_model("gps")
def _gps_with_outliers(truth, cfg, sim, rig, rng):
    ms = _plain_gps(truth, cfg, sim, rig, rng)
    rate = float(sim.truth.get("outlier_rate", 0.0))
    if rate > 0:
        lo, hi = sim.truth.get("outlier_m", (50.0, 500.0))
        ms, _ = add_position_outliers(ms, cfg.id, rate, float(lo), float(hi), rng)
    return ms
