"""The FactorContext a plugin sees while it turns one reading into factors
(api.FactorContext): the states and keys of the graph, the estimates, and the
factor book, through the assembly."""

from __future__ import annotations

from typing import TYPE_CHECKING

import gtsam
import numpy as np

from ..api import SensorPlugin, StateKeys
from .backend import read_value
from .factor_book import FactorHandle
from .state_graph import AUX_CHARS, DIM_OF

if TYPE_CHECKING:
    from .assembly import Assembly


class PluginContext:
    def __init__(self, assembly: "Assembly", plugin: SensorPlugin, attached: tuple | None = None):
        self._asm = assembly
        self._plugin = plugin
        self.rig = assembly.rig
        self._attached = attached   # (t, state): a deferred reading's nearest state

    def state(self, t: float) -> StateKeys:
        if self._attached is not None and t == self._attached[0]:
            return self._attached[1]
        return self._asm.graph.state_at(t)

    def offset(self, t: float) -> float:
        if self._attached is not None and t == self._attached[0]:
            return t - self._attached[1].t
        return 0.0

    def bias_key(self, sensor_id: str, state: StateKeys) -> int:
        return self._asm.graph.bias_key(self._asm.sensors.plugins[sensor_id], state)

    def new_key(self, dim: int = 3, persistent: bool = False, gauge: str | None = None) -> int:
        return self._asm.graph.new_key(dim, persistent=persistent, gauge=gauge)

    def insert_value(self, key: int, value) -> None:
        dim = value.dim() if hasattr(value, "dim") else int(np.size(value))
        ch = chr(gtsam.Symbol(key).chr())
        if AUX_CHARS.get(dim) != ch:
            raise ValueError(f"value of dimension {dim} for a key made with new_key(dim={DIM_OF.get(ch)})")
        if not self._asm.graph.is_live(key):
            raise ValueError("value for a variable that left the fixed-lag window")
        self._asm.graph.pending[key] = value

    def estimate(self, state: StateKeys):
        """(pose, velocity) of a state that is already solved or initialised, else None."""
        g = self._asm.graph
        if not g.is_live(state.pose) or not g.state_ready(state):
            return None
        pose, vel, _ = g.estimate(state)
        return pose, vel

    def value(self, key: int):
        """Current value of a plugin-owned variable (its estimate once solved)."""
        g = self._asm.graph
        if key in g.committed:
            return read_value(self._asm.solver.backend, key)
        return g.pending.get(key)

    def add_factor(self, factor, t: float | None = None) -> FactorHandle | None:
        """Add a factor (from factors() or before_update); the handle allows
        removing it. A factor on a variable that left the fixed-lag window is
        not added (counted) and None is returned."""
        a, p = self._asm, self._plugin
        if not all(a.graph.is_live(k) for k in factor.keys()):
            a.ledger.count(p.id, "factor on a variable that left the fixed-lag window", t)
            return None
        return a.book.add(factor, p.config.type, p.id, t)

    def remove_factor(self, handle: FactorHandle | None) -> None:
        """Remove a factor this plugin added (pending: dropped; committed: removed
        from the backend; marginalized: nothing to do)."""
        if handle is not None:
            self._asm.book.remove(handle)

    def live(self, handle: FactorHandle | None) -> bool:
        return handle is not None and handle.live

    def in_window(self, state: StateKeys) -> bool:
        return self._asm.graph.is_live(state.pose)

    def states(self, until: float) -> list[StateKeys]:
        return self._asm.graph.timeline.until(until)

    @property
    def settled(self) -> float:
        return self._asm.settled

    def leaving(self, state: StateKeys) -> bool:
        c = self._asm.cutoff
        return c is not None and state.t < c

    def marginal_covariance(self, key: int):
        """The backend's marginal covariance of a committed variable, else None."""
        if key not in self._asm.graph.committed:
            return None
        return self._asm.solver.backend.marginal_covariance(key)
