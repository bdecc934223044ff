"""`allsource ros` against a real ROS 1 master: roscore, the node, the
TurtleBot bag (converted to ROS 1 with rosbags) played by `rosbag play` at
four times its real rate, and `rosbag record` of what the node publishes. The node's
odometry must match `allsource run` on the same bag and rig, its TF tree be
map -> odom -> base_link with increasing stamps, its diagnostics count the
rejections, and its services act; and with an IMU published live, a
prediction at each IMU reading. Needs Debian's ROS 1 (ros-core, python3-rospy
and the message packages: .ci/run installs them), the bag test the real data
folder; each skips with the reason otherwise."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import xmlrpc.client
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

pytest.importorskip("rosbags")

from allsource.evaluation.metrics import Reference, error_stats  # noqa: E402
from allsource.trajectory_io import read_solutions, read_tum  # noqa: E402

pytestmark = pytest.mark.slow
ALLSOURCE = [sys.executable, "-m", "allsource.cli"]
ROS_TOOLS = ("roscore", "rosbag", "rosservice", "rostopic")
# a limit on the odometer's turn rate the TurtleBot passes now and then (its fastest turn
# is 0.98 rad/s): readings refused the same way by `run` and by the node, for the count
MAX_RATE_RADPS = 0.95
# the bag is played this many times faster than recorded (the node keeps up with far more;
# its subscriptions queue without limit, so a slow moment delays, never drops, a reading)
PLAY_RATE = 4


def _ros_missing() -> str | None:
    missing = [t for t in ROS_TOOLS if shutil.which(t) is None]
    if missing:
        return f"ROS 1 tools {missing} not installed (Debian: apt-get install ros-core python3-rosbag)"
    r = subprocess.run([sys.executable, "-c", "from allsource.node.ros1 import import_rospy; import_rospy()"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        return f"rospy cannot be imported: {r.stderr.strip().splitlines()[-1]}"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(p: subprocess.Popen, sig=signal.SIGINT, timeout=20) -> None:
    """Stop a process started in a session of its own, with its children, and wait
    for all of them (`rosbag record` closes its bag in a child after the script exits)."""
    if p.poll() is None:
        os.killpg(p.pid, sig)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    end = time.monotonic() + timeout
    while _group_running(p.pid) and time.monotonic() < end:
        time.sleep(0.05)
    if _group_running(p.pid):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)


def _group_running(pgid: int) -> bool:
    """A process of the group that is not a zombie (a zombie may wait long for its reaper)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def _stop_node_then_recorder(procs: list[subprocess.Popen]) -> None:
    """The node first, so that nothing it publishes is in flight when the recorder
    stops (its wall-clock tick can publish an update at any moment), then the rest."""
    _stop(procs[0])
    if len(procs) > 1:
        time.sleep(1.0)   # the node's last messages reach the recorder
    for p in procs[1:]:
        _stop(p)


def _wait(what: str, ok, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            if ok():
                return
        except (OSError, xmlrpc.client.Error):
            pass
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


def _recording(master, topics) -> bool:
    """rosbag record subscribed to every topic (it subscribes one by one: a topic it
    reaches late would miss the first messages)."""
    subscribed = {t for t, nodes in master.getSystemState("/test")[2][1] if any("record" in n for n in nodes)}
    return subscribed >= set(topics)


def _stamp(h) -> float:
    return h.stamp.sec + 1e-9 * h.stamp.nanosec


def _values(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


def _xyz(v) -> np.ndarray:
    return np.array([v.x, v.y, v.z])


def _quat(q) -> np.ndarray:
    return np.array([q.x, q.y, q.z, q.w])


@pytest.fixture
def ros_env(tmp_path):
    why = _ros_missing()
    if why:
        pytest.skip(why)
    port = _free_port()
    env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_HOME=str(tmp_path / "ros"),
               ROS_LOG_DIR=str(tmp_path / "ros" / "log"), PYTHONUNBUFFERED="1")
    log = open(tmp_path / "roscore.log", "w")
    core = subprocess.Popen(["nice", "roscore", "-p", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    master = xmlrpc.client.ServerProxy(env["ROS_MASTER_URI"])
    try:
        _wait("roscore", lambda: master.getSystemState("/test")[0] == 1 and core.poll() is None)
        yield env, master
    finally:
        _stop(core)
        log.close()


def _turtlebot_case(shared_data, d: Path) -> dict:
    """The TurtleBot bag as ROS 1, the template mapping, the converted rig (the
    odometer's turn-rate limit lowered) and `allsource run`'s results."""
    from rosbags.convert import convert
    from rosbags.typesys import Stores, get_typestore

    from allsource.ros.bags import mapping_template
    bag = d / "turtlebot.bag"
    convert(srcs=[shared_data / "rosbags" / "nav2_turtlebot.mcap"], dst=bag, dst_storage="sqlite3",
            dst_version=None, compress=None, compress_mode="file",
            default_typestore=get_typestore(Stores.ROS2_HUMBLE), typestore=get_typestore(Stores.ROS1_NOETIC),
            exclude_topics=[], include_topics=["/odom", "/amcl_pose"], exclude_msgtypes=[], include_msgtypes=[])
    (d / "map.yaml").write_text(mapping_template(bag))
    r = subprocess.run(ALLSOURCE + ["bag", "convert", str(bag), "--map", str(d / "map.yaml"), "--truth-topic",
                                    "/amcl_pose", "--out", str(d / "bag")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rig = yaml.safe_load((d / "bag" / "rig.yaml").read_text())
    odom = next(s for s in rig["sensors"] if s["id"] == "odom")
    assert odom["type"] == "planar_odometer"
    odom["noise"] = {"max_rate_radps": MAX_RATE_RADPS}
    (d / "rig.yaml").write_text(yaml.safe_dump(rig))
    r = subprocess.run(["nice"] + ALLSOURCE + ["run", str(d / "rig.yaml"), str(d / "bag" / "measurements.parquet"),
                                               "--out", str(d / "run")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    import json
    per_sensor = json.loads((d / "run" / "run.json").read_text())["per_sensor"]
    return {"bag": bag, "rejected": {k: sum(v["rejected"].values()) for k, v in per_sensor.items()}}


def _recorded(path: Path) -> dict:
    from rosbags.highlevel import AnyReader
    out = {"odometry": [], "tf": [], "diagnostics": [], "odom": []}
    with AnyReader([path]) as r:
        for c, _, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            out[c.topic.rsplit("/", 1)[-1]].append(m)
    return out


@pytest.mark.needs_data("rosbags/nav2_turtlebot.mcap")
def test_the_node_on_the_turtlebot_bag_matches_run(shared_data, ros_env, tmp_path):
    env, master = ros_env
    case = _turtlebot_case(shared_data, tmp_path)
    assert case["rejected"]["odom"] > 0, case   # the limit refuses some readings, for the count below

    node_log = open(tmp_path / "node.log", "w")
    node = subprocess.Popen(["nice"] + ALLSOURCE + ["ros", str(tmp_path / "rig.yaml"), "--map",
                                                    str(tmp_path / "map.yaml"), "--odom-topic", "/odom"],
                            env=env, stdout=node_log, stderr=subprocess.STDOUT, start_new_session=True)
    procs = [node]
    try:
        _wait("the node's services", lambda: master.lookupService("/test", "/allsource/plug/odom")[0] == 1
              and node.poll() is None, timeout=120)
        topics = ["/allsource/odometry", "/tf", "/diagnostics", "/odom"]
        rec = subprocess.Popen(["rosbag", "record", "-O", str(tmp_path / "out.bag"), *topics], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(rec)
        _wait("rosbag record", lambda: _recording(master, topics))
        play = subprocess.run(["rosbag", "play", "-q", "-r", str(PLAY_RATE), str(case["bag"])], env=env, capture_output=True,
                              text=True, timeout=300)
        assert play.returncode == 0, play.stderr
        time.sleep(2.0)   # the updates due at the bag's end
        r = subprocess.run(["rosservice", "call", "/allsource/plug/odom", "data: false"], env=env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "success: True" in r.stdout and "odom plugged out" in r.stdout, r
        r = subprocess.run(["rosservice", "call", "/allsource/plug/nope", "data: true"], env=env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode != 0   # no such service: one per sensor of the rig
        r = subprocess.run(["rostopic", "pub", "-1", "/allsource/set_pose", "geometry_msgs/PoseWithCovarianceStamped",
                            "{header: {stamp: {secs: 2000}}, pose: {pose: {position: {x: 1.0, y: 2.0}, "
                            "orientation: {w: 1.0}}}}"], env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r
        time.sleep(2.5)   # a diagnostics message after both
    finally:
        _stop_node_then_recorder(procs)
        node_log.close()
    got = _recorded(tmp_path / "out.bag")

    # odometry: against amcl as `allsource run` is, within 2 %; the same updates within centimetres
    tt, pt, Rt = read_tum(tmp_path / "bag" / "truth.tum")
    ref = Reference(tt, pt, Rt)
    odo = [m for m in got["odometry"] if _stamp(m.header) <= tt[-1]]
    t = np.array([_stamp(m.header) for m in odo])
    p = np.array([(m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.position.z) for m in odo])
    tr, pr, Rr, Cr = read_solutions(tmp_path / "run" / "solutions.txt")
    rms_node, rms_run = error_stats(t, p, ref).rms_m, error_stats(tr, pr, ref).rms_m
    print(f"online RMS against amcl: node {rms_node:.4f} m over {len(t)} updates, "
          f"run {rms_run:.4f} m over {len(tr)}")
    assert abs(rms_node - rms_run) <= 0.02 * rms_run, (rms_node, rms_run)
    assert len(t) >= 0.9 * len(tr)
    common, i_node, i_run = np.intersect1d(np.round(t, 6), np.round(tr, 6), return_indices=True)
    assert len(common) >= 0.8 * len(tr)
    assert np.abs(p[i_node] - pr[i_run]).max() < 0.05
    assert all(m.header.frame_id == "map" and m.child_frame_id == "base_link" for m in odo)

    # TF over the robot's odometry (--odom-topic /odom): map -> odom at each update, stamps
    # increasing, and map -> odom -> the odometry's base (the /odom message played nearest
    # in time) the published pose
    odom_t = np.array([_stamp(m.header) for m in got["odom"]])
    assert {(m.header.frame_id, m.child_frame_id) for m in got["odom"]} == {("odom", "base_link")}
    # (an update with no odometry message after its time, as at the bag's end, has no map -> odom;
    # one at either edge of the odometry may lack it)
    by_stamp = {_stamp(m.header): m for m in got["odometry"]}
    inside = sum(odom_t[0] <= t <= odom_t[-1] for t in by_stamp)
    assert inside - 2 <= len(got["tf"]) <= inside and len(got["tf"]) >= 0.9 * len(tr)
    last, worst, in_gap = -np.inf, 0.0, 0
    for tf in got["tf"]:
        (a,) = tf.transforms
        assert (a.header.frame_id, a.child_frame_id) == ("map", "odom")
        ta = _stamp(a.header)
        od = by_stamp[ta]
        assert ta > last
        last = ta
        i = int(np.argmin(np.abs(odom_t - ta)))
        if abs(odom_t[i] - ta) >= 0.03:   # the bag's /odom pauses 1.76 s at 969.6 s: interpolated across
            in_gap += 1
            continue
        o = got["odom"][i].pose.pose
        R_mo = Rotation.from_quat(_quat(a.transform.rotation))
        pos = R_mo.apply(_xyz(o.position)) + _xyz(a.transform.translation)
        worst = max(worst, float(np.linalg.norm(pos - _xyz(od.pose.pose.position))))
    assert worst < 0.02 and in_gap <= 2, (worst, in_gap)   # the odometry's motion between samples (0.5 m/s, 27 Hz)

    # diagnostics: the rejections per sensor as `run` counts them, the integrity flag, the
    # latency; then the plug-out and the set_pose
    def status(arr, name):
        return next(s for s in arr.status if s.name == name)
    before = [a for a in got["diagnostics"] if _values(status(a, "allsource: sensor odom"))["plugged in"] == "true"]
    v_odom = _values(status(before[-1], "allsource: sensor odom"))
    v_amcl = _values(status(before[-1], "allsource: sensor amcl_pose"))
    assert int(v_odom["refused"]) == case["rejected"]["odom"], (v_odom, case)
    assert int(v_amcl["refused"]) == case["rejected"]["amcl_pose"]
    assert int(v_odom["readings"]) == 2639 and int(v_amcl["readings"]) == 135
    est = _values(status(before[-1], "allsource: estimator"))
    print(f"refused: odom {v_odom['refused']} (run {case['rejected']['odom']}); update latency "
          f"{est['update latency s']} s, max {est['max update latency s']} s; positions on {len(common)} "
          f"common updates within {np.abs(p[i_node] - pr[i_run]).max():.4f} m")
    assert est["health"] == "ok" and status(before[-1], "allsource: estimator").level == 0
    assert int(est["updates"]) >= len(t) and 0 < float(est["update latency s"]) <= float(est["max update latency s"])
    final = got["diagnostics"][-1]
    assert _values(status(final, "allsource: sensor odom"))["plugged in"] == "false"
    assert _values(status(final, "allsource: estimator"))["restarts"] == "1"


FEEDER = """
import sys, time
from allsource.node.ros1 import import_rospy
rospy = import_rospy()
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import Imu
rospy.init_node("feeder")
imu = rospy.Publisher("/imu", Imu, queue_size=1000)
fix = rospy.Publisher("/fix", PoseWithCovarianceStamped, queue_size=100)
start = rospy.Publisher("/allsource/set_pose", PoseWithCovarianceStamped, queue_size=1, latch=True)
while min(imu.get_num_connections(), fix.get_num_connections(), start.get_num_connections()) == 0:
    time.sleep(0.05)
def pose(t):
    m = PoseWithCovarianceStamped()
    m.header.stamp, m.header.frame_id = t, "map"
    m.pose.pose.position.x, m.pose.pose.position.y, m.pose.pose.orientation.w = 3.0, 4.0, 1.0
    m.pose.covariance = [0.25 if i in (0, 7, 14) else 0.0 for i in range(36)]
    return m
start.publish(pose(rospy.Time.now()))
time.sleep(1.0)
rate = rospy.Rate(100)
for k in range(int(sys.argv[1])):
    m = Imu()
    m.header.stamp, m.header.frame_id = rospy.Time.now(), "base_link"
    m.linear_acceleration.z = 9.81
    imu.publish(m)
    if k % 100 == 0:
        fix.publish(pose(m.header.stamp))
    rate.sleep()
time.sleep(2.0)
"""


def test_the_node_predicts_at_each_imu_reading(ros_env, tmp_path):
    """A robot standing still, IMU at 100 Hz and a pose fix a second published
    live (stamps on the node's clock) after a ~set_pose: ~prediction at each IMU
    reading's stamp once the first update solved, ~odometry each second."""
    env, master = ros_env
    from test_node_logic import STILL_MAPPING, STILL_RIG
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(STILL_RIG))   # its initial state: the set_pose's
    (tmp_path / "map.yaml").write_text(yaml.safe_dump(STILL_MAPPING))
    node_log = open(tmp_path / "node.log", "w")
    node = subprocess.Popen(["nice"] + ALLSOURCE + ["ros", str(tmp_path / "rig.yaml"), "--map",
                                                    str(tmp_path / "map.yaml")],
                            env=env, stdout=node_log, stderr=subprocess.STDOUT, start_new_session=True)
    procs = [node]
    n_imu = 600
    try:
        _wait("the node's services", lambda: master.lookupService("/test", "/allsource/plug/imu")[0] == 1
              and node.poll() is None, timeout=120)
        topics = ["/allsource/odometry", "/allsource/prediction", "/imu", "/diagnostics", "/tf"]
        rec = subprocess.Popen(["rosbag", "record", "-O", str(tmp_path / "out.bag"), *topics], env=env,
                               stdout=subprocess.DEVNULL,
                               stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(rec)
        _wait("rosbag record", lambda: _recording(master, topics))
        feed = subprocess.run([sys.executable, "-c", FEEDER, str(n_imu)], env=env, capture_output=True, text=True,
                              timeout=120)
        assert feed.returncode == 0, feed.stderr
    finally:
        _stop_node_then_recorder(procs)
        node_log.close()
    from rosbags.highlevel import AnyReader
    got: dict[str, list] = {}
    with AnyReader([tmp_path / "out.bag"]) as r:
        for c, _, raw in r.messages():
            got.setdefault(c.topic, []).append(r.deserialize(raw, c.msgtype))
    imu_t = np.array([_stamp(m.header) for m in got["/imu"]])
    pred = got["/allsource/prediction"]
    pred_t = np.array([_stamp(m.header) for m in pred])
    odo = got["/allsource/odometry"]
    assert len(imu_t) == n_imu and len(odo) >= 4
    first = _stamp(odo[0].header)
    after = imu_t[imu_t > first + 0.05]
    # one prediction per IMU reading after the first solved state, at its stamp
    print(f"{len(pred)} predictions for {len(after)} IMU readings after the first update, {len(odo)} updates")
    assert len(pred) >= len(after) and np.all(np.diff(pred_t) > 0)
    assert np.abs(pred_t[:, None] - imu_t[None, :]).min(axis=1).max() < 1e-6
    pos = np.array([(m.pose.pose.position.x, m.pose.pose.position.y) for m in pred + odo])
    assert np.abs(pos - [3.0, 4.0]).max() < 0.5   # standing where set_pose and the fixes say
    # TF without an odometry of the robot's: map -> odom the identity, odom -> base_link the
    # published pose, at each update's stamp, increasing
    assert len(got["/tf"]) == len(odo)
    last = -np.inf
    for tf, od in zip(got["/tf"], odo):
        (a, b) = tf.transforms
        assert (a.header.frame_id, a.child_frame_id, b.header.frame_id, b.child_frame_id) == (
            "map", "odom", "odom", "base_link")
        ta = _stamp(a.header)
        assert ta == _stamp(b.header) == _stamp(od.header) and ta > last
        last = ta
        assert np.all(_xyz(a.transform.translation) == 0) and np.all(_quat(a.transform.rotation) == [0, 0, 0, 1])
        assert np.allclose(_xyz(b.transform.translation), _xyz(od.pose.pose.position), atol=1e-9)
        assert np.allclose(_quat(b.transform.rotation), _quat(od.pose.pose.orientation), atol=1e-9)
    final = {s.name: _values(s) for s in got["/diagnostics"][-1].status}
    assert final["allsource: estimator"]["restarts"] == "1" and final["allsource: estimator"]["health"] == "ok"
    assert final["allsource: sensor imu"]["readings"] == str(n_imu)
    assert final["allsource: sensor imu"]["refused"] == "0"
