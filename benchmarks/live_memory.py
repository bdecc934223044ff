"""A long live session's memory: a simulated drive fed line by line through
the live protocol (`allsource.live.Session`, the JSON parsing and the answers
included) at full speed, resident memory sampled along the way.

The drive: straight east at 10 m/s, an IMU (at `imu_hz`) reading gravity
only, GPS fixes at 1 Hz with 0.5 m of noise. The figure the issue asks for is
the growth after the first 30 minutes (`allsource bench --live-hours H`).
"""

from __future__ import annotations

import json
import time

import numpy as np

from allsource.estimator import Estimator
from allsource.live import Session, live_rig
from allsource.rig import parse_rig

from .bench import rss_mb

SPEED = 10.0   # m/s, east


def _rig(imu_hz: float):
    return live_rig(parse_rig({
        "origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": 500.0},
        "initial": {"velocity": [SPEED, 0.0, 0.0]},
        "sensors": [{"id": "imu", "type": "imu", "rate_hz": imu_hz},
                    {"id": "gps", "type": "gps", "rate_hz": 1, "noise": {"sigma_h": 0.5, "sigma_v": 0.5}}]}))


def _lines(hours: float, imu_hz: float, rng):
    n = int(round(hours * 3600 * imu_hz))
    per_fix = int(round(imu_hz))
    imu = [0.0, 0.0, 9.81, 0.0, 0.0, 0.0]
    for k in range(1, n + 1):
        t = k / imu_hz
        yield json.dumps({"sensor": "imu", "t": t, "value": imu})
        if k % per_fix == 0:
            fix = [SPEED * t + rng.normal(0, 0.5), rng.normal(0, 0.5), rng.normal(0, 0.5)]
            yield json.dumps({"sensor": "gps", "t": t, "value": fix})


def run_live_memory(hours: float, imu_hz: float = 20.0, sample_s: float = 600.0, seed: int = 0,
                    echo=None) -> dict:
    est = Estimator(_rig(imu_hz))
    session = Session(est, errors=lambda s: None)
    rng = np.random.default_rng(seed)
    samples, next_sample, written = [], 0.0, 0
    t0 = time.perf_counter()
    for n, line in enumerate(_lines(hours, imu_hz, rng), start=1):
        for d in session.line(line, n):
            written += len(json.dumps(d))   # what a client would be sent
        if est.clock >= next_sample:
            samples.append([est.clock / 3600, rss_mb(), len(est.solutions), len(est.archive)])
            if echo is not None:
                echo(f"{est.clock / 3600:6.2f} h  {samples[-1][1]:7.1f} MB  {samples[-1][2]} solutions kept, "
                     f"{samples[-1][3]} archived states kept  ({time.perf_counter() - t0:.0f} s)")
            next_sample += sample_s
    session.finish()
    samples.append([est.clock / 3600, rss_mb(), len(est.solutions), len(est.archive)])
    s = np.array(samples)
    after = s[s[:, 0] >= 0.5]
    rep = {"hours": hours, "imu_hz": imu_hz, "wall_s": time.perf_counter() - t0,
           "history": est.cfg.history, "answers_bytes": written,
           "samples": [{"hour": a, "rss_mb": b, "solutions": int(c), "archive": int(d)} for a, b, c, d in s]}
    if len(after) >= 2:
        rep["growth_after_30min_mb"] = float(after[-1, 1] - after[0, 1])
        rep["slope_mb_per_hour"] = float(np.polyfit(after[:, 0], after[:, 1], 1)[0])
    return rep
