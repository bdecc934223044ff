"""The ROS node's logic without ROS (allsource.node.logic): messages shaped as
rospy's (header.stamp.secs / nsecs, "sensor_msgs/Imu") in, what the ROS layer
publishes out. tests/test_ros_node.py runs the node itself against a roscore."""

from __future__ import annotations

from types import SimpleNamespace as NS

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from allsource.node.logic import OK, UNKNOWN, WARN, Frames, NodeLogic
from allsource.rig import parse_rig
from allsource.ros.bags import load_mapping

IMU_HZ = 100
T0 = 100.0


# an IMU and a pose fix (as a gps); tests/test_ros_node.py runs the node on it too
STILL_RIG = {"name": "still", "initial": {"t": T0}, "estimator": {"output_rate_hz": 1.0, "state_interval_s": 0.5},
             "sensors": [{"id": "imu", "type": "imu", "rate_hz": IMU_HZ},
                         {"id": "gps", "type": "gps", "rate_hz": 1.0, "noise": {"sigma_h": 0.5, "sigma_v": 0.5}}]}
STILL_MAPPING = {"topics": {"/imu": {"sensor": "imu", "type": "imu"}, "/fix": {"sensor": "gps", "type": "gps"}}}
MAPPING = load_mapping(STILL_MAPPING)


def _rig():
    return parse_rig(STILL_RIG, "still")


def _header(t):
    secs = int(t)
    return NS(stamp=NS(secs=secs, nsecs=int(round((t - secs) * 1e9))), frame_id="base_link")


def _imu(t, ax=0.0, wz=0.0):
    return NS(header=_header(t), linear_acceleration=NS(x=ax, y=0.0, z=9.81),
              angular_velocity=NS(x=0.0, y=0.0, z=wz))


def _fix(t, x=0.0, y=0.0):
    cov = np.diag([0.25, 0.25, 0.25, 0, 0, 0]).ravel().tolist()
    return NS(header=_header(t), pose=NS(pose=NS(position=NS(x=x, y=y, z=0.0),
                                                 orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0)), covariance=cov))


def _drive(logic, t0, t1, at=(0.0, 0.0)):
    """A robot standing still at `at`: IMU at 100 Hz, a pose fix a second;
    the node's clock is the stamps' (each message received when valid)."""
    out = []
    for k in range(int(round((t1 - t0) * IMU_HZ))):
        t = t0 + k / IMU_HZ
        out += logic.message("/imu", "sensor_msgs/Imu", _imu(t), t)
        if k % IMU_HZ == 0:
            out += logic.message("/fix", "geometry_msgs/PoseWithCovarianceStamped", _fix(t, *at), t)
    return out


def _status(logic, name):
    return next(s for s in logic.diagnostics() if s.name == name)


def test_solutions_at_the_output_rate_and_predictions_at_each_imu_reading():
    logic = NodeLogic(_rig(), MAPPING)
    out = _drive(logic, T0, T0 + 6.0)
    sols = [d for d in out if d["type"] == "solution"]
    preds = [d for d in out if d["type"] == "prediction"]
    assert [d["t_update"] for d in sols] == pytest.approx([T0 + k for k in range(1, 6)])
    # a prediction at each IMU reading's time once the first update solved a state
    imu_after = [T0 + k / IMU_HZ for k in range(600) if T0 + k / IMU_HZ > sols[0]["t"]]
    assert len(preds) >= len(imu_after) - IMU_HZ and preds[-1]["t"] == pytest.approx(T0 + 599 / IMU_HZ)
    assert np.linalg.norm(sols[-1]["position"]) < 0.5   # standing still at the fixes

    o = logic.odometry(sols[-1])
    assert (o.frame, o.child) == ("map", "base_link")
    c = np.asarray(o.pose_cov).reshape(6, 6)
    assert np.allclose(c[:3, :3], sols[-1]["position_cov"]) and np.all(np.diag(c)[3:] == UNKNOWN)
    R = Rotation.from_quat(sols[-1]["quaternion_xyzw"]).as_matrix()
    assert np.allclose(o.linear, R.T @ np.asarray(sols[-1]["velocity"]))   # the twist in the body frame
    assert np.all(np.diag(np.asarray(o.twist_cov).reshape(6, 6))[3:] == UNKNOWN)   # no angular rate


def test_the_full_covariance_goes_into_the_pose_covariance_in_ros_order():
    rig = _rig()
    rig = rig.model_copy(update={"estimator": rig.estimator.model_copy(update={"solution_covariance": "full"})})
    logic = NodeLogic(rig, MAPPING, predict=False)
    sol = [d for d in _drive(logic, T0, T0 + 3.0) if d["type"] == "solution"][-1]
    full = np.asarray(sol["covariance"])
    c = np.asarray(logic.odometry(sol).pose_cov).reshape(6, 6)
    assert np.allclose(c[:3, :3], full[3:6, 3:6]) and np.allclose(c[3:, 3:], full[:3, :3])
    assert np.allclose(c[:3, 3:], full[3:6, :3]) and np.allclose(c, c.T)


def test_tf_map_odom_is_the_identity_and_odom_base_the_solution():
    logic = NodeLogic(_rig(), MAPPING, Frames("world", "odo", "body"))
    sol = [d for d in _drive(logic, T0, T0 + 3.0) if d["type"] == "solution"][-1]
    a, b = logic.transforms(sol)
    assert (a.parent, a.child, b.parent, b.child) == ("world", "odo", "odo", "body")
    assert a.t == b.t == sol["t"] and a.translation == (0, 0, 0) and a.quaternion_xyzw == (0, 0, 0, 1)
    assert b.translation == tuple(sol["position"]) and b.quaternion_xyzw == tuple(sol["quaternion_xyzw"])


def test_the_tick_updates_while_the_sensors_are_silent():
    logic = NodeLogic(_rig(), MAPPING, predict=False)
    assert logic.tick(T0 + 5.0) == []   # nothing received yet: no clock to move on
    _drive(logic, T0, T0 + 2.5)
    sols = [d for d in logic.tick(T0 + 4.2) if d["type"] == "solution"]
    assert [d["t_update"] for d in sols] == pytest.approx([T0 + 3.0, T0 + 4.0])


def test_rejections_are_counted_per_sensor_by_reason():
    logic = NodeLogic(_rig(), MAPPING)
    _drive(logic, T0, T0 + 2.0)
    assert logic.message("/fix", "sensor_msgs/Imu", _imu(T0 + 2.0), T0 + 2.0) == []   # a type gps cannot take
    bad = _imu(T0 + 2.01)
    bad.linear_acceleration.x = float("nan")
    logic.message("/imu", "sensor_msgs/Imu", bad, T0 + 2.01)
    rej = logic.rejections()
    assert rej[("gps", "message type sensor_msgs/Imu")] == 1 and rej[("imu", "non-finite value")] == 1
    s = _status(logic, "allsource: sensor imu")
    v = dict(s.values)
    assert s.level == OK and v["refused"] == "1" and v["refused: non-finite value"] == "1"
    assert v["readings"] == "200" and v["plugged in"] == "true"   # readings the estimator was given


def test_plugging_a_sensor_out_and_in():
    logic = NodeLogic(_rig(), MAPPING)
    _drive(logic, T0, T0 + 2.0)
    assert logic.plug("gps", False) == (True, "gps plugged out")
    _drive(logic, T0 + 2.0, T0 + 4.0)
    v = dict(_status(logic, "allsource: sensor gps").values)
    assert v["plugged in"] == "false" and int(v["refused"]) == 2   # its readings refused while out
    assert logic.plug("gps", True) == (True, "gps plugged in")
    assert logic.plug("lidar", True)[0] is False
    _drive(logic, T0 + 4.0, T0 + 6.0)
    assert int(dict(_status(logic, "allsource: sensor gps").values)["refused"]) == 2


def test_set_pose_starts_again_from_the_pose():
    logic = NodeLogic(_rig(), MAPPING, predict=False)
    _drive(logic, T0, T0 + 3.0)
    assert _status(logic, "allsource: estimator").level == OK
    q = Rotation.from_euler("z", 90, degrees=True).as_quat()
    cov = np.diag([4.0, 4.0, 4.0, 0.0, 0.0, 0.01]).ravel()
    assert logic.set_pose(T0 + 10.0, (30.0, -20.0, 0.0), q, cov).startswith("started again at t=110.000")
    assert logic.rig.initial.position_sigma_m == pytest.approx(2.0)
    assert logic.rig.initial.yaw_sigma_deg == pytest.approx(np.degrees(0.1))
    est = _status(logic, "allsource: estimator")
    assert est.level == WARN and dict(est.values)["restarts"] == "1"   # no update since
    sols = [d for d in _drive(logic, T0 + 10.0, T0 + 14.0, at=(30.0, -20.0)) if d["type"] == "solution"]
    assert len(sols) == 3 and np.linalg.norm(np.asarray(sols[-1]["position"][:2]) - [30.0, -20.0]) < 0.5
    yaw = Rotation.from_quat(sols[-1]["quaternion_xyzw"]).as_euler("xyz", degrees=True)[2]
    assert yaw == pytest.approx(90.0, abs=2.0)
    with pytest.raises(ValueError):
        logic.set_pose(T0 + 20.0, (float("nan"), 0.0, 0.0), q, cov)   # refused: the running estimator kept
    assert logic.restarts == 1


def test_with_stamps_on_another_clock_readings_are_taken_in_stamp_order():
    """Stamps on another clock than the node's (a bag's simulation time): the
    readings are taken in stamp order with the stamp as arrival, as `allsource
    run` takes such a bag; one that comes more than reorder_s behind, at the
    last arrival (not refused)."""
    logic = NodeLogic(_rig(), MAPPING, predict=False)
    taken = []
    take = logic.session.take
    logic.session.take = lambda msg, n=None: taken.append(msg.get("reading")) or take(msg, n)
    far = 1e6   # the node's clock is far from the stamps: not one clock
    for k in range(150):
        t = T0 + k / IMU_HZ
        logic.message("/imu", "sensor_msgs/Imu", _imu(t), far + t)
        if k == 110:   # a fix stamped 0.1 s back: within reorder_s
            logic.message("/fix", "geometry_msgs/PoseWithCovarianceStamped", _fix(T0 + 1.0), far + t)
    logic.message("/fix", "geometry_msgs/PoseWithCovarianceStamped", _fix(T0 + 0.5), far + T0 + 1.5)   # 1 s back
    assert logic.conv.arrival_clock["/fix"] == "stamp" and not logic.rejections()
    got = [(m.sensor_id, m.t_valid, m.t_arrival) for m in taken if m is not None]
    fix = [g for g in got if g[0] == "gps"]
    assert fix[0][1] == fix[0][2] == T0 + 1.0   # in stamp order: taken at its stamp
    i = got.index(fix[0])
    assert got[i - 1][1] <= T0 + 1.0 < got[i + 1][1]
    assert fix[1][1] == T0 + 0.5 and fix[1][2] == got[got.index(fix[1]) - 1][2] > T0 + 1.2   # at the last arrival
    assert all(a[2] <= b[2] for a, b in zip(got, got[1:]))   # arrivals never go back
    assert max(g[1] for g in got) <= T0 + 1.49 - logic.reorder_s + 1e-9   # the newest quarter second held


def test_with_stamps_on_another_clock_the_tick_waits_for_a_silence():
    logic = NodeLogic(_rig(), MAPPING, predict=False)
    far = 1e6
    for k in range(250):
        logic.message("/imu", "sensor_msgs/Imu", _imu(T0 + k / IMU_HZ), far + k / IMU_HZ)
    last = far + 249 / IMU_HZ
    assert logic.tick(last + 0.9) == []   # readings may still be queued: no extrapolated clock
    sols = [d for d in logic.tick(last + 1.6) if d["type"] == "solution"]
    assert [d["t_update"] for d in sols] == pytest.approx([T0 + 3.0, T0 + 4.0])


def test_the_command_refuses_a_missing_mapping_before_starting(tmp_path):
    from typer.testing import CliRunner

    from allsource.cli import app
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(STILL_RIG))
    res = CliRunner().invoke(app, ["ros", str(tmp_path / "rig.yaml"), "--map", str(tmp_path / "none.yaml")])
    assert res.exit_code == 2 and "mapping file not found" in res.output


def test_without_rospy_the_error_says_what_to_install(tmp_path, monkeypatch):
    import importlib.util

    from allsource.node import ros1
    if importlib.util.find_spec("rospy") is not None:
        pytest.skip("this Python imports rospy itself")
    monkeypatch.setattr(ros1, "DEBIAN_ROS", tmp_path)   # no Debian packages there either
    with pytest.raises(ImportError, match="apt-get install ros-core python3-rospy"):
        ros1.import_rospy()


def test_with_an_odometry_topic_tf_is_map_odom_from_the_robots_odometry():
    """amcl's way: the robot's odometry publishes odom -> base, the node map -> odom
    such that map -> odom -> base is its estimate."""
    mapping = load_mapping({"topics": {**STILL_MAPPING["topics"], "/odom": {"sensor": "wheel", "type": "odometer"}}})
    rig = dict(STILL_RIG, sensors=STILL_RIG["sensors"] + [{"id": "wheel", "type": "odometer", "rate_hz": 10.0}])
    logic = NodeLogic(parse_rig(rig, "still"), mapping, Frames(odom_topic="/odom"), predict=False)
    with pytest.raises(ValueError, match="not a topic of the mapping"):
        NodeLogic(parse_rig(rig, "still"), mapping, Frames(odom_topic="/wheel"))
    # the odometry's frame: rotated 30 degrees and shifted from the map, the robot still
    q_odom = Rotation.from_euler("z", -30, degrees=True)
    p_odom = q_odom.apply([-5.0, 2.0, 0.0])

    def odom(t):
        return NS(header=_header(t), child_frame_id="base_link",
                  pose=NS(pose=NS(position=NS(x=p_odom[0], y=p_odom[1], z=p_odom[2]),
                                  orientation=NS(**dict(zip("xyzw", q_odom.as_quat())))),
                          covariance=[0.0] * 36),
                  twist=NS(twist=NS(linear=NS(x=0.0, y=0.0, z=0.0), angular=NS(x=0.0, y=0.0, z=0.0)),
                           covariance=[0.0] * 36))
    assert logic.transforms({"t": T0, "position": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 1]}) == []   # no odometry yet
    sols = []
    for k in range(400):
        t = T0 + k / IMU_HZ
        sols += logic.message("/imu", "sensor_msgs/Imu", _imu(t), t)
        if k % 10 == 5:
            sols += logic.message("/odom", "nav_msgs/Odometry", odom(t), t)
        if k % IMU_HZ == 0:
            sols += logic.message("/fix", "geometry_msgs/PoseWithCovarianceStamped", _fix(t), t)
    sol = [d for d in sols if d["type"] == "solution"][-1]
    (tf,) = logic.transforms(sol)
    assert (tf.parent, tf.child, tf.t) == ("map", "odom", sol["t"])
    R_mo = Rotation.from_quat(tf.quaternion_xyzw)
    # map -> odom composed with the odometry's odom -> base is the estimate
    assert np.allclose(R_mo.apply(p_odom) + tf.translation, sol["position"], atol=1e-9)
    R_est = Rotation.from_quat(sol["quaternion_xyzw"])
    assert (R_mo * q_odom * R_est.inv()).magnitude() < 1e-9
    # the odom frame sits where the odometry says: 30 degrees off, the origin at (-5, 2) in odom
    assert np.degrees(R_mo.as_euler("xyz")[2]) == pytest.approx(30.0, abs=2.0)


def test_a_long_update_is_no_silence_of_the_sensors():
    """Stamps on another clock: while the node was busy its sensors' messages
    waited in the queue, so the tick counts the silence from when it was done."""
    logic = NodeLogic(_rig(), MAPPING, predict=False)
    far = 1e6
    for k in range(250):
        logic.message("/imu", "sensor_msgs/Imu", _imu(T0 + k / IMU_HZ), far + k / IMU_HZ)
    last = far + 249 / IMU_HZ
    logic.settled(last + 1.2)   # the last message took 1.2 s
    assert logic.tick(last + 1.5) == []
    assert [d["t_update"] for d in logic.tick(last + 2.3) if d["type"] == "solution"] == pytest.approx(
        [T0 + 3.0, T0 + 4.0])
