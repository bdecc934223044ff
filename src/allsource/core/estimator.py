"""The plug-and-play estimator: sensor plugins + timeline + iSAM2.

Measurements come in arrival order. Each non-IMU reading gets a state at its
time of validity (inserted between two states if it is late, paper III-C);
a filler state is made when no reading came for `state_interval_s`. Factors
are collected and committed to iSAM2 once per output interval (paper III-D),
each update yielding a Solution. Sensors can be added and removed while it
runs. Bad readings are rejected with a counted reason, never applied.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter, deque
from dataclasses import dataclass, field

import gtsam
import numpy as np

from ..measurement import Measurement
from ..rig import Rig, SensorConfig
from ..sensors.base import SensorPlugin, StateKeys
from ..sensors.registry import SensorRegistry, default_registry
from .factor_book import FactorBook, FactorHandle
from .process_models import ConstantVelocityModel
from .timeline import SegmentChain, Timeline

log = logging.getLogger(__name__)

_X = lambda i: gtsam.symbol("x", i)  # noqa: E731  pose
_V = lambda i: gtsam.symbol("v", i)  # noqa: E731  velocity
_B = lambda i: gtsam.symbol("b", i)  # noqa: E731  IMU bias
# plugin-owned variables (sensor biases, landmarks) get a symbol character per
# dimension, so iSAM2 can hold one relinearization threshold vector per character
_AUX_CHARS = {1: "h", 2: "k", 3: "l", 4: "m", 5: "n", 6: "o", 7: "q", 8: "r", 9: "s"}
_DIM_OF = {c: d for d, c in _AUX_CHARS.items()}
# no reading of any sensor is this large (ECEF coordinates ~1e7 m, Unix times ~2e9 s):
# a larger value is a corrupt reading, and one such factor makes iSAM2's system indeterminate
_VALUE_LIMIT = 1e12
# the factors that keep the states solvable: kept when iSAM2 is rebuilt after a failed update
_STRUCTURAL = ("prior", "motion", "bias")


@dataclass
class Solution:
    """The navigation solution of one periodic update."""
    t_update: float          # arrival-clock time of the update
    t: float                 # time of the state reported (the latest one solved)
    index: int
    pose: gtsam.Pose3
    velocity: np.ndarray
    position_cov: np.ndarray  # 3x3, navigation frame
    wall_s: float            # time the update took


@dataclass
class UpdateRecord:
    """What one update handed to iSAM2 (kept when record=True, for the bench)."""
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    removed: list[int]


@dataclass
class _BiasChain:
    plugin: SensorPlugin
    chain: SegmentChain = field(default_factory=SegmentChain)
    by_state: dict[int, int] = field(default_factory=dict)  # state index -> key
    prior: FactorHandle | None = None


_AWAITING = None  # a motion segment whose factors are not built yet


class Estimator:
    def __init__(self, rig: Rig, registry: SensorRegistry | None = None, record: bool = False):
        self.rig = rig
        self.cfg = rig.estimator
        self.registry = registry or default_registry()
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self._thresholds())
        p.relinearizeSkip = self.cfg.relinearize_skip
        p.setFactorization(self.cfg.factorization)
        p.enablePartialRelinearizationCheck = True
        p.setOptimizationParams(gtsam.ISAM2GaussNewtonParams(self.cfg.wildfire_threshold))
        self.isam = gtsam.ISAM2(p)
        self.last_isam_result: gtsam.ISAM2Result | None = None
        self.isam_params = p
        self.book = FactorBook()
        self.timeline = Timeline(self.cfg.state_merge_s)
        self.rejections: Counter[tuple[str, str]] = Counter()
        self.solutions: list[Solution] = []
        self.records: list[UpdateRecord] | None = [] if record else None

        self.plugins: dict[str, SensorPlugin] = {}   # every sensor known, active or not
        self.active: set[str] = set()
        self.imu_model = None
        self.imu_id: str | None = None
        for sc in rig.sensors:
            self._make_plugin(sc)

        self.cv_model = ConstantVelocityModel(
            self.cfg.cv_accel_sigma, math.radians(self.cfg.cv_rot_sigma_deg),
            None if self.imu_model is None else (self.imu_model.noise.accel_bias_rw,
                                                 self.imu_model.noise.gyro_bias_rw))
        self._segments: dict[tuple[int, int], list[FactorHandle] | None] = {}
        self._awaiting: set[tuple[int, int]] = set()  # segments not built yet
        self._pending_values: dict[int, object] = {}
        self._committed: set[int] = set()
        self._bias_chains: dict[str, _BiasChain] = {}
        self._seen: dict[str, tuple[set, deque]] = {}  # recent readings per sensor (duplicates)
        self.failed_updates: list[str] = []   # iSAM2 errors the estimator went on after
        self.rebuilds = 0                      # iSAM2 rebuilt after a failed update
        # False: a caller that discards a run with a failed update anyway (a selection window)
        # saves the rebuild, a batch solve of the whole graph
        self.rebuild_on_failure = True
        self._n_states = 0
        self._by_index: dict[int, StateKeys] = {}
        self._n_aux = 0
        self.clock = rig.initial.t
        self._next_tick = rig.initial.t + 1.0 / self.cfg.output_rate_hz
        self._filler_cursor = rig.initial.t
        self._last_valid = rig.initial.t
        self._create_first_state()

    def _thresholds(self) -> gtsam.ISAM2ThresholdMap:
        c = self.cfg
        m = gtsam.ISAM2ThresholdMap()
        m.insert(("x", np.r_[np.full(3, c.relinearize_rotation_rad), np.full(3, c.relinearize_translation_m)]))
        m.insert(("v", np.full(3, c.relinearize_velocity_mps)))
        m.insert(("b", np.r_[np.full(3, 0.1 * c.relinearize_other), np.full(3, 0.01 * c.relinearize_other)]))
        for dim, ch in _AUX_CHARS.items():
            m.insert((ch, np.full(dim, c.relinearize_other)))
        return m

    # ------------------------------------------------------------------ sensors
    def _make_plugin(self, sc: SensorConfig, running: bool = False) -> SensorPlugin:
        """Build and register a sensor's plugin; every check comes before any change."""
        cls = self.registry.get(sc.type)
        plugin = cls(sc, self.rig)
        mm = plugin.motion_model()
        if mm is not None:
            if self.imu_model is not None:
                raise ValueError(f"sensor {sc.id!r}: only one motion source (IMU) is supported, "
                                 f"{self.imu_id!r} is already one")
            if running:  # the states made so far have no IMU bias variable
                raise ValueError("an IMU cannot be plugged in after start: declare it in the rig "
                                 "with enabled: false and add it later")
            self.imu_model, self.imu_id = mm, sc.id
        self.plugins[sc.id] = plugin
        if sc.enabled:
            self.active.add(sc.id)
        return plugin

    def add_sensor(self, config: SensorConfig) -> None:
        """Plug a sensor in while running (or re-activate a known one, with the
        configuration it was declared with)."""
        known = self.plugins.get(config.id)
        if known is not None:
            if config.model_copy(update={"enabled": True}) != known.config.model_copy(update={"enabled": True}):
                raise ValueError(f"sensor {config.id!r} is known with another configuration; to change "
                                 "it, add it under a new id (its plugin holds state built with the old one)")
            self.active.add(config.id)
            return
        try:
            self.registry.get(config.type)
        except KeyError:
            raise ValueError(f"unknown sensor type {config.type!r}") from None
        self._make_plugin(config.model_copy(update={"enabled": True}), running=True)

    def remove_sensor(self, sensor_id: str) -> None:
        """Unplug a sensor; its past factors stay, new readings are rejected."""
        if sensor_id not in self.plugins:
            raise KeyError(f"unknown sensor {sensor_id!r}")
        self.active.discard(sensor_id)

    def set_active(self, ids) -> None:
        ids = set(ids)
        unknown = ids - set(self.plugins)
        if unknown:
            raise KeyError(f"unknown sensors {sorted(unknown)}")
        self.active = ids

    @property
    def max_latency(self) -> float:
        return max((self.plugins[s].config.latency_s for s in self.active), default=0.0)

    # ------------------------------------------------------------------ states
    def _new_state_keys(self, t: float) -> StateKeys:
        i = self._n_states
        self._n_states += 1
        s = StateKeys(i, t, _X(i), _V(i), _B(i) if self.imu_model is not None else None)
        self._by_index[i] = s
        return s

    def _create_first_state(self) -> None:
        ini = self.rig.initial
        s = self._new_state_keys(ini.t)
        self.timeline.add(s)
        r = np.radians(ini.rpy_deg)
        pose = gtsam.Pose3(gtsam.Rot3.Ypr(r[2], r[1], r[0]), np.asarray(ini.position, float))
        vel = np.asarray(ini.velocity, float)
        pn = gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, math.radians(ini.rotation_sigma_deg)),
                                                    np.full(3, ini.position_sigma_m)])
        self.book.add(gtsam.PriorFactorPose3(s.pose, pose, pn), "prior")
        self.book.add(gtsam.PriorFactorVector(s.vel, vel, gtsam.noiseModel.Isotropic.Sigma(
            3, ini.velocity_sigma_mps)), "prior")
        self._pending_values[s.pose] = pose
        self._pending_values[s.vel] = vel
        if s.bias is not None:
            b0 = self.imu_model.bias0
            self.book.add(gtsam.PriorFactorConstantBias(s.bias, b0, gtsam.noiseModel.Diagonal.Sigmas(
                np.r_[np.full(3, ini.accel_bias_sigma), np.full(3, ini.gyro_bias_sigma)])), "prior")
            self._pending_values[s.bias] = b0

    def state_at(self, t: float) -> StateKeys:
        """The state at time t, creating or inserting one if needed."""
        s = self.timeline.find(t)
        if s is not None:
            return s
        first = self.timeline.first
        if t < first.t:
            raise _Reject("before the first state")
        s = self._new_state_keys(t)
        prev, nxt = self.timeline.neighbours(t)
        if nxt is not None:  # late reading: split the segment prev -> nxt (paper III-C)
            old = self._segments.pop((prev.index, nxt.index))
            self._awaiting.discard((prev.index, nxt.index))
            if old is not _AWAITING:
                for h in old:
                    self.book.remove(h)
                if self.imu_model is not None:
                    self.imu_model.forget(prev.t, nxt.t)
            self._segments[(s.index, nxt.index)] = _AWAITING
            self._awaiting.add((s.index, nxt.index))
        self._segments[(prev.index, s.index)] = _AWAITING
        self._awaiting.add((prev.index, s.index))
        self.timeline.add(s)
        return s

    def _state_ready(self, s: StateKeys) -> bool:
        return s.pose in self._committed or s.pose in self._pending_values

    def _estimate(self, s: StateKeys):
        """Current pose, velocity and IMU bias of a ready state."""
        if s.pose in self._committed:
            pose = self.isam.calculateEstimatePose3(s.pose)
            vel = self.isam.calculateEstimateVector(s.vel)
            bias = (self.isam.calculateEstimateConstantBias(s.bias) if s.bias is not None else None)
        else:
            pose, vel = self._pending_values[s.pose], self._pending_values[s.vel]
            bias = self._pending_values.get(s.bias) if s.bias is not None else None
        return pose, vel, bias

    def _build_segments(self, horizon: float) -> None:
        """Build the awaiting process-model segments whose data is complete."""
        awaiting = sorted(self._awaiting, key=lambda k: self._state_by_index(k[0]).t)
        for ia, ib in awaiting:
            a, b = self._state_by_index(ia), self._state_by_index(ib)
            if not self._state_ready(a):
                continue
            model = self._model_for(a, b, horizon)
            if model is None:
                continue
            self._segments[(ia, ib)] = [self.book.add(f, "motion") for f in model.factors(a, b)]
            self._awaiting.discard((ia, ib))
            if not self._state_ready(b):
                pose, vel, bias = self._estimate(a)
                p, v = model.predict(pose, vel, bias if bias is not None else gtsam.imuBias.ConstantBias(),
                                     a.t, b.t)
                self._pending_values[b.pose] = p
                self._pending_values[b.vel] = np.asarray(v)
                if b.bias is not None:
                    self._pending_values[b.bias] = bias

    def _model_for(self, a: StateKeys, b: StateKeys, horizon: float):
        imu = self.imu_model
        if imu is None:
            return self.cv_model
        if imu.bridges(a.t, b.t):
            return imu
        # the samples needed may still arrive: the one just after b.t is due within
        # max_gap_s, plus the latency already in the horizon
        if self.imu_id in self.active and b.t + imu.noise.max_gap_s > horizon:
            return None
        # no more IMU data can come for this span: hold the last sample over a short
        # tail, bridge a real hole by constant velocity
        return imu if imu.bridges(a.t, b.t, tail_ok=True) else self.cv_model

    def _state_by_index(self, i: int) -> StateKeys:
        return self._by_index[i]

    def _make_fillers(self, horizon: float) -> None:
        """A state every state_interval_s where no reading made one, decided only
        once no reading for that span can still arrive (so the states made do
        not depend on the arrival order)."""
        dt = self.cfg.state_interval_s
        eps = 1e-9
        while True:
            a = self.timeline.find(self._filler_cursor) or self.timeline.neighbours(self._filler_cursor)[0]
            nxt = self.timeline.after(a)
            if nxt is not None and nxt.t - a.t <= dt + eps:
                if nxt.t > horizon:
                    return
                self._filler_cursor = nxt.t
                continue
            if a.t + dt > horizon:
                return
            self.state_at(a.t + dt)
            self._filler_cursor = a.t + dt

    # ------------------------------------------------------------------ bias blocks
    def bias_key(self, plugin: SensorPlugin, s: StateKeys) -> int:
        bc = self._bias_chains.get(plugin.id)
        if bc is None:
            bc = self._bias_chains[plugin.id] = _BiasChain(plugin)
        key = bc.by_state.get(s.index)
        if key is not None:
            return key
        spec = plugin.bias_block()
        key = self.new_key(int(np.size(spec.initial)) if not hasattr(spec.initial, "dim") else spec.initial.dim())
        bc.by_state[s.index] = key
        prev, nxt, replaced = bc.chain.insert(s.t, (s.t, key))
        if replaced is not None:
            self.book.remove(replaced)
        if prev is not None:
            bc.chain.segments[(prev, (s.t, key))] = self.book.add(spec.between(prev[1], key, s.t - prev[0]), "bias")
        if nxt is not None:
            bc.chain.segments[((s.t, key), nxt)] = self.book.add(spec.between(key, nxt[1], nxt[0] - s.t), "bias")
        if prev is None:  # the prior sits on the earliest block, whatever the arrival order
            if bc.prior is not None:
                self.book.remove(bc.prior)
            bc.prior = self.book.add(spec.prior(key), "bias")
        self._pending_values[key] = spec.initial
        return key

    def new_key(self, dim: int = 3) -> int:
        """A fresh key for a plugin-owned variable of tangent dimension `dim`."""
        if dim not in _AUX_CHARS:
            raise ValueError(f"plugin variables of dimension {dim} are not supported (1..9)")
        self._n_aux += 1
        return gtsam.symbol(_AUX_CHARS[dim], self._n_aux)

    # ------------------------------------------------------------------ input
    def process(self, m: Measurement) -> list[Solution]:
        """Take one measurement (in arrival order); returns the solutions of
        the periodic updates that became due before it."""
        sols: list[Solution] = []
        if not (math.isfinite(m.t_arrival) and math.isfinite(m.t_valid)):
            self._reject(m, "non-finite time")
            return sols
        if m.t_arrival < self.clock - 1e-9:
            self._reject(m, "arrival time going backwards")
            return sols
        if m.t_arrival > self.clock + self.cfg.max_clock_jump_s:
            # a wrong clock (say a Unix time among times since start) would otherwise make
            # an update per output period up to it, and then reject every good reading
            self._reject(m, "arrival time jumps ahead by more than max_clock_jump_s")
            return sols
        try:  # a reading rejected on its own merits does not move the clock
            self._check_reading(m)
        except _Reject as r:
            self._reject(m, str(r))
            return sols
        except Exception as e:  # a value numpy cannot read, say
            self._reject(m, f"unreadable reading: {type(e).__name__}: {e}")
            return sols
        # the update at T takes every reading that arrived by T
        sols = self._ticks_before(m.t_arrival, inclusive=False)
        self.clock = max(self.clock, m.t_arrival)
        try:
            self._accept(m)
            self._last_valid = max(self._last_valid, m.t_valid)
        except _Reject as r:
            self._reject(m, str(r))
        except Exception as e:  # a plugin bug must not take the estimator down
            log.exception("sensor %s raised on a reading at t=%.3f", m.sensor_id, m.t_valid)
            self._reject(m, f"plugin error: {type(e).__name__}: {e}")
        return sols

    def advance(self, t: float) -> list[Solution]:
        """Move the arrival clock to t without a reading (a live loop calls this
        at the output rate, so updates happen even when sensors fall silent)."""
        sols = self._ticks_before(t, inclusive=True)
        self.clock = max(self.clock, t)
        return sols

    def _ticks_before(self, t: float, inclusive: bool) -> list[Solution]:
        """Run the periodic updates due before time t (at t too if inclusive)."""
        sols = []
        while self._next_tick < t or (inclusive and self._next_tick == t):
            sol = self._tick(self._next_tick)
            if sol is not None:
                sols.append(sol)
            self._next_tick += 1.0 / self.cfg.output_rate_hz
        return sols

    def _check_reading(self, m: Measurement) -> None:
        """The checks of a reading on its own (no state of the estimator needed)."""
        plugin = self.plugins.get(m.sensor_id)
        if plugin is None:
            raise _Reject("unknown sensor")
        if m.sensor_id not in self.active:
            raise _Reject("sensor not active")
        if m.t_valid > m.t_arrival + 1e-9:
            raise _Reject("valid after its arrival")
        v = np.asarray(m.value)
        if v.ndim != 1:
            raise _Reject(f"value must be 1-D (got shape {v.shape})")
        if plugin.value_size is not None and v.size != plugin.value_size:
            raise _Reject(f"wrong value size {v.size} (expected {plugin.value_size})")
        if not np.all(np.isfinite(v)):
            raise _Reject("non-finite value")
        if v.size and np.max(np.abs(v)) > _VALUE_LIMIT:
            raise _Reject(f"value out of range (|x| > {_VALUE_LIMIT:g})")
        if m.covariance is not None:
            c = np.asarray(m.covariance)
            if c.size != v.size ** 2 or not np.all(np.isfinite(c)):
                raise _Reject("bad covariance size or value")
            C = c.reshape(v.size, v.size)
            ev = np.linalg.eigvalsh(C) if np.allclose(C, C.T) else np.zeros(1)
            if ev.min() <= 0:
                raise _Reject("covariance not symmetric positive definite")
            # a sigma below 1e-9 (in the value's units) or a condition number above 1e12
            # is a unit or scaling error, and would let this one reading override the graph
            if ev.min() < 1e-18 or ev.max() > 1e12 * ev.min():
                raise _Reject("covariance degenerate (a sigma below 1e-9 or condition number above 1e12)")

    def _accept(self, m: Measurement) -> None:
        plugin = self.plugins[m.sensor_id]
        if m.t_valid < self.clock - self.cfg.max_delay_s:
            raise _Reject("older than max_delay_s")
        if m.t_valid < self.timeline.first.t - self.cfg.state_merge_s:
            raise _Reject("before the first state")
        reason = plugin.check(m)
        if reason:
            raise _Reject(reason)
        if plugin.motion_model() is not None:
            try:
                plugin.ingest(m)
            except ValueError as e:
                raise _Reject(str(e)) from None
            return
        self._check_duplicate(m)
        for t in plugin.times(m):  # create or insert the states first (a split may be needed)
            self.state_at(t)
        for f in plugin.factors(m, _Context(self, plugin)):
            self.book.add(f, plugin.config.type)

    def _check_duplicate(self, m: Measurement) -> None:
        """The same reading twice (a re-sent message) would count its information
        twice. Kept for max_delay_s of arrival time: an older copy is rejected anyway."""
        seen = self._seen.get(m.sensor_id)
        if seen is None:
            seen = self._seen[m.sensor_id] = (set(), deque())
        keys, order = seen
        while order and order[0][0] < self.clock - self.cfg.max_delay_s:
            keys.discard(order.popleft()[1])
        k = (float(m.t_valid), np.asarray(m.value, float).tobytes())
        if k in keys:
            raise _Reject("duplicate reading (same time and value)")
        keys.add(k)
        order.append((m.t_arrival, k))

    def _reject(self, m: Measurement, reason: str) -> None:
        k = (m.sensor_id, reason)
        self.rejections[k] += 1
        if self.rejections[k] <= 3:
            log.warning("rejected %s reading at t=%.3f: %s", m.sensor_id, m.t_valid, reason)

    # ------------------------------------------------------------------ updates
    def _tick(self, t_update: float, horizon: float | None = None, final: bool = False) -> Solution | None:
        """One periodic update. `horizon`: no reading valid before it can still
        arrive. `final`: no reading at all can arrive any more."""
        t0 = time.perf_counter()
        if horizon is None:
            horizon = t_update - self.max_latency
        self._make_fillers(horizon)
        self._build_segments(math.inf if final else horizon)
        for sid in sorted(self.active):  # plugins that batch their readings (cameras) add factors now
            hook = getattr(self.plugins[sid], "before_update", None)
            if hook is not None:
                hook(_Context(self, self.plugins[sid]), horizon)
        self._commit()
        sol = self._solution(t_update, time.perf_counter() - t0)
        if sol is not None:
            self.solutions.append(sol)
        return sol

    def _commit(self, extra_iterations: int = 0) -> None:
        ready = lambda k: k in self._committed or k in self._pending_values  # noqa: E731
        handles = self.book.take_ready(ready)
        removed = self.book.take_removals()
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for h in handles:
            graph.add(h.factor)
            for k in h.keys:
                if k not in self._committed and not values.exists(k):
                    _insert(values, k, self._pending_values.pop(k))
        if graph.size() or removed:
            try:
                res = self.isam.update(graph, values, removed)
            except RuntimeError as e:
                # the readings' checks should keep this from happening; if it does, no
                # exception reaches the caller, and a caller judging a run (selection
                # windows, full runs) must see that it failed
                self.failed_updates.append(f"{type(e).__name__}: {e}")
                log.error("iSAM2 update failed (sensors %s, new factors %s): %s", ",".join(sorted(self.active)),
                          dict(Counter(h.tag for h in handles)), str(e).strip().splitlines()[0:2])
                if self.rebuild_on_failure:
                    self._rebuild(handles, values)
                else:
                    self._drop(handles)
                return
            self.last_isam_result = res  # for diagnostics: relinearized / re-eliminated counts
            self.book.committed(handles, res.getNewFactorsIndices())
            self._committed.update(values.keys())
            if self.records is not None:
                self.records.append(UpdateRecord(graph, values, removed))
        for _ in range(extra_iterations):
            self.isam.update()
            if self.records is not None:
                self.records.append(UpdateRecord(gtsam.NonlinearFactorGraph(), gtsam.Values(), []))

    def _rebuild(self, handles: list[FactorHandle], values: gtsam.Values) -> None:
        """After a failed update, whose Bayes tree iSAM2 may have left half
        changed: a new iSAM2 from the factors committed before, at their
        linearization point, plus this update's priors, motion and bias
        factors, so its states still get solved and later ones chain on; the
        sensors' new factors are dropped and counted. (Without this the failed
        update's states stayed unsolved, and the solution stopped there.) If
        that fails too, only the factors committed before are kept; the values
        no kept factor needs are dropped with their factors."""
        keep = [h for h in handles if h.tag in _STRUCTURAL]
        old = list(self.book.live.values())
        committed = gtsam.Values(self.isam.getLinearizationPoint())
        for k in list(committed.keys()):
            if k not in self._committed:   # inserted by the failed update
                committed.erase(k)
        for attempt in (keep, []):
            graph = gtsam.NonlinearFactorGraph()
            for h in old + attempt:
                graph.add(h.factor)
            needed = {k for h in attempt for k in h.keys} - self._committed
            init = gtsam.Values(committed)
            new = gtsam.Values(values)
            for k in list(new.keys()):
                if k not in needed:
                    new.erase(k)
            init.insert(new)
            isam = gtsam.ISAM2(self.isam_params)
            try:
                res = isam.update(graph, init)
            except RuntimeError as e:
                log.error("rebuilding iSAM2 %s failed: %s", "with this update's motion factors" if attempt
                          else "from the committed factors", str(e).strip().splitlines()[0:1])
                continue
            dropped = [h for h in handles if h not in attempt]
            self._drop(dropped)
            self.isam, self.last_isam_result = isam, res
            self.book.recommitted(old + attempt, res.getNewFactorsIndices())
            self._committed.update(new.keys())
            self.rebuilds += 1
            log.warning("iSAM2 rebuilt from %d factors; %d new factors dropped", graph.size(), len(dropped))
            return
        self._drop(handles)   # nothing could be rebuilt: go on with iSAM2 as it is

    def _drop(self, handles: list[FactorHandle]) -> None:
        self.book.dropped(handles)
        for h in handles:
            self.rejections[(h.tag, "dropped: iSAM2 update failed")] += 1

    def _latest_solved(self) -> StateKeys | None:
        for s in reversed(self.timeline):
            if s.pose in self._committed:
                return s
        return None

    def _solution(self, t_update: float, wall: float) -> Solution | None:
        s = self._latest_solved()
        if s is None:
            return None
        return Solution(t_update, s.t, s.index, self.isam.calculateEstimatePose3(s.pose),
                        np.asarray(self.isam.calculateEstimateVector(s.vel)),
                        self.position_covariance(s), wall)

    def finish(self, iterations: int = 5) -> list[Solution]:
        """No more readings will come: make the remaining states up to the last
        time of validity seen, commit everything and iterate iSAM2."""
        end = self._last_valid
        sol = self._tick(max(self._next_tick, self.clock), horizon=end, final=True)
        self._commit(extra_iterations=iterations)
        return [sol] if sol is not None else []

    # ------------------------------------------------------------------ results
    def batch_estimate(self, max_iterations: int = 100) -> gtsam.Values:
        """Converged batch (Levenberg-Marquardt) solution of the graph iSAM2 holds,
        started from iSAM2's estimate: the full-SLAM optimum, independent of the
        order and timing of the incremental updates."""
        graph = self.isam.getFactorsUnsafe()
        p = gtsam.LevenbergMarquardtParams()
        p.setRelativeErrorTol(1e-14)
        p.setAbsoluteErrorTol(1e-14)
        p.setMaxIterations(max_iterations)
        return gtsam.LevenbergMarquardtOptimizer(graph, self.isam.calculateEstimate(), p).optimize()

    def trajectory(self, batch: bool = False):
        """Smoothed estimate of every solved state: (t, Pose3, velocity), by time.
        batch=True returns the converged batch solution instead of iSAM2's."""
        est = self.batch_estimate() if batch else self.isam.calculateEstimate()
        out = []
        for s in self.timeline:
            if est.exists(s.pose):
                out.append((s.t, est.atPose3(s.pose), est.atVector(s.vel)))
        return out

    def position_covariance(self, s: StateKeys) -> np.ndarray:
        """3x3 position covariance of a solved state, in the navigation frame
        (iSAM2's Pose3 marginal is in the body frame)."""
        pose = self.isam.calculateEstimatePose3(s.pose)
        R = pose.rotation().matrix()
        return R @ self.isam.marginalCovariance(s.pose)[3:, 3:] @ R.T

    def bias_keys(self, sensor_id: str) -> dict[float, int]:
        """State time -> key of this sensor's own bias block."""
        bc = self._bias_chains.get(sensor_id)
        return {} if bc is None else {self._by_index[i].t: k for i, k in bc.by_state.items()}

    def factor_count(self, tag: str | None = None) -> int:
        return self.book.count(tag)

    def run(self, measurements, progress=None) -> list[Solution]:
        """Process a whole stream (already in arrival order) and finish."""
        for m in measurements:
            self.process(m)
            if progress is not None:
                progress()
        self.finish()
        return self.solutions


class _Reject(Exception):
    pass


class _Context:
    """The FactorContext a plugin sees while it turns one reading into factors."""

    def __init__(self, est: Estimator, plugin: SensorPlugin):
        self._est = est
        self._plugin = plugin
        self.rig = est.rig

    def state(self, t: float) -> StateKeys:
        return self._est.state_at(t)

    def bias_key(self, sensor_id: str, state: StateKeys) -> int:
        return self._est.bias_key(self._est.plugins[sensor_id], state)

    def new_key(self, dim: int = 3) -> int:
        return self._est.new_key(dim)

    def insert_value(self, key: int, value) -> None:
        dim = value.dim() if hasattr(value, "dim") else int(np.size(value))
        ch = chr(gtsam.Symbol(key).chr())
        if _AUX_CHARS.get(dim) != ch:
            raise ValueError(f"value of dimension {dim} for a key made with new_key(dim={_DIM_OF.get(ch)})")
        self._est._pending_values[key] = value

    def estimate(self, state: StateKeys):
        """(pose, velocity) of a state that is already solved or initialised, else None."""
        if not self._est._state_ready(state):
            return None
        pose, vel, _ = self._est._estimate(state)
        return pose, vel

    def value(self, key: int):
        """Current value of a plugin-owned variable (its estimate once solved)."""
        est = self._est
        if key in est._committed:
            return _value_of(est.isam, key)
        return est._pending_values.get(key)

    def add_factor(self, factor) -> FactorHandle:
        """Add a factor outside factors() (from before_update); the handle allows removing it."""
        return self._est.book.add(factor, self._plugin.config.type)

    def remove_factor(self, handle: FactorHandle) -> None:
        """Remove a factor this plugin added (pending: dropped; committed: removed from iSAM2)."""
        self._est.book.remove(handle)

    def marginal_covariance(self, key: int):
        """iSAM2's marginal covariance of a committed variable, else None."""
        if key not in self._est._committed:
            return None
        return self._est.isam.marginalCovariance(key)


def _value_of(isam: gtsam.ISAM2, key: int):
    """The estimate of one variable whatever its type."""
    for getter in ("calculateEstimatePose3", "calculateEstimatePoint3", "calculateEstimateVector",
                   "calculateEstimateDouble", "calculateEstimateConstantBias"):
        try:
            return getattr(isam, getter)(key)
        except RuntimeError:
            continue
    return isam.calculateEstimate().atOrientedPlane3(key)


def _insert(values: gtsam.Values, key: int, v) -> None:
    if isinstance(v, (float, int)):
        values.insert(key, float(v))
    else:
        values.insert(key, v)
