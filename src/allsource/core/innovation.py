"""The innovation gate: one reading must not override the graph.

A reading whose factors touch the pose and velocity of one state, and
perhaps sensor bias blocks (a barometer's offset, a receiver clock), is
tested before it is added: its whitened residual r and Jacobian A at the
predicted values, with their joint covariance P, give the chi-square
r' (I + A P A')^-1 r. The state's prediction is its marginal if solved, else
the motion model's from the latest solved state; a bias block's is its
estimate if solved, else its chain's latest solved block carried through the
chain's between factors (or the chain's prior), with its correlation to the
state kept. Beyond the gate the reading is refused. Robust factors and those
of plugins that say their factors are not Gaussian (mixtures) are not gated:
they bound their own influence; nor are factors on other variables
(landmarks).

The bound scales with the median chi-square of the sensor's recent readings
(see `bound`). Beyond it a reading is held, not refused, until the sensor's
next reading decides: refused if that one passes (the estimate was right and
it was the odd one), taken with it if that one fails too in the same way
(two in a row: the estimate is the likelier culprit), refused if that one
fails in a way of its own (two outliers: that one is held in turn), taken
anyway after the hold time or before its state leaves the window. A sensor slower than the hold time is not held
(nothing could decide in time). Beyond the far bound (100 sigma) a reading is
refused at once, unless `reopen` were refused in a row.
"""

from __future__ import annotations

import functools
import logging
import math
import statistics
from collections import Counter, deque
from typing import TYPE_CHECKING

import gtsam
import numpy as np
from scipy import stats

from ..api import StateKeys
from ..measurement import Measurement
from .backend import read_value

if TYPE_CHECKING:
    from ..rig import Rig
    from .ledger import Ledger
    from .plugins import Plugins
    from .solver import Solver
    from .state_graph import StateGraph

log = logging.getLogger(__name__)


HISTORY = 20   # readings of a sensor whose median chi-square scales its bound
MIN_HISTORY = 5


def bound(sigmas: float, dof: int, recent) -> float:
    """The gate's chi-square bound for a reading of `dof` dimensions: the
    n-sigma bound, scaled by the median chi-square per dof of the sensor's
    previous readings when that is above 1 (once there are MIN_HISTORY of
    them). An estimator that is overconfident for every reading of a sensor
    (an IMU noise set too low) is not something a single reading can be an
    outlier from: only a reading far out of line with the sensor's own recent
    innovations is."""
    # statistics' median: numpy's takes 15 us on 20 floats, per reading (in the update for a grid sensor)
    scale = max(1.0, statistics.median(recent)) if len(recent) >= MIN_HISTORY else 1.0
    return threshold(sigmas, dof) * scale


@functools.lru_cache(maxsize=256)
def threshold(sigmas: float, dof: int) -> float:
    """Chi-square bound with the two-sided probability of `sigmas` in one dimension."""
    x = float(stats.chi2.isf(2 * stats.norm.sf(sigmas), dof))
    if math.isfinite(x):
        return x
    # beyond ~38 sigma the tail probability underflows: solve the tail's asymptotic form
    # log Q(d/2, x/2) ~ (d/2 - 1) log(x/2) - x/2 - log Gamma(d/2) for x
    target = math.log(2.0) + float(stats.norm.logsf(sigmas))
    x = sigmas * sigmas
    for _ in range(50):
        x = 2.0 * ((dof / 2 - 1) * math.log(x / 2) - math.lgamma(dof / 2) - target)
    return x


def gateable(factors, pose_key: int, vel_key: int, blocks=()) -> bool:
    """Whether the factors touch only the state's pose and velocity and the
    bias blocks `blocks`, each with a Gaussian noise model."""
    keys = {k for f in factors for k in f.keys()}
    if not factors or not keys - set(blocks) <= {pose_key, vel_key}:
        return False
    for f in factors:
        if not hasattr(f, "noiseModel"):
            return False
        if isinstance(f.noiseModel(), gtsam.noiseModel.Robust):
            return False
    return True


def chi_square(b: np.ndarray, S: np.ndarray) -> float:
    """b' S^-1 b (inf where it is not finite)."""
    x = float(b @ np.linalg.solve(S, b))
    return x if math.isfinite(x) else math.inf


def innovation(factors, values: gtsam.Values, P: np.ndarray,
               cols: dict[int, slice]) -> tuple[np.ndarray, np.ndarray]:
    """One reading's whitened innovation b and its covariance S = I + A P A',
    over its factors (they share P, whose rows and columns `cols` assigns to
    each key)."""
    n = max(c.stop for c in cols.values())
    rows_A, rows_b = [], []
    for f in factors:
        j = f.linearize(values)
        A, b = j.jacobian()
        full = np.zeros((A.shape[0], n))
        c = 0
        for k in j.keys():
            d = cols[k].stop - cols[k].start
            full[:, cols[k]] = A[:, c:c + d]
            c += d
        rows_A.append(full)
        rows_b.append(b)
    A = np.vstack(rows_A)
    b = np.concatenate(rows_b)
    return b, np.eye(len(b)) + A @ P @ A.T


def disagreement(first: tuple[np.ndarray, np.ndarray], second: tuple[np.ndarray, np.ndarray]) -> float | None:
    """Chi-square of the difference of two readings' innovations (b, S) of one
    sensor, or None when their dimensions differ. An estimate gone wrong
    moves both innovations alike (a small difference); two outliers of their
    own do not. S1 + S2 ignores the two predictions' correlation, which only
    makes the difference look smaller."""
    (b1, S1), (b2, S2) = first, second
    if b1.shape != b2.shape:
        return None
    return chi_square(b2 - b1, S1 + S2)


class InnovationGate:
    """The gate's state: each sensor's readings held beyond it, its recent
    chi-squares, its readings refused in a row, and this update's predictions."""

    def __init__(self, cfg, rig: "Rig", graph: "StateGraph", solver: "Solver", sensors: "Plugins",
                 ledger: "Ledger"):
        self.cfg = cfg
        self.rig = rig
        self.graph = graph
        self.solver = solver
        self.sensors = sensors
        self.ledger = ledger
        self.overruled: Counter[str] = Counter()   # readings the gate held, then took
        self._gated: dict[str, list] = {}   # sensor -> its readings in a row beyond the gate
        self._nis: dict[str, deque] = {}   # sensor -> chi-square per dof of its recent readings
        self._refused_in_a_row: dict[str, int] = {}   # sensor -> readings refused far beyond the gate
        self._pred_cache: dict[int, tuple] = {}   # state index -> prediction, at _pred_generation
        self._pred_generation = -1
        # (latest solved state index, anchors) -> their joint marginal, at _pred_generation: the
        # readings that make states of their own between two updates (a 25 Hz barometer) are all
        # propagated from the same one
        self._joint_cache: dict[tuple, np.ndarray] = {}
        self._chi_squares: list[tuple[str, float, int]] = []   # screened since take_chi_squares

    def screen(self, m: Measurement, factors: list) -> list[tuple[Measurement, list]]:
        """The readings to add now, as (reading, factors): m's unless the gate
        holds or refuses it, after the held readings of its sensor that m decided."""
        sig = self.cfg.innovation_gate_sigmas
        if sig is None or not factors:
            return [(m, factors)]
        s = next((self.graph.by_index.get(gtsam.Symbol(k).index()) for k in factors[0].keys()
                  if chr(gtsam.Symbol(k).chr()) == "x"), None)
        if s is None or not gateable(factors, s.pose, s.vel, self.graph.block_state):
            return [(m, factors)]
        blocks = tuple(sorted({k for f in factors for k in f.keys()} - {s.pose, s.vel}))
        pred = self._predicted(s, blocks)
        if pred is None:
            return [(m, factors)]
        b, S = innovation(factors, *pred)
        x, dof = chi_square(b, S), len(b)
        sid = m.sensor_id
        recent = self._nis.setdefault(sid, deque(maxlen=HISTORY))
        limit = bound(sig, dof, recent)   # from the readings before this one
        recent.append(x / dof)
        self._chi_squares.append((sid, x, dof))
        held = self._gated.setdefault(sid, [])
        if x <= limit:
            self._refused_in_a_row[sid] = 0
            # the estimate agrees with this reading: a held one still beyond the bound was the
            # odd one out; one within it (the bound grew) is taken
            taken = []
            for hm, fs, hx, hdof, _ in self._gated.pop(sid):
                held_limit = bound(sig, hdof, recent)
                if hx <= held_limit:
                    taken.append(self._overrule(hm, fs))
                else:
                    self.ledger.reject(hm, "beyond the innovation gate",
                                       f"chi-square {hx:.4g} with {hdof} dof, bound {held_limit:.3g}")
            return taken + [(m, factors)]
        far = self.cfg.innovation_refuse_sigmas
        if (far is not None and x > bound(far, dof, recent)
                and self._refused_in_a_row.get(sid, 0) < self.cfg.innovation_gate_reopen):
            self._refused_in_a_row[sid] = self._refused_in_a_row.get(sid, 0) + 1
            self.ledger.reject(m, "far beyond the innovation gate", f"chi-square {x:.4g} with {dof} dof")
            return []
        rate = self.sensors.plugins[sid].config.rate_hz
        if rate and 1.0 / rate > self.cfg.innovation_gate_hold_s:
            return [(m, factors)]   # no next reading can come in time to decide: holding would only delay it
        if held:
            (hm, fs, hx, hdof, hinn), = held
            d = disagreement(hinn, (b, S))
            if (d is not None and d > bound(sig, dof, recent)
                    and self._refused_in_a_row.get(sid, 0) < self.cfg.innovation_gate_reopen):
                # two in a row beyond the gate that disagree with each other as well: outliers
                # of their own, not an estimate gone wrong; the held one is refused, this one held
                self._refused_in_a_row[sid] = self._refused_in_a_row.get(sid, 0) + 1
                self.ledger.reject(hm, "beyond the innovation gate",
                                   f"chi-square {hx:.4g} with {hdof} dof; the next reading disagrees "
                                   f"with it too (chi-square {d:.4g})")
                self._gated[sid] = [(m, factors, x, dof, (b, S))]
                return []
            # two in a row disagree with the estimate alike: the estimate is the likelier culprit
            log.info("%s: two readings in a row beyond the innovation gate: taking them", sid)
            taken = [self._overrule(hm, fs) for hm, fs, *_ in self._gated.pop(sid)]
            self.overruled[sid] += 1
            return taken + [(m, factors)]
        held.append((m, factors, x, dof, (b, S)))
        return []

    def take_chi_squares(self) -> list[tuple[str, float, int]]:
        """(sensor, chi-square, dof) of each reading screened since the last call
        (the integrity monitor's innovations)."""
        out, self._chi_squares = self._chi_squares, []
        return out

    def release(self, before: float) -> list[tuple[Measurement, list]]:
        """The held readings valid before `before`, to add now (their wait is
        over, or their state would leave the window)."""
        out = []
        for sid in [k for k, h in self._gated.items() if h and h[0][0].t_valid < before]:
            held = self._gated.pop(sid)
            if sid in self.sensors.plugins and sid in self.sensors.active:
                out += [self._overrule(hm, fs) for hm, fs, *_ in held]
            else:
                for hm, *_ in held:
                    self.ledger.reject(hm, "sensor removed while the innovation gate held it")
        return out

    def _overrule(self, m: Measurement, factors: list) -> tuple[Measurement, list]:
        """A reading the gate held, taken after all."""
        self.overruled[m.sensor_id] += 1
        return m, factors

    def _predicted(self, s: StateKeys, blocks: tuple[int, ...] = ()):
        """(predicted values of s's pose and velocity and of the bias blocks,
        their joint covariance in the tangent space, the key -> columns map),
        or None when there is no cheap one."""
        if self._pred_generation != self.solver.generation:   # the estimate changed
            self._pred_cache.clear()
            self._joint_cache.clear()
            self._pred_generation = self.solver.generation
        hit = self._pred_cache.get((s.index, blocks))
        if hit is not None:
            return hit
        try:
            paths = [self._chain_path(k) for k in blocks]
            if any(p is None for p in paths):
                return None   # a chain with no solved block or prior to start from
            anchors = [p[0] for p in paths if p[0] is not None]
            if len(set(anchors)) < len(anchors):
                return None   # two blocks of one chain
            v = gtsam.Values()
            latest = None if s.pose in self.graph.committed else self.solver.latest_solved()
            if s.pose in self.graph.committed:
                pose, vel, _ = self.solver.read_state(s)
                P = self.solver.backend.joint_marginal_covariance([s.pose, s.vel, *anchors])
            elif latest is None:   # before the first update: from the first state's prior
                if anchors:
                    return None
                pose, vel, P = self._predicted_from_prior(s.t)
            elif s.t < latest.t:
                return None
            else:
                pose, vel, P = self._propagated(latest, s.t, anchors)
            v.insert(s.pose, pose)
            v.insert(s.vel, np.asarray(vel, float))
            order = [s.pose, s.vel, *anchors]
            for a, _, spec in paths:
                if a is not None:
                    _insert(v, a, read_value(self.solver.backend, a, spec.initial))
            for anchor, path, spec in paths:
                for b in path:
                    P, order = self._carried(v, P, order, anchor, b, spec)
                    anchor = b
        except Exception:   # no prediction: the reading goes ungated, never lost
            log.debug("no prediction for the innovation gate at state %d", s.index, exc_info=True)
            return None
        cols, c = {}, 0
        for k, d in zip(order, _dims(order, v)):
            cols[k] = slice(c, c + d)
            c += d
        out = (v, P, cols)
        self._pred_cache[(s.index, blocks)] = out
        return out

    def _chain_path(self, key: int):
        """(the latest solved block of key's chain at or before it, or None for
        the chain's prior; the blocks after it up to key; the chain's BiasBlock),
        or None when the chain has neither."""
        g = self.graph
        chain = next((bc for bc in g.chains.values() if key in bc.by_state.values()), None)
        if chain is None:
            return None
        nodes = [k for _, k in chain.chain.nodes]
        i = nodes.index(key)
        j = i
        while j >= 0 and nodes[j] not in g.committed:
            j -= 1
        if j < 0 and (chain.chain.trimmed or nodes[0] not in g.pending):
            return None
        return (nodes[j] if j >= 0 else None), nodes[j + 1:i + 1], chain.plugin.bias_block()

    def _propagated(self, latest: StateKeys, t: float, anchors: list[int]):
        """Pose, velocity and the joint tangent-space covariance of the state
        at t and the blocks `anchors`, from the latest solved state's."""
        pose, vel, own = self.solver.read_state(latest)
        key = (latest.index, tuple(anchors))
        J = self._joint_cache.get(key)
        if J is None:
            J = self._joint_cache[key] = (self.solver.backend.joint_marginal_covariance(
                [latest.pose, latest.vel, *anchors]) if anchors else self.solver.joint_covariance(latest))
        p, v, F, Q = self.sensors.motion.propagate(pose, np.asarray(vel), own, latest.t, t)
        # M J M' + Q with M = [body(p) F body(pose)', 0; 0, I] and Q in p's body frame, on the
        # blocks that differ from the identity: a reading's prediction is a few dozen small
        # numpy operations, each of a few microseconds
        Rt = p.rotation().matrix().T
        M = F.copy()
        M[3:6] = Rt @ M[3:6]
        M[:, 3:6] = M[:, 3:6] @ pose.rotation().matrix()
        P = J.copy()
        P[:9] = M @ J[:9]
        P[:, :9] = P[:, :9] @ M.T
        Qb = Q.copy()
        Qb[3:6] = Rt @ Qb[3:6]
        Qb[:, 3:6] = Qb[:, 3:6] @ Rt.T
        P[:9, :9] += Qb
        return p, v, P

    def _carried(self, v: gtsam.Values, P: np.ndarray, order: list[int], a: int | None, b: int, spec):
        """The prediction of bias block b from block a (None: from the chain's
        prior) through the chain's factor between them (`spec`, the chain's
        BiasBlock): b's value goes into v, P gains b's rows and columns and loses a's."""
        g = self.graph
        _insert(v, b, g.pending[b])
        if a is None:
            f = spec.prior(b)
        else:
            f = spec.between(a, b, g.block_state[b].t - g.block_state[a].t)
        j = f.linearize(v)
        A, rhs = j.jacobian()
        d = _dims([None, None, b], v)[2]
        cb = list(j.keys()).index(b) * d
        Jb_inv = np.linalg.inv(A[:, cb:cb + d])
        mean = np.atleast_1d(np.asarray(g.pending[b], float)) + Jb_inv @ rhs
        v.erase(b)
        _insert(v, b, mean if np.ndim(g.pending[b]) else float(mean[0]))
        n = len(P)
        out = np.zeros((n + d, n + d))
        out[:n, :n] = P
        out[n:, n:] = Jb_inv @ Jb_inv.T
        if a is not None:
            i = sum(_dims(order, v)[:order.index(a)])
            ca = list(j.keys()).index(a) * d
            Mab = -Jb_inv @ A[:, ca:ca + d]
            out[n:, :n] = Mab @ P[i:i + d, :]
            out[:n, n:] = out[n:, :n].T
            out[n:, n:] += Mab @ P[i:i + d, i:i + d] @ Mab.T
            keep = np.r_[0:i, i + d:n + d]
            out = out[np.ix_(keep, keep)]
            order = [k for k in order if k != a]
        return out, order + [b]

    def _predicted_from_prior(self, t: float):
        """Pose, velocity and tangent-space covariance at t, propagated from the
        first state's prior (the prediction before anything is solved)."""
        ini = self.rig.initial
        g = self.graph
        first = g.timeline.first
        pose, vel = g.pending[first.pose], np.asarray(g.pending[first.vel], float)
        rs = math.radians(ini.rotation_sigma_deg)
        ys = math.radians(ini.yaw_sigma_deg) if ini.yaw_sigma_deg is not None else rs
        sig = np.r_[rs, rs, ys, np.full(3, ini.position_sigma_m),
                    np.full(3, ini.velocity_sigma_mps)]
        P0 = np.diag(sig ** 2)
        T = _body_frame(pose).T
        own = tuple(g.pending[k] for k in first.motion)
        p, v, F, Q = self.sensors.motion.propagate(pose, vel, own, first.t, t)
        Pn = F @ (T @ P0 @ T.T) @ F.T + Q
        Ti = _body_frame(p)
        return p, v, Ti @ Pn @ Ti.T


def _insert(v: gtsam.Values, key: int, value) -> None:
    v.insert(key, float(value) if np.ndim(value) == 0 else np.asarray(value, float))


def _dims(order: list, v: gtsam.Values) -> list[int]:
    """The tangent dimensions of `order`: a pose, a velocity, then bias blocks (in v)."""
    out = [6, 3]
    for k in order[2:]:
        try:
            v.atDouble(k)
            out.append(1)
        except RuntimeError:
            out.append(v.atVector(k).size)
    return out[:len(order)]


def _body_frame(pose: gtsam.Pose3) -> np.ndarray:
    """The 9x9 that turns a [rotation, position, velocity] covariance's
    navigation-frame position block into the body frame (Pose3's tangent space)."""
    Ti = np.eye(9)
    Ti[3:6, 3:6] = pose.rotation().matrix().T
    return Ti
