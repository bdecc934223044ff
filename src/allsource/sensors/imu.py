"""IMU: the motion source. Value: [ax, ay, az, gx, gy, gz], specific force
(m/s^2) and angular rate (rad/s) in the IMU frame.

The plugin provides the estimator's MotionModel: CombinedImuFactor between
any two state times, preintegrated from the buffered raw samples, and
constant velocity over a hole in them. Its states carry the bias, a
variable it declares (`bias_variable`). Samples and preintegrations older
than the estimator's window are purged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gtsam
import numpy as np
from pydantic import Field

from ..api import VALUE_LIMIT, NoiseParams, RosMapping, SensorInfo, SensorPlugin, StateKeys, StateVariable
from ..motion.constant_velocity import ConstantVelocityModel
from ..sim_api import emit
from . import ros_msgs


class ImuNoiseParams(NoiseParams):
    accel_noise_density: float = Field(0.01, gt=0, description="m/s^2/sqrt(Hz)")
    gyro_noise_density: float = Field(1e-3, gt=0, description="rad/s/sqrt(Hz)")
    accel_bias_rw: float = Field(1e-3, gt=0, description="m/s^3/sqrt(Hz)")
    gyro_bias_rw: float = Field(1e-5, gt=0, description="rad/s^2/sqrt(Hz)")
    integration_sigma: float = Field(1e-4, gt=0, description="preintegration's own uncertainty, m/s^2/sqrt(Hz)")
    gravity: float = Field(9.81, gt=0, description="local gravity, m/s^2")
    max_gap_s: float = Field(0.1, gt=0, description="holes longer than this are bridged by constant velocity")
    # measuring ranges: a sample beyond them is corrupt (a MEMS IMU saturates at 16 g / 2000 deg/s)
    accel_range_mps2: float = Field(160.0, gt=0, description="largest specific force per axis")
    gyro_range_radps: float = Field(35.0, gt=0, description="largest angular rate per axis")


class ImuSamples:
    """Raw samples in time order; the oldest can be dropped (a sliding buffer).
    New samples wait in a list until the arrays are read: a sample comes in at
    100-1000 Hz, the arrays are read once per segment or prediction."""

    def __init__(self):
        self._t = np.empty(1024)
        self._v = np.empty((1024, 6))
        self._i0 = 0   # first live sample
        self._n = 0    # end of the live samples in the arrays
        self._new_t: list[float] = []   # samples not in the arrays yet
        self._new_v: list[float] = []   # their values, six floats each, one flat list (numpy reads it fastest)
        self.last_time = -math.inf   # of the newest sample (a float: every sample is checked against it)

    def __len__(self) -> int:
        return self._n - self._i0 + len(self._new_t)

    @property
    def t(self) -> np.ndarray:
        if self._new_t:
            self._flush()
        return self._t[self._i0: self._n]

    @property
    def v(self) -> np.ndarray:
        if self._new_t:
            self._flush()
        return self._v[self._i0: self._n]

    def add(self, t: float, acc, gyr=None) -> None:
        """A sample: specific force and angular rate, or one 6-vector [acc, gyr]."""
        if t <= self.last_time:
            raise ValueError(f"IMU sample at {t:.6f} s is not after the previous one ({self.last_time:.6f} s)")
        v = np.asarray(acc, float).ravel() if gyr is None else np.r_[np.ravel(acc), np.ravel(gyr)].astype(float)
        if v.size != 6:
            raise ValueError(f"IMU sample of {v.size} values (6 expected: specific force, angular rate)")
        self.append(float(t), v.tolist())

    def append(self, t: float, v: list[float]) -> None:
        """A sample already checked: a float time after last_time, six floats."""
        self._new_t.append(t)
        self._new_v += v
        self.last_time = t

    def _flush(self) -> None:
        k = len(self._new_t)
        if self._n + k > len(self._t):
            live = self._n - self._i0
            cap = max(1024, 2 * (live + k))
            t_new, v_new = np.empty(cap), np.empty((cap, 6))
            t_new[:live], v_new[:live] = self._t[self._i0: self._n], self._v[self._i0: self._n]
            self._t, self._v, self._i0, self._n = t_new, v_new, 0, live
        self._t[self._n: self._n + k] = self._new_t
        self._v[self._n: self._n + k] = np.array(self._new_v).reshape(k, 6)
        self._n += k
        self._new_t, self._new_v = [], []

    def drop_before(self, t: float) -> None:
        """Drop samples before t, keeping the one that holds at t (zero-order hold)."""
        k = int(np.searchsorted(self.t, t, side="right")) - 1
        if k > 0:
            self._i0 += k


def preintegration_params(noise: "ImuNoiseParams", body_P_sensor: gtsam.Pose3 | None = None):
    """GTSAM's CombinedImuFactor parameters for this noise (navigation frame z up)."""
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(noise.gravity)
    I3 = np.eye(3)
    p.setAccelerometerCovariance(noise.accel_noise_density ** 2 * I3)
    p.setGyroscopeCovariance(noise.gyro_noise_density ** 2 * I3)
    p.setIntegrationCovariance(noise.integration_sigma ** 2 * I3)
    p.setBiasAccCovariance(noise.accel_bias_rw ** 2 * I3)
    p.setBiasOmegaCovariance(noise.gyro_bias_rw ** 2 * I3)
    if body_P_sensor is not None and not body_P_sensor.equals(gtsam.Pose3(), 1e-12):
        p.setBodyPSensor(body_P_sensor)
    return p


def bias_variable(noise: "ImuNoiseParams") -> StateVariable:
    """The bias [accel, gyro] every state carries: zero to begin with, under the
    rig's initial bias sigmas, and held by its random walk alone where
    constant velocity bridges a hole in the samples."""
    zero = gtsam.imuBias.ConstantBias()

    def threshold(cfg):
        return np.r_[np.full(3, 0.1 * cfg.relinearize_other), np.full(3, 0.01 * cfg.relinearize_other)]

    def prior(key, initial):
        return gtsam.PriorFactorConstantBias(key, zero, gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, initial.accel_bias_sigma), np.full(3, initial.gyro_bias_sigma)]))

    def between(ka, kb, dt):
        s = np.sqrt(max(dt, 1e-6))
        return gtsam.BetweenFactorConstantBias(ka, kb, zero, gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, noise.accel_bias_rw * s), np.full(3, noise.gyro_bias_rw * s)]))

    return StateVariable("b", 6, threshold, "ConstantBias", zero, prior, between)


@dataclass
class _ImuSegment:
    pim: gtsam.PreintegratedCombinedMeasurements
    factors: list

    def predict(self, pose, vel, own):
        nav = self.pim.predict(gtsam.NavState(pose, vel), own[0])
        return nav.pose(), np.asarray(nav.velocity())


class ImuMotionModel:
    """CombinedImuFactor between two states from the buffered raw samples.

    Preintegration always uses the same bias linearization point (the prior
    bias): the factor of a segment is then a function of the samples alone,
    so the same segment built early or late, in order or after a split, is
    the same factor; GTSAM's first-order bias correction handles the rest.
    """

    def __init__(self, noise: ImuNoiseParams, body_P_sensor: gtsam.Pose3 | None, cv_accel_sigma: float,
                 cv_rot_sigma_rad: float):
        self.params = preintegration_params(noise, body_P_sensor)
        self.noise = noise
        self.variables = (bias_variable(noise),)
        self.bias0 = self.variables[0].initial
        self.samples = ImuSamples()
        self._cache: dict[tuple[float, float], gtsam.PreintegratedCombinedMeasurements] = {}
        self._prop: tuple | None = None   # (ta, tb, preintegration, reusable) of the last propagate()
        # propagations that may serve as a segment's preintegration, with the samples they used
        self._propagated: dict[tuple[float, float], tuple] = {}
        # over a hole in the samples: constant velocity, the bias held by its random walk
        self.bridge = ConstantVelocityModel(cv_accel_sigma, cv_rot_sigma_rad, self.variables)

    # --- MotionModel -------------------------------------------------------
    def segment(self, a: StateKeys, b: StateKeys, horizon: float, live: bool):
        if self.bridges(a.t, b.t):
            return self._imu_segment(a, b)
        # the samples needed may still arrive: the one just after b.t is due within
        # max_gap_s, plus the latency already in the horizon
        if live and b.t + self.noise.max_gap_s > horizon:
            return None
        # no more IMU data can come for this span: hold the last sample over a short
        # tail, bridge a real hole by constant velocity
        if self.bridges(a.t, b.t, tail_ok=True):
            return self._imu_segment(a, b)
        return self.bridge.segment(a, b, horizon, live)

    def forget(self, ta: float, tb: float) -> None:
        self._cache.pop((ta, tb), None)

    def purge(self, t: float) -> None:
        self.samples.drop_before(t)
        for cache in (self._cache, self._propagated):
            for k in [k for k in cache if k[0] < t]:
                del cache[k]

    def propagate(self, pose, vel, own, ta: float, tb: float):
        """Preintegrate the samples after ta (the last one held to tb). Predictions
        from the same ta to later and later times (the innovation gate's, predict())
        extend one preintegration instead of redoing it."""
        c = self._prop
        if c is not None and c[0] == ta and c[1] <= tb and c[3]:
            if tb > c[1]:
                self._propagated.pop((c[0], c[1]), None)   # extended in place: no longer that span's
                pim = self._integrate(c[1], tb, c[2])
            else:
                pim = c[2]
        else:
            pim = self._integrate(ta, tb)
            # the innovation gate predicts a reading's state from the latest solved one: that
            # span is often the next segment, whose preintegration this then is. One from an
            # earlier state is stale: that state's segments were built before a later one was solved
            for k in [k for k in self._propagated if k[0] < ta]:
                del self._propagated[k]
            self._propagated[(ta, tb)] = (pim, self._used(ta, tb))
        # reusable only if no sample was held past the data (later samples would change it)
        self._prop = (ta, tb, pim, tb <= self.samples.last_time)
        nav = pim.predict(gtsam.NavState(pose, vel), own[0])
        R = pose.rotation().matrix()
        F = np.eye(9)
        F[0:3, 0:3] = pim.deltaRij().matrix().T
        F[3:6, 0:3] = -R @ _skew(pim.deltaPij())
        np.fill_diagonal(F[3:6, 6:9], tb - ta)
        F[6:9, 0:3] = -R @ _skew(pim.deltaVij())
        # [rotation, position, velocity] in the frame at ta, position and velocity turned by R
        # (G C G' with G = diag(I, R, R), one batched product per side)
        Q = pim.preintMeasCov()[:9, :9].copy()
        Q[3:9] = (R @ Q[3:9].reshape(2, 3, 9)).reshape(6, 9)
        Q[:, 3:9] = (Q[:, 3:9].reshape(9, 2, 3) @ R.T).reshape(9, 6)
        return nav.pose(), np.asarray(nav.velocity()), F, Q

    # --- samples -----------------------------------------------------------
    def add_sample(self, t: float, acc, gyr=None) -> None:
        self.samples.add(t, acc, gyr)

    def bridges(self, ta: float, tb: float, tail_ok: bool = False) -> bool:
        """True when the samples span [ta, tb] without a hole over max_gap_s.
        tail_ok: the last sample may end up to max_gap_s before tb (it is held
        to tb), for when no later sample can come any more."""
        t = self.samples.t
        gap = self.noise.max_gap_s
        if not len(t) or t[0] > ta + gap:
            return False
        if t[-1] < tb and not (tail_ok and t[-1] >= tb - gap):
            return False
        i0 = max(int(np.searchsorted(t, ta, side="right")) - 1, 0)
        i1 = int(np.searchsorted(t, tb, side="left"))
        ts = t[i0: i1 + 1]
        return len(ts) < 2 or float(np.max(np.diff(ts))) <= gap

    def _imu_segment(self, a: StateKeys, b: StateKeys) -> _ImuSegment:
        key = (a.t, b.t)
        pim = self._cache.get(key)
        if pim is None:
            done = self._propagated.pop(key, None)
            # a propagation over the same samples is the same preintegration, bit for bit
            # (unless propagate() may still extend it in place)
            reuse = (done is not None and done[1] == self._used(a.t, b.t)
                     and not (self._prop is not None and self._prop[2] is done[0] and self._prop[3]))
            pim = self._cache[key] = done[0] if reuse else self._integrate(a.t, b.t)
        return _ImuSegment(pim, [gtsam.CombinedImuFactor(a.pose, a.vel, b.pose, b.vel, a.motion[0], b.motion[0], pim)])

    def _used(self, ta: float, tb: float) -> tuple:
        """What _integrate(ta, tb) reads: the times of its first sample and of the
        last one before tb. Samples only come in time order, so the same two
        times mean the same samples in between."""
        t = self.samples.t
        if not len(t):
            return ()
        k0 = max(int(np.searchsorted(t, ta, side="right")) - 1, 0)
        k1 = int(np.searchsorted(t, tb, side="left")) - 1
        return float(t[k0]), float(t[k1]) if k1 >= 0 else None

    def _integrate(self, ta: float, tb: float, pim=None):
        """Preintegrate [ta, tb] (into `pim` when given: it continues one that ends at ta)."""
        # the last sample holds until tb (a tail, or a prediction past the data)
        if pim is None:
            pim = gtsam.PreintegratedCombinedMeasurements(self.params, self.bias0)
        t, v = self.samples.t, self.samples.v
        n = len(t)
        k = max(int(np.searchsorted(t, ta, side="right")) - 1, 0)
        # zero-order hold: sample k holds from t[k] until t[k+1]; the first one also back
        # to ta when it starts after it (bridges() allowed that gap): a segment must cover
        # its whole span, and one with no sample in it would preintegrate zero time (a
        # factor with a zero covariance, an indeterminate system)
        if k < n and t[k] >= tb and tb - ta > 1e-9:   # no sample inside: the next one holds
            pim.integrateMeasurement(v[k, :3], v[k, 3:], tb - ta)
            return pim
        k1 = int(np.searchsorted(t, tb, side="left"))   # samples k..k1-1 start before tb
        # sample k from ta, each later one from its own time (after ta), each until the next or tb
        dts = np.diff(np.concatenate(([ta], t[k + 1:k1], [tb]))).tolist() if k1 > k else ()
        for acc, gyr, dt in zip(v[k:k1, :3], v[k:k1, 3:], dts):
            if dt > 1e-9:
                pim.integrateMeasurement(acc, gyr, dt)
        return pim


def _from_ros(msgtype, msg, t, ctx):
    a, g = msg.linear_acceleration, msg.angular_velocity
    return [a.x, a.y, a.z, g.x, g.y, g.z], None


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


class ImuSensor(SensorPlugin):
    noise_mixture = False
    noise_mixture_note = "it is the motion model, not a reading's factor"
    type_name = "imu"
    info = SensorInfo("motion", "differential", ("rotation", "acceleration"), 6)
    Noise = ImuNoiseParams
    value_size = 6
    template_rate_hz = 100.0
    ros = RosMapping((ros_msgs.IMU,), _from_ros, suggested=(ros_msgs.IMU,))

    def __init__(self, config, rig):
        super().__init__(config, rig)
        est = rig.estimator
        self._model = ImuMotionModel(self.noise, config.extrinsic.pose3(), est.cv_accel_sigma,
                                     math.radians(est.cv_rot_sigma_deg))
        self._accel_range, self._gyro_range = self.noise.accel_range_mps2, self.noise.gyro_range_radps
        # take_reading's ranges: a value beyond the input contract's limit goes the long way (its reason)
        self._take_ranges = min(self._accel_range, VALUE_LIMIT), min(self._gyro_range, VALUE_LIMIT)

    def motion_model(self):
        return self._model

    def check(self, m):
        a = m.value.tolist()   # plain floats: this runs 100-1000 times a second
        if max(abs(a[0]), abs(a[1]), abs(a[2])) > self._accel_range:
            return "specific force beyond the IMU's range (accel_range_mps2)"
        if max(abs(a[3]), abs(a[4]), abs(a[5])) > self._gyro_range:
            return "angular rate beyond the IMU's range (gyro_range_radps)"
        if m.t_valid <= self._model.samples.last_time:
            return "IMU sample not after the previous one"
        return None

    def ingest(self, m) -> None:
        self._model.add_sample(m.t_valid, m.value)

    def take_reading(self, t, a) -> bool:
        ar, gr = self._take_ranges
        samples = self._model.samples
        # chained comparisons: a NaN fails them, so the range test is the finiteness test too
        if (t > samples.last_time and -ar <= a[0] <= ar and -ar <= a[1] <= ar and -ar <= a[2] <= ar
                and -gr <= a[3] <= gr and -gr <= a[4] <= gr and -gr <= a[5] <= gr):
            samples.append(t, a)
            return True
        return False

    @classmethod
    def simulate(cls, truth, cfg, sim, rig, rng):
        """At the truth's own rate: white noise and random-walk biases, the initial
        biases from sim.truth (accel_bias, gyro_bias) or the rig's initial sigmas."""
        n = cls.validate_noise(cfg.noise)
        rate = cfg.rate_hz
        if abs(rate - 1.0 / np.median(np.diff(truth.t))) > 1e-6:
            raise ValueError(f"IMU {cfg.id!r}: rate {rate} Hz must equal the truth rate")
        N = len(truth.t)
        dt = 1.0 / rate
        ini = rig.initial
        ba0 = np.asarray(sim.truth.get("accel_bias", rng.normal(0, ini.accel_bias_sigma, 3)), float)
        bg0 = np.asarray(sim.truth.get("gyro_bias", rng.normal(0, ini.gyro_bias_sigma, 3)), float)
        ba = ba0 + np.cumsum(rng.normal(0, n.accel_bias_rw * np.sqrt(dt), (N, 3)), axis=0)
        bg = bg0 + np.cumsum(rng.normal(0, n.gyro_bias_rw * np.sqrt(dt), (N, 3)), axis=0)
        acc = truth.specific_force + ba + rng.normal(0, n.accel_noise_density * np.sqrt(rate), (N, 3))
        gyr = truth.gyro + bg + rng.normal(0, n.gyro_noise_density * np.sqrt(rate), (N, 3))
        keep = np.ones(N, bool)
        for a, b in sim.dropouts:
            keep &= ~((truth.t >= a) & (truth.t < b))
        return emit(cfg, sim, rng, truth.t[keep], np.hstack([acc, gyr])[keep])
