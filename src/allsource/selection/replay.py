"""Full-run replays of a subset, to judge a selection against the truth."""

from __future__ import annotations

import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..core.estimator import Estimator
from ..evaluation.metrics import ErrorStats, Reference, error_stats


@dataclass
class FullRun:
    sensors: tuple[str, ...]
    stats: ErrorStats | None
    wall_s: float
    error: str | None = None

    @property
    def rms(self) -> float:
        return self.stats.rms_m if self.stats is not None else float("nan")


def full_run(rig, measurements, sensors, reference: Reference) -> FullRun:
    """Run the whole stream with only `sensors`; errors of the periodic
    (online) navigation solutions against the reference."""
    w = time.perf_counter()
    sensors = tuple(sensors)
    try:
        sub = rig.with_sensors(sensors)
        sub = sub.model_copy(update={"sensors": [s.model_copy(update={"enabled": True}) for s in sub.sensors]})
        keep = set(sensors)
        est = Estimator(sub)
        sols = [s for s in est.run([m for m in measurements if m.sensor_id in keep]) if s is not None]
        st = error_stats([s.t for s in sols], [s.pose.translation() for s in sols], reference)
        return FullRun(sensors, st, time.perf_counter() - w)
    except Exception as e:
        return FullRun(sensors, None, time.perf_counter() - w, f"{type(e).__name__}: {e}")


_JOB: dict = {}


def _init(rig, ms, ref):
    from .parallel import limit_blas_threads
    limit_blas_threads(1)
    _JOB.update(rig=rig, ms=ms, ref=ref)


def _one(sensors):
    return full_run(_JOB["rig"], _JOB["ms"], sensors, _JOB["ref"])


def full_runs(rig, measurements, subsets, reference: Reference, workers: int = 2) -> list[FullRun]:
    subsets = [tuple(s) for s in subsets]
    if workers <= 1 or len(subsets) <= 1:
        return [full_run(rig, measurements, s, reference) for s in subsets]
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    with ProcessPoolExecutor(min(workers, len(subsets)), mp_context=ctx, initializer=_init,
                             initargs=(rig, measurements, reference)) as ex:
        return list(ex.map(_one, subsets))


def rms_array(runs) -> np.ndarray:
    return np.array([r.rms for r in runs])
