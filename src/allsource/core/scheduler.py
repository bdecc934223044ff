"""The periodic updates (paper III-D): one per output interval of the arrival
clock, each one run before the first reading that arrives after it.

An update prepares the assembly, commits its Transaction to the solver,
reads the solution out and has the integrity monitor check it. Its data horizon lags its time by the largest latency
of the active sensors: no reading valid before the horizon can still arrive.
"""

from __future__ import annotations

import time
from collections import deque

from ..factors.custom import callbacks
from .assembly import Assembly
from .factor_book import FactorHandle
from .integrity import IntegrityMonitor
from .plugins import Plugins
from .solver import Solution, Solver


class Scheduler:
    def __init__(self, cfg, t0: float, sensors: Plugins, assembly: Assembly, solver: Solver,
                 integrity: IntegrityMonitor):
        self.period = 1.0 / cfg.output_rate_hz
        self.lag_s = cfg.lag_s
        self.sensors = sensors
        self.assembly = assembly
        self.solver = solver
        self.integrity = integrity
        self.next_tick = t0 + self.period
        self.solutions: deque[Solution] = deque(maxlen=cfg.history)   # the newest `history` (None: all)

    def run_due(self, t: float, inclusive: bool = False) -> list[Solution]:
        """Run the periodic updates due before time t (at t too if inclusive)."""
        sols = []
        while self.next_tick < t or (inclusive and self.next_tick == t):
            sol = self.tick(self.next_tick)
            if sol is not None:
                sols.append(sol)
            self.next_tick += self.period
        return sols

    def cutoff_before(self, t: float) -> float | None:
        """The cutoff of the last update run_due(t) would run (None: it runs none,
        or the backend keeps the whole history)."""
        if self.assembly.full or not self.next_tick < t:
            return None
        tick = self.next_tick
        while tick + self.period < t:   # the same sum as run_due's
            tick += self.period
        return tick - self.sensors.max_latency - self.lag_s

    def tick(self, t_update: float, horizon: float | None = None, final: bool = False) -> Solution | None:
        """One periodic update. `horizon`: no reading valid before it can still
        arrive. `final`: no reading at all can arrive any more."""
        t0, c0, n0 = time.perf_counter(), time.thread_time(), callbacks()
        if horizon is None:
            horizon = t_update - self.sensors.max_latency
        handles = self.commit(self.assembly.prepare(horizon, final))
        mixtures = self.sensors.noise_mixtures
        if mixtures.due() and self.solver.last_update is not None:
            mixtures.learn(self.solver.backend.estimate(), self.assembly.graph.edge)
        sol = self.solver.solution(t_update)
        if sol is not None:
            self.integrity.check(sol, handles)
            sol.wall_s, sol.cpu_s = time.perf_counter() - t0, time.thread_time() - c0
            self.solutions.append(sol)
        c1 = time.thread_time()
        self.solver.after_solution()
        if sol is not None:
            sol.after_cpu_s = time.thread_time() - c1
            sol.callbacks = callbacks() - n0
        return sol

    def commit(self, cutoff: float | None = None, iterations: int = 0) -> list[FactorHandle]:
        """Seal and commit one update; the factors it took."""
        self.solver.recover()
        txn = self.assembly.seal(cutoff)
        res = self.solver.commit(txn, iterations)
        if res is not None and res.marginalized:
            self.assembly.purge()
        return txn.handles

    def finish(self, clock: float, end: float, iterations: int) -> list[Solution]:
        """No more readings will come: the updates a reading valid at `end`
        (the last time of validity seen) could still have come in, a final one
        up to it, and `iterations` more solver steps."""
        sols = []
        if not self.assembly.full:
            # with them the states leave the window with the same data whatever the order of
            # arrival was
            sols = self.run_due(end + self.sensors.max_latency)
        sol = self.tick(max(self.next_tick, clock), horizon=end, final=True)
        self.commit(iterations=iterations)
        return sols + ([sol] if sol is not None else [])
