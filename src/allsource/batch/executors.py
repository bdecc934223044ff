"""Where a batch's runs are made: one after another in this process, on a
local process pool (the default: nothing to start), or on a Ray cluster
(the `ray` extra). Each calls `done(spec, row)` as a run finishes, in the
driver's process; the scheduling is the pool's or Ray's."""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Callable

from .plan import RunSpec
from .run import describe, run_one

Done = Callable[[RunSpec, dict], None]


def _lost(spec: RunSpec, why: str) -> dict:
    return {**describe(spec), "status": "failed", "failure": why}


def serial(specs: list[RunSpec], runs_dir: Path, done: Done) -> None:
    for s in specs:
        done(s, run_one(s, runs_dir))


def _init_worker() -> None:
    from ..selection.parallel import limit_blas_threads
    limit_blas_threads(1)


def _mark(runs_dir: Path, spec: RunSpec) -> Path:
    return Path(runs_dir) / f".running-{spec.key}"


def _pooled(spec: RunSpec, runs_dir: Path) -> dict:
    """run_one, with a mark on disk while it runs: after a worker died, the
    runs it took down are told from those not started yet."""
    _mark(runs_dir, spec).touch()
    row = run_one(spec, runs_dir)
    _mark(runs_dir, spec).unlink(missing_ok=True)
    return row


def _pass(specs, runs_dir, done, workers, ctx) -> list[RunSpec]:
    """One pool over specs; the runs its breaking left without a row."""
    for s in specs:
        _mark(runs_dir, s).unlink(missing_ok=True)
    broken = []
    with ProcessPoolExecutor(min(workers, len(specs)), mp_context=ctx, initializer=_init_worker) as ex:
        futs = {ex.submit(_pooled, s, runs_dir): s for s in specs}
        for f in as_completed(futs):
            try:
                done(futs[f], f.result())
            except BrokenProcessPool:
                broken.append(futs[f])
    return broken


def pool(specs: list[RunSpec], runs_dir: Path, done: Done, workers: int) -> None:
    """A process pool of `workers`. A worker that dies (a crash inside GTSAM)
    breaks the pool: the runs not started yet go to a new pool, and each run
    that was under way is tried again alone, so the one that kills its worker
    is recorded as failed and the runs beside it are not."""
    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    todo = list(specs)
    while todo:
        broken = _pass(todo, runs_dir, done, workers, ctx)
        started = [s for s in broken if _mark(runs_dir, s).exists()]
        if broken and not started:   # the workers die before any run starts
            for s in broken:
                done(s, _lost(s, "the worker process died before the run started"))
            return
        todo = [s for s in broken if s not in started]
        for s in started:
            if _pass([s], runs_dir, done, 1, ctx):
                _mark(runs_dir, s).unlink(missing_ok=True)
                done(s, _lost(s, "its worker process died during the run (a crash inside the estimator?)"))


def ray_cluster(specs: list[RunSpec], runs_dir: Path, done: Done, address: str) -> None:
    """On the Ray cluster at `address` ('local' starts one on this machine):
    one task of one CPU per run. The workers read the inputs from the paths
    in the plan and write the run folders under runs_dir: both must be on
    storage every node sees (a simulated input is made on the worker)."""
    try:
        import ray
    except ImportError:
        raise RuntimeError("--ray needs the ray extra: pip install 'allsource[ray]'") from None
    if not ray.is_initialized():
        ray.init(address=None if address == "local" else address, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)
    task = ray.remote(num_cpus=1, max_retries=1)(_ray_run)
    # twice the cluster's CPUs in flight: every CPU busy, and the driver's waits stay
    # short whatever the plan's size
    window = 2 * max(int(ray.cluster_resources().get("CPU", 1)), 1)
    queue, pending = list(reversed(specs)), {}
    while queue or pending:
        while queue and len(pending) < window:
            s = queue.pop()
            pending[task.remote(s, str(runs_dir))] = s
        ready, _ = ray.wait(list(pending), num_returns=1)
        s = pending.pop(ready[0])
        try:
            row = ray.get(ready[0])
        except Exception as e:  # noqa: BLE001 - a lost worker or node: the run's failure
            row = _lost(s, f"{type(e).__name__}: {e}")
        done(s, row)


def _ray_run(spec: RunSpec, runs_dir: str) -> dict:
    _init_worker()
    return run_one(spec, runs_dir)


__all__ = ["pool", "ray_cluster", "serial"]
