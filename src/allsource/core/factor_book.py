"""Bookkeeping of factors between the estimator and its backend.

A factor is pending until the periodic update commits it, then it has a
backend slot. Removing a pending factor just drops it; removing a committed
one queues its slot for removal (so replaced factors really leave the
graph). A committed factor on a variable the fixed-lag backend marginalized
went into the marginal: its handle is released, and removing it later is a
no-op. Each handle carries its kind (`prior`, `motion`, `bias`, or the
sensor type) and the id of the sensor that made it, so two sensors of one
type keep their own counts.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass, field

import gtsam

STRUCTURAL = ("prior", "motion", "bias", "constraint")   # the factors that keep the states solvable


@dataclass(eq=False)
class FactorHandle:
    factor: gtsam.NonlinearFactor
    keys: tuple[int, ...]
    kind: str
    sensor: str | None = None     # the sensor that made it (None: the core's own)
    t: float | None = None        # time of validity of the reading
    slot: int | None = None       # backend factor index once committed
    removed: bool = False
    marginalized: bool = False

    @property
    def tag(self) -> str:
        return self.kind

    @property
    def live(self) -> bool:
        return not (self.removed or self.marginalized)


@dataclass
class FactorBook:
    pending: list[FactorHandle] = field(default_factory=list)
    to_remove: list[int] = field(default_factory=list)
    live: dict[int, FactorHandle] = field(default_factory=dict)  # slot -> handle
    _by_key: dict = field(default_factory=lambda: defaultdict(set))   # key -> committed handles
    _total: Counter = field(default_factory=Counter)   # (kind, sensor) -> committed and not removed

    def add(self, factor: gtsam.NonlinearFactor, kind: str, sensor: str | None = None,
            t: float | None = None) -> FactorHandle:
        h = FactorHandle(factor, tuple(factor.keys()), kind, sensor, t)
        self.pending.append(h)
        return h

    def remove(self, h: FactorHandle) -> None:
        if not h.live:
            return
        h.removed = True
        if h.slot is None:
            self.pending.remove(h)
        else:
            self.to_remove.append(h.slot)
            self._release(h)
            self._total[(h.kind, h.sensor)] -= 1

    def _release(self, h: FactorHandle) -> None:
        self.live.pop(h.slot, None)
        for k in h.keys:
            s = self._by_key.get(k)
            if s is not None:
                s.discard(h)
                if not s:
                    del self._by_key[k]

    def take_ready(self, ready) -> list[FactorHandle]:
        """Pop the pending factors whose keys all satisfy `ready(key)`."""
        out, keep = [], []
        for h in self.pending:
            (out if all(ready(k) for k in h.keys) else keep).append(h)
        self.pending = keep
        return out

    def take_pending(self, touches) -> list[FactorHandle]:
        """Pop the pending factors with a key for which `touches(key)` is true."""
        out, keep = [], []
        for h in self.pending:
            (out if any(touches(k) for k in h.keys) else keep).append(h)
        self.pending = keep
        for h in out:
            h.removed = True
        return out

    def committed(self, handles: list[FactorHandle], slots) -> None:
        for h, s in zip(handles, slots):
            h.slot = int(s)
            self.live[h.slot] = h
            for k in h.keys:
                self._by_key[k].add(h)
            self._total[(h.kind, h.sensor)] += 1

    def recommitted(self, handles: list[FactorHandle], slots) -> None:
        """All live factors, committed again to a new backend (a rebuild): its slots replace the old."""
        self.live = {}
        self._by_key = defaultdict(set)
        total = self._total.copy()
        self.committed(handles, slots)
        self._total = total

    def reslotted(self, moved: dict[int, int]) -> None:
        """The same live factors in a new backend (a refresh): only their slots change, so
        the index by key stays as it is (rebuilding it was a tenth of a refresh)."""
        live = {}
        for slot, h in self.live.items():
            h.slot = moved[slot]
            live[h.slot] = h
        self.live = live

    def dropped(self, handles: list[FactorHandle]) -> None:
        """Factors taken for an update that failed and will not be committed: a
        plugin that later removes one (a camera replacing a smart factor) must
        find it gone, not pending."""
        for h in handles:
            h.removed = True

    def marginalized(self, keys) -> list[FactorHandle]:
        """The backend marginalized these keys: every committed factor on one of
        them is now inside a marginal factor. Returns those handles."""
        out = []
        for k in keys:
            for h in list(self._by_key.get(k, ())):
                h.marginalized = True
                self._release(h)
                out.append(h)
        return out

    def take_removals(self) -> list[int]:
        out, self.to_remove = self.to_remove, []
        return out

    def count(self, tag: str | None = None, sensor: str | None = None) -> int:
        return sum(1 for h in self.live.values()
                   if (tag is None or h.kind == tag) and (sensor is None or h.sensor == sensor))

    def total(self, tag: str | None = None, sensor: str | None = None) -> int:
        """Like count, over the whole run (marginalized factors included)."""
        return sum(n for (k, sid), n in self._total.items()
                   if (tag is None or k == tag) and (sensor is None or sid == sensor))

    def of_sensor(self, sensor: str, since: float = -float("inf")) -> list[FactorHandle]:
        """Committed factors of one sensor valid at or after `since`, by time."""
        hs = [h for h in self.live.values() if h.sensor == sensor and h.t is not None and h.t >= since]
        return sorted(hs, key=lambda h: h.t)
