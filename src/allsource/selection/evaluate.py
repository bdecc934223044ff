"""Judge one candidate subset on a buffered window (paper IV-B.2, IV-B.3).

A fresh Estimator with only the candidate's sensors replays the window. Two
figures come out:
- predicted drift rate: slope of a line fitted to the 3-sigma bound of the
  3D position (3 sqrt(trace P) of each periodic solution) over the window;
- index (config.index), on variables every candidate shares: subsets create
  states at different times (one per reading), so before replaying we create
  a state at each time of a common grid (window start + k * grid_dt) in every
  candidate's estimator.
  - velocity_3d (default): 1 / trace of the marginal covariance of the
    velocity (all three axes) of the last grid state, (m/s)^-2. After the
    window the position error grows by the velocity error times the time, so
    this is the inverse of the predicted position variance per squared second
    of horizon. The vertical counts: the error a subset is judged by is 3-D,
    and a planar sensor (a 2-D lidar) holds the horizontal only.
  - velocity: the same over the horizontal axes only.
  - sigma_min (the paper's): the smallest singular value of the joint
    marginal information (iSAM2 jointMarginalInformation: the Schur
    complement, i.e. everything else marginalised) of the grid states' pose
    and velocity, scaled to metres (config.IndexScaling).
  On Scenario 1 the velocity indices follow the subsets' full-run RMS more
  closely than sigma_min, a worst-direction figure of the whole window set by
  the heading and the start's prior (docs/selection.md).
  Identical variables, identical units: the figures compare.
A `probe` (est, grid states) -> dict may read more from the replayed graph
(NodeEval.extra): a study of candidate indices takes them all from one replay.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..estimator import Estimator
from .config import SelectionConfig
from .drift import fit_drift, three_sigma_bound


@dataclass
class NodeEval:
    sensors: tuple[str, ...]
    drift_mps: float = math.nan
    bound0_m: float = math.nan        # fitted 3-sigma bound at the window start
    index: float = math.nan           # config.index: velocity information or sigma_min
    n_grid: int = 0
    n_states: int = 0
    n_rejected: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0                # CPU time of the replay (its process, all threads)
    error: str | None = None
    bound_t: list = field(default_factory=list)
    bound_m: list = field(default_factory=list)
    extra: dict = field(default_factory=dict)   # what a probe read from the replay

    @property
    def ok(self) -> bool:
        return self.error is None and math.isfinite(self.index) and math.isfinite(self.drift_mps)


def window_of(measurements, sensors, t0: float, window_s: float) -> list:
    """The readings of `sensors` valid inside [t0, t0 + window_s], in arrival order."""
    keep = set(sensors)
    t1 = t0 + window_s + 1e-9
    return [m for m in measurements if m.sensor_id in keep and t0 - 1e-9 <= m.t_valid <= t1]


def grid_times(t0: float, window_s: float, dt: float) -> np.ndarray:
    n = int(math.floor(window_s / dt + 1e-9))
    return t0 + dt * np.arange(n + 1)


def _scale_vector(cfg: SelectionConfig, n_grid: int) -> np.ndarray:
    sc = cfg.scaling
    rot, vel = (1.0, 1.0) if sc.mode == "none" else (sc.rot_m_per_rad, sc.vel_s)
    per = [rot] * 3 + [1.0] * 3
    if cfg.grid_variables == "pose_velocity":
        per += [vel] * 3
    return np.tile(per, n_grid)


def solved_grid_states(est: Estimator, grid) -> list:
    states = [est.timeline.find(float(g)) for g in grid]
    states = [s for s in states if s is not None and est.is_solved(s)]
    if not states:
        raise RuntimeError("no grid state was solved")
    return states


def observability_index(est: Estimator, grid, cfg: SelectionConfig) -> tuple[float, int]:
    """The configured index on the grid states, and how many of them were solved."""
    states = solved_grid_states(est, grid)
    if cfg.index in ("velocity", "velocity_3d"):
        return velocity_information(est, states[-1], 3 if cfg.index == "velocity_3d" else 2), len(states)
    return sigma_min_index(est, states, cfg), len(states)


def velocity_information(est: Estimator, state, axes: int = 2) -> float:
    """1 / trace of the velocity's marginal covariance over its first `axes`
    axes: 2 the horizontal, 3 with the vertical (the velocity variable is in
    the navigation frame, z up)."""
    cov = np.linalg.inv(est.joint_marginal_information([state.vel]))
    return float(1.0 / np.trace(cov[:axes, :axes]))


def sigma_min_index(est: Estimator, states, cfg: SelectionConfig) -> float:
    """sigma_min of the scaled joint marginal information of the grid states."""
    keys = []
    for s in states:
        keys.append(s.pose)
        if cfg.grid_variables == "pose_velocity":
            keys.append(s.vel)
    info = est.joint_marginal_information(keys)
    d = _scale_vector(cfg, len(states))
    info = info / np.outer(d, d)   # information in metres: S^-1 I S^-1
    # symmetric positive semi-definite: the singular values are the eigenvalues
    # (eigvalsh is ~20x faster than svd here once gtsam's threads are up)
    ev = np.linalg.eigvalsh(0.5 * (info + info.T))
    return float(max(ev[0], 0.0))


def evaluate_subset(rig, measurements, sensors, cfg: SelectionConfig | None = None,
                    t0: float | None = None, registry=None, probe=None) -> NodeEval:
    """Replay the window with only `sensors` and return drift rate and index.
    The rig's `initial` is the prior at the window start (t0 defaults to it).
    `probe(est, grid_states) -> dict`, if given, fills NodeEval.extra."""
    cfg = cfg or SelectionConfig()
    w0, c0 = time.perf_counter(), time.process_time()
    fact = cfg.replay_factorization
    est_log = logging.getLogger("allsource.core")
    level = est_log.level
    if fact == "CHOLESKY":   # a failed update here is expected now and then, and retried with QR
        est_log.setLevel(logging.CRITICAL)
    try:
        out = _evaluate(rig, measurements, tuple(sensors), cfg, t0, registry,
                        None if fact == "rig" else fact, probe)
    finally:
        est_log.setLevel(level)
    if out.error is not None and fact == "CHOLESKY":   # indeterminant system: QR copes
        out = _evaluate(rig, measurements, tuple(sensors), cfg, t0, registry, "QR", probe)
    out.wall_s, out.cpu_s = time.perf_counter() - w0, time.process_time() - c0
    return out


def _merge(base: dict, patch: dict | None) -> dict:
    if not patch:
        return base
    out = dict(base)
    for k, v in patch.items():
        out[k] = _merge(out.get(k) or {}, v) if isinstance(v, dict) else v
    return out


def replay_rig(rig, sensors, cfg: SelectionConfig, factorization: str | None = None):
    """The rig a candidate's replay runs: only `sensors`, all enabled, with the
    replay's params patches and `factorization` (None: the rig's)."""
    sub = rig.with_sensors(sensors)
    # the integrity monitor only reads (the estimate is the same without it), and no
    # figure of a candidate uses its verdict
    back = {"integrity": sub.estimator.integrity.model_copy(update={"enabled": False})}
    if factorization is not None:
        back["factorization"] = factorization
    return sub.model_copy(update={
        "sensors": [s.model_copy(update={"enabled": True, "params": _merge(s.params, cfg.replay_params.get(s.type))})
                    for s in sub.sensors],
        "estimator": sub.estimator.model_copy(update=back)})


def replay_window(sub, measurements, cfg: SelectionConfig, t0: float, registry=None) -> tuple[Estimator, np.ndarray]:
    """A full-history estimator of rig `sub` with the common grid's states that
    has taken the readings of sub's sensors in the window, and the grid. It stops
    at the first failed update (the candidate is not judged then: the rest of
    the window would be replayed for nothing)."""
    # the window's grid states must all stay in the graph: no marginalization here
    est = Estimator(sub, registry=registry, smoother="full")
    est.rebuild_on_failure = False   # a window with a failed update is not used
    grid = grid_times(t0, cfg.window_s, cfg.grid_dt)
    for g in grid[1:]:
        est.state_at(float(g))
    for m in window_of(measurements, [s.id for s in sub.sensors], t0, cfg.window_s):
        est.process(m)
        if est.failed_updates or est.factorization_fallbacks:
            break
    else:
        est.finish()
    return est, grid


def _evaluate(rig, measurements, sensors, cfg, t0, registry, factorization, probe=None) -> NodeEval:
    out = NodeEval(sensors)
    try:
        t0 = rig.initial.t if t0 is None else t0
        est, grid = replay_window(replay_rig(rig, sensors, cfg, factorization), measurements, cfg, t0, registry)
        if est.failed_updates:   # the graph lost factors: not this subset's answer
            raise RuntimeError(est.failed_updates[0])
        if est.factorization_fallbacks:   # a window judged with one factorization throughout: retry with QR
            raise RuntimeError("Cholesky failed on the window; QR took over")
        sols = [s for s in est.solutions if s is not None]
        t = np.array([s.t for s in sols])
        b = three_sigma_bound([s.position_cov for s in sols])
        fit = fit_drift(t, b)
        out.drift_mps, out.bound0_m = fit.slope_mps, fit.intercept_m
        out.bound_t, out.bound_m = t.tolist(), b.tolist()
        out.index, out.n_grid = observability_index(est, grid, cfg)
        out.n_states = est.n_states
        if probe is not None:
            out.extra = probe(est, solved_grid_states(est, grid))
        out.n_rejected = sum(est.rejections.values())
    except Exception as e:  # one failing candidate must not sink the selection
        out.error = f"{type(e).__name__}: {e}"
    return out
