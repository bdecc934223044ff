"""The plug-and-play estimator: the facade over the input gate, the state
graph, the factor book and the backend.

Measurements come in arrival order. Each non-IMU reading gets a state at its
time of validity (inserted between two states if it is late, paper III-C);
a filler state is made when no reading came for `state_interval_s`. Factors
are collected and committed to the backend once per output interval (paper
III-D), each update yielding a Solution. With the fixed-lag backend (the
default) the states older than `lag_s` behind the data horizon are
marginalized at each update; their last smoothed estimate stays in the
trajectory. Sensors can be added and removed while it runs. Bad readings are
rejected with a counted reason, never applied.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter, deque
from dataclasses import dataclass

import gtsam
import numpy as np

from ..api import SensorPlugin, StateKeys
from ..factors.custom import callbacks
from ..measurement import Measurement
from ..rig import Rig, SensorConfig
from ..registry import SensorRegistry, default_registry
from . import innovation
from .backend import Backend, isam2_params, make_backend, read_value
from ..motion.constant_velocity import ConstantVelocityModel
from .noise_mixtures import NoiseMixtures
from .factor_book import STRUCTURAL, FactorBook, FactorHandle
from .input_gate import InputGate, category, is_time
from .state_graph import AUX_CHARS, DIM_OF, Reject, StateGraph, relinearize_thresholds

log = logging.getLogger(__name__)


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
    cpu_s: float = 0.0       # main-thread CPU time of the update
    callbacks: int = 0       # Python CustomFactor evaluations it made
    # 9x9 [rotation (body), position, velocity (navigation frame)], with
    # estimator.solution_covariance: full (else None: the position block only)
    covariance: np.ndarray | None = None


@dataclass
class Prediction:
    """Pose, velocity and covariance at any time after the last update."""
    t: float
    pose: gtsam.Pose3
    velocity: np.ndarray
    covariance: np.ndarray   # 9x9: rotation (body frame), position, velocity (navigation frame)
    from_t: float            # time of the solved state it was propagated from

    @property
    def position_cov(self) -> np.ndarray:
        return self.covariance[3:6, 3:6]


@dataclass
class UpdateRecord:
    """What one update handed to the backend (kept when record=True, for the bench)."""
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    removed: list[int]
    stamps: dict
    cutoff: float | None


class Estimator:
    def __init__(self, rig: Rig, registry: SensorRegistry | None = None, record: bool = False,
                 smoother: str | None = None):
        self.rig = rig
        self.smoother = smoother or rig.estimator.smoother
        # redescending losses and mixtures: their weights change with the estimate (Huber's
        # and Fair's do not switch a reading off, and keep the backend's defaults)
        robust = any((sc.robust is not None and sc.robust.kind not in ("huber", "fair"))
                     or (sc.params or {}).get("mixture") not in (None, False)
                     or sc.has_mixture for sc in rig.sensors)
        self.cfg = cfg = rig.estimator.resolved(self.smoother, robust)
        self.registry = registry or default_registry()
        self.plugins: dict[str, SensorPlugin] = {}   # every sensor known, active or not
        self.active: set[str] = set()
        self._nearest: set[str] = set()              # sensors whose readings use the nearest state
        self._deferred: list[Measurement] = []       # their readings not attached yet
        self.motion_id: str | None = None
        self.motion = None
        self.noise_mixtures = NoiseMixtures()        # the rig's `mixture` of each sensor that has one
        for sc in rig.sensors:
            self._make_plugin(sc)
        if self.motion is None:
            self.motion = ConstantVelocityModel(cfg.cv_accel_sigma, math.radians(cfg.cv_rot_sigma_deg))
        self._check_lag()

        self.book = FactorBook()
        self.graph = StateGraph(cfg, self.motion, self.book, cfg.state_constraints())
        self.graph.estimate_of = self._read_state
        self.gate = InputGate(cfg, rig.initial.t)
        thresholds = relinearize_thresholds(cfg, self.motion.variables)
        self.backend: Backend = make_backend(self.smoother, isam2_params(cfg, thresholds,
                                                                         reuse_slots=self.smoother != "full"))
        self.solutions: list[Solution] = []
        self.records: list[UpdateRecord] | None = [] if record else None
        self.archive: list[tuple[float, gtsam.Pose3, np.ndarray]] = []  # marginalized states' last estimates
        self.failed_updates: list[str] = []   # backend errors the estimator went on after
        self.rebuilds = 0                      # backend rebuilt after a failed update
        self.factorization_fallbacks = 0       # Cholesky failed, QR took over
        # False: a caller that discards a run with a failed update anyway (a selection window)
        # saves the rebuild, a batch solve of the whole graph
        self.rebuild_on_failure = True
        self.last_update: object | None = None   # the backend's UpdateResult (diagnostics)
        self._next_tick = rig.initial.t + 1.0 / cfg.output_rate_hz
        self._last_valid = rig.initial.t
        self._joint: tuple[int, np.ndarray] | None = None   # (state index, 9x9) cached for predict
        self._cutoff: float | None = None   # the current update's cutoff, once known
        self._indeterminate: list | None = None   # why the backend could not be solved, until rebuilt
        self._gated: dict[str, list] = {}   # sensor -> its readings in a row beyond the innovation gate
        self.gate_overruled: Counter[str] = Counter()   # readings the gate held, then took
        self._nis: dict[str, deque] = {}   # sensor -> chi-square per dof of its recent readings
        self._refused_in_a_row: dict[str, int] = {}   # sensor -> readings refused far beyond the gate
        self._pred_cache: dict[int, tuple] = {}   # state index -> gate prediction, this update's
        self._held: list[Measurement] = []   # readings far ahead of the clock, until confirmed
        self._contradicted = 0   # readings since that arrived well before them
        self.graph.create_first_state(rig.initial)

    # ------------------------------------------------------------------ views
    @property
    def timeline(self):
        return self.graph.timeline

    @property
    def next_update(self) -> float:
        """Arrival time of the next periodic update (it runs before the first
        reading that arrives after it)."""
        return self._next_tick

    @property
    def rejections(self) -> Counter:
        return self.gate.rejections

    @property
    def clock(self) -> float:
        return self.gate.clock

    @property
    def n_states(self) -> int:
        """States made over the whole run (the timeline holds the window's)."""
        return self.graph.n_states

    @property
    def window_edge(self) -> float:
        """States before this time have been marginalized (-inf: none)."""
        return self.graph.edge

    def _check_lag(self) -> None:
        if self.smoother == "full":
            return
        need = max((s.latency_s for s in self.rig.sensors), default=0.0) + self.cfg.state_interval_s \
            + 1.0 / self.cfg.output_rate_hz
        if self.cfg.lag_s < need:
            raise ValueError(f"estimator.lag_s = {self.cfg.lag_s:g} s is too short for this rig: a reading "
                             f"may arrive up to its latency late and must still find its states in the window; "
                             f"use at least max latency + state_interval_s + one output period = {need:g} s")

    # ------------------------------------------------------------------ sensors
    def _make_plugin(self, sc: SensorConfig, running: bool = False) -> SensorPlugin:
        """Build and register a sensor's plugin; every check comes before any change."""
        cls = self.registry.get(sc.type)
        mode = sc.attach or cls.attach_modes[0]
        if mode not in cls.attach_modes:
            raise ValueError(f"sensor {sc.id!r}: a {sc.type} cannot attach to the {mode!r} state "
                             f"(it can: {', '.join(cls.attach_modes)})")
        if sc.has_mixture and not cls.noise_mixture:
            raise ValueError(f"sensor {sc.id!r}: a {sc.type} takes no `mixture` ({cls.noise_mixture_note})")
        plugin = cls(sc, self.rig)
        mm = plugin.motion_model()
        if mm is not None:
            if self.motion_id is not None:
                raise ValueError(f"sensor {sc.id!r}: only one motion source is supported; "
                                 f"{self.motion_id!r} already provides one")
            if running:  # the states made so far lack its model's variables
                raise ValueError(f"a motion source ({sc.type}) cannot be plugged in after start: declare it "
                                 "in the rig with enabled: false and add it later")
            self.motion, self.motion_id = mm, sc.id
        self.plugins[sc.id] = plugin
        self.noise_mixtures.add(sc.id, sc.mixture)
        if mode == "nearest":
            self._nearest.add(sc.id)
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
        if self.smoother != "full" and config.latency_s + self.cfg.state_interval_s > self.cfg.lag_s:
            raise ValueError(f"sensor {config.id!r}: latency {config.latency_s:g} s does not fit the "
                             f"fixed-lag window (estimator.lag_s = {self.cfg.lag_s:g} s)")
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
    def state_at(self, t: float) -> StateKeys:
        """The state at time t, creating or inserting one if needed."""
        return self.graph.state_at(t)

    def is_solved(self, s: StateKeys) -> bool:
        return s.pose in self.graph.committed

    def _read_state(self, s: StateKeys):
        b = self.backend
        try:
            pose = b.value(s.pose, "calculateEstimatePose3")
            vel = b.value(s.vel, "calculateEstimateVector")
            own = tuple(b.value(k, var.getter) for var, k in zip(self.motion.variables, s.motion))
        except RuntimeError as e:
            # iSAM2 took the update but cannot back-substitute (an indeterminate system that
            # QR only finds when solving): carry on from the linearization point, and
            # rebuild before the next update
            if self._indeterminate is None:
                self._indeterminate = str(e).strip().splitlines()[0:2]
                log.error("state %d cannot be solved: %s", s.index, self._indeterminate)
            lp = b.linearization_point()
            pose, vel = lp.atPose3(s.pose), lp.atVector(s.vel)
            own = tuple(var.read(lp, k) for var, k in zip(self.motion.variables, s.motion))
        return pose, vel, own

    def bias_key(self, plugin: SensorPlugin, s: StateKeys) -> int:
        return self.graph.bias_key(plugin, s)

    def new_key(self, dim: int = 3) -> int:
        """A fresh key for a plugin-owned variable of tangent dimension `dim`."""
        return self.graph.new_key(dim)

    # ------------------------------------------------------------------ input
    def process(self, m: Measurement) -> list[Solution]:
        """Take one measurement (in arrival order); returns the solutions of
        the periodic updates that became due before it."""
        try:  # a reading refused on its own merits does not move the clock
            self.gate.arrival(m)
            plugin = self.plugins.get(m.sensor_id)
            self.gate.check_reading(m, plugin, m.sensor_id in self.active)
            self.gate.check_age(m)
            reason = plugin.check(m)
            if reason:   # a plugin's reason may carry the values: count it by kind
                raise Reject(category(reason), reason)
        except Reject as r:
            self.gate.reject(m, *r.args)
            return []
        except Exception as e:  # a value numpy cannot read, say
            self.gate.reject(m, f"unreadable reading ({type(e).__name__})", str(e))
            return []
        sols = self._release_held(m)
        if m.t_arrival > self.gate.clock + self.cfg.clock_confirm_s:
            # one reading must not move the clock far ahead of the others (a wrong stamp
            # would make every other sensor's readings "going backwards"): it waits until
            # another sensor, or advance(), confirms its time (_release_held)
            self._held.append(m)
            return sols
        return sols + self._take(m)

    _AHEAD = "arrival time ahead of the other readings' (a wrong clock?)"

    def _release_held(self, m: Measurement | None, t: float | None = None) -> list[Solution]:
        """The readings held ahead of the clock (in arrival order) are taken once
        their time is confirmed: by a reading of another sensor that arrives at
        about their time, by advance(t), by the held sensor itself when it is
        the only active one, or by three of its readings in a row at its own
        rate (a sensor that resumed alone after a gap). They are refused once
        two readings arrived well before them (the other sensors' clock goes on
        where it was)."""
        h = self._held
        if not h:
            return []
        first = h[0]
        tol = self.cfg.clock_confirm_s
        if m is None:   # advance(t)
            ok = t >= first.t_arrival - tol
        elif m.t_arrival < first.t_arrival - tol:
            self._contradicted += 1
            if self._contradicted >= 2:
                for x in h:
                    self.gate.reject(x, self._AHEAD)
                self._held, self._contradicted = [], 0
            return []
        elif m.sensor_id != first.sensor_id and all(x.sensor_id == first.sensor_id for x in h):
            ok = True
        elif self.active == {first.sensor_id} and m.t_valid > first.t_valid:
            ok = True
        else:
            ok = self._steady(h + [m])
        if not ok:
            return []
        self._held, self._contradicted = [], 0
        sols = []
        for x in h:
            sols += self._take(x)
        return sols

    def _steady(self, ms: list[Measurement]) -> bool:
        """Three or more readings of one sensor at about its rate, in order."""
        if len(ms) < 3 or len({x.sensor_id for x in ms}) != 1 or ms[0].sensor_id not in self.plugins:
            return False
        period = 1.0 / self.plugins[ms[0].sensor_id].config.rate_hz
        gaps = np.diff([x.t_valid for x in ms])
        return bool(np.all(gaps > 0.5 * period) and np.all(gaps < 1.5 * period))

    def _take(self, m: Measurement) -> list[Solution]:
        sols: list[Solution] = []
        # the update at T takes every reading that arrived by T
        if self._next_tick < m.t_arrival:
            sols = self._ticks_before(m.t_arrival, inclusive=False)
        if m.t_arrival > self.gate.clock:
            self.gate.clock = m.t_arrival
        if self._admit(m, self._accept) and m.t_valid > self._last_valid:
            self._last_valid = m.t_valid
        return sols

    def _admit(self, m: Measurement, take) -> bool:
        """take(m); a Reject or a plugin's error is a counted rejection of m."""
        try:
            take(m)
            return True
        except Reject as r:
            self.gate.reject(m, *r.args)
        except Exception as e:  # a plugin bug must not take the estimator down
            log.exception("sensor %s raised on a reading at t=%.3f", m.sensor_id, m.t_valid)
            self.gate.reject(m, f"plugin error ({type(e).__name__})", str(e))
        return False

    def _hook(self, sid: str, name: str, *args) -> None:
        """A plugin's per-update hook; its error is logged and counted, the run goes on."""
        try:
            getattr(self.plugins[sid], name)(*args)
        except Exception as e:   # a plugin bug must not take the estimator down
            log.exception("sensor %s raised in %s", sid, name)
            self.gate.rejections[(sid, f"plugin error in {name}: {type(e).__name__}")] += 1

    def advance(self, t: float) -> list[Solution]:
        """Move the arrival clock to t without a reading (a live loop calls this
        at the output rate, so updates happen even when sensors fall silent)."""
        if not is_time(t) or not math.isfinite(t):
            raise ValueError(f"advance({t!r}): the time must be a finite number of seconds")
        if t > self.gate.clock + self.cfg.max_clock_jump_s:
            raise ValueError(
                f"advance({t:.6g}) is {t - self.gate.clock:.6g} s past the clock ({self.gate.clock:.6g} s), "
                f"more than max_clock_jump_s ({self.cfg.max_clock_jump_s:g} s): a Unix or millisecond "
                "time among times since start? Advance in steps across a real gap that long")
        sols = self._release_held(None, t)
        sols += self._ticks_before(t, inclusive=True)
        self.gate.clock = max(self.gate.clock, t)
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

    def _accept(self, m: Measurement) -> None:
        plugin = self.plugins[m.sensor_id]   # checked on its own in process(): value, age, type
        first = self.graph.timeline.first
        if m.t_valid < first.t - self.cfg.state_merge_s:
            raise Reject("older than the fixed-lag window" if self.graph.edge > -math.inf
                         else "before the first state")
        if m.sensor_id == self.motion_id:
            try:
                plugin.ingest(m)
            except ValueError as e:
                raise Reject(category(str(e)), str(e)) from None
            return
        self.gate.check_duplicate(m)
        if m.sensor_id in self._nearest:   # attached once every state near it is known
            self._deferred.append(m)
            self.gate.remember(m)
            return
        for t in plugin.times(m):  # create or insert the states first (a split may be needed)
            self.graph.state_at(t)
        self._add_factors(m, plugin, _Context(self, plugin))
        self.gate.remember(m)   # after its factors: a refused reading's copy is not a duplicate

    def _add_factors(self, m: Measurement, plugin: SensorPlugin, ctx: "_Context") -> None:
        factors = list(plugin.factors(m, ctx))
        if m.sensor_id in self.noise_mixtures:   # not one Gaussian: no chi-square gate
            factors = self.noise_mixtures.wrap(m.sensor_id, m.t_valid, factors)
        elif plugin.gaussian and self._gate(m, factors):
            return
        for f in factors:
            ctx.add_factor(f, m.t_valid)

    def _gate(self, m: Measurement, factors: list) -> bool:
        """The innovation gate (core/innovation.py). True: the reading is not
        added now (refused, or held)."""
        sig = self.cfg.innovation_gate_sigmas
        if sig is None or not factors:
            return False
        s = next((self.graph.by_index.get(gtsam.Symbol(k).index()) for k in factors[0].keys()
                  if chr(gtsam.Symbol(k).chr()) == "x"), None)
        if s is None or not innovation.gateable(factors, s.pose, s.vel):
            return False
        pred = self._predicted(s)
        if pred is None:
            return False
        x, dof = innovation.chi_square(factors, pred[0], pred[1], s.pose, s.vel)
        sid = m.sensor_id
        recent = self._nis.setdefault(sid, deque(maxlen=innovation.HISTORY))
        bound = innovation.bound(sig, dof, recent)   # from the readings before this one
        recent.append(x / dof)
        held = self._gated.setdefault(sid, [])
        if x <= bound:
            self._refused_in_a_row[sid] = 0
            # the estimate agrees with this reading: a held one still beyond the bound was the
            # odd one out; one within it (the bound grew) is taken
            for hm, fs, hx, hdof in self._gated.pop(sid):
                b = innovation.bound(sig, hdof, recent)
                if hx <= b:
                    self._take_gated(hm, fs)
                else:
                    self.gate.reject(hm, "beyond the innovation gate", f"chi-square {hx:.4g} with {hdof} dof, bound {b:.3g}")
            return False
        far = self.cfg.innovation_refuse_sigmas
        if far is not None and x > innovation.bound(far, dof, recent) \
                and self._refused_in_a_row.get(sid, 0) < self.cfg.innovation_gate_reopen:
            self._refused_in_a_row[sid] = self._refused_in_a_row.get(sid, 0) + 1
            self.gate.reject(m, "far beyond the innovation gate", f"chi-square {x:.4g} with {dof} dof")
            return True
        rate = self.plugins[sid].config.rate_hz
        if rate and 1.0 / rate > self.cfg.innovation_gate_hold_s:
            return False   # no next reading can come in time to decide: holding would only delay it
        if held:   # two in a row disagree with the estimate: the estimate is the likelier culprit
            log.info("%s: two readings in a row beyond the innovation gate: taking them", sid)
            for hm, fs, _, _ in self._gated.pop(sid):
                self._take_gated(hm, fs)
            self.gate_overruled[sid] += 1
            return False
        held.append((m, factors, x, dof))
        return True

    def _take_gated(self, m: Measurement, factors: list) -> None:
        """Add a reading the gate held, after all."""
        self.gate_overruled[m.sensor_id] += 1
        ctx = _Context(self, self.plugins[m.sensor_id])
        for f in factors:
            ctx.add_factor(f, m.t_valid)

    def _release_gated(self, before: float) -> None:
        """Held readings valid before `before` are taken (their wait is over, or
        their state would leave the window)."""
        for sid in [k for k, h in self._gated.items() if h and h[0][0].t_valid < before]:
            held = self._gated.pop(sid)
            if sid in self.plugins and sid in self.active:
                for hm, fs, _, _ in held:
                    self._take_gated(hm, fs)
            else:
                for hm, *_ in held:
                    self.gate.reject(hm, "sensor removed while the innovation gate held it")

    def _predicted(self, s: StateKeys):
        """(values of s's pose and velocity, their 9x9 covariance in the tangent
        space) for the gate, or None when there is no cheap one."""
        hit = self._pred_cache.get(s.index)
        if hit is not None:
            return hit
        try:
            if s.pose in self.graph.committed:
                pose, vel, _ = self._read_state(s)
                P = self.backend.joint_marginal_covariance([s.pose, s.vel])
            else:
                latest = self._latest_solved()
                if latest is None:   # before the first update: from the first state's prior
                    pose, vel, P = self._predicted_from_prior(s.t)
                elif s.t < latest.t:
                    return None
                else:
                    pr = self.predict(s.t)
                    pose, vel = pr.pose, pr.velocity
                    Ti = np.eye(9)
                    Ti[3:6, 3:6] = pose.rotation().matrix().T   # navigation-frame position -> body
                    P = Ti @ pr.covariance @ Ti.T
        except Exception:   # no prediction: the reading goes ungated, never lost
            log.debug("no prediction for the innovation gate at state %d", s.index, exc_info=True)
            return None
        v = gtsam.Values()
        v.insert(s.pose, pose)
        v.insert(s.vel, np.asarray(vel, float))
        self._pred_cache[s.index] = (v, P)
        return v, P

    def _predicted_from_prior(self, t: float):
        """Pose, velocity and tangent-space covariance at t, propagated from the
        first state's prior (the gate's prediction before anything is solved)."""
        ini = self.rig.initial
        first = self.graph.timeline.first
        pose, vel = self.graph.pending[first.pose], np.asarray(self.graph.pending[first.vel], float)
        rs = math.radians(ini.rotation_sigma_deg)
        ys = math.radians(ini.yaw_sigma_deg) if ini.yaw_sigma_deg is not None else rs
        sig = np.r_[rs, rs, ys, np.full(3, ini.position_sigma_m),
                    np.full(3, ini.velocity_sigma_mps)]
        P0 = np.diag(sig ** 2)
        T = np.eye(9)
        T[3:6, 3:6] = pose.rotation().matrix()
        own = tuple(self.graph.pending[k] for k in first.motion)
        p, v, F, Q = self.motion.propagate(pose, vel, own, first.t, t)
        Pn = F @ (T @ P0 @ T.T) @ F.T + Q
        Ti = np.eye(9)
        Ti[3:6, 3:6] = p.rotation().matrix().T
        return p, v, Ti @ Pn @ Ti.T

    def _attach_deferred(self, horizon: float) -> None:
        """Attach the deferred readings (sensors that use the nearest state) whose
        neighbourhood is complete: every state within nearest_state_s of them
        exists once the horizon is that far past, so the state chosen does not
        depend on the arrival order. Without one that near, a reading gets its
        own state."""
        r = self.cfg.nearest_state_s
        due = sorted((m for m in self._deferred if m.t_valid + r <= horizon), key=lambda m: m.t_valid)
        if not due:
            return
        self._deferred = [m for m in self._deferred if m.t_valid + r > horizon]
        for m in due:
            self._admit(m, self._attach)

    def _attach(self, m: Measurement) -> None:
        s = self.graph.nearest_state(m.t_valid, self.cfg.nearest_state_s) or self.graph.state_at(m.t_valid)
        plugin = self.plugins[m.sensor_id]
        self._add_factors(m, plugin, _Context(self, plugin, (m.t_valid, s)))

    # ------------------------------------------------------------------ updates
    def _tick(self, t_update: float, horizon: float | None = None, final: bool = False) -> Solution | None:
        """One periodic update. `horizon`: no reading valid before it can still
        arrive. `final`: no reading at all can arrive any more."""
        t0, c0, n0 = time.perf_counter(), time.thread_time(), callbacks()
        if horizon is None:
            horizon = t_update - self.max_latency
        self.graph.make_fillers(horizon)
        self._attach_deferred(math.inf if final else horizon)
        until = math.inf if final or self.smoother == "full" else horizon
        self.graph.horizon = horizon   # stamps of new plugin variables and of the bias chains' heads
        self.graph.build_segments(math.inf if final else horizon, self.motion_id in self.active, until)
        cutoff = None if self.smoother == "full" or final else horizon - self.cfg.lag_s
        self._cutoff = cutoff   # plugins may ask which states this update marginalizes
        wait = horizon - self.cfg.innovation_gate_hold_s
        if final:
            wait = math.inf
        elif cutoff is not None:   # and before the next update's cutoff passes them
            wait = max(wait, cutoff + 1.0 / self.cfg.output_rate_hz)
        self._release_gated(wait)
        for sid in sorted(self.active):  # plugins that batch their readings (cameras) add factors now
            self._hook(sid, "before_update", _Context(self, self.plugins[sid]), horizon)
        self._commit(cutoff)
        if self.noise_mixtures.due() and self.last_update is not None:
            self.noise_mixtures.learn(self.backend.estimate(), self.graph.edge)
        sol = self._solution(t_update)
        if sol is not None:
            sol.wall_s, sol.cpu_s = time.perf_counter() - t0, time.thread_time() - c0
            sol.callbacks = callbacks() - n0
            self.solutions.append(sol)
        return sol

    def _commit(self, cutoff: float | None = None, extra_iterations: int = 0) -> None:
        g = self.graph
        if self._indeterminate is not None:
            self.failed_updates.append(f"indeterminate after an update: {' '.join(self._indeterminate)}")
            self._indeterminate = None
            self.book.take_removals()            # their slots are the old backend's; live holds none of them
            self._rebuild([], gtsam.Values())   # afresh from what it holds, in a new order
        handles = self.book.take_ready(g.ready)
        removed = self.book.take_removals()
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for h in handles:
            graph.add(h.factor)
            for k in h.keys:
                if k not in g.committed and not values.exists(k):
                    _insert(values, k, g.pending.pop(k))
        new_keys = list(values.keys())
        stamps = g.commit_stamps(handles, new_keys)
        edge, leaving = self.backend.leaving(stamps, cutoff)
        if graph.size() or removed or leaving:
            self._archive(leaving)
            try:
                res = self.backend.update(graph, values, stamps, removed, cutoff)
            except RuntimeError as e:
                # the readings' checks should keep this from happening; if it does, no
                # exception reaches the caller, and a caller judging a run (selection
                # windows, full runs) must see that it failed
                self.failed_updates.append(f"{type(e).__name__}: {e}")
                log.error("backend update failed (sensors %s, new factors %s): %s", ",".join(sorted(self.active)),
                          dict(Counter(h.kind for h in handles)), str(e).strip().splitlines()[0:2])
                if self.backend.params.getFactorization() == "CHOLESKY":
                    # Cholesky squares the condition number: what fails it, QR solves. Go on with
                    # QR from here (rebuilt with this update's factors, so no reading is lost)
                    self.backend.params = isam2_params(   # the rebuild makes a new one with these
                        self.cfg.model_copy(update={"factorization": "QR"}),
                        relinearize_thresholds(self.cfg, self.motion.variables),
                        reuse_slots=self.smoother != "full")
                    self.factorization_fallbacks += 1
                    log.warning("switched the backend from Cholesky to QR")
                    self._rebuild(handles, values, everything=True)
                elif self.rebuild_on_failure:
                    self._rebuild(handles, values)
                else:
                    self._drop(handles)
                return
            self.last_update = res
            self.book.committed(handles, res.slots)
            g.committed.update(new_keys)
            self._joint = None
            self._pred_cache.clear()
            if self.records is not None:
                self.records.append(UpdateRecord(graph, values, removed, stamps, cutoff))
            if res.marginalized:
                for h in g.forget(res.marginalized, res.edge):
                    self.gate.rejections[(h.sensor or h.kind, "older than the fixed-lag window")] += 1
                for sid in self.plugins:
                    self._hook(sid, "purge", g.edge)
        for _ in range(extra_iterations):
            try:
                self.backend.iterate()
            except RuntimeError as e:   # an indeterminate system: the estimate stays as it is
                self.failed_updates.append(f"final iteration: {type(e).__name__}: {e}")
                log.error("final iteration failed: %s", str(e).strip().splitlines()[0:2])
                break
            if self.records is not None:
                self.records.append(UpdateRecord(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], {}, None))

    def _archive(self, keys) -> None:
        """Keep the last smoothed estimate of the states about to be marginalized."""
        if not keys:
            return
        keys = set(keys)
        for s in self.graph.timeline:
            if s.pose not in keys:
                break
            if s.pose in self.graph.committed:
                pose, vel, _ = self._read_state(s)
                self.archive.append((s.t, pose, np.asarray(vel)))

    def _rebuild(self, handles: list[FactorHandle], values: gtsam.Values, everything: bool = False) -> None:
        """After a failed update, whose Bayes tree the backend may have left
        half changed: a new backend from the factors committed before (with the
        marginals), at their linearization point, plus this update's priors,
        motion and bias factors, so its states still get solved and later ones
        chain on; the sensors' new factors are dropped and counted. If that
        fails too, only the factors committed before are kept. `everything`: try
        with all of this update's factors first (a new backend that may take them)."""
        g = self.graph
        keep = [h for h in handles if h.kind in STRUCTURAL]
        old = list(self.book.live.values())
        marginals = self.backend.marginal_factors()
        committed = gtsam.Values(self.backend.linearization_point())
        for k in list(committed.keys()):
            if k not in g.committed:   # inserted by the failed update
                committed.erase(k)
        for attempt in ((handles, keep, []) if everything else (keep, [])):
            graph = gtsam.NonlinearFactorGraph()
            for h in old + attempt:
                graph.add(h.factor)
            for f in marginals:
                graph.add(f)
            needed = {k for h in attempt for k in h.keys} - g.committed
            init = gtsam.Values(committed)
            new = gtsam.Values(values)
            for k in list(new.keys()):
                if k not in needed:
                    new.erase(k)
            init.insert(new)
            stamps = {k: g.stamps[k] for k in init.keys() if k in g.stamps}
            try:
                slots = self.backend.rebuild(graph, init, stamps)
            except RuntimeError as e:
                log.error("rebuilding the backend %s failed: %s", "with this update's motion factors" if attempt
                          else "from the committed factors", str(e).strip().splitlines()[0:1])
                continue
            dropped = [h for h in handles if h not in attempt]
            self._drop(dropped)
            self.book.recommitted(old + attempt, slots[:len(old) + len(attempt)])
            g.committed.update(new.keys())
            self._joint = None
            self._pred_cache.clear()
            self.rebuilds += 1
            log.warning("backend rebuilt from %d factors; %d new factors dropped", graph.size(), len(dropped))
            return
        self._drop(handles)   # nothing could be rebuilt: go on with the backend as it is

    def _drop(self, handles: list[FactorHandle]) -> None:
        self.book.dropped(handles)
        for h in handles:
            self.gate.rejections[(h.kind, "dropped: iSAM2 update failed")] += 1

    def _latest_solved(self) -> StateKeys | None:
        for s in reversed(self.graph.timeline):
            if s.pose in self.graph.committed:
                return s
        return None

    def _solution(self, t_update: float) -> Solution | None:
        s = self._latest_solved()
        if s is None:
            return None
        full = None
        try:
            pose, vel, _ = self._read_state(s)
            if self.cfg.solution_covariance == "full":
                T = np.eye(9)
                T[3:6, 3:6] = pose.rotation().matrix()   # Pose3's translation error is in the body frame
                full = T @ self.backend.joint_marginal_covariance([s.pose, s.vel]) @ T.T
                cov = full[3:6, 3:6]
            else:
                cov = self.position_covariance(s)
        except (RuntimeError, IndexError) as e:
            # a backend left without the state (every rebuild failed) or with an indeterminate
            # system: no solution this time, and the failure is on record
            self.failed_updates.append(f"readout: {type(e).__name__}: {e}")
            log.error("no solution at t=%.3f: reading state %d failed: %s", t_update, s.index,
                      str(e).strip().splitlines()[0:1])
            return None
        return Solution(t_update, s.t, s.index, pose, np.asarray(vel), cov, 0.0, covariance=full)

    def finish(self, iterations: int = 5) -> list[Solution]:
        """No more readings will come: make the remaining states up to the last
        time of validity seen, commit everything and iterate."""
        for x in self._held:   # nothing came to confirm their time
            self.gate.reject(x, self._AHEAD)
        self._held = []
        end = self._last_valid
        sols = []
        if self.smoother != "full":
            # the updates a reading valid at the end could still have come in: with them the
            # states leave the window with the same data whatever the order of arrival was
            sols = self._ticks_before(end + self.max_latency, inclusive=False)
        sol = self._tick(max(self._next_tick, self.gate.clock), horizon=end, final=True)
        self._commit(extra_iterations=iterations)
        return sols + ([sol] if sol is not None else [])

    # ------------------------------------------------------------------ prediction
    def predict(self, t: float) -> Prediction:
        """Pose, velocity and covariance at time t, propagated by the motion
        model (the IMU samples that came since, or constant velocity) from the
        latest solved state: IMU-rate output between the periodic updates."""
        s = self._latest_solved()
        if s is None:
            raise RuntimeError("no state solved yet")
        if t < s.t:
            raise ValueError(f"predict({t:.3f}) is before the latest solved state ({s.t:.3f} s): "
                             "read the solution or the trajectory instead")
        pose, vel, own = self._read_state(s)
        if self._joint is None or self._joint[0] != s.index:
            P = self.backend.joint_marginal_covariance([s.pose, s.vel])
            T = np.eye(9)
            T[3:6, 3:6] = pose.rotation().matrix()   # Pose3 translation error is in the body frame
            self._joint = (s.index, T @ P @ T.T)
        P = self._joint[1]
        p, v, F, Q = self.motion.propagate(pose, np.asarray(vel), own, s.t, t)
        return Prediction(t, p, np.asarray(v), F @ P @ F.T + Q, s.t)

    # ------------------------------------------------------------------ results
    def batch_estimate(self, max_iterations: int = 100) -> gtsam.Values:
        """Converged batch (Levenberg-Marquardt) solution of the graph the
        backend holds, started from its estimate: with the full-history
        backend the full-SLAM optimum, independent of the order and timing of
        the incremental updates; with fixed lag, that of the window."""
        p = gtsam.LevenbergMarquardtParams()
        p.setRelativeErrorTol(1e-14)
        p.setAbsoluteErrorTol(1e-14)
        p.setMaxIterations(max_iterations)
        graph = gtsam.NonlinearFactorGraph()
        fg = self.backend.factors()
        for i in range(fg.size()):
            if fg.exists(i):
                graph.add(fg.at(i))
        return gtsam.LevenbergMarquardtOptimizer(graph, self.backend.estimate(), p).optimize()

    def trajectory(self, batch: bool = False):
        """Smoothed estimate of every solved state: (t, Pose3, velocity), by time.
        States that left the fixed-lag window keep their last estimate.
        batch=True: the converged batch solution of the graph held instead."""
        est = self.batch_estimate() if batch else self.backend.estimate()
        out = list(self.archive)
        for s in self.graph.timeline:
            if est.exists(s.pose):
                out.append((s.t, est.atPose3(s.pose), est.atVector(s.vel)))
        return out

    def position_covariance(self, s: StateKeys) -> np.ndarray:
        """3x3 position covariance of a solved state, in the navigation frame
        (the Pose3 marginal is in the body frame)."""
        pose = self.backend.value(s.pose, "calculateEstimatePose3")
        R = pose.rotation().matrix()
        return R @ self.backend.marginal_covariance(s.pose)[3:, 3:] @ R.T

    def joint_marginal_information(self, keys: list[int]) -> np.ndarray:
        return self.backend.joint_marginal_information(keys)

    def estimate_values(self) -> gtsam.Values:
        """The backend's current estimate of every variable it holds."""
        return self.backend.estimate()

    def recent_factors(self, sensor_id: str, since: float) -> list:
        """The committed factors of one sensor valid at or after `since`."""
        return [h.factor for h in self.book.of_sensor(sensor_id, since)]

    def bias_keys(self, sensor_id: str) -> dict[float, int]:
        """State time -> key of this sensor's own bias block."""
        return self.graph.bias_keys(sensor_id)

    def factor_count(self, tag: str | None = None, sensor: str | None = None, window: bool = False) -> int:
        """Factors committed over the run and not removed (window=True: only those
        the backend holds now, outside the marginals)."""
        return self.book.count(tag, sensor) if window else self.book.total(tag, sensor)

    def run(self, measurements, progress=None) -> list[Solution]:
        """Process a whole stream (already in arrival order) and finish."""
        for m in measurements:
            self.process(m)
            if progress is not None:
                progress()
        self.finish()
        return self.solutions


class _Context:
    """The FactorContext a plugin sees while it turns one reading into factors."""

    def __init__(self, est: Estimator, plugin: SensorPlugin, attached: tuple | None = None):
        self._est = est
        self._plugin = plugin
        self.rig = est.rig
        self._attached = attached   # (t, state): a deferred reading's nearest state

    def state(self, t: float) -> StateKeys:
        if self._attached is not None and t == self._attached[0]:
            return self._attached[1]
        return self._est.graph.state_at(t)

    def offset(self, t: float) -> float:
        if self._attached is not None and t == self._attached[0]:
            return t - self._attached[1].t
        return 0.0

    def bias_key(self, sensor_id: str, state: StateKeys) -> int:
        return self._est.graph.bias_key(self._est.plugins[sensor_id], state)

    def new_key(self, dim: int = 3, persistent: bool = False) -> int:
        return self._est.graph.new_key(dim, persistent=persistent)

    def insert_value(self, key: int, value) -> None:
        dim = value.dim() if hasattr(value, "dim") else int(np.size(value))
        ch = chr(gtsam.Symbol(key).chr())
        if AUX_CHARS.get(dim) != ch:
            raise ValueError(f"value of dimension {dim} for a key made with new_key(dim={DIM_OF.get(ch)})")
        if not self._est.graph.is_live(key):
            raise ValueError("value for a variable that left the fixed-lag window")
        self._est.graph.pending[key] = value

    def estimate(self, state: StateKeys):
        """(pose, velocity) of a state that is already solved or initialised, else None."""
        g = self._est.graph
        if not g.is_live(state.pose) or not g.state_ready(state):
            return None
        pose, vel, _ = g.estimate(state)
        return pose, vel

    def value(self, key: int):
        """Current value of a plugin-owned variable (its estimate once solved)."""
        g = self._est.graph
        if key in g.committed:
            return read_value(self._est.backend, key)
        return g.pending.get(key)

    def add_factor(self, factor, t: float | None = None) -> FactorHandle | None:
        """Add a factor (from factors() or before_update); the handle allows
        removing it. A factor on a variable that left the fixed-lag window is
        not added (counted) and None is returned."""
        est, p = self._est, self._plugin
        if not all(est.graph.is_live(k) for k in factor.keys()):
            est.gate.rejections[(p.id, "factor on a variable that left the fixed-lag window")] += 1
            return None
        return est.book.add(factor, p.config.type, p.id, t)

    def remove_factor(self, handle: FactorHandle | None) -> None:
        """Remove a factor this plugin added (pending: dropped; committed: removed
        from the backend; marginalized: nothing to do)."""
        if handle is not None:
            self._est.book.remove(handle)

    def live(self, handle: FactorHandle | None) -> bool:
        return handle is not None and handle.live

    def in_window(self, state: StateKeys) -> bool:
        return self._est.graph.is_live(state.pose)

    def leaving(self, state: StateKeys) -> bool:
        c = self._est._cutoff
        return c is not None and state.t < c

    def marginal_covariance(self, key: int):
        """The backend's marginal covariance of a committed variable, else None."""
        if key not in self._est.graph.committed:
            return None
        return self._est.backend.marginal_covariance(key)


def _insert(values: gtsam.Values, key: int, v) -> None:
    if isinstance(v, (float, int)):
        values.insert(key, float(v))
    else:
        values.insert(key, v)
