"""The last stage: the backend, what keeps it going, and what is read from it.

The solver commits each update's Transaction to the backend. A failed update
is recorded (`failed_updates`) and never reaches the caller: Cholesky gives
way to QR, or the backend is rebuilt from what it held (see `_rebuild`).
States about to be marginalized leave their last estimate in the archive.
The readout: the solution of each update, the prediction between updates,
covariances, and the smoothed trajectory.
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from dataclasses import dataclass

import gtsam
import numpy as np

from ..api import StateKeys
from .backend import Backend, UpdateResult, isam2_params, make_backend
from .factor_book import STRUCTURAL, FactorBook, FactorHandle
from .ledger import Ledger
from .plugins import Plugins
from .state_graph import StateGraph, relinearize_threshold_vectors, relinearize_thresholds
from .transaction import Transaction

log = logging.getLogger(__name__)


@dataclass
class Solution:
    """The navigation solution of one periodic update."""
    t_update: float          # arrival-clock time of the update
    t: float                 # time of the state reported (the latest one solved)
    index: int
    pose: gtsam.Pose3
    velocity: np.ndarray
    position_cov: np.ndarray  # 3x3, navigation frame
    wall_s: float            # time the update took
    cpu_s: float = 0.0       # main-thread CPU time of the update
    callbacks: int = 0       # Python CustomFactor evaluations it made (with the work after it)
    # main-thread CPU of the work run once the solution was made, before the next update
    # (the refresh of a window this update left stale: `Solver.after_solution`)
    after_cpu_s: float = 0.0
    # 9x9 [rotation (body), position, velocity (navigation frame)], with
    # estimator.solution_covariance: full (else None: the position block only)
    covariance: np.ndarray | None = None
    # the integrity monitor's verdict (core/integrity.py): "ok" or "inconsistent", once flagged
    # for the rest of the run, with the reason and the state time from which it was inconsistent
    health: str = "ok"
    health_reason: str = ""
    health_since: float | None = None
    integrity: dict | None = None   # the statistics it tested (residual, innovation, jump)


@dataclass
class Prediction:
    """Pose, velocity and covariance at any time after the last update."""
    t: float
    pose: gtsam.Pose3
    velocity: np.ndarray
    covariance: np.ndarray   # 9x9: rotation (body frame), position, velocity (navigation frame)
    from_t: float            # time of the solved state it was propagated from

    @property
    def position_cov(self) -> np.ndarray:
        return self.covariance[3:6, 3:6]


def _navigation_frame(pose: gtsam.Pose3) -> np.ndarray:
    """The 9x9 that turns a [rotation, position, velocity] covariance's body-frame
    position block (Pose3's translation error) into the navigation frame."""
    T = np.eye(9)
    T[3:6, 3:6] = pose.rotation().matrix()
    return T


def _refreshes(cfg, sensors: Plugins) -> bool:
    """Whether the fixed-lag window is refreshed when a frozen variable goes stale
    (auto: while a sensor of a type that needs it is plugged in)."""
    if cfg.refresh_frozen == "auto":
        return any(type(p).refresh_frozen for p in sensors.plugins.values())
    return bool(cfg.refresh_frozen)


class Solver:
    def __init__(self, cfg, smoother: str, graph: StateGraph, book: FactorBook, ledger: Ledger,
                 sensors: Plugins, record: bool = False):
        self.cfg = cfg
        self.smoother = smoother
        self.graph = graph
        self.book = book
        self.ledger = ledger
        self.sensors = sensors
        thresholds = relinearize_thresholds(cfg, sensors.motion.variables)
        # the refresh's thresholds are always given: whether it runs is asked at each update,
        # so a camera plugged in while running turns it on
        self.backend: Backend = make_backend(smoother, isam2_params(cfg, thresholds, reuse_slots=smoother != "full"),
                                             relinearize_threshold_vectors(cfg, sensors.motion.variables),
                                             graph.kind_of if cfg.anchor_heading else None, cfg.fixed_lag_order)
        self.records: list[Transaction] | None = [] if record else None
        # with record and anchor_heading: each committed key's kind for the gauge (a replay's
        # refreshes anchor as this backend's do; without them, no key's kind is known)
        self.recorded_kinds: dict[int, str | None] = {}
        # marginalized states' last estimates, the newest `history` of them (None: all)
        self.archive: deque[tuple[float, gtsam.Pose3, np.ndarray]] = deque(maxlen=cfg.history)
        self.failed_updates: list[str] = []   # backend errors the estimator went on after
        self.rebuilds = 0                      # backend rebuilt after a failed update
        self.factorization_fallbacks = 0       # Cholesky failed, QR took over
        self._qr_until: float | None = None    # QR since Cholesky failed on the window up to this time
        # False: a caller that discards a run with a failed update anyway (a selection window)
        # saves the rebuild, a batch solve of the whole graph
        self.rebuild_on_failure = True
        self.last_update: UpdateResult | None = None   # the backend's result (diagnostics)
        self.generation = 0   # bumped whenever the estimate changes (caches of it are stale)
        # (state index, its pose's and velocity's joint marginal in the tangent space) at this
        # generation: the readout's, predict()'s and the innovation gate's, made once
        self._joint: tuple[int, np.ndarray] | None = None
        self._read: dict[int, tuple] = {}   # state index -> read_state's answer, at this generation
        self._indeterminate: list | None = None   # why the backend could not be solved, until rebuilt

    # ------------------------------------------------------------------ commit
    def recover(self) -> None:
        """Before an update: a backend found indeterminate when it was read is
        rebuilt afresh from what it holds, in a new order."""
        if self._indeterminate is None:
            return
        self.failed_updates.append(f"indeterminate after an update: {' '.join(self._indeterminate)}")
        self._indeterminate = None
        self.book.take_removals()            # their slots are the old backend's; live holds none of them
        self._rebuild([], gtsam.Values())

    def commit(self, txn: Transaction, iterations: int = 0) -> UpdateResult | None:
        """Commit one update (then `iterations` more solver steps); the
        backend's result, or None when there was nothing to commit or it failed."""
        res = None
        _, leaving = self.backend.leaving(txn.stamps, txn.cutoff)
        if txn.graph.size() or txn.removed or leaving:
            self._archive(leaving)
            try:
                res = self.backend.update(txn.graph, txn.values, txn.stamps, txn.removed, txn.cutoff, txn.last)
            except RuntimeError as e:
                self._failed(txn, e)
                return None
            self.last_update = res
            self.book.committed(txn.handles, res.slots)
            self.graph.committed.update(txn.values.keys())
            self._changed()
            if self.records is not None:
                self.records.append(txn)
                if self.cfg.anchor_heading:
                    self.recorded_kinds.update((k, self.graph.kind_of(k)) for k in txn.values.keys())
            if res.marginalized:
                for h in self.graph.forget(res.marginalized, res.edge):
                    self.ledger.count(h.sensor or h.kind, "older than the fixed-lag window", h.t)
            if iterations:   # the final update: no solution waits, the iterations go on afresh
                self._refresh()
        for _ in range(iterations):
            try:
                self.backend.iterate()
            except RuntimeError as e:   # an indeterminate system: the estimate stays as it is
                self.failed_updates.append(f"final iteration: {type(e).__name__}: {e}")
                log.error("final iteration failed: %s", str(e).strip().splitlines()[0:2])
                break
            if self.records is not None:
                self.records.append(Transaction())
        if iterations:
            self._changed()
        return res

    def _params(self, factorization: str) -> gtsam.ISAM2Params:
        return isam2_params(self.cfg.model_copy(update={"factorization": factorization}),
                            relinearize_thresholds(self.cfg, self.sensors.motion.variables),
                            reuse_slots=self.smoother != "full")

    def after_solution(self) -> None:
        """Work that changes no solution already made, run once the update's is
        out: a window this update left stale starts afresh (`_refresh`). The next
        update is made in the refreshed window, as when the refresh ran inside
        this one; only this update's solution is read before it, and its
        latency does not carry the batch elimination."""
        self._refresh()

    def _refresh(self) -> None:
        """A backend whose frozen variables went stale starts afresh at the
        current estimate (`Backend.refresh`): the live factors take their new slots.
        A refresh after Cholesky failed, once the states of that window have left,
        starts with Cholesky again (the ill-conditioned window is gone)."""
        if not _refreshes(self.cfg, self.sensors):
            return
        first = self.graph.timeline.first
        back = self._qr_until is not None and first is not None and first.t > self._qr_until
        if back:
            self.backend.params = self._params(self.cfg.factorization)
        try:
            moved = self.backend.refresh()
        except RuntimeError as e:   # the backend kept its window, frozen: go on with it
            log.warning("refreshing the fixed-lag window failed: %s", str(e).strip().splitlines()[0:1])
            moved = None
        if back:
            if moved is None:   # the window was not rebuilt: it is still QR's
                self.backend.params = self._params("QR")
            else:
                self._qr_until = None
                log.info("back to Cholesky: the window it failed on has left")
        if moved is None:
            return
        if self.records is not None:
            self.records.append(Transaction(refresh=True))
        self.book.reslotted(moved)
        self._changed()

    def _failed(self, txn: Transaction, e: RuntimeError) -> None:
        # the readings' checks should keep this from happening; if it does, no
        # exception reaches the caller, and a caller judging a run (selection
        # windows, full runs) must see that it failed
        first = str(e).strip().splitlines()[0:2]
        if self.backend.params.getFactorization() == "CHOLESKY":
            # Cholesky squares the condition number: what fails it, QR solves. Go on with
            # QR (rebuilt with this update's factors, so no reading is lost) until the
            # states of this window have left (`_refresh`). Taken whole, the update did not
            # fail: the fallback is counted, not listed among the failed updates
            self.backend.params = self._params("QR")   # the rebuild makes a new one with these
            self._qr_until = max(txn.stamps.values(), default=max((s.t for s in self.graph.timeline), default=0.0))
            self.factorization_fallbacks += 1
            if self._rebuild(txn.handles, txn.values, everything=True) == 0:
                log.warning("Cholesky failed (%s): switched the backend to QR, which took the update whole",
                            " ".join(first))
                return
            log.warning("switched the backend from Cholesky to QR")
        elif self.rebuild_on_failure:
            self._rebuild(txn.handles, txn.values)
        else:
            self._drop(txn.handles)
        self.failed_updates.append(f"{type(e).__name__}: {e}")
        log.error("backend update failed (sensors %s, new factors %s): %s", ",".join(sorted(self.sensors.active)),
                  dict(Counter(h.kind for h in txn.handles)), first)

    def _changed(self) -> None:
        self._joint = None
        self._read = {}
        self.generation += 1

    def _archive(self, keys) -> None:
        """Keep the last smoothed estimate of the states about to be marginalized."""
        if not keys:
            return
        keys = set(keys)
        for s in self.graph.timeline:
            if s.pose not in keys:
                break
            if s.pose in self.graph.committed:
                pose, vel, _ = self.read_state(s)
                self.archive.append((s.t, pose, np.asarray(vel)))

    def _rebuild(self, handles: list[FactorHandle], values: gtsam.Values, everything: bool = False) -> int:
        """After a failed update, whose Bayes tree the backend may have left
        half changed: a new backend from the factors committed before (with the
        marginals), at their linearization point, plus this update's priors,
        motion and bias factors, so its states still get solved and later ones
        chain on; the sensors' new factors are dropped and counted. If that
        fails too, only the factors committed before are kept. `everything`: try
        with all of this update's factors first (a new backend that may take them).
        Returns how many of this update's factors were dropped."""
        g = self.graph
        keep = [h for h in handles if h.kind in STRUCTURAL]
        old = list(self.book.live.values())
        marginals = self.backend.marginal_factors()
        committed = gtsam.Values(self.backend.linearization_point())
        for k in list(committed.keys()):
            if k not in g.committed:   # inserted by the failed update
                committed.erase(k)
        for attempt in ((handles, keep, []) if everything else (keep, [])):
            graph = gtsam.NonlinearFactorGraph()
            for h in old + attempt:
                graph.add(h.factor)
            for f in marginals:
                graph.add(f)
            needed = {k for h in attempt for k in h.keys} - g.committed
            init = gtsam.Values(committed)
            new = gtsam.Values(values)
            for k in list(new.keys()):
                if k not in needed:
                    new.erase(k)
            init.insert(new)
            stamps = {k: g.stamps[k] for k in init.keys() if k in g.stamps}
            try:
                slots = self.backend.rebuild(graph, init, stamps)
            except RuntimeError as e:
                log.error("rebuilding the backend %s failed: %s", "with this update's motion factors" if attempt
                          else "from the committed factors", str(e).strip().splitlines()[0:1])
                continue
            dropped = [h for h in handles if h not in attempt]
            self._drop(dropped)
            self.book.recommitted(old + attempt, slots[:len(old) + len(attempt)])
            g.committed.update(new.keys())
            self._changed()
            self.rebuilds += 1
            log.warning("backend rebuilt from %d factors; %d new factors dropped", graph.size(), len(dropped))
            return len(dropped)
        self._drop(handles)   # nothing could be rebuilt: go on with the backend as it is
        return len(handles)

    def _drop(self, handles: list[FactorHandle]) -> None:
        self.book.dropped(handles)
        for h in handles:
            self.ledger.count(h.kind, "dropped: iSAM2 update failed", h.t)

    # ------------------------------------------------------------------ readout
    def read_state(self, s: StateKeys):
        """A state's pose, velocity and motion-model variables, read once per estimate
        (the readout, the innovation gate and the new states' initial values ask for
        the same few)."""
        hit = self._read.get(s.index)
        if hit is not None:
            return hit[0], hit[1].copy(), hit[2]
        out = self._read[s.index] = self._read_state(s)
        return out[0], out[1].copy(), out[2]

    def _read_state(self, s: StateKeys):
        b = self.backend
        try:
            pose = b.value(s.pose, "calculateEstimatePose3")
            vel = b.value(s.vel, "calculateEstimateVector")
            own = tuple(b.value(k, var.getter) for var, k in zip(self.sensors.motion.variables, s.motion))
        except RuntimeError as e:
            # iSAM2 took the update but cannot back-substitute (an indeterminate system that
            # QR only finds when solving): carry on from the linearization point, and
            # rebuild before the next update
            if self._indeterminate is None:
                self._indeterminate = str(e).strip().splitlines()[0:2]
                log.error("state %d cannot be solved: %s", s.index, self._indeterminate)
            lp = b.linearization_point()
            pose, vel = lp.atPose3(s.pose), lp.atVector(s.vel)
            own = tuple(var.read(lp, k) for var, k in zip(self.sensors.motion.variables, s.motion))
        return pose, vel, own

    def latest_solved(self) -> StateKeys | None:
        for s in reversed(self.graph.timeline):
            if s.pose in self.graph.committed:
                return s
        return None

    def solution(self, t_update: float) -> Solution | None:
        s = self.latest_solved()
        if s is None:
            return None
        full = None
        try:
            pose, vel, _ = self.read_state(s)
            if self.cfg.solution_covariance == "full":
                T = _navigation_frame(pose)
                full = T @ self.joint_covariance(s) @ T.T
                cov = full[3:6, 3:6]
            else:
                cov = self.position_covariance(s)
        except (RuntimeError, IndexError) as e:
            # a backend left without the state (every rebuild failed) or with an indeterminate
            # system: no solution this time, and the failure is on record
            self.failed_updates.append(f"readout: {type(e).__name__}: {e}")
            log.error("no solution at t=%.3f: reading state %d failed: %s", t_update, s.index,
                      str(e).strip().splitlines()[0:1])
            return None
        return Solution(t_update, s.t, s.index, pose, np.asarray(vel), cov, 0.0, covariance=full)

    def predict(self, t: float) -> Prediction:
        """Pose, velocity and covariance at time t, propagated by the motion
        model from the latest solved state."""
        s = self.latest_solved()
        if s is None:
            raise RuntimeError("no state solved yet")
        if t < s.t:
            raise ValueError(f"predict({t:.3f}) is before the latest solved state ({s.t:.3f} s): "
                             "read the solution or the trajectory instead")
        pose, vel, own = self.read_state(s)
        T = _navigation_frame(pose)
        P = T @ self.joint_covariance(s) @ T.T
        p, v, F, Q = self.sensors.motion.propagate(pose, np.asarray(vel), own, s.t, t)
        return Prediction(t, p, np.asarray(v), F @ P @ F.T + Q, s.t)

    def joint_covariance(self, s: StateKeys) -> np.ndarray:
        """The 9 x 9 joint marginal covariance of a solved state's pose and velocity,
        in the tangent space (the pose's in the body frame), once per estimate."""
        if self._joint is None or self._joint[0] != s.index:
            self._joint = (s.index, self.backend.joint_marginal_covariance([s.pose, s.vel]))
        return self._joint[1]

    def position_covariance(self, s: StateKeys) -> np.ndarray:
        """3x3 position covariance of a solved state, in the navigation frame
        (the Pose3 marginal is in the body frame)."""
        R = self.read_state(s)[0].rotation().matrix()
        return R @ self._pose_marginal(s)[3:, 3:] @ R.T

    def _pose_marginal(self, s: StateKeys) -> np.ndarray:
        if self.cfg.covariance_readout == "window":
            states = [k for w in self.graph.timeline for k in (w.pose, w.vel, *w.motion)]
            try:
                return self.backend.window_marginal_covariance(s.pose, states, [s.pose, s.vel, *s.motion])
            except RuntimeError as e:   # an indeterminate system in this order: the Bayes tree's
                log.warning("the window's marginal of state %d failed: %s", s.index,
                            str(e).strip().splitlines()[0:1])
        try:   # the joint one, which the innovation gate and predict() read next
            return self.joint_covariance(s)[:6, :6]
        except RuntimeError:   # the pose's alone has a fallback (QR)
            return self.backend.marginal_covariance(s.pose)

    def batch_estimate(self, max_iterations: int = 100) -> gtsam.Values:
        """Converged batch (Levenberg-Marquardt) solution of the graph the
        backend holds, started from its estimate: with the full-history
        backend the full-SLAM optimum, independent of the order and timing of
        the incremental updates; with fixed lag, that of the window."""
        p = gtsam.LevenbergMarquardtParams()
        p.setRelativeErrorTol(1e-14)
        p.setAbsoluteErrorTol(1e-14)
        p.setMaxIterations(max_iterations)
        graph = gtsam.NonlinearFactorGraph()
        fg = self.backend.factors()
        for i in range(fg.size()):
            if fg.exists(i):
                graph.add(fg.at(i))
        return gtsam.LevenbergMarquardtOptimizer(graph, self.backend.estimate(), p).optimize()

    def trajectory(self, batch: bool = False):
        """Smoothed estimate of every solved state: (t, Pose3, velocity), by time.
        States that left the fixed-lag window keep their last estimate.
        batch=True: the converged batch solution of the graph held instead."""
        est = self.batch_estimate() if batch else self.backend.estimate()
        out = list(self.archive)
        for s in self.graph.timeline:
            if est.exists(s.pose):
                out.append((s.t, est.atPose3(s.pose), est.atVector(s.vel)))
        return out
