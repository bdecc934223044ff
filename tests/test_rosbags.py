"""ROS 1 and ROS 2 bags -> Measurements (../shared/data/rosbags/, skipped without)."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="rosbags is not installed (pip install .[ros])")

from allsource.ros.bags import BagError, load_mapping, read_bag, read_poses, rig_for  # noqa: E402

ROS2_MAP = """
topics:
  /odom: {sensor: wheel, type: odometer}
  /amcl_pose: {sensor: amcl, type: gps}
"""


def test_ros1_pose_topics(shared_data):
    bag = shared_data / "rosbags" / "ROS_example.bag"
    res = read_bag(bag, {"topics": {"groundtruth": {"sensor": "gt", "type": "gps"},
                                    "S-PTAM": {"sensor": "sptam", "type": "compass"}}})
    assert res.counts == {"gt": 12765, "sptam": 5439} and not res.rejections
    assert res.topics["groundtruth"] == "geometry_msgs/msg/PoseStamped"
    ts = [m.t_arrival for m in res.measurements]
    assert ts == sorted(ts)
    t, p, R = read_poses(bag, "groundtruth")
    gt = [m for m in res.measurements if m.sensor_id == "gt"]
    assert np.allclose([m.value for m in gt], p) and np.allclose([m.t_valid for m in gt], t)
    yaw = [m.value[0] for m in res.measurements if m.sensor_id == "sptam"]
    assert all(-math.pi <= y <= math.pi for y in yaw)


def test_ros2_odometry_and_amcl(shared_data):
    bag = shared_data / "rosbags" / "nav2_turtlebot.mcap"
    res = read_bag(bag, ROS2_MAP)
    assert res.counts == {"wheel": 2639, "amcl": 135}
    # the header stamps are simulation time, the bag's clock is wall time: arrival = stamp
    assert res.arrival_clock == {"/odom": "stamp", "/amcl_pose": "stamp"}
    wheel = [m for m in res.measurements if m.sensor_id == "wheel"]
    v = np.array([m.value[0] for m in wheel])
    tv = np.array([m.t_valid for m in wheel])
    # a TurtleBot: at most 0.5 m/s; the twist integrated over time gives the
    # length of the /odom pose path (34.3 m) within 3 %
    assert v.max() <= 0.5 + 1e-6 and v.min() > -0.1
    _, p, _ = read_poses(bag, "/odom")
    path = np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
    assert np.sum(np.abs(v[:-1]) * np.diff(tv)) == pytest.approx(path, rel=0.03)
    rig = rig_for(res, ROS2_MAP, "turtlebot")
    assert [s.type for s in rig.sensors] == ["odometer", "gps"]
    assert 20 < rig.sensor("wheel").rate_hz < 40


def test_ros2_odometry_as_planar_relative_pose(shared_data):
    """Composing the lidar2d increments reproduces the /odom path."""
    bag = shared_data / "rosbags" / "nav2_turtlebot.mcap"
    res = read_bag(bag, {"topics": {"/odom": {"sensor": "odo", "type": "lidar2d"}}})
    assert res.rejections == {("/odom", "first pose (no relative pose yet)"): 1}
    t, p, R = read_poses(bag, "/odom")
    x, y = p[0, 0], p[0, 1]
    th = math.atan2(R[0, 1, 0], R[0, 0, 0])
    for m in res.measurements:
        _, dx, dy, dyaw = m.value
        x += math.cos(th) * dx - math.sin(th) * dy
        y += math.sin(th) * dx + math.cos(th) * dy
        th += dyaw
    assert math.hypot(x - p[-1, 0], y - p[-1, 1]) < 1e-6


def test_bad_mappings_are_clear_errors(shared_data, tmp_path):
    bag = shared_data / "rosbags" / "nav2_turtlebot.mcap"
    with pytest.raises(BagError, match="not in the bag"):
        read_bag(bag, {"topics": {"/nope": {"sensor": "x", "type": "imu"}}})
    with pytest.raises(BagError, match="cannot feed a imu"):
        read_bag(bag, {"topics": {"/odom": {"sensor": "x", "type": "imu"}}})
    with pytest.raises(BagError, match="not supported"):
        read_bag(bag, {"topics": {"/tf": {"sensor": "x", "type": "gps"}}})
    with pytest.raises(BagError, match="invalid bag mapping"):
        load_mapping({"topics": {"/odom": {"sensor": "x", "type": "sonar"}}})
    with pytest.raises(BagError, match="not found"):
        read_bag(tmp_path / "none.bag", ROS2_MAP)
    (tmp_path / "junk.bag").write_bytes(b"not a bag")
    with pytest.raises(BagError, match="cannot open"):
        read_bag(tmp_path / "junk.bag", ROS2_MAP)
    m = tmp_path / "map.yaml"
    m.write_text(ROS2_MAP)
    assert set(load_mapping(m).topics) == {"/odom", "/amcl_pose"}
