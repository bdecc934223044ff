"""Print the figures quoted in tests/test_sensors_more.py (same seeds):
    python tests/aiding_figures.py"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
logging.basicConfig(level=logging.ERROR)

from aiding_scenarios import rms, run, scenario  # noqa: E402
from allsource.sim.scenario import simulate  # noqa: E402
from test_sensors_more import AIDING, CASES  # noqa: E402

DEG = 57.29578


def main():
    res = simulate(scenario(list(AIDING.values()), duration_s=90.0, seed=11))
    _, imu = run(res, ["imu"])
    print("per type, 90 s, seed 11 (IMU only -> IMU + sensor):")
    for sid, what, metric, _, _ in CASES:
        _, e = run(res, ["imu", sid])
        k = DEG if what in ("yaw", "roll and pitch") else 1
        unit = "deg" if k != 1 else ("m/s" if what == "velocity" else "m")
        print(f"  {AIDING[sid]['type']:13s} {what:20s} {k * metric(imu):8.3f} -> {k * metric(e):7.3f} {unit}")

    _, e = run(res, ["imu", "odom", "mag"])
    print(f"magnetometer: IMU + odometer + magnetometer RMS {rms(e['pos']):.2f} m, "
          f"max {np.linalg.norm(e['pos'], axis=1).max():.2f} m")

    est0, _ = run(res, ["imu"])
    est1, _ = run(res, ["imu", "lidar"])
    c0, c1 = est0.solutions[-1].position_cov, est1.solutions[-1].position_cov
    print(f"lidar2d end to end: altitude variance ratio {c1[2, 2] / c0[2, 2]:.3f}, "
          f"horizontal variance shrinks {np.trace(c0[:2, :2]) / np.trace(c1[:2, :2]):.0f}x")

    _, e = run(res, ["imu", "pr", "dr"])
    _, e_pr = run(res, ["imu", "pr"])
    print(f"pseudo-range + delta-range (shared clock): vel RMS {rms(e['vel']):.3f} m/s "
          f"(pseudo-range alone {rms(e_pr['vel']):.3f}), pos {rms(e['pos']):.2f} m ({rms(e_pr['pos']):.2f})")

    for sats, sig in ((4, 2.0), (4, 3.0), (8, 3.0)):
        pr = {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": sig},
              "sim": {"truth": {"satellites": sats}}}
        r = simulate(scenario([pr], duration_s=90.0, seed=11))
        n = len([m for m in r.measurements if m.sensor_id == "pr"]) / 91
        _, e = run(r, ["imu", "pr"])
        print(f"pseudo-range, {n:.0f} satellites, sigma {sig} m: RMS {rms(e['pos']):.2f} m")
    pr = {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0},
          "sim": {"truth": {"satellites": [17]}}}
    r = simulate(scenario([pr], duration_s=90.0, seed=11))
    ms = [m for m in r.measurements if m.sensor_id == "pr"]
    u = ms[0].value[1:4] / np.linalg.norm(ms[0].value[1:4])
    _, e = run(r, ["imu", "pr"])
    print(f"pseudo-range, 1 satellite: RMS {rms(imu['pos']):.1f} -> {rms(e['pos']):.1f} m, "
          f"along its line of sight {rms(imu['pos'] @ u):.1f} -> {rms(e['pos'] @ u):.1f} m")

    for typ, sid, sensor, ids in (
            ("gps", "gps", {"id": "gps", "type": "gps", "rate_hz": 1, "noise": {"sigma_h": 2.0, "sigma_v": 2.0},
                            "extrinsic": {"translation": [0.5, 0.0, 1.2]}}, ["imu", "gps"]),
            ("pseudorange", "pr", {"id": "pr", "type": "pseudorange", "rate_hz": 1, "noise": {"sigma_m": 3.0}},
             ["imu", "pr"])):
        out = {"truth": {"outlier_rate": 0.05, "outlier_m": [50.0, 500.0]}}
        rob = {"kind": "cauchy", "threshold": 2.3849}
        clean = rms(run(simulate(scenario([sensor], 90.0, 11)), ids)[1]["pos"])
        plain = rms(run(simulate(scenario([{**sensor, "sim": out}], 90.0, 11)), ids)[1]["pos"])
        line = f"{typ} with 5 % outliers 50-500 m: clean {clean:.2f} m, outliers without robust {plain:.2f} m"
        for kind, th in (("huber", 1.345), ("cauchy", 2.3849), ("tukey", 4.6851)):
            rob = {"kind": kind, "threshold": th}
            r = rms(run(simulate(scenario([{**sensor, "sim": out, "robust": rob}], 90.0, 11)), ids)[1]["pos"])
            line += f", {kind} {r:.2f} m"
        print(line)


if __name__ == "__main__":
    main()
