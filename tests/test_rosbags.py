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


@pytest.mark.slow
@pytest.mark.needs_data("rosbags/ROS_example.bag")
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
    # the first ground-truth pose, read from the bag by hand (rosbags' AnyReader, header stamp)
    assert gt[0].t_valid == pytest.approx(1502792570.2834048, abs=1e-6)
    np.testing.assert_allclose(gt[0].value, [-0.004899939787714927, -0.01775981455685227,
                                             -0.013755318406774505], atol=1e-12)


@pytest.mark.needs_data("rosbags/nav2_turtlebot.mcap")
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


@pytest.mark.needs_data("rosbags/nav2_turtlebot.mcap")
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


@pytest.mark.needs_data("rosbags/nav2_turtlebot.mcap")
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


def _write_synthetic_ros2_bag(path):
    """A small ROS 2 bag with one topic of each sensor message type."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    z9 = np.zeros(9)

    def header(t):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t % 1) * 1e9))),
                                        frame_id="base_link")

    V3 = lambda x, y, z: T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z)  # noqa: E731
    Q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)
    msgs = {
        "/imu": ("sensor_msgs/msg/Imu", lambda t: T["sensor_msgs/msg/Imu"](
            header=header(t), orientation=Q, orientation_covariance=z9, angular_velocity=V3(0.0, 0.0, 0.1),
            angular_velocity_covariance=z9, linear_acceleration=V3(0.2, 0.0, 9.81),
            linear_acceleration_covariance=z9)),
        "/fix": ("sensor_msgs/msg/NavSatFix", lambda t: T["sensor_msgs/msg/NavSatFix"](
            header=header(t), status=T["sensor_msgs/msg/NavSatStatus"](status=-1 if t > 100.35 else 0, service=1),
            latitude=37.0 + 1e-5 * (t - 100), longitude=-122.0, altitude=10.0,
            position_covariance=np.diag([4.0, 4.0, 9.0]).ravel(), position_covariance_type=2)),
        "/mag": ("sensor_msgs/msg/MagneticField", lambda t: T["sensor_msgs/msg/MagneticField"](
            header=header(t), magnetic_field=V3(0.0, 2.3e-5, -4.2e-5), magnetic_field_covariance=z9)),
        "/baro": ("sensor_msgs/msg/FluidPressure", lambda t: T["sensor_msgs/msg/FluidPressure"](
            header=header(t), fluid_pressure=101000.0, variance=4.0)),
        "/sonar": ("sensor_msgs/msg/Range", lambda t: T["sensor_msgs/msg/Range"](
            header=header(t), radiation_type=0, field_of_view=0.3, min_range=0.2, max_range=5.0,
            range=9.0 if t > 100.35 else 2.5)),
        "/twist": ("geometry_msgs/msg/TwistStamped", lambda t: T["geometry_msgs/msg/TwistStamped"](
            header=header(t), twist=T["geometry_msgs/msg/Twist"](linear=V3(1.5, 0.0, 0.0), angular=V3(0.0, 0.0, 0.0)))),
    }
    with Writer(path, version=9) as w:
        conns = {k: w.add_connection(k, mt, typestore=ts) for k, (mt, _) in msgs.items()}
        for i in range(5):
            t = 100.0 + 0.1 * i
            for k, (mt, make) in msgs.items():
                # received 20 ms after the stamp, on the same clock
                w.write(conns[k], int(round((t + 0.02) * 1e9)), ts.serialize_cdr(make(t), mt))


def test_every_sensor_message_type(tmp_path):
    bag = tmp_path / "synthetic"
    _write_synthetic_ros2_bag(bag)
    res = read_bag(bag, {
        "origin": {"lat_deg": 37.0, "lon_deg": -122.0, "alt_m": 10.0},
        "topics": {"/imu": {"sensor": "imu", "type": "imu"}, "/fix": {"sensor": "gps", "type": "gps"},
                   "/mag": {"sensor": "compass", "type": "compass", "declination_deg": 10.0},
                   "/baro": {"sensor": "baro", "type": "barometer"},
                   "/sonar": {"sensor": "r1", "type": "ranging", "beacon": [1.0, 2.0, 3.0]},
                   "/twist": {"sensor": "speed", "type": "odometer"}}})
    # t = 100.4 has no fix (status -1) and a range beyond max_range: counted, not converted
    assert res.counts == {"imu": 5, "gps": 4, "compass": 5, "baro": 5, "r1": 4, "speed": 5}
    assert res.rejections == {("/fix", "no fix (status < 0)"): 1,
                              ("/sonar", "range outside [min_range, max_range]"): 1}
    by = {}
    for m in res.measurements:
        by.setdefault(m.sensor_id, []).append(m)
    assert np.allclose(by["imu"][0].value, [0.2, 0.0, 9.81, 0.0, 0.0, 0.1])
    m = by["imu"][2]
    assert m.t_valid == pytest.approx(100.2) and m.t_arrival == pytest.approx(100.22)  # same clock
    # 1e-6 deg of latitude per 0.1 s step = 0.111 m north each; origin at the first fix
    g = np.array([x.value for x in by["gps"]])
    assert np.allclose(g[:, 0], 0, atol=1e-6) and np.allclose(np.diff(g[:, 1]), 0.1110, atol=2e-4)
    assert np.allclose(by["gps"][0].covariance_matrix(), np.diag([4.0, 4.0, 9.0]))
    # horizontal field along body +y: magnetic north is to the left, so body x points to
    # magnetic east: yaw 0 from magnetic east, i.e. -10 deg from true east (declination 10 deg E)
    assert by["compass"][0].value[0] == pytest.approx(np.radians(-10.0))
    assert by["baro"][0].value[0] == 101000.0
    assert np.allclose(by["r1"][0].value, [2.5, 1.0, 2.0, 3.0])
    assert by["speed"][0].value[0] == 1.5


@pytest.mark.needs_data("rosbags/nav2_turtlebot.mcap")
def test_bag_info_lists_topics_with_counts_and_rates(shared_data):
    from typer.testing import CliRunner
    from allsource.cli import app
    from allsource.ros.bags import bag_info
    d = bag_info(shared_data / "rosbags/nav2_turtlebot.mcap")
    odom = d["topics"]["/odom"]
    assert odom["type"] == "nav_msgs/msg/Odometry" and odom["count"] == 2639 and odom["supported"]
    assert 25 < odom["rate_hz"] < 30 and 95 < d["duration_s"] < 100
    assert not d["topics"]["/tf"]["supported"] and d["topics"]["/tf_static"]["rate_hz"] is None
    r = CliRunner().invoke(app, ["bag", "info", str(shared_data / "rosbags/nav2_turtlebot.mcap")])
    assert r.exit_code == 0 and "/amcl_pose" in r.output and "2639" in r.output, r.output
    r = CliRunner().invoke(app, ["bag", "info", str(shared_data / "no_such.bag")])
    assert r.exit_code == 2 and "bag not found" in r.output


@pytest.mark.slow
@pytest.mark.needs_data("rosbags/nav2_turtlebot.mcap")
@pytest.mark.parametrize("odometer,rms_max,rot_max", [("odometer", 0.6, None), ("planar_odometer", 0.3, 5.0)])
def test_bag_convert_starts_from_the_first_truth_pose(shared_data, tmp_path, odometer, rms_max, rot_max):
    """`allsource bag convert --truth-topic`: log, rig and truth from the bag, the
    initial state at amcl's first pose (before: pinned at the origin facing east,
    80 deg of heading error), amcl's fixes with their own covariance. Measured: online
    RMS 0.35 m with the speed odometer (but 68 deg of heading: its speed alone does not
    hold the heading while the robot turns on the spot), 0.24 m and 3.7 deg with the
    twist odometer (vx, vy, wz) on the same /odom."""
    from typer.testing import CliRunner
    from allsource.cli import app
    from allsource.evaluation.metrics import Reference
    from allsource.trajectory_io import read_solutions, read_tum
    from allsource.rig import load_rig
    from scipy.spatial.transform import Rotation
    (tmp_path / "map.yaml").write_text(ROS2_MAP.replace("type: odometer", f"type: {odometer}"))
    bag = shared_data / "rosbags" / "nav2_turtlebot.mcap"
    r = CliRunner().invoke(app, ["bag", "convert", str(bag), "--map", str(tmp_path / "map.yaml"),
                                 "--truth-topic", "/amcl_pose", "--out", str(tmp_path / "b")])
    assert r.exit_code == 0, r.output
    rig = load_rig(tmp_path / "b" / "rig.yaml")
    tt, pt, Rt = read_tum(tmp_path / "b" / "truth.tum")
    np.testing.assert_allclose(rig.initial.position, pt[0], atol=1e-6)
    r = CliRunner().invoke(app, ["run", str(tmp_path / "b" / "rig.yaml"), str(tmp_path / "b" / "measurements.parquet"),
                                 "--out", str(tmp_path / "r")])
    assert r.exit_code == 0, r.output
    t, p, R, _ = read_solutions(tmp_path / "r" / "solutions.txt")
    ref = Reference(tt, pt, Rt)
    assert np.degrees(Rotation.from_matrix(ref.rotation(t[:1])[0].T @ R[0]).magnitude()) < 5.0
    assert np.linalg.norm(p[0] - ref.position(t[:1])[0]) < 0.5
    assert np.sqrt(np.mean(np.sum((p - ref.position(t)) ** 2, axis=1))) < rms_max
    if rot_max is not None:
        ang = [np.degrees(Rotation.from_matrix(a.T @ b).magnitude()) for a, b in zip(ref.rotation(t), R)]
        assert np.sqrt(np.mean(np.square(ang))) < rot_max


@pytest.mark.needs_data("rosbags/nav2_turtlebot.mcap")
def test_bag_template_and_one_topic_feeding_two_sensors(shared_data, tmp_path):
    from typer.testing import CliRunner
    from allsource.cli import app
    from allsource.ros.bags import load_mapping, read_bag
    bag = shared_data / "rosbags" / "nav2_turtlebot.mcap"
    r = CliRunner().invoke(app, ["bag", "template", str(bag), "--out", str(tmp_path / "map.yaml")])
    assert r.exit_code == 0, r.output
    m = load_mapping(tmp_path / "map.yaml")
    assert m.topics["/odom"].type == "planar_odometer" and m.topics["/amcl_pose"].type == "gps"
    assert "/tf" not in m.topics                     # not readable: a comment in the template
    # /odom as a twist odometer and, from the same messages, its pose as a heading
    two = {"topics": {"/odom": [{"sensor": "wheel", "type": "planar_odometer"},
                                {"sensor": "odom_heading", "type": "compass"}],
                      "/amcl_pose": {"sensor": "amcl", "type": "gps"}}}
    res = read_bag(bag, two)
    assert res.counts == {"wheel": 2639, "odom_heading": 2639, "amcl": 135}


@pytest.mark.needs_data("rosbags/nav2_turtlebot.mcap")
def test_extrinsics_come_from_tf_static(shared_data):
    from allsource.ros.bags import _extrinsic, read_bag
    res = read_bag(shared_data / "rosbags" / "nav2_turtlebot.mcap", ROS2_MAP)
    assert res.frames == {"wheel": "base_link", "amcl": "map"}
    # base_link -> shell_link (z 0.0942) -> rplidar_link (-0.04, 0, 0.098715), the lidar turned 90 deg
    ext = _extrinsic(res.static_tf, "base_link", "rplidar_link")
    np.testing.assert_allclose(ext["translation"], [-0.04, 0.0, 0.192915], atol=1e-9)
    np.testing.assert_allclose(ext["rpy_deg"], [0.0, 0.0, 90.0], atol=1e-6)
    assert _extrinsic(res.static_tf, "base_link", "base_link") is None      # the body itself
    assert _extrinsic(res.static_tf, "base_link", "map") is None            # a world frame: no chain


def test_a_2d_localizers_covariance_is_kept_with_its_plane():
    """amcl fills x-y and leaves z at zero: kept, z as certain as x-y (before, the
    whole covariance fell back to the rig's 2 m default); a covariance that is
    not one (zero, singular x-y, non-finite) gives the rig's noise."""
    from allsource.sensors.ros_msgs import position_cov
    c6 = np.zeros((6, 6))
    c6[:2, :2] = [[0.09, 0.01], [0.01, 0.04]]
    np.testing.assert_allclose(position_cov(c6), [[0.09, 0.01, 0], [0.01, 0.04, 0], [0, 0, 0.09]])
    full = np.diag([1.0, 2.0, 3.0, 0, 0, 0])
    np.testing.assert_allclose(position_cov(full), np.diag([1.0, 2.0, 3.0]))
    assert position_cov(np.zeros((6, 6))) is None and position_cov(None) is None
    bad = c6.copy()
    bad[0, 0] = np.nan
    assert position_cov(bad) is None
    bad = c6.copy()
    bad[:2, :2] = [[1.0, 1.0], [1.0, 1.0]]
    assert position_cov(bad) is None
