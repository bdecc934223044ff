"""`allsource ros`: the node on ROS 1 (rospy), a thin layer over NodeLogic.

Subscribes to the mapping's topics (any message type: the type comes with
each connection and the sensor type's bag mapping converts it), publishes
`~odometry` (nav_msgs/Odometry) at each update, `~prediction` at each IMU
reading, TF (map -> odom -> base, or map -> odom over the robot's own
odometry), `/diagnostics` once a second and after each
service call; `~set_pose` (geometry_msgs/PoseWithCovarianceStamped) starts
the estimator again from a pose, `~plug/<sensor>` (std_srvs/SetBool) plugs a
sensor in (true) or out (false). docs/ros.md has the whole interface.
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path

from .logic import REORDER_S, Frames, NodeLogic

DEBIAN_ROS = Path("/usr/lib/python3/dist-packages")


def import_rospy():
    """rospy, from Debian's packages when this interpreter has none of its own:
    python3-rospy installs for the system Python only, and its modules are pure
    Python, so another interpreter of the same Python 3 can import them. The
    folder goes last on sys.path, so it shadows none of this environment's
    packages."""
    try:
        import rospy
    except ImportError:
        if not (DEBIAN_ROS / "rospy").is_dir():
            raise ImportError("rospy not found: install ROS 1 (Debian: apt-get install ros-core python3-rospy "
                              "python3-nav-msgs python3-tf2-msgs python3-diagnostic-msgs python3-std-srvs)") from None
        sys.path.append(str(DEBIAN_ROS))
        import rospy
    return rospy


def run(rig, mapping, frames: Frames | None = None, name: str = "allsource", predict: bool = True,
        reorder_s: float = REORDER_S) -> None:
    rospy = import_rospy()
    import roslib.message
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
    from nav_msgs.msg import Odometry
    from std_srvs.srv import SetBool, SetBoolResponse
    from tf2_msgs.msg import TFMessage

    logic = NodeLogic(rig, mapping, frames, predict, rospy.logwarn, reorder_s)   # a bad option stops it here
    rospy.init_node(name)
    lock = threading.Lock()   # rospy calls each subscription and service on a thread of its own
    odom_pub = rospy.Publisher("~odometry", Odometry, queue_size=100)
    pred_pub = rospy.Publisher("~prediction", Odometry, queue_size=1000)
    tf_pub = rospy.Publisher("/tf", TFMessage, queue_size=100)
    diag_pub = rospy.Publisher("/diagnostics", DiagnosticArray, queue_size=10)
    classes: dict[str, type] = {}

    def stamp(t: float):
        return rospy.Time.from_sec(max(t, 0.0))

    def odometry(d: dict) -> Odometry:
        o = logic.odometry(d)
        m = Odometry()
        m.header.stamp, m.header.frame_id, m.child_frame_id = stamp(o.t), o.frame, o.child
        p, q = m.pose.pose.position, m.pose.pose.orientation
        p.x, p.y, p.z = o.position
        q.x, q.y, q.z, q.w = o.quaternion_xyzw
        m.pose.covariance = o.pose_cov
        m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z = o.linear
        m.twist.covariance = o.twist_cov
        return m

    def transforms(d: dict) -> TFMessage:
        out = []
        for tr in logic.transforms(d):
            m = TransformStamped()
            m.header.stamp, m.header.frame_id, m.child_frame_id = stamp(tr.t), tr.parent, tr.child
            a, q = m.transform.translation, m.transform.rotation
            a.x, a.y, a.z = tr.translation
            q.x, q.y, q.z, q.w = tr.quaternion_xyzw
            out.append(m)
        return TFMessage(transforms=out)

    def publish(answers: list[dict]) -> None:
        for d in answers:
            if d["type"] == "solution":
                odom_pub.publish(odometry(d))
                tf = transforms(d)
                if tf.transforms:
                    tf_pub.publish(tf)
            elif d["type"] == "prediction":
                pred_pub.publish(odometry(d))

    def diagnostics() -> None:
        arr = DiagnosticArray()
        arr.header.stamp = rospy.Time.now()
        arr.status = [DiagnosticStatus(level=s.level, name=s.name, message=s.message, hardware_id=name,
                                       values=[KeyValue(k, v) for k, v in s.values])
                      for s in logic.diagnostics()]
        diag_pub.publish(arr)

    def on_message(raw, topic: str) -> None:
        now = rospy.get_time()
        msgtype = raw._connection_header["type"]
        if msgtype not in classes:
            classes[msgtype] = roslib.message.get_message_class(msgtype)   # None: no package installed for it
        try:
            msg = classes[msgtype]().deserialize(raw._buff)
        except Exception as e:  # noqa: BLE001 - no class, or bytes that are not the type: counted
            with lock:
                logic.refuse(topic, f"undecodable {msgtype}: {type(e).__name__}")
            return
        with lock:
            publish(logic.message(topic, msgtype, msg, now))
            logic.settled(rospy.get_time())

    def on_tick(_event) -> None:
        with lock:
            publish(logic.tick(rospy.get_time()))

    def on_diagnostics(_event) -> None:
        with lock:
            diagnostics()

    def on_set_pose(msg) -> None:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        t = msg.header.stamp.to_sec() or logic.est.clock
        with lock:
            try:
                rospy.loginfo(logic.set_pose(t, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w), msg.pose.covariance))
            except ValueError as e:
                rospy.logerr(f"set_pose refused: {e}")
            diagnostics()

    def plug_service(sensor_id: str):
        def handle(req):
            with lock:
                ok, text = logic.plug(sensor_id, bool(req.data))
                diagnostics()
            return SetBoolResponse(success=ok, message=text)
        return handle

    for topic in logic.topics:
        rospy.Subscriber(topic, rospy.AnyMsg, on_message, callback_args=topic, queue_size=None)
    rospy.Subscriber("~set_pose", PoseWithCovarianceStamped, on_set_pose, queue_size=10)
    for sid in logic.sensor_ids:
        rospy.Service(f"~plug/{sid}", SetBool, plug_service(sid))
    rospy.Timer(rospy.Duration(1.0 / logic.est.cfg.output_rate_hz), on_tick)
    rospy.Timer(rospy.Duration(1.0), on_diagnostics)
    rospy.loginfo(f"{name}: {len(logic.topics)} topics in, odometry on {rospy.resolve_name('~odometry')}")
    rospy.spin()
