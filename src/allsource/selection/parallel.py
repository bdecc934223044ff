"""Evaluate many candidates at once: serially, on a local process pool
(default; the window is handed to the workers once, by fork), or on Ray
(optional extra `allsource[ray]`, only when asked for and installed)."""

from __future__ import annotations

import multiprocessing as mp
import os
from concurrent.futures import ProcessPoolExecutor

from .config import SelectionConfig
from .evaluate import NodeEval, evaluate_subset

_JOB: dict = {}


def cpu_seconds() -> float:
    """CPU time (user + system) of this process, all its threads, and its
    children that have ended (a process pool's workers, once the pool is shut
    down): on a shared machine the wall time says little, the CPU time what
    the work costs."""
    import resource
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def limit_blas_threads(n: int = 1) -> bool:
    """Cap OpenBLAS threads in this process. Each candidate's graph is small:
    with the default one BLAS thread per core, two workers on two cores
    oversubscribe and spin, and the pool ran no faster than one process
    (measured 0.9x); with one thread each it runs 1.8x faster."""
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(n, user_api="blas")
        return True
    except ImportError:
        pass
    import ctypes
    import glob
    import importlib.util
    done = False
    for pkg in ("numpy", "scipy"):
        spec = importlib.util.find_spec(pkg)
        if spec is None or not spec.submodule_search_locations:
            continue
        root = os.path.dirname(list(spec.submodule_search_locations)[0])
        for lib in glob.glob(os.path.join(root, f"{pkg}.libs", "*openblas*")):
            try:
                dll = ctypes.CDLL(lib)
            except OSError:
                continue
            for sym in ("scipy_openblas_set_num_threads64_", "openblas_set_num_threads64_",
                        "scipy_openblas_set_num_threads", "openblas_set_num_threads"):
                fn = getattr(dll, sym, None)
                if fn is not None:
                    fn(int(n))
                    done = True
                    break
    return done


def _init(rig, measurements, cfg, t0, registry, probe=None):
    limit_blas_threads(1)
    _JOB.update(rig=rig, measurements=measurements, cfg=cfg, t0=t0, registry=registry, probe=probe)


def _one(sensors) -> NodeEval:
    return evaluate_subset(_JOB["rig"], _JOB["measurements"], sensors, _JOB["cfg"], _JOB["t0"], _JOB["registry"],
                           _JOB["probe"])


def evaluate_many(rig, measurements, subsets, cfg: SelectionConfig | None = None,
                  t0: float | None = None, executor: str | None = None,
                  workers: int | None = None, registry=None, probe=None) -> list[NodeEval]:
    """NodeEvals in the order of `subsets`. `registry`: a custom SensorRegistry
    (its plugin classes reach the workers by fork, or by pickling for Ray);
    `probe`: as evaluate_subset's (a module-level function, for the workers)."""
    cfg = cfg or SelectionConfig()
    executor = executor or cfg.executor
    workers = workers or cfg.workers
    subsets = [tuple(s) for s in subsets]
    t0 = rig.initial.t if t0 is None else t0
    if t0 is not None:
        t1 = t0 + cfg.window_s + 1e-9
        measurements = [m for m in measurements if t0 - 1e-9 <= m.t_valid <= t1]
    if executor == "serial" or workers <= 1 or len(subsets) <= 1:
        return [evaluate_subset(rig, measurements, s, cfg, t0, registry, probe) for s in subsets]
    if executor == "process":
        # fork hands the window to each worker without pickling it per task
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
        # largest subsets first (longest job first): the last jobs to start are the short
        # ones, so the workers finish together instead of waiting on one big graph
        order = sorted(range(len(subsets)), key=lambda i: -len(subsets[i]))
        with ProcessPoolExecutor(min(workers, len(subsets)), mp_context=ctx, initializer=_init,
                                 initargs=(rig, measurements, cfg, t0, registry, probe)) as ex:
            done = dict(zip(order, ex.map(_one, [subsets[i] for i in order])))
        return [done[i] for i in range(len(subsets))]
    if executor == "ray":
        return _ray_many(rig, measurements, subsets, cfg, t0, registry, probe)
    raise ValueError(f"unknown executor {executor!r} (serial, process, ray)")


def _ray_many(rig, measurements, subsets, cfg, t0, registry=None, probe=None) -> list[NodeEval]:
    try:
        import ray
    except ImportError:
        raise RuntimeError("executor 'ray' asked for but ray is not installed "
                           "(pip install 'allsource[ray]')") from None
    if not ray.is_initialized():
        ray.init(address=os.environ.get("RAY_ADDRESS"), ignore_reinit_error=True,
                 log_to_driver=False)
    job = ray.put((rig, measurements, cfg, t0, registry, probe))

    @ray.remote
    def run(job, sensors):
        limit_blas_threads(1)
        r, ms, c, t, reg, pr = job
        return evaluate_subset(r, ms, sensors, c, t, reg, pr)

    return ray.get([run.remote(job, s) for s in subsets])
