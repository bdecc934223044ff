"""Planar twist odometer: the most common ground-robot sensor. Value:
    [vx_mps, vy_mps, wz_radps]
body-frame velocity in the ground plane and turn rate, as a wheel odometer or
a ROS `Odometry` twist gives them. A reading's twist is held over the
interval from the reading before it:
- `integration: exp` (default): the exact arc of a constant twist (Pose2 exponential);
- `integration: earlier_frame`: dx = vx dt, dy = vy dt in the earlier heading
  frame, dyaw = wz dt (how some data sets, e.g. libRSF's M3500, build it).
Two ways to meet the timeline (`attach`):
- `composed` (default): no state per reading. At each update the readings
  between two consecutive states of the estimator's grid are composed into
  one relative pose with its propagated covariance
  (factors/planar_increment.py), the way the IMU is preintegrated; a
  segment's factor is final once a reading at or after its end state is
  valid before the data horizon and no state can still be inserted in it
  (ctx.settled); until then (a state past the newest reading) it holds the
  last twist to its end, and is rebuilt and replaced as readings come. Built
  only from readings valid before the horizon, so a late reading lands in the
  same factors as in order. A robust loss applies to the composition.
- `own_state` (paper III-C): a state at every reading, a factor between it and
  the reading before.
The factor is GTSAM's BetweenFactorPose3 (C++, no Python callback): x, y and
yaw from the twist's noise, and the motion out of the ground plane (z, roll,
pitch) held tight per reading (`planar_sigma_m`, `planar_sigma_rad`; a
composed factor allows the sum of its readings' variances), so a robot with
no IMU stays on its plane. A reading's covariance (3x3, diagonal
or one variance) is of (vx, vy, wz); its diagonal is used.

From a bag: the twist of an Odometry (its covariance's vx, vy, wz diagonal) or
a TwistStamped. Simulated: the mean twist over each interval, as wheel
odometry reports it (the log of the ground-plane relative pose from the
previous reading, over dt), plus white noise."""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Literal

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..api import SIGMA_FLOOR_RATIO, VALUE_LIMIT, NoiseParams, Reject, RosMapping, SensorInfo, SensorPlugin
from ..factors.planar_increment import between_factor, compose
from ..noise.robust import apply_robust
from ..sim_api import emit, sample_times
from . import ros_msgs


class PlanarOdometerNoise(NoiseParams):
    sigma_v_mps: float = Field(0.05, gt=0, description="velocity noise per axis, m/s")
    sigma_wz_radps: float = Field(0.01, gt=0, description="turn-rate noise, rad/s")
    # tight on the tilt: nothing else holds roll and pitch without an IMU, and a tilt random
    # walk turns distance into height (0.01 rad a step: 33 m of height error over 780 m)
    planar_sigma_m: float = Field(0.01, gt=0, description="height change allowed per reading, m")
    planar_sigma_rad: float = Field(1e-4, gt=0, description="roll and pitch change allowed per reading, rad")
    max_speed_mps: float = Field(50.0, gt=0, description="faster readings are refused (wrong units?)")
    max_rate_radps: float = Field(10.0, gt=0, description="faster turns are refused (deg/s given as rad/s?)")
    max_step_s: float = Field(2.0, gt=0, description="readings farther apart than this are not integrated")


class PlanarOdometerParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    integration: Literal["exp", "earlier_frame"] = Field(
        "exp", description="exp: the exact arc of a constant twist; earlier_frame: dx = vx dt, dy = vy dt")


def _from_ros(msgtype, msg, t, ctx):
    tw, c6 = ros_msgs.twist_of(msg, msgtype)
    cov = None
    if c6 is not None:
        d = np.array([c6[0, 0], c6[1, 1], c6[5, 5]])
        cov = np.diag(d) if np.all(d > 0) else None
    return [tw.linear.x, tw.linear.y, tw.angular.z], cov


@dataclass
class _Segment:
    """The composed factor of the readings between two consecutive states."""
    t: float             # its first state's time
    handle: object       # None: no factor (a gap in the readings)
    final: bool          # False: the newest readings are still to come; rebuilt as they do
    used: tuple          # the readings it was built from (the times of the first and the last)


class PlanarOdometerSensor(SensorPlugin):
    type_name = "planar_odometer"
    info = SensorInfo("binary", "differential", ("speed", "yaw"), 3)
    Noise = PlanarOdometerNoise
    Params = PlanarOdometerParams
    value_size = 3
    template_rate_hz = 1.0
    ros = RosMapping(ros_msgs.TWISTS, _from_ros, suggested=ros_msgs.TWISTS)
    # a state per 27-100 Hz reading made ground robots slower than real time
    attach_modes = ("composed", "own_state")

    def __init__(self, config, rig):
        super().__init__(config, rig)
        self._times: list[float] = []   # own_state: valid times of the readings taken, in order
        # composed: the readings (t, vx, vy, wz, sigma vx, sigma vy, sigma wz) in time order
        self._readings: list[tuple[float, ...]] = []
        self._rt: list[float] = []      # their times
        self._segments: dict[tuple[int, int], _Segment] = {}
        n = self.noise
        self._rig_sigmas = (n.sigma_v_mps, n.sigma_v_mps, n.sigma_wz_radps)   # of a reading without covariance
        # take_reading's bounds: a value beyond the input contract's limit goes the long way (its reason)
        self._take_bounds = min(n.max_speed_mps, VALUE_LIMIT), min(n.max_rate_radps, VALUE_LIMIT)

    def check(self, m):
        vx, vy, wz = m.value.tolist()   # plain floats: this runs for every reading, at up to 100 Hz and more
        if math.hypot(vx, vy) > self.noise.max_speed_mps:
            return f"speed {math.hypot(vx, vy):.4g} m/s beyond max_speed_mps (wrong units?)"
        if abs(wz) > self.noise.max_rate_radps:
            return f"turn rate {wz:.4g} rad/s beyond max_rate_radps (deg/s?)"
        return None

    def _prev(self, t: float) -> float | None:
        earlier = [x for x in self._times[-8:] if x < t]
        return max(earlier) if earlier else None

    def times(self, m):
        p = self._prev(m.t_valid)
        return (m.t_valid,) if p is None else (p, m.t_valid)

    def _sigmas(self, m) -> np.ndarray:
        """The reading's (vx, vy, wz) sigmas: its own covariance's, else the rig's."""
        n = self.noise
        sv = np.array([n.sigma_v_mps, n.sigma_v_mps, n.sigma_wz_radps])
        C = m.covariance_matrix()
        if C is None:
            return sv
        own = np.sqrt(np.maximum(np.diag(C), 0.0))
        if np.any(own < SIGMA_FLOOR_RATIO * sv):
            raise Reject("covariance far below the sensor's noise (a variance given as a sigma? "
                         "wrong units?)", f"sigmas {np.round(own, 6)} against the rig's {sv}")
        return own

    def take_reading(self, t, v) -> bool:
        if self.attach_mode != "composed":
            return False
        vmax, wmax = self._take_bounds
        vx, vy, wz = v
        # the check's tests: a NaN fails the comparisons (hypot is NaN or infinite), so they
        # test finiteness too
        if not (-wmax <= wz <= wmax and math.hypot(vx, vy) <= vmax):
            return False
        self._record(t, v, self._rig_sigmas)
        return True

    def _record(self, t: float, v: list[float], sigmas: tuple[float, ...]) -> None:
        entry = (t, *v, *sigmas)
        i = bisect.bisect_right(self._readings, entry)
        self._readings.insert(i, entry)
        self._rt.insert(i, t)

    def factors(self, m, ctx):
        if self.attach_mode == "composed":   # recorded: composed at the update (before_update)
            sigmas = self._rig_sigmas if m.covariance is None else tuple(self._sigmas(m).tolist())
            self._record(m.t_valid, m.value.tolist(), sigmas)
            return []
        t = m.t_valid
        tp = self._prev(t)
        self._times.append(t)
        self._times.sort()
        del self._times[:-16]
        if tp is None:
            return []   # the first reading: nothing to integrate yet
        dt = t - tp
        if dt > self.noise.max_step_s:
            return []   # a gap: the motion between is not known
        si, sj = ctx.state(tp), ctx.state(t)
        if si.index == sj.index:
            return []
        vx, vy, wz = (float(x) for x in m.value)
        if self.params.integration == "exp":
            d = gtsam.Pose2.Expmap(np.array([vx * dt, vy * dt, wz * dt]))
            dx, dy, dyaw = d.x(), d.y(), d.theta()
        else:
            dx, dy, dyaw = vx * dt, vy * dt, wz * dt
        n = self.noise
        sv = self._sigmas(m)
        pr, pz = n.planar_sigma_rad, n.planar_sigma_m
        model = apply_robust(gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[pr, pr, sv[2] * dt, sv[0] * dt, sv[1] * dt, pz]), self.config.robust)
        rel = gtsam.Pose3(gtsam.Rot3.Rz(dyaw), np.array([dx, dy, 0.0]))
        return [gtsam.BetweenFactorPose3(si.pose, sj.pose, rel, model)]

    # ------------------------------------------------------------------ composed
    def before_update(self, ctx, horizon: float) -> None:
        """The composed factor of each segment between consecutive settled
        states that has none, or a provisional one whose readings changed."""
        if self.attach_mode != "composed":
            return
        known = bisect.bisect_right(self._rt, horizon)   # valid before the horizon: all arrived
        states = ctx.states(ctx.settled)
        for a, b in zip(states, states[1:]):
            seg = self._segments.get((a.index, b.index))
            if seg is not None and seg.final:
                continue
            pieces, final, used = self._pieces(a.t, b.t, known, horizon)
            if seg is not None:
                if seg.used == used and seg.final == final:
                    continue
                ctx.remove_factor(seg.handle)
            handle = None
            if pieces is not None:
                T, P = compose(*pieces, self.params.integration)
                n = self.noise
                steps = math.sqrt(np.sum(pieces[2] / pieces[3]))   # as many readings' freedom
                f = between_factor(a.pose, b.pose, T, P, steps * n.planar_sigma_rad, steps * n.planar_sigma_m,
                                   lambda base: apply_robust(base, self.config.robust))
                handle = ctx.add_factor(f, t=b.t)
            self._segments[(a.index, b.index)] = _Segment(a.t, handle, final, used)

    def _pieces(self, ta: float, tb: float, known: int, horizon: float):
        """(pieces, final, used): the pieces of the known readings over [ta, tb]
        (twists, sigmas, dt, span: compose's arguments; None: none), whether they
        are all there is to know, and the readings they came from. A reading's
        twist holds from the reading before it; the newest known one's is held
        on to tb until the next one comes (provisional); a gap longer than
        max_step_s breaks the segment (final, no pieces)."""
        rt = self._rt
        j0 = bisect.bisect_right(rt, ta, 0, known)
        if j0 == 0:   # nothing before ta: the motion from ta on is not known
            return None, True, ()
        k = bisect.bisect_left(rt, tb, j0, known)   # the first reading at or after tb
        final = k < known
        R = np.array(self._readings[j0 - 1:k + 1 if final else known])
        t = R[:, 0]
        used = (t[0], t[-1])
        span = np.diff(t)
        if np.any(span > self.noise.max_step_s) or (
                not final and horizon - t[-1] >= self.noise.max_step_s):   # a gap (the next one after it)
            return None, True, used
        dt = np.minimum(t[1:], tb) - np.maximum(t[:-1], ta)
        twists, sigmas = R[1:, 1:4], R[1:, 4:7]
        if not final:   # the newest twist held to tb, its variance as of an interval like the last
            dt = np.r_[dt, tb - max(t[-1], ta)]
            span = np.r_[span, max(span[-1] if len(span) else 0.0, dt[-1])]
            twists, sigmas = np.vstack([twists, R[-1:, 1:4]]), np.vstack([sigmas, R[-1:, 4:7]])
        keep = dt > 0
        if not np.any(keep):
            return None, final, used
        return (twists[keep], sigmas[keep], dt[keep], span[keep]), final, used

    def purge(self, t: float) -> None:
        i = max(bisect.bisect_right(self._rt, t) - 1, 0)   # the reading before t starts the first piece
        del self._readings[:i], self._rt[:i]
        self._segments = {k: s for k, s in self._segments.items() if s.t >= t}

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        n = cls.validate_noise(cfg.noise)
        t = sample_times(truth, cfg, sim)
        vals, prev = [], None

        def pose2(ti):
            R, p, _ = truth.at(ti)
            return gtsam.Pose2(p[0], p[1], math.atan2(R[1, 0], R[0, 0]))
        for ti in t:
            tp = prev if prev is not None else ti - 1.0 / cfg.rate_hz
            dt = ti - tp
            xi = gtsam.Pose2.Logmap(pose2(tp).between(pose2(ti))) / dt
            vals.append([xi[0] + rng.normal(0, n.sigma_v_mps), xi[1] + rng.normal(0, n.sigma_v_mps),
                         xi[2] + rng.normal(0, n.sigma_wz_radps)])
            prev = ti
        return emit(cfg, sim, rng, t, vals)
