"""ROS 1 (.bag) and ROS 2 (.db3 / .mcap) bags -> Measurements, with `rosbags`.

A mapping file (YAML) says which topic feeds which sensor of the rig:

    origin: {lat_deg: 37.72, lon_deg: -122.47, alt_m: 0}   # NavSatFix -> ENU (default: first fix)
    time: header            # t_valid from the message header (default) or `bag` (receive time)
    topics:
      /imu/data:  {sensor: imu, type: imu}
      /gps/fix:   {sensor: gps, type: gps}
      /mag:       {sensor: compass, type: compass, declination_deg: 13.5}
      /pressure:  {sensor: baro, type: barometer}
      /sonar:     {sensor: r1, type: ranging, beacon: [10.0, 0.0, 2.0]}
      /odom:      {sensor: wheel, type: odometer}     # or lidar2d (planar relative pose), gps (position)
      /cmd_twist: {sensor: speed, type: odometer}
      /amcl_pose: {sensor: amcl, type: gps}           # or compass (its yaw), lidar2d

Which messages feed which sensor type, and what each takes from them, is the
type's own bag mapping (`SensorPlugin.ros`, in its module, found through the
sensor registry); a topic entry's keys beyond `sensor` and `type` are the
type's options (a ranging beacon's position, a compass's declination). Body
frame = the message's frame, REP-103 forward-left-up.

Times: t_valid is the header stamp (or the bag's receive time with
`time: bag`); t_arrival is the receive time when both are on one clock
(within `same_clock_s`, and not before the stamp), else t_valid.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from ..api import RosMapping
from ..measurement import Measurement, sort_by_arrival
from ..registry import default_registry
from ..sensors.ros_msgs import pose_of


class BagError(ValueError):
    """A bag or mapping that cannot be converted; the message says why."""


def _ros_types() -> dict[str, RosMapping]:
    return default_registry().ros_types()


def _accepts() -> dict[str, set[str]]:
    """Message type -> the sensor types it can feed."""
    out: dict[str, set[str]] = {}
    for t, r in _ros_types().items():
        for mt in r.messages:
            out.setdefault(mt, set()).add(t)
    return out


class TopicMap(BaseModel):
    """One sensor a topic feeds; keys beyond `sensor` and `type` are the type's
    options (RosMapping.options)."""
    model_config = ConfigDict(extra="allow", allow_inf_nan=False)
    sensor: str = Field(min_length=1)
    type: str
    _options: BaseModel | None = PrivateAttr(None)

    @model_validator(mode="after")
    def _type_and_options(self):
        ros = _ros_types()
        if self.type not in ros:
            raise ValueError(f"sensor type {self.type!r} cannot be read from a bag "
                             f"(types that can: {', '.join(sorted(ros))})")
        extra = dict(self.model_extra or {})
        model = ros[self.type].options
        if model is None:
            if extra:
                raise ValueError(f"a {self.type} sensor takes no options (got {', '.join(sorted(extra))})")
            return self
        try:
            self._options = model.model_validate(extra)
        except ValidationError as e:
            raise ValueError(f"{self.type} options: " + "; ".join(
                f"{'.'.join(map(str, er['loc']))}: {er['msg']}" for er in e.errors())) from None
        return self

    @property
    def options(self) -> BaseModel | None:
        return self._options


class Origin(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    lat_deg: float = Field(ge=-90, le=90)
    lon_deg: float = Field(ge=-180, le=180)
    alt_m: float = 0.0


class BagMapping(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    origin: Origin | None = None
    time: Literal["header", "bag"] = "header"
    same_clock_s: float = Field(10.0, gt=0)
    base_frame: str = Field("base_link", description="the body frame: sensor extrinsics come from "
                            "/tf_static as the transform from it to each message's frame")
    # a topic feeds one sensor, or several (a list: an Odometry's twist as an odometer and
    # its pose as a fix)
    topics: dict[str, TopicMap | list[TopicMap]]

    def feeds(self, topic: str) -> list[TopicMap]:
        tm = self.topics[topic]
        return tm if isinstance(tm, list) else [tm]

    def all(self) -> list[TopicMap]:
        return [tm for t in self.topics for tm in self.feeds(t)]


def load_mapping(src: str | Path | dict) -> BagMapping:
    """A mapping from a YAML file, a YAML string or a dict."""
    if isinstance(src, dict):
        data = src
    else:
        is_text = isinstance(src, str) and ("\n" in src or ":" in src.split("/")[0])
        if is_text:
            text = src
        else:
            if not Path(src).exists():
                raise BagError(f"mapping file not found: {src}")
            text = Path(src).read_text()
        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise BagError(f"mapping is not YAML: {e}") from None
    if not isinstance(data, dict):
        raise BagError("mapping: the top level must be a mapping with a `topics` key")
    try:
        return BagMapping.model_validate(data)
    except ValidationError as e:
        # (a validator's own name in the location says nothing to the user)
        lines = [f"  {'.'.join(str(x) for x in err['loc'] if 'function-' not in str(x))}: {err['msg']}"
                 for err in e.errors()]
        raise BagError("invalid bag mapping:\n" + "\n".join(lines)) from None


@dataclass
class BagResult:
    measurements: list[Measurement]
    counts: Counter = field(default_factory=Counter)       # sensor id -> readings made
    rejections: Counter = field(default_factory=Counter)   # (topic, reason) -> count
    topics: dict[str, str] = field(default_factory=dict)   # topic -> message type in the bag
    origin: Origin | None = None
    arrival_clock: dict[str, str] = field(default_factory=dict)  # topic -> "bag" | "stamp"
    frames: dict[str, str] = field(default_factory=dict)       # sensor id -> its messages' frame
    static_tf: dict[str, tuple] = field(default_factory=dict)  # child frame -> (parent, translation, quat xyzw)


def stamp_of(msg) -> float | None:
    """A message's header stamp in seconds (None: it has no header)."""
    h = getattr(msg, "header", None)
    if h is None:
        return None
    st = h.stamp
    if hasattr(st, "secs"):   # a ROS 1 message of rospy (rosbags' and ROS 2's: sec, nanosec)
        return float(st.secs) + 1e-9 * float(st.nsecs)
    return float(st.sec) + 1e-9 * float(st.nanosec)


class _TopicContext:
    """The RosContext of one mapped topic and sensor."""

    def __init__(self, converter: "MessageConverter", options: BaseModel | None):
        self._converter = converter
        self.options = options
        self.memory: dict = {}

    def local(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        return self._converter.local(lat_deg, lon_deg, alt_m)


def ros2_name(msgtype: str) -> str:
    """A message type as the sensor types' mappings name it: "sensor_msgs/msg/Imu"
    (ROS 1 and rospy say "sensor_msgs/Imu")."""
    pkg, _, name = msgtype.rpartition("/")
    return msgtype if pkg.endswith("/msg") or not pkg else f"{pkg}/msg/{name}"


class MessageConverter:
    """The messages of a mapping's topics -> Measurements, one message at a
    time, by each sensor type's own bag mapping: what read_bag does for each
    message of a bag, and a live node for each message it receives."""

    def __init__(self, mapping: BagMapping):
        self.mapping = mapping
        self.origin = mapping.origin
        self._ros = _ros_types()
        self._accepts = _accepts()
        self._contexts: dict[str, _TopicContext] = {}
        self.arrival_clock: dict[str, str] = {}   # topic -> "bag" | "stamp": the clock t_arrival came from
        self.frames: dict[str, str] = {}          # sensor id -> its messages' frame

    def refuses(self, topic: str, msgtype: str) -> str | None:
        """Why the topic's message type cannot feed its sensors, or None when it can."""
        mt = ros2_name(msgtype)
        if mt not in self._accepts:
            return (f"{topic}: message type {mt} is not supported "
                    f"(supported: {', '.join(sorted(self._accepts))})")
        for tm in self.mapping.feeds(topic):
            if tm.type not in self._accepts[mt]:
                return (f"{topic}: a {mt} cannot feed a {tm.type} sensor "
                        f"(it can feed {', '.join(sorted(self._accepts[mt]))})")
        return None

    def message(self, topic: str, msgtype: str, msg,
                t_receive: float) -> tuple[list[Measurement], list[tuple[str, str]]]:
        """The readings one message of a mapped topic makes, received at
        t_receive (the bag's receive time, or a node's clock), and the
        (sensor id, reason) of each reading it could not make."""
        m = self.mapping
        stamp = stamp_of(msg)
        t_valid = t_receive if (m.time == "bag" or stamp is None or stamp == 0.0) else stamp
        same_clock = 0.0 <= t_receive - t_valid <= m.same_clock_s
        t_arr = t_receive if same_clock else t_valid
        self.arrival_clock.setdefault(topic, "bag" if same_clock else "stamp")
        frame = getattr(msg, "child_frame_id", "") or getattr(getattr(msg, "header", None), "frame_id", "")
        mt = ros2_name(msgtype)
        readings, refused = [], []
        for tm in m.feeds(topic):
            self.frames.setdefault(tm.sensor, frame)
            out = self._convert(topic + "#" + tm.sensor, mt, msg, t_valid, tm)
            if isinstance(out, str):
                refused.append((tm.sensor, out))
                continue
            value, cov = out
            v = np.asarray(value, float)
            if not np.all(np.isfinite(v)):
                refused.append((tm.sensor, "non-finite value"))
                continue
            readings.append(Measurement.make(tm.sensor, t_valid, v, t_arrival=t_arr, covariance=cov))
        return readings, refused

    def local(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        import pymap3d as pm
        if self.origin is None:
            self.origin = Origin(lat_deg=lat_deg, lon_deg=lon_deg, alt_m=alt_m)
        o = self.origin
        return np.array(pm.geodetic2enu(lat_deg, lon_deg, alt_m, o.lat_deg, o.lon_deg, o.alt_m), float)

    def _convert(self, topic: str, msgtype: str, msg, t: float, tm: TopicMap):
        """(value, covariance) or a rejection reason string, by the type's own mapping."""
        ctx = self._contexts.get(topic)
        if ctx is None:
            ctx = self._contexts[topic] = _TopicContext(self, tm.options)
        return self._ros[tm.type].convert(msgtype, msg, t, ctx)


def read_bag(path: str | Path | list, mapping: str | Path | dict | BagMapping) -> BagResult:
    """Convert the mapped topics of a ROS 1 or ROS 2 bag into Measurements
    (sorted by arrival). Unmapped topics are ignored; mapped topics missing
    from the bag, or of a message type the sensor cannot take, are errors."""
    from rosbags.highlevel import AnyReader

    m = mapping if isinstance(mapping, BagMapping) else load_mapping(mapping)
    paths = [Path(p) for p in (path if isinstance(path, list) else [path])]
    for p in paths:
        if not p.exists():
            raise BagError(f"bag not found: {p}")
    res = BagResult([])
    conv = MessageConverter(m)
    try:
        reader_cm = AnyReader(paths)
        reader = reader_cm.__enter__()
    except Exception as e:  # rosbags raises its own types for unreadable files
        raise BagError(f"cannot open {', '.join(map(str, paths))}: {type(e).__name__}: {e}") from None
    try:
        in_bag = {c.topic: c.msgtype for c in reader.connections}
        res.topics = dict(in_bag)
        missing = [t for t in m.topics if t not in in_bag]
        if missing:
            raise BagError(f"topics {missing} not in the bag (it has {sorted(in_bag)})")
        for topic in m.topics:
            problem = conv.refuses(topic, in_bag[topic])
            if problem:
                raise BagError(problem)
        tf_conns = [c for c in reader.connections if c.topic == "/tf_static"]
        # (an empty connection list would mean every connection to rosbags)
        for conn, _, raw in (reader.messages(connections=tf_conns) if tf_conns else ()):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception:   # an unreadable /tf_static costs the extrinsics only
                continue
            for tr in getattr(msg, "transforms", ()):
                tt, q = tr.transform.translation, tr.transform.rotation
                res.static_tf[tr.child_frame_id] = (tr.header.frame_id, (tt.x, tt.y, tt.z), (q.x, q.y, q.z, q.w))
        conns = [c for c in reader.connections if c.topic in m.topics]
        for conn, t_bag_ns, raw in reader.messages(connections=conns):
            topic = conn.topic
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as e:
                res.rejections[(topic, f"undecodable: {type(e).__name__}")] += 1
                continue
            readings, refused = conv.message(topic, conn.msgtype, msg, t_bag_ns * 1e-9)
            for _, reason in refused:
                res.rejections[(topic, reason)] += 1
            for x in readings:
                res.measurements.append(x)
                res.counts[x.sensor_id] += 1
    finally:
        reader_cm.__exit__(None, None, None)
    res.measurements = sort_by_arrival(res.measurements)
    res.origin = conv.origin
    res.arrival_clock, res.frames = conv.arrival_clock, conv.frames
    return res


def read_poses(path: str | Path, topic: str, use_bag_time: bool = False):
    """A pose topic (PoseStamped, PoseWithCovarianceStamped, Odometry) as a
    trajectory (t, p (N,3), R (N,3,3)), e.g. a ground-truth topic."""
    from rosbags.highlevel import AnyReader
    from scipy.spatial.transform import Rotation
    p = Path(path)
    if not p.exists():
        raise BagError(f"bag not found: {p}")
    ts, ps, qs = [], [], []
    with AnyReader([p]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        if not conns:
            raise BagError(f"topic {topic!r} not in {p} (it has {sorted({c.topic for c in reader.connections})})")
        for conn, t_bag_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            try:
                pos, q, _ = pose_of(msg, conn.msgtype)
            except ValueError as e:
                raise BagError(f"{topic}: {e}") from None
            st = stamp_of(msg)
            ts.append(t_bag_ns * 1e-9 if use_bag_time or not st else st)
            ps.append((pos.x, pos.y, pos.z))
            qs.append((q.x, q.y, q.z, q.w))
    t = np.asarray(ts)
    order = np.argsort(t, kind="stable")
    return t[order], np.asarray(ps)[order], Rotation.from_quat(np.asarray(qs)[order]).as_matrix()


def rig_for(result: BagResult, mapping: BagMapping | dict | str | Path, name: str = "rosbag"):
    """A starting rig for the converted sensors: type-default noise, the rate
    measured from the readings, the origin of the fixes."""
    from ..rig import parse_rig
    m = mapping if isinstance(mapping, BagMapping) else load_mapping(mapping)
    by_sensor: dict[str, list[float]] = {}
    for meas in result.measurements:
        by_sensor.setdefault(meas.sensor_id, []).append(meas.t_valid)
    sensors, seen = [], set()
    for tm in m.all():
        if tm.sensor in seen:
            continue
        seen.add(tm.sensor)
        ts = np.asarray(by_sensor.get(tm.sensor, []))
        rate = (len(ts) - 1) / float(ts[-1] - ts[0]) if len(ts) > 1 and ts[-1] > ts[0] else 1.0
        cfg = {"id": tm.sensor, "type": tm.type, "rate_hz": rate}
        ext = _extrinsic(result.static_tf, m.base_frame, result.frames.get(tm.sensor, ""))
        if ext is not None:
            cfg["extrinsic"] = ext
        sensors.append(cfg)
    t0 = min((x.t_valid for x in result.measurements), default=0.0)
    data = {"name": name, "initial": {"t": t0}, "sensors": sensors}
    if result.origin is not None:
        data["origin"] = result.origin.model_dump()
    return parse_rig(data, name)


def bag_info(path: str | Path) -> dict:
    """Topics of a ROS 1 or ROS 2 bag: type, message count, rate and time span
    (bag receive times), for writing a topic mapping."""
    from rosbags.highlevel import AnyReader

    p = Path(path)
    if not p.exists():
        raise BagError(f"bag not found: {p}")
    try:
        with AnyReader([p]) as reader:
            t0, t1 = reader.start_time * 1e-9, reader.end_time * 1e-9
            topics = {}
            for c in reader.connections:
                d = topics.setdefault(c.topic, {"type": c.msgtype, "count": 0, "first_s": None, "last_s": None})
                d["count"] += c.msgcount
            for c, t, _ in reader.messages():
                d = topics[c.topic]
                ts = t * 1e-9
                d["first_s"] = ts if d["first_s"] is None else min(d["first_s"], ts)
                d["last_s"] = ts if d["last_s"] is None else max(d["last_s"], ts)
    except BagError:
        raise
    except Exception as e:  # rosbags raises its own types for unreadable files
        raise BagError(f"cannot open {p}: {type(e).__name__}: {e}") from None
    accepts = _accepts()
    for d in topics.values():
        span = (d["last_s"] - d["first_s"]) if d["count"] > 1 else 0.0
        d["rate_hz"] = (d["count"] - 1) / span if span > 0 else None
        d["supported"] = d["type"] in accepts
    return {"path": str(p), "start_s": t0, "end_s": t1, "duration_s": t1 - t0, "topics": topics}


def convert(path: str | Path, mapping, truth_topic: str | None = None, name: str = "rosbag"):
    """A bag as (measurements, rig, truth or None). The initial state comes from
    the truth topic's first pose when one is named (position and heading), else
    from the first position fix with a loose heading (180 deg): the rig does not
    pin the robot at the origin facing east."""
    from ..rig import parse_rig
    res = read_bag(path, mapping)
    rig = rig_for(res, mapping, name)
    data = rig.model_dump(mode="json")
    ini = data["initial"]
    truth = None
    if truth_topic is not None:
        t, p, R = read_poses(path, truth_topic)
        if len(t) == 0:
            raise BagError(f"{truth_topic}: no poses")
        truth = (t, p, R)
        i = int(np.searchsorted(t, ini["t"]))
        i = min(i, len(t) - 1)
        from scipy.spatial.transform import Rotation
        ini["position"] = [float(x) for x in p[i]]
        ini["rpy_deg"] = [float(x) for x in Rotation.from_matrix(R[i]).as_euler("xyz", degrees=True)]
        ini["t"] = float(max(ini["t"], t[i]))
    else:
        m = load_mapping(mapping) if not isinstance(mapping, BagMapping) else mapping
        ros = _ros_types()
        fixes = {tm.sensor for tm in m.all() if ros[tm.type].starts_position}
        first = next((x for x in res.measurements if x.sensor_id in fixes), None)
        if first is not None:
            ini["position"] = [float(x) for x in first.value[:3]]
        ini["yaw_sigma_deg"] = 180.0
    res.measurements = [x for x in res.measurements if x.t_valid >= ini["t"]]
    return res, parse_rig(data, name), truth


def mapping_template(path: str | Path) -> str:
    """A topic mapping YAML for a bag: each readable topic with the sensor type its
    message most likely feeds (the alternatives in a comment), to edit."""
    info = bag_info(path)
    ros, accepts = _ros_types(), _accepts()
    lines = ["# allsource bag mapping (docs/datasets.md): keep the topics you want, check each type",
             "time: header        # header: the message stamps; bag: the bag's receive times", "topics:"]
    for topic, d in sorted(info["topics"].items()):
        if not d["supported"]:
            lines.append(f"  # {topic}: {d['type']} is not read")
            continue
        sid = topic.strip("/").replace("/", "_") or "sensor"
        can = sorted(accepts[d["type"]])
        kind = next((t for t in can if d["type"] in ros[t].suggested), can[0])
        extra = f", {ros[kind].template_keys}" if ros[kind].template_keys else ""
        alt = ", ".join(t for t in can if t != kind)
        rate = f"{d['rate_hz']:.1f} Hz" if d["rate_hz"] else "one message"
        lines.append(f"  {topic}: {{sensor: {sid}, type: {kind}{extra}}}   # {d['type']}, {d['count']} "
                     f"messages, {rate}" + (f"; also: {alt}" if alt else ""))
    return "\n".join(lines) + "\n"


def _extrinsic(tf: dict, base: str, frame: str) -> dict | None:
    """The rig extrinsic (translation, rpy_deg) of `frame` in `base` from the static
    transforms, or None when /tf_static has no chain from it to base."""
    from scipy.spatial.transform import Rotation
    if not frame or frame == base or not tf:
        return None
    R, t = np.eye(3), np.zeros(3)
    cur, seen = frame, set()
    while cur != base:   # walk up to base, composing parent <- child
        if cur not in tf or cur in seen:
            return None
        seen.add(cur)
        parent, tr, q = tf[cur]
        Rp = Rotation.from_quat(q).as_matrix()
        R, t = Rp @ R, Rp @ t + np.asarray(tr, float)
        cur = parent
    rpy = Rotation.from_matrix(R).as_euler("xyz", degrees=True)
    return {"translation": [float(x) for x in t], "rpy_deg": [float(x) for x in rpy]}
