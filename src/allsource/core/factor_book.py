"""Bookkeeping of factors between the estimator and iSAM2.

A factor is pending until the periodic update commits it, then it has an
iSAM2 slot. Removing a pending factor just drops it; removing a committed one
queues its slot for iSAM2's removeFactorIndices (so replaced factors really
leave the graph).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam


@dataclass(eq=False)
class FactorHandle:
    factor: gtsam.NonlinearFactor
    keys: tuple[int, ...]
    tag: str
    slot: int | None = None   # iSAM2 factor index once committed
    removed: bool = False


@dataclass
class FactorBook:
    pending: list[FactorHandle] = field(default_factory=list)
    to_remove: list[int] = field(default_factory=list)
    live: dict[int, FactorHandle] = field(default_factory=dict)  # slot -> handle

    def add(self, factor: gtsam.NonlinearFactor, tag: str) -> FactorHandle:
        h = FactorHandle(factor, tuple(factor.keys()), tag)
        self.pending.append(h)
        return h

    def remove(self, h: FactorHandle) -> None:
        if h.removed:
            return
        h.removed = True
        if h.slot is None:
            self.pending.remove(h)
        else:
            self.to_remove.append(h.slot)
            del self.live[h.slot]

    def take_ready(self, ready) -> list[FactorHandle]:
        """Pop the pending factors whose keys all satisfy `ready(key)`."""
        out, keep = [], []
        for h in self.pending:
            (out if all(ready(k) for k in h.keys) else keep).append(h)
        self.pending = keep
        return out

    def committed(self, handles: list[FactorHandle], slots) -> None:
        for h, s in zip(handles, slots):
            h.slot = int(s)
            self.live[h.slot] = h

    def recommitted(self, handles: list[FactorHandle], slots) -> None:
        """All live factors, committed again to a new iSAM2 (a rebuild): its slots replace the old."""
        self.live = {}
        self.committed(handles, slots)

    def dropped(self, handles: list[FactorHandle]) -> None:
        """Factors taken for an update that failed and will not be committed: a
        plugin that later removes one (a camera replacing a smart factor) must
        find it gone, not pending."""
        for h in handles:
            h.removed = True

    def take_removals(self) -> list[int]:
        out, self.to_remove = self.to_remove, []
        return out

    def count(self, tag: str | None = None) -> int:
        return sum(1 for h in self.live.values() if tag is None or h.tag == tag)
