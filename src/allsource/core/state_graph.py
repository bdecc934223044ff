"""The states and the variables around them (the role of fuse's TimestampManager).

- keys: pose, velocity and the motion model's declared variables (the
  IMU's bias) of each state, plugin-owned variables (sensor biases,
  landmarks) with one symbol character per dimension;
- the timeline of states, and the motion segments between consecutive
  states: a state inserted inside a segment (a late reading, paper III-C)
  removes it and asks the motion model for two;
- the state constraints it is handed (factors on every state: the rig's
  plane);
- fillers: a state every `state_interval_s` where no reading made one;
- bias chains: a sensor's own bias block on the states with its readings,
  linked by the block's random walk;
- what the backend holds (committed keys), initial values waiting for the
  next commit, a time stamp per variable for the fixed-lag window, and the
  purge of everything older than the window once it is marginalized.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import gtsam
import numpy as np

from ..api import Reject, MotionModel, SensorPlugin, StateKeys, StateVariable
from .factor_book import FactorBook, FactorHandle
from .gauge import KINDS as GAUGE_KINDS
from .timeline import SegmentChain, Timeline

_X = lambda i: gtsam.symbol("x", i)  # noqa: E731  pose
_V = lambda i: gtsam.symbol("v", i)  # noqa: E731  velocity
# plugin-owned variables get a symbol character per dimension, so iSAM2 can
# hold one relinearization threshold vector per character
AUX_CHARS = {1: "h", 2: "k", 3: "l", 4: "m", 5: "n", 6: "o", 7: "q", 8: "r", 9: "s"}
DIM_OF = {c: d for d, c in AUX_CHARS.items()}


def check_variables(variables: tuple[StateVariable, ...]) -> None:
    """A motion model's declared variables each need a key character of their own."""
    taken = {"x", "v", *AUX_CHARS.values()}
    for var in variables:
        if len(var.symbol) != 1 or var.symbol in taken:
            raise ValueError(f"motion model variable {var.symbol!r}: the key character must be one character "
                             f"other than {', '.join(sorted(taken))} (the state's and plugins' keys)")
        if var.dim < 1:
            raise ValueError(f"motion model variable {var.symbol!r}: dimension {var.dim} (at least 1)")
        taken.add(var.symbol)


def relinearize_threshold_vectors(cfg, variables: tuple[StateVariable, ...]) -> dict[str, np.ndarray]:
    """iSAM2's relinearization thresholds per key character (a resolved
    EstimatorConfig; `variables`: the motion model's)."""
    m = {"x": np.r_[np.full(3, cfg.relinearize_rotation_rad), np.full(3, cfg.relinearize_translation_m)],
         "v": np.full(3, cfg.relinearize_velocity_mps)}
    for var in variables:
        th = np.asarray(var.threshold(cfg), float)
        if th.shape != (var.dim,):
            raise ValueError(f"motion model variable {var.symbol!r}: a threshold of shape {th.shape} "
                             f"for dimension {var.dim}")
        m[var.symbol] = th
    for dim, ch in AUX_CHARS.items():
        m[ch] = np.full(dim, cfg.relinearize_other)
    return m


def relinearize_thresholds(cfg, variables: tuple[StateVariable, ...]) -> gtsam.ISAM2ThresholdMap:
    """The same as iSAM2's threshold map."""
    m = gtsam.ISAM2ThresholdMap()
    for ch, th in relinearize_threshold_vectors(cfg, variables).items():
        m.insert((ch, th))
    return m

_AWAITING = None   # a motion segment whose factors are not built yet




@dataclass
class _BiasChain:
    plugin: SensorPlugin
    chain: SegmentChain = field(default_factory=SegmentChain)
    by_state: dict[int, int] = field(default_factory=dict)  # state index -> key
    prior: FactorHandle | None = None


class StateGraph:
    def __init__(self, cfg, motion: MotionModel, book: FactorBook, constraints=()):
        """`constraints`: callables that each give a factor for a new state's keys."""
        check_variables(motion.variables)
        self.cfg = cfg
        self.motion = motion
        self.book = book
        self.constraints = tuple(constraints)
        self.timeline = Timeline(cfg.state_merge_s)
        self.segments: dict[tuple[int, int], list[FactorHandle] | None] = {}
        self.awaiting: set[tuple[int, int]] = set()
        self.pending: dict[int, object] = {}     # initial values of keys not committed yet
        self.committed: set[int] = set()          # keys the backend holds
        self.stamps: dict[int, float] = {}        # every live key -> its time in the window
        self.free: set[int] = set()               # plugin variables whose stamp follows their factors
        self.block_state: dict[int, StateKeys] = {}   # bias block key -> its state
        self.persistent: set[int] = set()          # map variables kept in the window
        self.gauge: dict[int, str] = {}            # plugin variables' kinds for the gauge, where known
        self._motion_var = {var.symbol: var for var in motion.variables}
        self.chains: dict[str, _BiasChain] = {}
        self.by_index: dict[int, StateKeys] = {}
        self.edge = -math.inf                     # states before this were marginalized
        self._n_states = 0
        self._n_aux = 0
        self._filler_cursor = 0.0
        self.estimate_of = None   # callable(state) -> (pose, vel, own values) for committed states
        self.horizon = -math.inf  # the data horizon of the current update

    # ------------------------------------------------------------------ keys
    def _new_state_keys(self, t: float) -> StateKeys:
        i = self._n_states
        self._n_states += 1
        s = StateKeys(i, t, _X(i), _V(i), tuple(gtsam.symbol(var.symbol, i) for var in self.motion.variables))
        self.by_index[i] = s
        for k in (s.pose, s.vel, *s.motion):
            self.stamps[k] = t
        for constraint in self.constraints:
            self.book.add(constraint(s), "constraint", t=t)
        return s

    def new_key(self, dim: int = 3, t: float | None = None, persistent: bool = False,
                gauge: str | None = None) -> int:
        """A fresh key for a plugin-owned variable of tangent dimension `dim`;
        its window stamp follows the states its factors touch. `persistent`: a
        map variable (a beacon, a plane) that stays in the window for the run;
        `gauge`: its kind for the gauge (core/gauge.py; None: not known)."""
        if gauge is not None and gauge not in GAUGE_KINDS:
            raise ValueError(f"gauge {gauge!r}: one of {', '.join(GAUGE_KINDS)} or None")
        if dim not in AUX_CHARS:
            raise ValueError(f"plugin variables of dimension {dim} are not supported (1..9)")
        self._n_aux += 1
        k = gtsam.symbol(AUX_CHARS[dim], self._n_aux)
        if t is None:   # the current update's horizon: the same whatever the arrival order
            t = self.horizon if math.isfinite(self.horizon) else self.timeline.last.t
        self.stamps[k] = t
        self.free.add(k)
        if persistent:
            self.persistent.add(k)
        if gauge is not None:
            self.gauge[k] = gauge
        return k

    def kind_of(self, key: int) -> str | None:
        """A live key's kind for the gauge (core/gauge.py), None if not known."""
        ch = chr(gtsam.Symbol(key).chr())
        if ch == "x":
            return "pose"
        if ch == "v":
            return "velocity"
        var = self._motion_var.get(ch)
        if var is not None:
            return var.gauge
        return self.gauge.get(key)

    @property
    def n_states(self) -> int:
        return self._n_states

    def is_live(self, key: int) -> bool:
        return key in self.stamps

    def ready(self, key: int) -> bool:
        if key in self.committed:
            return True
        if key not in self.pending:
            return False
        s = self.block_state.get(key)   # a bias block is ready with its state
        return s is None or self.ready(s.pose)

    # ------------------------------------------------------------------ states
    def create_first_state(self, initial) -> StateKeys:
        s = self._new_state_keys(initial.t)
        self.timeline.add(s)
        self._filler_cursor = initial.t
        r = np.radians(initial.rpy_deg)
        pose = gtsam.Pose3(gtsam.Rot3.Ypr(r[2], r[1], r[0]), np.asarray(initial.position, float))
        vel = np.asarray(initial.velocity, float)
        rs = math.radians(initial.rotation_sigma_deg)
        ys = math.radians(initial.yaw_sigma_deg) if initial.yaw_sigma_deg is not None else rs
        pn = gtsam.noiseModel.Diagonal.Sigmas(np.r_[rs, rs, ys, np.full(3, initial.position_sigma_m)])
        self.book.add(gtsam.PriorFactorPose3(s.pose, pose, pn), "prior")
        self.book.add(gtsam.PriorFactorVector(s.vel, vel, gtsam.noiseModel.Isotropic.Sigma(
            3, initial.velocity_sigma_mps)), "prior")
        self.pending[s.pose] = pose
        self.pending[s.vel] = vel
        for var, k in zip(self.motion.variables, s.motion):
            self.book.add(var.prior(k, initial), "prior")
            self.pending[k] = var.initial
        return s

    def first_after(self, cutoff: float | None) -> tuple[float, bool]:
        """The time of the window's first state once an update with this cutoff
        ran, and whether that update moves it (states before the cutoff leave;
        without a state after it, the cutoff itself)."""
        first = self.timeline.first.t
        if cutoff is None or first >= cutoff:
            return first, False
        return next((s.t for s in self.timeline if s.t >= cutoff), cutoff), True

    def state_at(self, t: float) -> StateKeys:
        """The state at time t, creating or inserting one if needed."""
        s = self.timeline.find(t)
        if s is not None:
            return s
        first = self.timeline.first
        if t < first.t:
            raise Reject("older than the fixed-lag window" if self.edge > -math.inf else "before the first state")
        s = self._new_state_keys(t)
        prev, nxt = self.timeline.neighbours(t)
        if nxt is not None:  # late reading: split the segment prev -> nxt (paper III-C)
            old = self.segments.pop((prev.index, nxt.index))
            self.awaiting.discard((prev.index, nxt.index))
            if old is not _AWAITING:
                for h in old:
                    self.book.remove(h)
                self.motion.forget(prev.t, nxt.t)
            self.segments[(s.index, nxt.index)] = _AWAITING
            self.awaiting.add((s.index, nxt.index))
        self.segments[(prev.index, s.index)] = _AWAITING
        self.awaiting.add((prev.index, s.index))
        self.timeline.add(s)
        return s

    def nearest_state(self, t: float, radius: float) -> StateKeys | None:
        """The existing state nearest to t within radius (the earlier on a tie), or None."""
        s = self.timeline.find(t)
        if s is not None:
            return s
        near = [n for n in self.timeline.neighbours(t) if n is not None and abs(n.t - t) <= radius]
        return min(near, key=lambda n: (abs(n.t - t), n.t)) if near else None

    def state_ready(self, s: StateKeys) -> bool:
        return self.ready(s.pose)

    def estimate(self, s: StateKeys):
        """Current pose, velocity and values of the motion model's variables of a ready state."""
        if s.pose in self.committed:
            return self.estimate_of(s)
        return self.pending[s.pose], self.pending[s.vel], tuple(self.pending[k] for k in s.motion)

    def build_segments(self, horizon: float, live: bool, until: float = math.inf) -> None:
        """Build the awaiting motion segments whose data is complete, up to the
        states at `until` (the fixed-lag backend commits nothing past the data
        horizon, so what it holds when a state leaves the window does not depend
        on which readings happened to arrive early)."""
        for ia, ib in sorted(self.awaiting, key=lambda k: self.by_index[k[0]].t):
            a, b = self.by_index[ia], self.by_index[ib]
            if not self.state_ready(a) or b.t > until:
                continue
            seg = self.motion.segment(a, b, horizon, live)
            if seg is None:
                continue
            self.segments[(ia, ib)] = [self.book.add(f, "motion") for f in seg.factors]
            self.awaiting.discard((ia, ib))
            if not self.state_ready(b):
                pose, vel, own = self.estimate(a)
                p, v = seg.predict(pose, vel, own)
                self.pending[b.pose] = p
                self.pending[b.vel] = np.asarray(v)
                self.pending.update(zip(b.motion, own))   # carried forward from a

    def make_fillers(self, horizon: float) -> None:
        """A state every state_interval_s where no reading made one, decided only
        once no reading for that span can still arrive (so the states made do
        not depend on the arrival order)."""
        dt = self.cfg.state_interval_s
        eps = 1e-9
        while True:
            a = self.timeline.find(self._filler_cursor) or self.timeline.neighbours(self._filler_cursor)[0]
            nxt = self.timeline.after(a)
            if nxt is not None and nxt.t - a.t <= dt + eps:
                if nxt.t > horizon:
                    return
                self._filler_cursor = nxt.t
                continue
            if a.t + dt > horizon:
                return
            self.state_at(a.t + dt)
            self._filler_cursor = a.t + dt

    # ------------------------------------------------------------------ bias blocks
    def bias_key(self, plugin: SensorPlugin, s: StateKeys) -> int:
        bc = self.chains.get(plugin.id)
        if bc is None:
            bc = self.chains[plugin.id] = _BiasChain(plugin)
        key = bc.by_state.get(s.index)
        if key is not None:
            return key
        spec = plugin.bias_block()
        key = self.new_key(int(np.size(spec.initial)) if not hasattr(spec.initial, "dim") else spec.initial.dim(),
                           s.t, gauge="invariant")   # a sensor's bias or clock: the map moving moves none
        self.free.discard(key)    # a block lives and goes with its state
        self.block_state[key] = s
        bc.by_state[s.index] = key
        prev, nxt, replaced = bc.chain.insert(s.t, (s.t, key))
        if replaced is not None:
            self.book.remove(replaced)
        if prev is not None:
            bc.chain.segments[(prev, (s.t, key))] = self.book.add(spec.between(prev[1], key, s.t - prev[0]), "bias")
        if nxt is not None:
            bc.chain.segments[((s.t, key), nxt)] = self.book.add(spec.between(key, nxt[1], nxt[0] - s.t), "bias")
        if prev is None and not bc.chain.trimmed:  # the prior sits on the earliest block, whatever the arrival order
            if bc.prior is not None:
                self.book.remove(bc.prior)
            bc.prior = self.book.add(spec.prior(key), "bias")
        self.pending[key] = spec.initial
        return key

    def bias_keys(self, sensor_id: str) -> dict[float, int]:
        """State time -> key of this sensor's own bias block (states in the window)."""
        bc = self.chains.get(sensor_id)
        return {} if bc is None else {self.by_index[i].t: k for i, k in bc.by_state.items() if i in self.by_index}

    # ------------------------------------------------------------------ the window
    def commit_stamps(self, handles: list[FactorHandle], new_keys) -> dict[int, float]:
        """The stamps to hand the backend with an update: the new keys', and
        those of plugin variables (landmarks) a new factor ties to a later state,
        and of each chain's newest block, held at the newest state so that the
        next block can always link to it.

        A landmark stays while a state in the window sees it. (Letting it leave
        with the first state that saw it, to keep the marginal sparse, fixes the
        linearization point of every later state that saw it: iSAM2 holds the
        variables of a marginal factor where they were. With IMU and one camera
        that diverged within 20 s. The camera keeps the marginal sparse instead
        by dropping the leaving states' observations of landmarks that stay.)"""
        out = {k: self.stamps[k] for k in new_keys}
        for h in handles:
            free = [k for k in h.keys if k in self.free]
            if not free:
                continue
            t = max((self.stamps[k] for k in h.keys if k not in self.free), default=None)
            if t is None:
                continue
            for k in free:
                if self.stamps[k] < t:
                    self.stamps[k] = out[k] = t
        hold = self.horizon
        for k in self.persistent:
            if (k in self.committed or k in out) and self.stamps[k] < hold:
                self.stamps[k] = out[k] = hold
        for bc in self.chains.values():
            for _, k in reversed(bc.chain.nodes):   # the newest block the backend will hold
                if k in self.committed or k in out:
                    if self.stamps[k] < hold:
                        self.stamps[k] = out[k] = hold
                    break
        return out

    def forget(self, keys, edge: float) -> list[FactorHandle]:
        """The backend marginalized these keys (every state before `edge`):
        drop them and everything that refers to them. Returns the pending
        factors that can no longer be committed."""
        keys = set(keys)
        if not keys:
            return []
        self.edge = max(self.edge, edge)
        dropped = self.timeline.drop_while(lambda s: s.t < edge or s.pose in keys)
        for s in dropped:   # with the states not committed yet (their values never came)
            keys.update((s.pose, s.vel, *s.motion))
        keys.update(k for k, t in self.stamps.items() if t < edge and k not in self.committed)
        for k in keys:
            self.stamps.pop(k, None)
            self.committed.discard(k)
            self.pending.pop(k, None)
            self.free.discard(k)
            self.block_state.pop(k, None)
            self.persistent.discard(k)
            self.gauge.pop(k, None)
        self.book.marginalized(keys)
        lost = self.book.take_pending(lambda k: k in keys)
        gone = {s.index for s in dropped}
        for i in gone:
            del self.by_index[i]
        for seg in [seg for seg in self.segments if seg[0] in gone or seg[1] in gone]:
            del self.segments[seg]
            self.awaiting.discard(seg)
        for bc in self.chains.values():
            for i in [i for i in bc.by_state if i in gone or bc.by_state[i] in keys]:
                del bc.by_state[i]
            bc.chain.drop_while(lambda node: node[1] in keys)
        first = self.timeline.first
        self._filler_cursor = max(self._filler_cursor, first.t)
        self.motion.purge(first.t)
        return lost
