"""Your own robot in a few lines: a rig from the template, your readings as a
CSV log, a run, and the files evo and plotting tools read.

    python examples/own_robot.py OUT_DIR

Here the "robot" is a standing IMU at 100 Hz, GPS fixes at 1 Hz and wheel
speed at 10 Hz written as a CSV, the way a logger of your own would; replace
`write_my_log` with your data (times in seconds, ENU metres or, with the GPS's
`params: {frame: geodetic}`, latitude/longitude/altitude).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import yaml

from allsource.estimator import Estimator
from allsource.trajectory_io import write_solutions_csv, write_tum
from allsource.measurement import Measurement, read_log, sort_by_arrival, write_log
from allsource.rig import parse_rig
from allsource.rig_template import template
from allsource.sanity import check_stream


def write_my_log(path: Path, seconds: float = 30.0) -> Path:
    rng = np.random.default_rng(0)
    ms = []
    for k in range(1, int(seconds * 100) + 1):
        t = k / 100
        ms.append(Measurement.make("imu", t, np.r_[0, 0, 9.81, 0, 0, 0] + rng.normal(0, 1e-3, 6)))
        if k % 100 == 0:
            ms.append(Measurement.make("gps", t, rng.normal(0, 1.0, 3), t_arrival=t + 0.1))
        if k % 10 == 0:
            ms.append(Measurement.make("odometer", t, [0.0]))
    return write_log(path, ms)


def main(out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    rig_data = yaml.safe_load(template(["imu", "gps", "odometer"]))   # every key at its default
    rig_data["origin"] = {"lat_deg": 48.137, "lon_deg": 11.575, "alt_m": 520.0}
    rig_data["sensors"][1]["noise"]["sigma_h"] = 1.0                 # the GPS's own figure
    rig = parse_rig(rig_data, "own_robot")
    (out / "rig.yaml").write_text(yaml.safe_dump(rig.model_dump(mode="json"), sort_keys=False))
    log = sort_by_arrival(read_log(write_my_log(out / "log.csv")))
    problems = [f for f in check_stream(rig, log) if f.level == "error"]
    if problems:
        raise SystemExit("\n".join(map(str, problems)))
    est = Estimator(rig)
    est.run(log)
    sols = [s for s in est.solutions if s is not None]
    write_tum(out / "online.tum", [s.t for s in sols], [s.pose.translation() for s in sols],
              [s.pose.rotation().matrix() for s in sols])
    write_solutions_csv(out / "solutions.csv", sols)
    return {"solutions": len(sols), "final_position_m": sols[-1].pose.translation().tolist(),
            "rejections": dict(est.rejections)}


if __name__ == "__main__":
    print(main(Path(sys.argv[1] if len(sys.argv) > 1 else "out/own_robot")))
