"""The ROS node's logic, with no ROS library: messages of the mapped topics in
(converted by the bag mapping's own MessageConverter), the live session's
answers out as plain data that a ROS layer turns into its messages
(nav_msgs/Odometry, TF, diagnostic_msgs/DiagnosticArray). One layer per ROS
version sits over it (ros1.py: rospy) and holds no estimation of its own.

Arrival times: a message's arrival is the node's clock when its stamp is on
that clock (the bag mapping's same-clock rule), and the reading is taken at
once. With stamps on another clock (a bag recorded in simulation time) the
node cannot tell when a reading arrived on the stamps' clock: it takes the
readings in stamp order with the stamp as arrival, as `allsource run` takes
such a bag, each once a reading stamped `reorder_s` later has come (a
reading later still is taken at the last arrival: arrivals never go back).
The output-rate tick moves the estimator's clock on to the node's clock, so
updates come while the sensors are silent; with stamps on another clock, only
after a silence of one output period since the node finished taking the last
message, by the node's clock since that message came, first taking every
reading held.
"""

from __future__ import annotations

import bisect
import heapq
import itertools
import math
import sys
from collections import Counter, deque
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..estimator import Estimator
from ..live import Session, live_rig
from ..rig import InitialState, Rig
from ..ros.bags import BagMapping, MessageConverter, ros2_name, stamp_of
from ..sensors.ros_msgs import pose_of

OK, WARN, ERROR = 0, 1, 2   # diagnostic_msgs/DiagnosticStatus levels
UNKNOWN = -1.0              # a covariance entry of a quantity not estimated (sensor_msgs' convention)
REORDER_S = 0.25           # stamps on another clock: how far (s of stamp time) a reading may come behind
ODOM_POSES = 2000           # odometry poses kept for map -> odom: over a minute at 30 Hz, past any solution's lag


@dataclass(frozen=True)
class Frames:
    """REP-105 frame names. `map` is the navigation frame (ENU at the rig's
    origin). With `odom_topic` (a mapped pose topic in the odom frame: the
    robot's own odometry, which publishes odom -> base itself) the node
    publishes map -> odom, the estimate composed with that odometry's inverse,
    as amcl does; without, it has no odometry frame of its own and publishes
    `odom` equal to `map` (an identity map -> odom) and the estimate as
    odom -> base."""
    map: str = "map"
    odom: str = "odom"
    base: str = "base_link"
    odom_topic: str | None = None


@dataclass(frozen=True)
class Odometry:
    """One nav_msgs/Odometry: the pose in `frame`, the twist in `child` (the body)."""
    t: float
    frame: str
    child: str
    position: tuple[float, float, float]
    quaternion_xyzw: tuple[float, float, float, float]
    pose_cov: list[float]    # 6x6 row-major, x y z, rotation about x y z
    linear: tuple[float, float, float]
    twist_cov: list[float]   # 6x6 row-major; the angular twist is not estimated (zeros, UNKNOWN variances)


@dataclass(frozen=True)
class Transform:
    t: float
    parent: str
    child: str
    translation: tuple[float, float, float]
    quaternion_xyzw: tuple[float, float, float, float]


@dataclass(frozen=True)
class Status:
    """One diagnostic_msgs/DiagnosticStatus."""
    name: str
    level: int
    message: str
    values: list[tuple[str, str]]


def _cov6(position_cov, full=None) -> list[float]:
    """The pose covariance in ROS order (position, then rotation) from the
    solution's 3x3 position block, and its 9x9 [rotation, position, velocity]
    when the rig asks for the full covariance (else the rotation is UNKNOWN)."""
    c = np.zeros((6, 6))
    if full is not None:
        f = np.asarray(full, float)
        c[:3, :3], c[3:, 3:] = f[3:6, 3:6], f[:3, :3]
        c[:3, 3:], c[3:, :3] = f[3:6, :3], f[:3, 3:6]
    else:
        c[:3, :3] = np.asarray(position_cov, float)
        c[3, 3] = c[4, 4] = c[5, 5] = UNKNOWN
    return [float(x) for x in c.ravel()]


def _twist_cov(R: np.ndarray, full=None) -> list[float]:
    c = np.zeros((6, 6))
    if full is not None:
        v = np.asarray(full, float)[6:9, 6:9]
        c[:3, :3] = R.T @ v @ R   # navigation frame -> body
    else:
        c[0, 0] = c[1, 1] = c[2, 2] = UNKNOWN
    c[3, 3] = c[4, 4] = c[5, 5] = UNKNOWN
    return [float(x) for x in c.ravel()]


class NodeLogic:
    """The estimator behind a ROS node: `message` for each message of a mapped
    topic, `tick` at the output rate, `set_pose`, `plug`, and what to publish
    (`odometry`, `transforms`, `diagnostics`)."""

    def __init__(self, rig: Rig, mapping: BagMapping, frames: Frames | None = None, predict: bool = True,
                 errors: Callable[[str], None] = lambda s: sys.stderr.write(s + "\n"), reorder_s: float = REORDER_S):
        self.mapping = mapping
        self.frames = frames or Frames(base=mapping.base_frame)
        self.predict = predict
        self.errors = errors
        self.conv = MessageConverter(mapping)
        self.refused_in_conversion: Counter = Counter()   # (sensor, reason) -> messages
        self.readings: Counter = Counter()                # sensor -> readings passed to the estimator
        self.updates = 0
        self.latency_s: float | None = None     # wall time of the latest update
        self.max_latency_s = 0.0
        self.lag_s: float | None = None         # the update's time minus its newest state's
        self.restarts = 0
        self._earlier_rejections: Counter = Counter()   # of the estimators before a set_pose
        self._types: dict[tuple[str, str], str | None] = {}
        self._last_arrival: float | None = None
        self._anchor: tuple[float, float] | None = None   # (node clock, arrival) of the last reading
        self._same_clock = False   # the last reading's stamp was on the node's clock
        self._busy_until = -math.inf   # the node's clock when it last finished taking a message
        self.reorder_s = reorder_s
        self._held: list = []   # heap of (t_valid, order, reading): stamps on another clock, in stamp order
        self._order = itertools.count()
        self._newest = -math.inf   # the newest stamp held
        self._odom: deque = deque(maxlen=ODOM_POSES)   # (t, position, quaternion xyzw) of odom_topic
        if self.frames.odom_topic is not None and self.frames.odom_topic not in mapping.topics:
            raise ValueError(f"odom topic {self.frames.odom_topic} is not a topic of the mapping "
                             f"(it has {', '.join(mapping.topics)})")
        self._start(live_rig(rig))

    def _start(self, rig: Rig, active=None) -> None:
        self.rig = rig
        self.est = Estimator(rig)
        if active is not None:
            self.est.set_active(active)
        self.session = Session(self.est, self.predict, sinks=(self,), errors=self.errors)
        self.solved = False   # an update of this estimator made a solution

    @property
    def topics(self) -> list[str]:
        return list(self.mapping.topics)

    @property
    def sensor_ids(self) -> list[str]:
        return [s.id for s in self.rig.sensors]

    # ------------------------------------------------------------------ in
    def message(self, topic: str, msgtype: str, msg, now: float) -> list[dict]:
        """The live session's answers (docs/live.md, Out) to one message of a
        mapped topic received at `now` on the node's clock."""
        key = (topic, msgtype)
        if key not in self._types:
            self._types[key] = self.conv.refuses(topic, msgtype)
            if self._types[key]:
                self.errors(self._types[key])
        if self._types[key]:
            self.refuse(topic, f"message type {msgtype}")
            return []
        if topic == self.frames.odom_topic:
            self._keep_odom(msgtype, msg, now)
        try:
            readings, refused = self.conv.message(topic, msgtype, msg, now)
        except Exception as e:  # noqa: BLE001 - a malformed message costs itself, not the node
            self.refuse(topic, f"unreadable: {type(e).__name__}")
            return []
        for k in refused:
            self.refused_in_conversion[k] += 1
        out: list[dict] = []
        for m in readings:
            self.readings[m.sensor_id] += 1
            self._same_clock = m.t_arrival == now
            if self._same_clock:
                out += self._release(math.inf) + self._take(m)
                self._anchor = (now, m.t_arrival)
                continue
            heapq.heappush(self._held, (m.t_valid, next(self._order), m))
            self._newest = max(self._newest, m.t_valid)
            last = self._last_arrival if self._last_arrival is not None else -math.inf
            self._anchor = (now, max(self._newest, last))
            out += self._release(self._newest - self.reorder_s)
        return out

    def _take(self, m) -> list[dict]:
        if self._last_arrival is not None and m.t_arrival < self._last_arrival:
            m = replace(m, t_arrival=self._last_arrival)
        self._last_arrival = m.t_arrival
        return self.session.take({"reading": m})

    def _release(self, upto: float) -> list[dict]:
        """Take the held readings stamped up to `upto`, in stamp order."""
        out: list[dict] = []
        while self._held and self._held[0][0] <= upto:
            out += self._take(heapq.heappop(self._held)[2])
        return out

    def settled(self, now: float) -> None:
        """The ROS layer's word that it finished taking a message at `now`: a
        silence is counted from here, not from the message's receipt (a long
        update is no silence of the sensors: their messages wait in the queue)."""
        self._busy_until = now

    def refuse(self, topic: str, reason: str) -> None:
        """Count a message of the topic that made no reading (one the ROS layer could not decode)."""
        for tm in self.mapping.feeds(topic):
            self.refused_in_conversion[(tm.sensor, reason)] += 1

    def tick(self, now: float) -> list[dict]:
        """The output-rate advance: the answers of the updates due by now."""
        if self._anchor is None:
            return []
        silent = now - max(self._anchor[0], self._busy_until)
        if not self._same_clock and silent < 1.0 / self.est.cfg.output_rate_hz:
            return []   # stamps on another clock: the readings move the estimator's clock while they come
        out = self._release(math.inf)
        t = self._anchor[1] + (now - self._anchor[0])
        if t <= self._last_arrival:
            return out
        self._last_arrival = t
        return out + self.session.take({"advance": t})

    def set_pose(self, t: float, position, quaternion_xyzw, cov6=None) -> str:
        """Start the estimator again from this pose at time t (the rig's other
        initial values; sigmas from the pose covariance where it has them),
        with the sensors plugged in as they are."""
        ini = self.rig.initial.model_dump()
        ini.update(t=float(t), position=tuple(float(x) for x in position),
                   rpy_deg=tuple(Rotation.from_quat(quaternion_xyzw).as_euler("xyz", degrees=True)))
        if cov6 is not None:
            c = np.asarray(cov6, float).reshape(6, 6)
            d = np.diag(c)
            if np.all(np.isfinite(d[:3])) and d[:3].max() > 0:
                ini["position_sigma_m"] = math.sqrt(d[:3].max())
            if math.isfinite(d[5]) and d[5] > 0:
                ini["yaw_sigma_deg"] = math.degrees(math.sqrt(d[5]))
        initial = InitialState.model_validate(ini)   # a bad pose is refused here, the running one kept
        self._earlier_rejections += self.est.rejections
        self._start(self.rig.model_copy(update={"initial": initial}), active=set(self.est.active))
        self._last_arrival = self._anchor = None
        self._held, self._newest = [], -math.inf   # readings of before the pose are the old estimator's
        self.restarts += 1
        return f"started again at t={t:.3f} from {', '.join(f'{x:.3f}' for x in initial.position)}"

    def plug(self, sensor_id: str, on: bool) -> tuple[bool, str]:
        """Plug a sensor of the rig in or out: (done, what happened)."""
        p = self.est.plugins.get(sensor_id)
        if p is None:
            return False, f"unknown sensor {sensor_id!r} (the rig has {', '.join(self.sensor_ids)})"
        try:
            if on:
                self.est.add_sensor(p.config)
            else:
                self.est.remove_sensor(sensor_id)
        except (KeyError, ValueError) as e:
            return False, str(e)
        return True, f"{sensor_id} plugged {'in' if on else 'out'}"

    def solution(self, s) -> None:
        """The session's sink: each update as it is made."""
        self.updates += 1
        self.solved = True
        self.latency_s = float(s.wall_s)
        self.max_latency_s = max(self.max_latency_s, self.latency_s)
        self.lag_s = float(s.t_update - s.t)

    # ------------------------------------------------------------------ out
    def odometry(self, d: dict) -> Odometry:
        """A solution or prediction answer as an Odometry in the map frame."""
        R = Rotation.from_quat(d["quaternion_xyzw"]).as_matrix()
        full = d.get("covariance")
        v_body = R.T @ np.asarray(d["velocity"], float)
        return Odometry(d["t"], self.frames.map, self.frames.base, tuple(d["position"]), tuple(d["quaternion_xyzw"]),
                        _cov6(d["position_cov"], full), tuple(float(x) for x in v_body), _twist_cov(R, full))

    def transforms(self, d: dict) -> list[Transform]:
        """The TF at a solution's time: map -> odom from the odometry of
        odom_topic (none while it has no pose near that time), else map -> odom
        the identity and odom -> base the solution."""
        f, t = self.frames, d["t"]
        if f.odom_topic is None:
            return [Transform(t, f.map, f.odom, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
                    Transform(t, f.odom, f.base, tuple(d["position"]), tuple(d["quaternion_xyzw"]))]
        odom = self._odom_at(t)
        if odom is None:
            return []
        R_mb = Rotation.from_quat(d["quaternion_xyzw"])
        R_ob = Rotation.from_quat(odom[1])
        R_mo = R_mb * R_ob.inv()
        t_mo = np.asarray(d["position"], float) - R_mo.apply(odom[0])
        return [Transform(t, f.map, f.odom, tuple(float(x) for x in t_mo),
                          tuple(float(x) for x in R_mo.as_quat()))]

    def _keep_odom(self, msgtype: str, msg, now: float) -> None:
        try:
            pos, q, _ = pose_of(msg, ros2_name(msgtype))
        except (ValueError, AttributeError):
            return   # not a pose message: refused as the mapping's type says
        t = stamp_of(msg)
        t = now if (self.mapping.time == "bag" or not t) else t   # the readings' time of validity
        self._odom.append((t, (pos.x, pos.y, pos.z), (q.x, q.y, q.z, q.w)))

    def _odom_at(self, t: float):
        """The odometry pose at t, interpolated between the two poses around it
        (position linearly, orientation by slerp); None outside them."""
        ts = [o[0] for o in self._odom]
        i = bisect.bisect_left(ts, t)
        if i < len(ts) and ts[i] == t:
            return self._odom[i][1], self._odom[i][2]
        if i == 0 or i == len(ts):
            return None
        (t0, p0, q0), (t1, p1, q1) = self._odom[i - 1], self._odom[i]
        w = (t - t0) / (t1 - t0)
        rot = Slerp([t0, t1], Rotation.from_quat([q0, q1]))([t])[0]
        return tuple((1 - w) * np.asarray(p0) + w * np.asarray(p1)), tuple(rot.as_quat())

    def rejections(self) -> Counter:
        """(sensor, reason) -> readings refused, by the conversion and by the
        estimator, since the node started."""
        return self.refused_in_conversion + self._earlier_rejections + self.est.rejections

    def diagnostics(self) -> list[Status]:
        est = self.est
        health, reason = est.health, est.health_reason
        if not self.solved:
            level, msg = WARN, "no update yet" if self.restarts == 0 else "no update since set_pose"
        elif health == "ok":
            level, msg = OK, "ok"
        else:
            level, msg = ERROR, f"{health}: {reason}"
        fmt = lambda x: "" if x is None else f"{x:.6f}"  # noqa: E731
        out = [Status("allsource: estimator", level, msg, [
            ("health", health), ("health reason", reason), ("updates", str(self.updates)),
            ("update latency s", fmt(self.latency_s)), ("max update latency s", fmt(self.max_latency_s)),
            ("lag s", fmt(self.lag_s)), ("clock", fmt(est.clock)), ("restarts", str(self.restarts))])]
        rej = self.rejections()
        types = {s.id: s.type for s in self.rig.sensors}
        ids = list(types) + sorted({k[0] for k in rej if isinstance(k[0], str)} - set(types))
        for sid in ids:
            mine = sorted((k[1], n) for k, n in rej.items() if k[0] == sid)
            refused = sum(n for _, n in mine)
            plugged = sid in est.active
            state = "plugged in" if plugged else ("plugged out" if sid in types else "not in the rig")
            out.append(Status(f"allsource: sensor {sid}", OK if sid in types else WARN,
                              f"{state}, {self.readings[sid]} readings, {refused} refused",
                              [("type", types.get(sid, "")), ("plugged in", str(plugged).lower()),
                               ("readings", str(self.readings[sid])), ("refused", str(refused))]
                              + [(f"refused: {r}", str(n)) for r, n in mine]))
        return out


__all__ = ["ERROR", "OK", "UNKNOWN", "WARN", "Frames", "NodeLogic", "Odometry", "Status", "Transform"]
