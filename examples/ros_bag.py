"""A ROS bag to a fused trajectory in Python (the CLI's `bag info`, `bag
template`, `bag convert`, `run` and `eval`, as library calls).

    python examples/ros_bag.py BAG [TRUTH_TOPIC] [OUT_DIR]

With the Nav2 TurtleBot bag of the shared data: wheel odometry (/odom, as a
planar twist odometer) and amcl (/amcl_pose, with its own covariance) fused,
then compared with amcl itself.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import yaml

from allsource.estimator import Estimator
from allsource.evaluation.metrics import Reference, error_stats
from allsource.trajectory_io import write_tum
from allsource.ros.bags import bag_info, convert, mapping_template


def main(bag: Path, truth_topic: str | None = "/amcl_pose", out: Path = Path("out/ros_bag")) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    for topic, d in sorted(bag_info(bag)["topics"].items()):          # what the bag holds
        print(f"{topic:28s} {d['type']:45s} {d['count']:6d}  {d['rate_hz'] or 0:6.1f} Hz")
    mapping = yaml.safe_load(mapping_template(bag))   # each readable topic, its likely sensor type
    (out / "map.yaml").write_text(yaml.safe_dump(mapping, sort_keys=False))   # edit it for your bag
    res, rig, truth = convert(bag, mapping, truth_topic)   # readings, a rig (initial state, /tf_static)
    est = Estimator(rig)
    est.run(res.measurements)
    sols = [s for s in est.solutions if s is not None]
    t = [s.t for s in sols]
    write_tum(out / "online.tum", t, [s.pose.translation() for s in sols], [s.pose.rotation().matrix() for s in sols])
    traj = est.trajectory()
    write_tum(out / "estimate.tum", [x[0] for x in traj], [x[1].translation() for x in traj],
              [x[1].rotation().matrix() for x in traj])
    result = {"sensors": [s.id for s in rig.sensors], "solutions": len(sols), "rejections": dict(est.rejections)}
    if truth is not None:
        ref = Reference(*truth)
        online = error_stats(t, [s.pose.translation() for s in sols], ref, [s.pose.rotation().matrix() for s in sols])
        smoothed = error_stats([x[0] for x in traj], [x[1].translation() for x in traj], ref)
        result |= {"online_rms_m": online.rms_m, "smoothed_rms_m": smoothed.rms_m, "rot_rms_deg": online.rot_rms_deg}
        print(f"against {truth_topic}: online RMS {online.rms_m:.2f} m, smoothed {smoothed.rms_m:.2f} m")
    return result


if __name__ == "__main__":
    args = sys.argv[1:]
    if not args:
        raise SystemExit(__doc__)
    print(main(Path(args[0]), args[1] if len(args) > 1 else "/amcl_pose",
               Path(args[2]) if len(args) > 2 else Path("out/ros_bag")))
