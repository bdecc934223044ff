"""Re-selection while the live estimator runs (paper IV, Fig. 3): when a
sensor comes online or goes offline, when the health monitor finds one
degraded, and when the budget changes, the selection re-runs on the buffered
last window and the live estimator switches its active sensors
(Estimator.set_active) without restarting.

The window replayed is [t - window_s, t]; its prior is the live estimator's
own online solution at the window start (pose, velocity, 3D position
covariance; rotation, velocity and bias sigmas from the rig's `initial`).
A sensor that has just come online has no data in that window yet, so an
online event re-selects `settle_s` later (offline, degraded and budget
events re-select at once).

With `background`, a re-selection (1.6-2.9 s of CPU in Scenario 2) runs in a
worker process on a copy of the window while the estimator goes on taking
readings and producing solutions; its result is applied before the first
periodic update after it is ready. Events that come meanwhile are held and
answered by one re-selection once it is done.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .budget import Budget
from .config import SelectionConfig
from .health import Finding, HealthMonitor
from .select import Selection, select_sensors


@dataclass
class Event:
    t: float
    kind: str            # online, offline, degraded, recovered, budget, start
    sensor_id: str | None
    detail: str = ""


@dataclass
class Reselection:
    t: float
    trigger: list[Event]
    available: tuple[str, ...]
    chosen: tuple[str, ...]
    selection: Selection | None
    wall_s: float
    applied_t: float | None = None   # arrival time of the update it was applied before
    updates_meanwhile: int = 0       # periodic updates the estimator made while it ran (background)

    def as_record(self, rig) -> dict:
        """The re-selection as plain data (run.json), with its tree."""
        return {"t": float(self.t), "trigger": [f"{e.kind} {e.sensor_id or ''}".strip() for e in self.trigger],
                "available": list(self.available), "chosen": list(self.chosen), "wall_s": float(self.wall_s),
                "applied_t": None if self.applied_t is None else float(self.applied_t),
                "tree": None if self.selection is None else self.selection.as_record(rig)}


def _select_job(rig, window, config, available, t0, registry):
    """A re-selection in the worker process."""
    return select_sensors(rig, window, config, available=available, t0=t0, registry=registry)


@dataclass
class LiveSelector:
    """Drives a live Estimator: feed it every measurement (of every sensor in
    the rig, active or not) through `process`."""
    est: object
    config: SelectionConfig = field(default_factory=SelectionConfig)
    health: HealthMonitor | None = None
    settle_s: float = 10.0
    start_after_s: float | None = None   # first selection (default: one window after the start)
    background: bool = False             # re-select in a worker process (see the module doc)
    registry: object | None = None       # custom SensorRegistry (default: the estimator's)
    buffer: deque = field(default_factory=deque)
    available: set = field(default_factory=set)
    events: list[Event] = field(default_factory=list)
    reselections: list[Reselection] = field(default_factory=list)
    _pending: list = field(default_factory=list)   # (due time, events)
    _clock: float = -math.inf
    _running: dict | None = None                    # the background re-selection under way

    def __post_init__(self):
        rig = self.est.rig
        if self.health is None:
            self.health = HealthMonitor(rig)
        if self.registry is None:
            self.registry = getattr(self.est, "registry", None)
        t0 = rig.initial.t
        first = t0 + (self.config.window_s if self.start_after_s is None else self.start_after_s)
        self._pending.append((first, [Event(first, "start", None, "initial selection")]))
        self._next_check = t0

    # ------------------------------------------------------------------ input
    def process(self, m) -> list:
        self._advance(m.t_arrival)
        self.buffer.append(m)
        for f in self.health.observe(m):
            self._finding(f)
        if (m.sensor_id in self.health.tracks and m.sensor_id not in self.available
                and m.sensor_id not in self.health.degraded):
            self.available.add(m.sensor_id)
            self._event(Event(m.t_arrival, "online", m.sensor_id), delay=self.settle_s)
        if self._running is not None and self.est.next_update < m.t_arrival:
            self._collect(wait=False)   # an update is due: apply a finished re-selection first
        return self.est.process(m)

    def run(self, measurements):
        for m in measurements:
            self.process(m)
        self.close()
        self.est.finish()
        return self.est.solutions

    def close(self) -> None:
        """Wait for a background re-selection still running and apply it, then
        answer the events that came due meanwhile: none is left unanswered at
        the end of the stream, however long the worker took."""
        while True:
            if self._running is not None:
                self._collect(wait=True)
            due = [p for p in self._pending if p[0] <= self._clock]
            if not due:
                return
            self._pending = [p for p in self._pending if p[0] > self._clock]
            self.reselect(self._clock, [e for _, evs in due for e in evs])

    def set_budget(self, budget: Budget, t: float | None = None) -> None:
        """A budget change (e.g. a power shortage): re-select now."""
        self.config = self.config.model_copy(update={"budget": budget})
        t = self._clock if t is None else t
        self._event(Event(t, "budget", None, budget.describe()), delay=0.0)

    # ------------------------------------------------------------------ internals
    def _event(self, ev: Event, delay: float) -> None:
        self.events.append(ev)
        if not self.reselections and ev.kind in ("online", "recovered"):
            return    # before the initial selection: it will see this sensor anyway
        self._pending.append((ev.t + delay, [ev]))

    def _finding(self, f: Finding) -> None:
        if f.kind == "recovered":
            if f.sensor_id not in self.available:
                self.available.add(f.sensor_id)
                kind = "online" if f.detail == "readings again" else "recovered"
                self._event(Event(f.t, kind, f.sensor_id, f.detail), delay=self.settle_s)
            return
        kind = "offline" if f.kind == "stale" else "degraded"
        if f.sensor_id in self.available:
            self.available.discard(f.sensor_id)
            self._event(Event(f.t, kind, f.sensor_id, f"{f.kind}: {f.detail}"), delay=0.0)

    def _advance(self, t: float) -> None:
        self._clock = max(self._clock, t)
        while self._next_check <= t:      # health checks once per second of arrival time
            for f in self.health.check(self._next_check, self.est):
                self._finding(f)
            self._next_check += 1.0
        due = [p for p in self._pending if p[0] <= t]
        if due and self._running is None:   # else held until the running one is applied
            self._pending = [p for p in self._pending if p[0] > t]
            self.reselect(t, [e for _, evs in due for e in evs])
        horizon = t - self.config.window_s - 5.0
        while self.buffer and self.buffer[0].t_arrival < horizon:
            self.buffer.popleft()

    def _prior_rig(self, t0: float):
        """The rig with `initial` set to the live online solution at t0."""
        rig = self.est.rig
        sols = [s for s in self.est.solutions if s is not None and s.t <= t0 + 1e-6]
        if not sols:
            return rig, rig.initial.t
        s = sols[-1]
        ypr = s.pose.rotation().ypr()
        sig = float(np.sqrt(max(np.max(np.diag(s.position_cov)), 1e-6)))
        ini = rig.initial.model_copy(update={
            "t": float(s.t), "position": tuple(map(float, s.pose.translation())),
            "rpy_deg": tuple(float(x) for x in np.degrees([ypr[2], ypr[1], ypr[0]])),
            "velocity": tuple(map(float, s.velocity)), "position_sigma_m": sig})
        return rig.model_copy(update={"initial": ini}), float(s.t)

    def reselect(self, t: float, trigger: list[Event]) -> Reselection | None:
        """Re-select now (or start doing so in the worker: then None)."""
        w = time.perf_counter()
        avail = [s.id for s in self.est.rig.sensors if s.id in self.available]
        imu = getattr(self.est, "motion_id", None)
        if imu is not None and imu not in avail and imu not in self.health.degraded:
            avail.insert(0, imu)          # the motion source is read continuously
        if not avail:
            return self._record(Reselection(t, trigger, (), (), None, time.perf_counter() - w))
        rig, t0 = self._prior_rig(max(self.est.rig.initial.t, t - self.config.window_s))
        win = [m for m in self.buffer if m.t_valid >= t0 - 1e-9 and m.t_arrival <= t]
        args = (rig, win, self.config, avail, t0, self.registry)
        if not self.background:
            sel = _select_job(*args)
            return self._record(Reselection(t, trigger, tuple(avail), tuple(sel.chosen), sel,
                                            time.perf_counter() - w, applied_t=t))
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
        pool = ProcessPoolExecutor(1, mp_context=ctx)
        self._running = {"future": pool.submit(_select_job, *args), "pool": pool, "t": t, "trigger": trigger,
                         "available": tuple(avail), "wall": w, "updates": len(self.est.solutions)}
        return None

    def _collect(self, wait: bool) -> None:
        run = self._running
        if not wait and not run["future"].done():
            return
        try:
            sel = run["future"].result()
        finally:
            run["pool"].shutdown(wait=False)
            self._running = None
        self._record(Reselection(run["t"], run["trigger"], run["available"], tuple(sel.chosen), sel,
                                 time.perf_counter() - run["wall"], applied_t=self._clock,
                                 updates_meanwhile=len(self.est.solutions) - run["updates"]))

    def _record(self, r: Reselection) -> Reselection:
        if r.chosen:
            self.est.set_active(r.chosen)
        self.reselections.append(r)
        return r

    def active_timeline(self):
        """(t, chosen) after each re-selection."""
        return [(r.t, r.chosen) for r in self.reselections]


__all__ = ["Event", "LiveSelector", "Reselection"]
