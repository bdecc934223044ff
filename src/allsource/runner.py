"""Run an estimator over a measurement stream and collect what it produced."""

from __future__ import annotations

import gc
import time
from collections import Counter
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from .estimator import Estimator, Solution
from .core.input_gate import NOT_ACTIVE
from .measurement import Measurement
from .rig import Rig


_frozen_depth = 0


@contextmanager
def log_out_of_collector():
    """Keep what exists now (a whole log read into memory, hundreds of thousands
    of readings) out of the passes of Python's cyclic garbage collector. Every
    full pass scans each tracked object: with the `cameras` scenario's 180 s log
    held, one pass took 150 ms inside an update. Frozen, a pass scans only what
    the estimator made since; a frozen reading is still freed when the last
    reference to it goes. Re-entrant."""
    global _frozen_depth
    if _frozen_depth == 0:
        gc.collect()
        gc.freeze()
    _frozen_depth += 1
    try:
        yield
    finally:
        _frozen_depth -= 1
        if _frozen_depth == 0:
            gc.unfreeze()


@dataclass
class RunResult:
    solutions: list[Solution]
    trajectory: list            # (t, Pose3, velocity) for every state, smoothed
    rejections: dict
    wall_s: float
    n_measurements: int
    estimator: Estimator = field(repr=False)
    received: dict = field(default_factory=dict)   # sensor id -> readings in the stream
    reselections: list = field(default_factory=list)  # with select=True: the live selector's

    def per_sensor(self) -> dict[str, tuple[int, dict[str, int]]]:
        """Sensor id -> (readings received, {reason: readings rejected})."""
        out = {sid: (n, {}) for sid, n in self.received.items()}
        for (sid, reason), n in self.estimator.rejections.items():
            out.setdefault(sid, (0, {}))[1][reason] = n
        return out

    def lossy_sensors(self, max_share: float) -> list[str]:
        """Sensors of the stream that lost more than max_share of their readings
        (readings of a sensor switched off on purpose, by the selection or the
        caller, are not lost)."""
        return [sid for sid, (n, rej) in self.per_sensor().items()
                if n and sum(v for k, v in rej.items() if k != NOT_ACTIVE) > max_share * n]

    @property
    def update_walls(self) -> np.ndarray:
        return np.array([s.wall_s for s in self.solutions])

    def online(self):
        """Arrays (t, p, R, cov) of the per-update solutions."""
        s = self.solutions
        return (np.array([x.t for x in s]), np.array([x.pose.translation() for x in s]),
                np.array([x.pose.rotation().matrix() for x in s]), np.array([x.position_cov for x in s]))

    def smoothed(self):
        tr = self.trajectory
        return (np.array([x[0] for x in tr]), np.array([x[1].translation() for x in tr]),
                np.array([x[1].rotation().matrix() for x in tr]))


def run(rig: Rig, measurements: list[Measurement], progress: bool = False,
        record: bool = False, schedule=None, smoother: str | None = None, registry=None,
        select: bool = False, sinks=()) -> RunResult:
    """Process the stream in arrival order. `schedule` is an optional list of
    (t_arrival, callable(estimator)) events, e.g. unplugging a sensor;
    `smoother` overrides the rig's (fixed_lag or full); `registry` a custom
    SensorRegistry; `select` runs the live selection (the rig's `selection:`
    block), which switches the active sensors as they come, go or degrade;
    `sinks` (viz.py) are given each solution as it is made."""
    est = Estimator(rig, registry=registry, record=record, smoother=smoother)
    feed = est
    if select:
        from .selection.config import SelectionConfig
        from .selection.policy import LiveSelector
        feed = LiveSelector(est, SelectionConfig.from_rig(rig))
    events = sorted(schedule or [], key=lambda e: e[0])
    t0 = time.perf_counter()

    def emit(sols) -> None:
        for sol in sols or ():
            if sol is not None:
                for sk in sinks:
                    sk.solution(sol)
    from .progress import progress_bar   # redrawn only here: no thread inside the timed updates
    try:
        with log_out_of_collector(), progress_bar("estimating", len(measurements), enabled=progress) as bar:
            for i, m in enumerate(measurements):
                while events and events[0][0] <= m.t_arrival:
                    events.pop(0)[1](est)
                emit(feed.process(m))
                if i % 2000 == 0:
                    bar(i)
        if select:
            feed.close()
        emit(est.finish())
    finally:
        for sk in sinks:
            sk.close()
    wall = time.perf_counter() - t0
    ledger = est.intake.ledger
    received = Counter(m.sensor_id if isinstance(m.sensor_id, str) and m.sensor_id in est.plugins
                       else ledger.counted_as(m.sensor_id) for m in measurements)
    return RunResult([s for s in est.solutions if s is not None], est.trajectory(),
                     {f"{k[0]}: {k[1]}": v for k, v in est.rejections.items()}, wall,
                     len(measurements), est, dict(received), feed.reselections if select else [])
