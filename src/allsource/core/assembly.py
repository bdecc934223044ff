"""The middle stage: readings become factors on the state graph, and each
periodic update seals them into a Transaction for the solver.

`attach` gives a reading its states (inserting one inside a motion segment if
it is late, paper III-C), has its plugin make the factors, passes them
through the innovation gate (or the sensor's noise mixture) into the factor
book. A sensor that attaches to the nearest state, or to the grid's (the
nearest within half the state interval), waits until every state near its
reading exists. At an update, `prepare` makes the fillers, attaches the
waiting nearest-state readings, picks the grid readings' states, builds the
motion segments whose data is complete, makes the grid readings' factors
(their bridge reads the state's estimate, which a new state has once its
segment is built) and runs the plugins' before_update hooks; `seal` takes the
factors whose variables are ready, with their initial values and window
stamps.
"""

from __future__ import annotations

import logging
import math


from ..api import Reject, SensorPlugin
from ..measurement import Measurement
from ..rig import Rig
from .context import PluginContext
from .factor_book import FactorBook
from .innovation import InnovationGate
from .input_gate import Duplicates
from .intake import Intake
from .ledger import category
from .plugins import Plugins
from .solver import Solver
from .state_graph import StateGraph
from .transaction import Transaction

log = logging.getLogger(__name__)


class Assembly:
    def __init__(self, cfg, smoother: str, rig: Rig, sensors: Plugins, graph: StateGraph, book: FactorBook,
                 gate: InnovationGate, solver: Solver, intake: Intake):
        self.cfg = cfg
        self.full = smoother == "full"
        self.rig = rig
        self.sensors = sensors
        self.graph = graph
        self.book = book
        self.gate = gate
        self.solver = solver
        self.intake = intake
        self.ledger = intake.ledger
        self.duplicates = Duplicates(cfg.max_delay_s)
        self.last_valid = rig.initial.t   # the latest time of validity attached
        self.cutoff: float | None = None   # the current update's cutoff, once known
        self.settled = rig.initial.t   # no state at or before it will be made any more (this update's)
        self._deferred: list[Measurement] = []   # readings of nearest-state sensors not attached yet
        self._gridded: list[Measurement] = []    # readings of grid sensors not attached yet
        self._composed: list[float] = []   # times of the composed readings since the last update's horizon

    # ------------------------------------------------------------------ a reading
    def attach(self, m: Measurement, screened: bool = False) -> None:
        """One reading in (its arrival confirmed): its factors, or a counted rejection.
        `screened`: refusal(m, None) passed on the window as it is now, so its
        checks are not repeated (they run for every reading, IMU samples among them)."""
        if self._guarded(m, self._attach_screened if screened else self._attach_own) and m.t_valid > self.last_valid:
            self.last_valid = m.t_valid

    def taken(self, m: Measurement, motion: bool) -> None:
        """m was taken by its plugin without attach (Estimator._quick): what attach
        does around a motion source's sample or a composed sensor's reading."""
        if not motion:
            self._composed.append(m.t_valid)
            self.duplicates.remember(m)
        if m.t_valid > self.last_valid:
            self.last_valid = m.t_valid

    def _guarded(self, m: Measurement, step) -> bool:
        """step(m); a Reject or a plugin's error is a counted rejection of m."""
        try:
            step(m)
            return True
        except Reject as r:
            self.ledger.reject(m, *r.args)
        except Exception as e:  # a plugin bug must not take the estimator down
            log.exception("sensor %s raised on a reading at t=%.3f", m.sensor_id, m.t_valid)
            self.ledger.reject(m, f"plugin error ({type(e).__name__})", str(e))
        return False

    def _attach_own(self, m: Measurement) -> None:
        self._screen(m, None)
        self._attach_screened(m)

    def _attach_screened(self, m: Measurement) -> None:
        plugin = self.sensors.plugins[m.sensor_id]   # checked on its own by the intake: value, age, type
        if m.sensor_id == self.sensors.motion_id:
            try:
                plugin.ingest(m)
            except ValueError as e:
                raise Reject(category(str(e)), str(e)) from None
            return
        if m.sensor_id in self.sensors.nearest:   # attached once every state near it is known
            self._deferred.append(m)
            self.duplicates.remember(m)
            return
        if m.sensor_id in self.sensors.grid:
            self._gridded.append(m)
            self.duplicates.remember(m)
            return
        if m.sensor_id in self.sensors.composed:   # recorded, no state of its own
            self._composed.append(m.t_valid)
        else:
            for t in plugin.times(m):  # create or insert the states first (a split may be needed)
                self.graph.state_at(t)
        self._make_factors(m, plugin, PluginContext(self, plugin))
        self.duplicates.remember(m)   # after its factors: a refused reading's copy is not a duplicate

    def refusal(self, m: Measurement, cutoff: float | None) -> Reject | None:
        """What attach would refuse m for, judged before the updates its arrival
        makes due (their cutoff: `cutoff`) run: so that a refused reading moves
        neither the clock nor the updates. The motion source's own order is its
        plugin's to judge, at attach."""
        try:
            self._screen(m, cutoff)
        except Reject as r:
            return r
        return None

    def _screen(self, m: Measurement, cutoff: float | None) -> None:
        """The window's and the duplicates' checks of m (a Reject)."""
        self._check_window(m, cutoff)
        if m.sensor_id != self.sensors.motion_id:
            # the memory is kept on the confirmed clock: a reading far ahead of it (held, or a
            # wrong stamp) must not age the remembered readings out
            self.duplicates.check(m, self.intake.clock, self.sensors.plugins[m.sensor_id].one_reading_per_time)

    def _check_window(self, m: Measurement, cutoff: float | None) -> None:
        first, moved = self.graph.first_after(cutoff)
        if m.t_valid < first - self.cfg.state_merge_s:
            raise Reject("older than the fixed-lag window" if moved or self.graph.edge > -math.inf
                         else "before the first state")

    def _attach_nearest(self, m: Measurement) -> None:
        self._attach_to(m, self.graph.nearest_state(m.t_valid, self.cfg.nearest_state_s)
                        or self.graph.state_at(m.t_valid))

    def _attach_to(self, m: Measurement, s) -> None:
        plugin = self.sensors.plugins[m.sensor_id]
        self._make_factors(m, plugin, PluginContext(self, plugin, (m.t_valid, s)))

    def _make_factors(self, m: Measurement, plugin: SensorPlugin, ctx: PluginContext) -> None:
        factors = list(plugin.factors(m, ctx))
        if not factors:   # a composed reading, recorded by its plugin; nothing to gate or wrap
            return
        mixtures = self.sensors.noise_mixtures
        if m.sensor_id in mixtures:   # not one Gaussian: no chi-square gate
            self._add(m, mixtures.wrap(m.sensor_id, m.t_valid, factors))
        elif plugin.gaussian:
            for x, fs in self.gate.screen(m, factors):
                self._add(x, fs)
        else:
            self._add(m, factors)

    def _add(self, m: Measurement, factors: list) -> None:
        ctx = PluginContext(self, self.sensors.plugins[m.sensor_id])
        for f in factors:
            ctx.add_factor(f, m.t_valid)

    # ------------------------------------------------------------------ an update
    def prepare(self, horizon: float, final: bool) -> float | None:
        """Everything an update commits, short of sealing it; returns its cutoff.
        `horizon`: no reading valid before it can still arrive. `final`: no
        reading at all can arrive any more."""
        g = self.graph
        newest = max((t for t in self._composed if t <= horizon), default=None)
        self._composed = [t for t in self._composed if t > horizon]
        if newest is not None and newest > g.timeline.first.t:
            # a state at the newest composed reading the horizon covers keeps the solution current
            # (every reading before the horizon is in, so which one it is does not depend on the order)
            g.state_at(newest)
        g.make_fillers(horizon)
        self._attach_deferred(math.inf if final else horizon)
        gridded = self._grid_states(math.inf if final else horizon)
        self.settled = min([horizon] + [m.t_valid for m in self._deferred + self._gridded])
        until = math.inf if final or self.full else horizon
        g.horizon = horizon   # stamps of new plugin variables and of the bias chains' heads
        g.build_segments(math.inf if final else horizon, self.sensors.motion_id in self.sensors.active, until)
        for m, s in gridded:
            self._guarded(m, lambda m, s=s: self._attach_to(m, s))
        cutoff = None if self.full or final else horizon - self.cfg.lag_s
        self.cutoff = cutoff   # plugins may ask which states this update marginalizes
        wait = horizon - self.cfg.innovation_gate_hold_s
        if final:
            wait = math.inf
        elif cutoff is not None:   # and before the next update's cutoff passes them
            wait = max(wait, cutoff + 1.0 / self.cfg.output_rate_hz)
        for m, fs in self.gate.release(wait):
            self._add(m, fs)
        for sid in sorted(self.sensors.active):  # plugins that batch their readings (cameras) add factors now
            self.hook(sid, "before_update", PluginContext(self, self.sensors.plugins[sid]), horizon)
        return cutoff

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
            self._guarded(m, self._attach_nearest)

    def _grid_states(self, horizon: float) -> list[tuple[Measurement, object]]:
        """The states of the grid readings whose neighbourhood is complete (the
        horizon half a state interval past them), as (reading, state). The
        fillers leave no gap longer than state_interval_s up to the horizon, so
        a state lies within half of it; one of its own only past the last state
        (the final update)."""
        r = self.grid_radius
        due = sorted((m for m in self._gridded if m.t_valid + r <= horizon), key=lambda m: m.t_valid)
        if not due:
            return []
        self._gridded = [m for m in self._gridded if m.t_valid + r > horizon]
        out = []
        for m in due:
            try:
                out.append((m, self.graph.nearest_state(m.t_valid, r) or self.graph.state_at(m.t_valid)))
            except Reject as e:   # before the first state
                self.ledger.reject(m, *e.args)
        return out

    @property
    def grid_radius(self) -> float:
        """How far a grid reading may be from its state: half the state interval
        (and the merge tolerance, for a reading halfway)."""
        return 0.5 * self.cfg.state_interval_s + max(self.cfg.state_merge_s, 1e-9)

    def seal(self, cutoff: float | None) -> Transaction:
        """The factors whose variables are all ready, their new values and stamps,
        and the slots removed since the last update."""
        g = self.graph
        txn = Transaction(self.book.take_ready(g.ready), removed=self.book.take_removals(), cutoff=cutoff)
        for h in txn.handles:
            txn.graph.add(h.factor)
            for k in h.keys:
                if k not in g.committed and not txn.values.exists(k):
                    v = g.pending.pop(k)
                    txn.values.insert(k, float(v) if isinstance(v, (float, int)) else v)
        txn.stamps = g.commit_stamps(txn.handles, list(txn.values.keys()))
        newest = next((s for s in reversed(g.timeline) if s.pose in g.committed or txn.values.exists(s.pose)), None)
        if newest is not None:   # an ordering backend keeps those of its keys its window holds
            txn.last = (newest.pose, newest.vel, *newest.motion)
        return txn

    def hook(self, sid: str, name: str, *args) -> None:
        """A plugin's per-update hook; its error is logged and counted, the run goes on."""
        try:
            getattr(self.sensors.plugins[sid], name)(*args)
        except Exception as e:   # a plugin bug must not take the estimator down
            log.exception("sensor %s raised in %s", sid, name)
            self.ledger.count(sid, f"plugin error in {name}: {type(e).__name__}")

    def purge(self) -> None:
        """States left the window: every plugin drops what refers to them."""
        for sid in self.sensors.plugins:
            self.hook(sid, "purge", self.graph.edge)
