"""The simulated world and feature tracker of the camera types (camera.py).

The world: landmarks on the building facades along the driven streets (both
sides, `street_half_width_m` from the path, up to `facade_height_m` high),
generated once per route and shared by every camera. A landmark is seen when
it projects inside the image, lies in front of the camera within
`max_range_m`, its facade faces the camera, and the street between the
vehicle and the landmark's street point turns by less than
`occlusion_turn_deg` (around a corner the buildings hide it).

The tracker: a track continues while its landmark stays visible, is not lost
(probability `lose_probability` per frame while moving, motion blur), and is
younger than `max_track_frames`. New tracks fill up to `tracks_moving`
features per frame while moving and `tracks_stopped` while standing still
(a still image tracks many more corners; the paper's Fig. 8 shows > 200).
Pixel noise is white, `noise.sigma` of the rig (in the camera's units).

Settings come from the scenario's `sim.truth` (names as above; defaults in
_World / _TRACKER), the intrinsics and image size from the rig `params`.
"""

from __future__ import annotations

import numpy as np

from ..measurement import Measurement
from ..sim_api import arrivals, sample_times

_WORLD_DEFAULTS = {"landmarks_per_m": 3.0, "street_half_width_m": 10.0, "facade_height_m": 15.0,
                   "world_seed": 0, "extend_m": 80.0}
_TRACKER = {"max_range_m": 45.0, "occlusion_turn_deg": 35.0, "lose_probability": 0.04,
            "max_track_frames": 60, "tracks_moving": 90, "tracks_stopped": 260,
            "stopped_speed_mps": 0.3}
TRUTH_SETTINGS = (*_WORLD_DEFAULTS, *_TRACKER)   # the names a camera's sim.truth may set
_CACHE: dict = {}


class _World:
    """Landmarks (sorted by the arc length of the street point they face)."""

    def __init__(self, truth, opts: dict):
        p = truth.p
        step = np.r_[0.0, np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)]
        s = np.cumsum(step)
        # a 1 m grid of the path: position, heading (unwrapped)
        grid = np.arange(0.0, s[-1] + 1.0, 1.0)
        gx, gy, gz = (np.interp(grid, s, p[:, i]) for i in range(3))
        hd = np.unwrap(np.arctan2(np.gradient(gy), np.gradient(gx))) if len(grid) > 2 else np.zeros(len(grid))
        # the streets go on beyond the driven part: extend straight at both ends, so what a
        # camera sees does not depend on where the simulation stops
        ext = float(opts.get("extend_m", 80.0))
        n_e = int(ext)
        a = np.arange(1, n_e + 1, dtype=float)
        gx = np.r_[gx[0] - a[::-1] * np.cos(hd[0]), gx, gx[-1] + a * np.cos(hd[-1])]
        gy = np.r_[gy[0] - a[::-1] * np.sin(hd[0]), gy, gy[-1] + a * np.sin(hd[-1])]
        gz = np.r_[np.full(n_e, gz[0]), gz, np.full(n_e, gz[-1])]
        hd = np.r_[np.full(n_e, hd[0]), hd, np.full(n_e, hd[-1])]
        grid = np.arange(len(gx), dtype=float) - n_e   # arc length, 0 at the start of the drive
        self.s_truth, self.grid, self.heading = s, grid, hd
        rng = np.random.default_rng(int(opts["world_seed"]))
        dens, W, H = opts["landmarks_per_m"], opts["street_half_width_m"], opts["facade_height_m"]
        pts, normals, sl = [], [], []
        for side in (+1.0, -1.0):
            n = int(max(grid[-1] - grid[0], 1.0) * dens)
            sa = np.sort(rng.uniform(grid[0], grid[-1], n))
            sc = sa
            h = np.interp(sc, grid, hd)
            base = np.column_stack([np.interp(sc, grid, gx), np.interp(sc, grid, gy), np.interp(sc, grid, gz)])
            t_dir = np.column_stack([np.cos(h), np.sin(h), np.zeros(n)])
            nrm = side * np.column_stack([-np.sin(h), np.cos(h), np.zeros(n)])  # towards the facade
            lat = W + rng.normal(0, 0.3, n)
            q = base + t_dir * (sa - sc)[:, None] + nrm * lat[:, None]
            q[:, 2] = base[:, 2] + rng.uniform(0.3, H, n)
            pts.append(q); normals.append(-nrm); sl.append(sc)
        order = np.argsort(np.concatenate(sl))
        self.points = np.concatenate(pts)[order]
        self.normals = np.concatenate(normals)[order]   # facade normal, pointing at the street
        self.s = np.concatenate(sl)[order]

    def arc(self, t: float, truth) -> float:
        return float(np.interp(t, truth.t, self.s_truth))

    def candidates(self, s_c: float, max_range: float, max_turn_rad: float) -> np.ndarray:
        i0, i1 = np.searchsorted(self.s, [s_c - max_range, s_c + max_range])
        idx = np.arange(i0, i1)
        if idx.size == 0:
            return idx
        g = self.grid
        off = -int(g[0])  # grid index of arc length 0
        ic = int(np.clip(round(s_c) + off, 0, len(g) - 1))
        R = int(max_range) + 2
        h0 = self.heading[ic]
        fwd = self.heading[ic:min(ic + R, len(g))] - h0
        bwd = self.heading[max(ic - R, 0):ic + 1][::-1] - h0
        dev_f = np.maximum.accumulate(np.abs(fwd))
        dev_b = np.maximum.accumulate(np.abs(bwd))
        k = np.round(self.s[idx] + off - ic).astype(int)
        dev = np.where(k >= 0, dev_f[np.clip(k, 0, len(dev_f) - 1)], dev_b[np.clip(-k, 0, len(dev_b) - 1)])
        return idx[dev < max_turn_rad]


def _world(truth, opts) -> _World:
    key = (id(truth), tuple(sorted(opts.items())))
    w = _CACHE.get(key)
    if w is None:
        _CACHE.clear()  # one route at a time: keep memory bounded
        w = _CACHE[key] = _World(truth, opts)
    return w


def _project(K, pc):
    fx, fy, s, cx, cy = K
    return np.column_stack([fx * pc[:, 0] / pc[:, 2] + s * pc[:, 1] / pc[:, 2] + cx,
                            fy * pc[:, 1] / pc[:, 2] + cy])


def simulate(truth, cfg, sim, rng, params, noise, stereo: bool) -> list[Measurement]:
    """The feature tracks of a camera with these CameraParams and CameraNoise."""
    opts = {**_WORLD_DEFAULTS, **{k: v for k, v in sim.truth.items() if k in _WORLD_DEFAULTS}}
    trk = {**_TRACKER, **{k: v for k, v in sim.truth.items() if k in _TRACKER}}
    unknown = set(sim.truth) - set(TRUTH_SETTINGS)
    if unknown:
        raise ValueError(f"camera {cfg.id!r}: unknown sim.truth settings {sorted(unknown)}")
    if params.units == "pixels":
        if params.intrinsics is None or params.image_size is None:
            raise ValueError(f"camera {cfg.id!r}: the simulator needs params.intrinsics and params.image_size")
        k = params.intrinsics
        K = np.array([k.fx, k.fy, k.s, k.cx, k.cy])
        w, h = params.image_size
        lim = (0.0, float(w), 0.0, float(h))
    else:  # normalised coordinates: a 90 x 70 degree field of view
        K = np.array([1.0, 1.0, 0.0, 0.0, 0.0])
        lim = (-1.0, 1.0, -0.7, 0.7)
    b = params.baseline_m if stereo else 0.0
    if stereo and not b:
        raise ValueError(f"stereo camera {cfg.id!r}: params.baseline_m is required")
    world = _world(truth, opts)
    ext = cfg.extrinsic.pose3()
    R_bc, t_bc = ext.rotation().matrix(), ext.translation()
    times = sample_times(truth, cfg, sim)
    arrival = arrivals(times, cfg, sim, rng)
    tracked: dict[int, list] = {}  # landmark -> [track id, age]
    next_id = 0
    out: list[Measurement] = []
    max_turn = np.radians(trk["occlusion_turn_deg"])
    for t, ta in zip(times, arrival):
        R, p, v = truth.at(float(t))
        R_wc, t_wc = R @ R_bc, p + R @ t_bc
        idx = world.candidates(world.arc(float(t), truth), trk["max_range_m"], max_turn)
        L = world.points[idx]
        pc = (L - t_wc) @ R_wc
        ok = (pc[:, 2] > 0.5) & (np.linalg.norm(pc, axis=1) < trk["max_range_m"])
        ok &= np.einsum("ij,ij->i", world.normals[idx], t_wc - L) > 0
        uv = np.full((len(idx), 2), -1e9)
        uv[ok] = _project(K, pc[ok])
        inside = ok & (uv[:, 0] >= lim[0]) & (uv[:, 0] <= lim[1]) & (uv[:, 1] >= lim[2]) & (uv[:, 1] <= lim[3])
        uvr = None
        if stereo:
            pr = pc.copy(); pr[:, 0] -= b
            uvr = np.full((len(idx), 2), -1e9)
            uvr[ok] = _project(K, pr[ok])
            inside &= (uvr[:, 0] >= lim[0]) & (uvr[:, 0] <= lim[1])
        vis = {int(i): j for j, i in enumerate(idx) if inside[j]}
        moving = np.linalg.norm(v) >= trk["stopped_speed_mps"]
        p_lose = trk["lose_probability"] if moving else 0.0
        keep = {}
        for lm, (tid, age) in tracked.items():
            if lm in vis and age < trk["max_track_frames"] and rng.random() >= p_lose:
                keep[lm] = [tid, age + 1]
        tracked = keep
        target = int(trk["tracks_moving"] if moving else trk["tracks_stopped"])
        free = [lm for lm in vis if lm not in tracked]
        n_new = max(0, min(target - len(tracked), len(free)))
        for lm in rng.permutation(free)[:n_new] if n_new else []:
            tracked[int(lm)] = [next_id, 1]
            next_id += 1
        sig = noise.sigma
        for lm, (tid, _) in sorted(tracked.items(), key=lambda kv: kv[1][0]):
            j = vis[lm]
            if stereo:
                d = rng.normal(0, sig, 3)
                val = [tid, uv[j, 0] + d[0], uvr[j, 0] + d[1], uv[j, 1] + d[2]]
            else:
                d = rng.normal(0, sig, 2)
                val = [tid, uv[j, 0] + d[0], uv[j, 1] + d[1]]
            out.append(Measurement(cfg.id, float(t), float(ta), np.asarray(val, float)))
    return out

