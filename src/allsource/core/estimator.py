"""The plug-and-play estimator: the facade over the pipeline of stages.

Measurements come in arrival order and flow one way: the intake admits them
(the clock, the checks, holds ahead of the clock), the assembly attaches each
one to the state graph (a state at its time of validity, inserted between
two states if it is late, paper III-C) through the innovation gate into the
factor book, and once per output interval the scheduler has the assembly seal
a Transaction that the solver commits (paper III-D), each update yielding a
Solution. A filler state is made when no reading came for
`state_interval_s`. With the fixed-lag backend (the default) the states older
than `lag_s` behind the data horizon are marginalized at each update; their
last smoothed estimate stays in the trajectory. Sensors can be added and
removed while it runs. Bad readings are rejected with a counted reason, never
applied. The sensor types come from the registry the caller passes in.
"""

from __future__ import annotations

from collections import Counter, deque

import gtsam
import numpy as np

from ..api import SensorPlugin, StateKeys
from ..measurement import Measurement
from ..rig import Rig, SensorConfig
from .assembly import Assembly
from .factor_book import FactorBook
from .innovation import InnovationGate
from .integrity import IntegrityMonitor
from .intake import Intake
from .plugins import Plugins, Registry
from .scheduler import Scheduler
from .solver import Prediction, Solution, Solver
from .state_graph import StateGraph
from .transaction import Transaction

__all__ = ["Estimator", "Prediction", "Solution"]


class Estimator:
    """`registry`: where the sensor types come from (allsource.estimator passes
    the installed ones); `record`: keep each update's Transaction (`records`);
    `smoother`: fixed_lag or full (default: the rig's)."""

    def __init__(self, rig: Rig, registry: Registry, record: bool = False, smoother: str | None = None):
        self.rig = rig
        self.smoother = smoother or rig.estimator.smoother
        # redescending losses and mixtures: their weights change with the estimate
        self.cfg = cfg = rig.estimator.resolved(self.smoother, any(sc.reweighted for sc in rig.sensors))
        self.registry = registry
        self.sensors = Plugins(rig, registry, cfg, self.smoother)
        self.book = FactorBook()
        self.graph = StateGraph(cfg, self.sensors.motion, self.book, cfg.state_constraints())
        # a reading the assembly would refuse is refused before it moves the clock
        self.intake = Intake(cfg, rig.initial.t, self.sensors,
                             lambda m: self.assembly.refusal(m, self.scheduler.cutoff_before(m.t_arrival)))
        self.solver = Solver(cfg, self.smoother, self.graph, self.book, self.intake.ledger, self.sensors, record)
        self.graph.estimate_of = self.solver.read_state
        self.innovation = InnovationGate(cfg, rig, self.graph, self.solver, self.sensors, self.intake.ledger)
        self.assembly = Assembly(cfg, self.smoother, rig, self.sensors, self.graph, self.book, self.innovation,
                                 self.solver, self.intake)
        self.integrity = IntegrityMonitor(cfg.integrity, self.solver, self.innovation)
        self.scheduler = Scheduler(cfg, rig.initial.t, self.sensors, self.assembly, self.solver, self.integrity)
        self.graph.create_first_state(rig.initial)

    # ------------------------------------------------------------------ input
    def process(self, m: Measurement) -> list[Solution]:
        """Take one measurement (in arrival order); returns the solutions of
        the periodic updates that became due before it."""
        if type(m.sensor_id) is str and self._quick(m):
            return []
        sols: list[Solution] = []
        for x in self.intake.admit(m):   # m, and the held readings it confirms
            sols += self._take(x)
        return sols

    def _quick(self, m: Measurement) -> bool:
        """A common reading of the motion source or of a composed sensor (they come
        at 100-1000 Hz) taken in one step, as the stages one by one would take it:
        the intake would hand it on at once, no update is due before it, it is inside
        the window and (a composed sensor's) no duplicate, and its plugin takes its
        values (`take_reading`). False: nothing was done."""
        sid = m.sensor_id
        motion = sid == self.sensors.motion_id
        if not (motion or sid in self.sensors.composed):
            return False
        plugin = self.sensors.plugins[sid]
        try:
            # no update due: the screen's cutoff is None, as the intake's would be
            if not (m.t_arrival <= self.scheduler.next_tick and self.intake.on_time(m, plugin)
                    and self.assembly.refusal(m, None) is None
                    and plugin.take_reading(m.t_valid, m.value.tolist())):
                return False
        except Exception:   # a plugin's error: the stages one by one count it
            return False
        self.intake.moved_to(m)
        self.assembly.taken(m, motion)
        return True

    def advance(self, t: float) -> list[Solution]:
        """Move the arrival clock to t without a reading (a live loop calls this
        at the output rate, so updates happen even when sensors fall silent)."""
        sols: list[Solution] = []
        for x in self.intake.advance(t):
            sols += self._take(x)
        return sols + self.scheduler.run_due(t, inclusive=True)

    def _take(self, m: Measurement) -> list[Solution]:
        tick = self.scheduler.next_tick
        sols = self.scheduler.run_due(m.t_arrival)   # the update at T takes every reading that arrived by T
        # the intake screened m just now (assembly.refusal): with no update run since, on this same window
        self.assembly.attach(m, screened=self.scheduler.next_tick == tick)
        return sols

    def finish(self, iterations: int = 5) -> list[Solution]:
        """No more readings will come: make the remaining states up to the last
        time of validity seen, commit everything and iterate."""
        sols: list[Solution] = []
        for x in self.intake.end():   # the held readings nothing contradicted
            sols += self._take(x)
        return sols + self.scheduler.finish(self.intake.clock, self.assembly.last_valid, iterations)

    def run(self, measurements, progress=None) -> list[Solution]:
        """Process a whole stream (already in arrival order) and finish."""
        for m in measurements:
            self.process(m)
            if progress is not None:
                progress()
        self.finish()
        return self.solutions

    def predict(self, t: float) -> Prediction:
        """Pose, velocity and covariance at time t, propagated by the motion
        model (the IMU samples that came since, or constant velocity) from the
        latest solved state: IMU-rate output between the periodic updates."""
        return self.solver.predict(t)

    # ------------------------------------------------------------------ sensors
    def add_sensor(self, config: SensorConfig) -> None:
        """Plug a sensor in while running (or re-activate a known one, with the
        configuration it was declared with)."""
        self.sensors.add(config)

    def remove_sensor(self, sensor_id: str) -> None:
        """Unplug a sensor; its past factors stay, new readings are rejected."""
        self.sensors.remove(sensor_id)

    def set_active(self, ids) -> None:
        self.sensors.set_active(ids)

    @property
    def plugins(self) -> dict[str, SensorPlugin]:
        return self.sensors.plugins

    @property
    def active(self) -> set[str]:
        return self.sensors.active

    @property
    def motion(self):
        return self.sensors.motion

    @property
    def motion_id(self) -> str | None:
        return self.sensors.motion_id

    @property
    def noise_mixtures(self):
        return self.sensors.noise_mixtures

    @property
    def max_latency(self) -> float:
        return self.sensors.max_latency

    # ------------------------------------------------------------------ views
    @property
    def timeline(self):
        return self.graph.timeline

    @property
    def clock(self) -> float:
        return self.intake.clock

    @property
    def next_update(self) -> float:
        """Arrival time of the next periodic update (it runs before the first
        reading that arrives after it)."""
        return self.scheduler.next_tick

    @property
    def rejections(self) -> Counter:
        return self.intake.ledger.counts

    @property
    def substituted(self) -> Counter:
        """(sensor, what): readings taken with a part replaced (a covariance of NaN or 0:
        the rig's noise)."""
        return self.intake.ledger.substituted

    @property
    def gate_overruled(self) -> Counter:
        return self.innovation.overruled

    @property
    def solutions(self) -> deque[Solution]:
        """The solutions of the updates so far (the newest `estimator.history`)."""
        return self.scheduler.solutions

    @property
    def records(self) -> list[Transaction] | None:
        return self.solver.records

    @property
    def archive(self) -> deque:
        return self.solver.archive

    @property
    def health(self) -> str:
        """The integrity monitor's verdict so far: "ok", or "inconsistent" (for the
        rest of the run; `health_reason`, `health_since`)."""
        return self.integrity.health

    @property
    def health_reason(self) -> str:
        return self.integrity.reason

    @property
    def health_since(self) -> float | None:
        """Time of the state from which the estimate was inconsistent (None: ok)."""
        return self.integrity.since

    @property
    def failed_updates(self) -> list[str]:
        return self.solver.failed_updates

    @property
    def rebuilds(self) -> int:
        return self.solver.rebuilds

    @property
    def factorization_fallbacks(self) -> int:
        return self.solver.factorization_fallbacks

    @property
    def rebuild_on_failure(self) -> bool:
        return self.solver.rebuild_on_failure

    @rebuild_on_failure.setter
    def rebuild_on_failure(self, on: bool) -> None:
        self.solver.rebuild_on_failure = on

    @property
    def backend(self):
        return self.solver.backend

    @backend.setter
    def backend(self, backend) -> None:   # a wrapped one (tests of failures)
        self.solver.backend = backend

    @property
    def last_update(self):
        """The backend's UpdateResult of the latest update (diagnostics)."""
        return self.solver.last_update

    @property
    def n_states(self) -> int:
        """States made over the whole run (the timeline holds the window's)."""
        return self.graph.n_states

    @property
    def window_edge(self) -> float:
        """States before this time have been marginalized (-inf: none)."""
        return self.graph.edge

    # ------------------------------------------------------------------ states and results
    def state_at(self, t: float) -> StateKeys:
        """The state at time t, creating or inserting one if needed."""
        return self.graph.state_at(t)

    def is_solved(self, s: StateKeys) -> bool:
        return s.pose in self.graph.committed

    def bias_key(self, plugin: SensorPlugin, s: StateKeys) -> int:
        return self.graph.bias_key(plugin, s)

    def new_key(self, dim: int = 3) -> int:
        """A fresh key for a plugin-owned variable of tangent dimension `dim`."""
        return self.graph.new_key(dim)

    def bias_keys(self, sensor_id: str) -> dict[float, int]:
        """State time -> key of this sensor's own bias block."""
        return self.graph.bias_keys(sensor_id)

    def batch_estimate(self, max_iterations: int = 100) -> gtsam.Values:
        return self.solver.batch_estimate(max_iterations)

    def trajectory(self, batch: bool = False):
        """Smoothed estimate of every solved state: (t, Pose3, velocity), by time."""
        return self.solver.trajectory(batch)

    def position_covariance(self, s: StateKeys) -> np.ndarray:
        return self.solver.position_covariance(s)

    def joint_marginal_information(self, keys: list[int]) -> np.ndarray:
        return self.backend.joint_marginal_information(keys)

    def estimate_values(self) -> gtsam.Values:
        """The backend's current estimate of every variable it holds."""
        return self.backend.estimate()

    def recent_factors(self, sensor_id: str, since: float) -> list:
        """The committed factors of one sensor valid at or after `since`."""
        return [h.factor for h in self.book.of_sensor(sensor_id, since)]

    def factor_count(self, tag: str | None = None, sensor: str | None = None, window: bool = False) -> int:
        """Factors committed over the run and not removed (window=True: only those
        the backend holds now, outside the marginals)."""
        return self.book.count(tag, sensor) if window else self.book.total(tag, sensor)
