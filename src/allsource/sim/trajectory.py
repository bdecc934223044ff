"""Ground-vehicle trajectories in a city grid, and the exact ground truth.

The route runs along the streets of a grid, with rounded corners, gentle
hills, speed limited by lateral acceleration in turns, and stops at some
intersections. The truth is then produced by integrating ideal IMU readings
(zero-order hold at the IMU rate, the scheme GTSAM's preintegration uses), so
a noise-free IMU reproduces it exactly; `Truth.at(t)` interpolates with the
same scheme.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.ndimage import gaussian_filter1d


class CityRoute(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    duration_s: float = Field(400.0, gt=0)
    block_m: float = Field(180.0, gt=10)
    corner_radius_m: float = Field(12.0, gt=1)
    cruise_mps: float = Field(11.0, gt=0)
    lateral_accel: float = Field(2.0, gt=0)
    accel: float = Field(1.2, gt=0)
    decel: float = Field(1.8, gt=0)
    stop_probability: float = Field(0.4, ge=0, le=1)
    stop_s: tuple[float, float] = (4.0, 12.0)
    hill_amplitude_m: float = Field(3.0, ge=0)
    hill_wavelength_m: float = Field(700.0, gt=0)
    start_heading_deg: float = 0.0
    roam_m: float = Field(600.0, gt=0, description="beyond this distance from the start, prefer turns back")
    start_stopped: bool = True
    rate_hz: float = Field(100.0, gt=0, description="truth/IMU rate")
    gravity: float = 9.81


@dataclass
class Truth:
    t: np.ndarray        # (N,)
    R: np.ndarray        # (N,3,3) body -> nav
    p: np.ndarray        # (N,3)
    v: np.ndarray        # (N,3)
    gyro: np.ndarray     # (N,3) ideal angular rate, held over [t_k, t_k+1)
    accel_nav: np.ndarray  # (N,3) nav-frame acceleration, held over [t_k, t_k+1)
    gravity: float

    @property
    def specific_force(self) -> np.ndarray:
        g = np.array([0.0, 0.0, -self.gravity])
        return np.einsum("nji,nj->ni", self.R, self.accel_nav - g)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    def distance(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.p, axis=0), axis=1)))

    def at(self, t: float):
        """(R, p, v) at any time in [t0, tN], exact for the ZOH motion."""
        k = int(np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 1))
        tau = t - self.t[k]
        a = self.accel_nav[k]
        R = self.R[k] @ gtsam.Rot3.Expmap(self.gyro[k] * tau).matrix()
        return R, self.p[k] + self.v[k] * tau + 0.5 * a * tau ** 2, self.v[k] + a * tau

    def positions_at(self, ts) -> np.ndarray:
        return np.array([self.at(float(t))[1] for t in ts])

    def yaw(self) -> np.ndarray:
        return np.arctan2(self.R[:, 1, 0], self.R[:, 0, 0])


def _route_polyline(cfg: CityRoute, length: float, rng: np.random.Generator):
    """Intersections visited along the grid: straight, left or right at random,
    never the same turn at two intersections in a row (no U-turn around one block), and
    heading back towards the start once more than `roam_m` away, so the drive
    tours a neighbourhood instead of leaving in a straight line."""
    heading = np.radians(cfg.start_heading_deg)
    pts = [np.zeros(2)]
    turns = []  # turn at pts[i] for i>=1: -1 right, 0 straight, +1 left
    total = 0.0
    last_turn = 0
    while total < length + 2 * cfg.block_m:
        pts.append(pts[-1] + cfg.block_m * np.array([np.cos(heading), np.sin(heading)]))
        total += cfg.block_m
        options = [t for t in (0, 1, -1) if t == 0 or t != last_turn]
        weights = np.array([0.4 if t == 0 else 0.3 for t in options])
        if np.linalg.norm(pts[-1]) > cfg.roam_m:
            nxt = [np.linalg.norm(pts[-1] + cfg.block_m * np.array([np.cos(heading + t * np.pi / 2),
                                                                    np.sin(heading + t * np.pi / 2)]))
                   for t in options]
            weights = weights * np.where(np.array(nxt) < np.linalg.norm(pts[-1]), 4.0, 1.0)
        turn = int(rng.choice(options, p=weights / weights.sum()))
        turns.append(turn)
        last_turn = turn
        heading += turn * np.pi / 2
    return np.array(pts), turns


def _dense_path(cfg: CityRoute, pts: np.ndarray, turns: list[int], ds: float):
    """Arc-length samples (x, y, heading, curvature) with rounded corners."""
    r = cfg.corner_radius_m
    xs, ys, hs, ks, corner_s = [], [], [], [], []
    s_acc = 0.0
    pos = pts[0].copy()
    heading = np.arctan2(*(pts[1] - pts[0])[::-1])

    def straight(length):
        nonlocal pos, s_acc
        n = max(int(round(length / ds)), 1)
        for i in range(n):
            xs.append(pos[0]); ys.append(pos[1]); hs.append(heading); ks.append(0.0)
            pos = pos + (length / n) * np.array([np.cos(heading), np.sin(heading)])
        s_acc += length

    for i in range(1, len(pts) - 1):
        turn = turns[i - 1]
        seg = cfg.block_m - (r if i > 1 and turns[i - 2] != 0 else 0.0) - (r if turn != 0 else 0.0)
        straight(seg)
        corner_s.append(s_acc + (r * np.pi / 4 if turn else 0.0))
        if turn:
            n = max(int(round(r * np.pi / 2 / ds)), 2)
            for j in range(n):
                xs.append(pos[0]); ys.append(pos[1]); hs.append(heading); ks.append(turn / r)
                step = r * np.pi / 2 / n
                heading_mid = heading + turn * step / (2 * r)
                pos = pos + step * np.array([np.cos(heading_mid), np.sin(heading_mid)])
                heading += turn * step / r
            s_acc += r * np.pi / 2
    s = np.arange(len(xs)) * 0.0
    xy = np.column_stack([xs, ys])
    s[1:] = np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))
    return s, xy, np.unwrap(np.array(hs)), np.array(ks), np.array(corner_s)


def _speed_profile(cfg: CityRoute, s, kappa, stops):
    v = np.minimum(cfg.cruise_mps, np.sqrt(cfg.lateral_accel / np.maximum(np.abs(kappa), 1e-9)))
    for st in stops:
        v[np.argmin(np.abs(s - st))] = 0.0
    v[0] = 0.0 if cfg.start_stopped else v[0]
    ds = np.diff(s)
    for i in range(len(v) - 1):  # acceleration limit forward
        v[i + 1] = min(v[i + 1], np.sqrt(v[i] ** 2 + 2 * cfg.accel * ds[i]))
    for i in range(len(v) - 2, -1, -1):  # deceleration limit backward
        v[i] = min(v[i], np.sqrt(v[i + 1] ** 2 + 2 * cfg.decel * ds[i]))
    return v


def simulate_route(cfg: CityRoute, rng: np.random.Generator) -> Truth:
    ds = 0.25
    pts, turns = _route_polyline(cfg, cfg.duration_s * cfg.cruise_mps, rng)
    s, xy, heading, kappa, corners = _dense_path(cfg, pts, turns, ds)
    stop_at = [c for c in corners if rng.random() < cfg.stop_probability]
    dwell = {float(c): rng.uniform(*cfg.stop_s) for c in stop_at}
    v = _speed_profile(cfg, s, kappa, stop_at)

    # time along the path; dwell at each stop
    t_of_s = np.zeros_like(s)
    stop_idx = {int(np.argmin(np.abs(s - c))): d for c, d in dwell.items()}
    for i in range(len(s) - 1):
        vm = 0.5 * (v[i] + v[i + 1])
        t_of_s[i + 1] = t_of_s[i] + (s[i + 1] - s[i]) / max(vm, 1e-3) + stop_idx.get(i, 0.0)
    # hold the position during a dwell: duplicate the stop sample
    ts_knots, s_knots = [0.0], [s[0]]
    for i in range(1, len(s)):
        if (i - 1) in stop_idx:
            ts_knots.append(t_of_s[i - 1] + stop_idx[i - 1]); s_knots.append(s[i - 1])
        ts_knots.append(t_of_s[i]); s_knots.append(s[i])
    ts_knots, s_knots = np.array(ts_knots), np.array(s_knots)

    dt = 1.0 / cfg.rate_hz
    n = int(round(cfg.duration_s / dt)) + 1
    t = np.arange(n) * dt
    if ts_knots[-1] < t[-1]:
        raise ValueError("route too short for the duration; lower cruise speed or raise duration")
    st = np.interp(t, ts_knots, s_knots)
    # the knot interpolation has speed steps; smooth the speed (0.5 s) and re-integrate
    speed = np.clip(gaussian_filter1d(np.gradient(st, dt), 0.5 * cfg.rate_hz, mode="nearest"), 0.0, None)
    speed[speed < 1e-3] = 0.0
    st = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt)])
    x = np.interp(st, s, xy[:, 0])
    y = np.interp(st, s, xy[:, 1])
    psi = np.interp(st, s, heading)
    k_hill = 2 * np.pi / cfg.hill_wavelength_m
    z = cfg.hill_amplitude_m * np.sin(k_hill * st)
    slope = cfg.hill_amplitude_m * k_hill * np.cos(k_hill * st)
    pitch = -np.arctan(slope)

    R_des = np.array([gtsam.Rot3.Ypr(a, b, 0.0).matrix() for a, b in zip(psi, pitch)])
    R = np.empty((n, 3, 3)); p = np.empty((n, 3)); vel = np.empty((n, 3))
    gyro = np.zeros((n, 3)); acc = np.zeros((n, 3))
    R[0] = R_des[0]; p[0] = [x[0], y[0], z[0]]; vel[0] = R[0][:, 0] * speed[0]
    for k in range(n - 1):
        w = gtsam.Rot3.Logmap(gtsam.Rot3(R[k].T @ R_des[k + 1])) / dt
        gyro[k] = w
        R[k + 1] = R[k] @ gtsam.Rot3.Expmap(w * dt).matrix()
        v_next = R[k + 1][:, 0] * speed[k + 1]
        acc[k] = (v_next - vel[k]) / dt
        p[k + 1] = p[k] + vel[k] * dt + 0.5 * acc[k] * dt ** 2
        vel[k + 1] = vel[k] + acc[k] * dt
    gyro[-1] = gyro[-2]; acc[-1] = acc[-2]
    return Truth(t, R, p, vel, gyro, acc, cfg.gravity)
