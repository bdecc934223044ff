"""The simulated sky of the GNSS sensor types (pseudorange.py): a stand-in,
documented because it simplifies.

- A circular-orbit constellation (24 satellites, 6 planes at 55 deg
  inclination, orbit radius 26,560 km, i.e. ~20,200 km altitude, period half
  a sidereal day) around a spherical Earth, expressed directly in the local
  ENU frame of the origin (latitude from the rig's origin, 45 deg without
  one). The Earth does not rotate under it, so there is no Sagnac term to
  correct: a real source must apply it when it converts ECEF satellite
  positions (geodesy.py). No ionosphere/troposphere, no
  satellite clock error (taken as corrected).
- The receiver clock: a two-state random process (bias, drift) started from
  the clock sensor's priors (clock_bias_prior_m, clock_drift_prior_mps) and
  driven by its noise figures, seeded by the clock sensor id and the route,
  so every model that shares the clock sees the same one.
"""

from __future__ import annotations

import math
import zlib
from functools import lru_cache

import numpy as np

EARTH_RADIUS_M = 6_371_000.0
ORBIT_RADIUS_M = 26_560_000.0
ORBIT_PERIOD_S = 43_082.0
N_PLANES, PER_PLANE, INCLINATION_DEG = 6, 4, 55.0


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


def epochs(truth, times, cfg, sim, rig):
    """(t, p_antenna, R, v, sat ids, sat positions, sat velocities) per epoch. sim.truth:
    satellites (int: the N highest visible, default 8; or a list of satellite
    numbers 0..23), elevation_mask_deg (10)."""
    arm = np.asarray(cfg.extrinsic.translation, float)
    choice = sim.truth.get("satellites", 8)
    mask = float(sim.truth.get("elevation_mask_deg", 10.0))
    lat = rig.origin.lat_deg if rig is not None and rig.origin is not None else 45.0
    for ti in times:
        R, p, v = truth.at(ti)
        pa = p + R @ arm
        sp, sv = constellation(ti, lat)
        yield ti, pa, R, v, _pick_satellites(sp, pa, choice, mask), sp, sv


class ClockTruth:
    """A realisation of the two-state clock on a 0.1 s grid: bias (m), drift (m/s)."""

    def __init__(self, t0, t1, bias_rw, drift_rw, bias0_sigma, drift0_sigma, seed):
        rng = np.random.default_rng(seed)
        dt = 0.1
        self.t = np.arange(t0 - dt, t1 + 2 * dt, dt)
        n = len(self.t)
        d = rng.normal(0.0, drift0_sigma) + np.concatenate([[0.0], np.cumsum(rng.normal(0, drift_rw * math.sqrt(dt), n - 1))])
        b = (rng.normal(0.0, bias0_sigma) + np.concatenate([[0.0], np.cumsum(d[:-1] * dt)])
             + np.concatenate([[0.0], np.cumsum(rng.normal(0, bias_rw * math.sqrt(dt), n - 1))]))
        self.b, self.d = b, d

    def bias(self, t):
        return np.interp(t, self.t, self.b)

    def drift(self, t):
        return np.interp(t, self.t, self.d)


@lru_cache(maxsize=16)
def _clock_cached(clock_id, t0, t1, bias_rw, drift_rw, b0, d0, route_seed) -> ClockTruth:
    return ClockTruth(t0, t1, bias_rw, drift_rw, b0, d0, [zlib.crc32(clock_id.encode()), route_seed])


def clock_truth(truth, clock_id: str, noise) -> ClockTruth:
    """The receiver clock of sensor `clock_id`, drawn from its own priors and
    noise (a ClockNoise), so the estimator's clock model is the true one."""
    route_seed = zlib.crc32(np.ascontiguousarray(truth.p[::100]).tobytes())
    return _clock_cached(clock_id, float(truth.t[0]), float(truth.t[-1]), noise.clock_bias_rw,
                         noise.clock_drift_rw, noise.clock_bias_prior_m, noise.clock_drift_prior_mps, route_seed)
