"""Full-run replays of a subset, to judge a selection against the truth."""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..estimator import Estimator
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


def full_run(rig, measurements, sensors, reference: Reference, smoother: str = "full") -> FullRun:
    """Run the whole stream with only `sensors`; errors of the periodic
    (online) navigation solutions against the reference. The full-history
    backend by default: this is the offline judge of a subset, and under the
    fixed-lag window IMU + cameras alone (no absolute sensor) drift away over
    minutes (docs/benchmarks.md)."""
    w = time.perf_counter()
    sensors = tuple(sensors)
    try:
        sub = rig.with_sensors(sensors)
        sub = sub.model_copy(update={"sensors": [s.model_copy(update={"enabled": True}) for s in sub.sensors]})
        keep = set(sensors)
        est = Estimator(sub, smoother=smoother)
        sols = [s for s in est.run([m for m in measurements if m.sensor_id in keep]) if s is not None]
        if est.failed_updates:   # the graph lost factors: not this subset's figure
            raise RuntimeError(f"{len(est.failed_updates)} failed iSAM2 updates, first: {est.failed_updates[0]}")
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


def full_runs(rig, measurements, subsets, reference: Reference, workers: int = 2,
              cache: "RunCache | None" = None, progress=None) -> list[FullRun]:
    """Full runs of `subsets`, in their order. With a cache, runs found in it
    are not repeated and each finished run is stored at once, so a long
    experiment that is stopped resumes where it was. `progress(n)` is told
    how many of the subsets are done."""
    subsets = [tuple(s) for s in subsets]
    done = {s: cache.get(s) for s in subsets} if cache is not None else {}
    todo = [s for s in subsets if done.get(s) is None]
    tell = progress or (lambda n: None)
    tell(len(subsets) - len(todo))
    if workers <= 1 or len(todo) <= 1:
        for i, s in enumerate(todo, start=1):
            done[s] = full_run(rig, measurements, s, reference)
            if cache is not None:
                cache.put(done[s])
            tell(len(subsets) - len(todo) + i)
    else:
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
        with ProcessPoolExecutor(min(workers, len(todo)), mp_context=ctx, initializer=_init,
                                 initargs=(rig, measurements, reference)) as ex:
            futs = {ex.submit(_one, s): s for s in todo}
            for i, f in enumerate(as_completed(futs), start=1):
                r = done[futs[f]] = f.result()
                if cache is not None:
                    cache.put(r)
                tell(len(subsets) - len(todo) + i)
    return [done[s] for s in subsets]


class RunCache:
    """Full-run results on disk (JSON lines), valid for one scenario and one
    version of the code: the file's first line is a fingerprint of both (see
    fingerprint_of), and a file with another fingerprint is started afresh."""

    def __init__(self, path: str | Path, fingerprint: str):
        self.path = Path(path)
        self.fingerprint = fingerprint
        self._runs: dict[frozenset, FullRun] = {}
        lines = self.path.read_text().splitlines() if self.path.exists() else []
        if lines and json.loads(lines[0]).get("fingerprint") == fingerprint:
            for ln in lines[1:]:
                d = json.loads(ln)
                st = ErrorStats(**d["stats"]) if d["stats"] is not None else None
                self._runs[frozenset(d["sensors"])] = FullRun(tuple(d["sensors"]), st, d["wall_s"], d["error"])
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(json.dumps({"fingerprint": fingerprint}) + "\n")

    # code a full run does not execute: changing how the selection ranks, or
    # how an experiment reports, must not throw away hours of full runs
    _NOT_RUN = ("selection/", "cli.py", "ros/")

    @classmethod
    def fingerprint_of(cls, *parts) -> str:
        """A hash of `parts` and of the package source a full run executes
        (estimator, factors, sensors, simulator, metrics, and full_run itself):
        a run made by other code (a changed estimator or sensor model) is never
        reused."""
        h = hashlib.sha256()
        for p in parts:
            h.update(str(p).encode())
        for f in cls.run_sources():
            h.update(f.read_bytes())
        return h.hexdigest()[:16]

    @classmethod
    def run_sources(cls) -> list[Path]:
        root = Path(__file__).resolve().parents[1]
        return [f for f in sorted(root.rglob("*.py"))
                if not f.relative_to(root).as_posix().startswith(cls._NOT_RUN)
                or f.relative_to(root).as_posix() == "selection/replay.py"]

    def get(self, sensors) -> FullRun | None:
        r = self._runs.get(frozenset(sensors))
        return None if r is None else FullRun(tuple(sensors), r.stats, r.wall_s, r.error)

    def put(self, r: FullRun) -> None:
        self._runs[frozenset(r.sensors)] = r
        d = {"sensors": list(r.sensors), "stats": r.stats.as_dict() if r.stats is not None else None,
             "wall_s": r.wall_s, "error": r.error}
        with self.path.open("a") as f:
            f.write(json.dumps(d, default=float) + "\n")


def rms_array(runs) -> np.ndarray:
    return np.array([r.rms for r in runs])
