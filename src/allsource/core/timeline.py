"""State times and the chains of segment factors between them.

The Timeline keeps the navigation states sorted by time. A SegmentChain keeps
one group of factors between each pair of consecutive nodes (the process
model between states, or a sensor's bias random walk between its bias
blocks); inserting a node between two others hands back the segment that
must be removed and replaced by two.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Generic, Hashable, Iterator, TypeVar

from ..api import StateKeys

N = TypeVar("N", bound=Hashable)


class Timeline:
    def __init__(self, merge_tol: float):
        self.merge_tol = merge_tol
        self._times: list[float] = []
        self._states: list[StateKeys] = []

    def __len__(self) -> int:
        return len(self._states)

    def __iter__(self) -> Iterator[StateKeys]:
        return iter(self._states)

    def __reversed__(self) -> Iterator[StateKeys]:
        return reversed(self._states)

    @property
    def first(self) -> StateKeys | None:
        return self._states[0] if self._states else None

    @property
    def last(self) -> StateKeys | None:
        return self._states[-1] if self._states else None

    def find(self, t: float) -> StateKeys | None:
        """The state within merge_tol of t, if any."""
        i = bisect.bisect_left(self._times, t - self.merge_tol)
        if i < len(self._times) and abs(self._times[i] - t) <= self.merge_tol:
            return self._states[i]
        return None

    def neighbours(self, t: float) -> tuple[StateKeys | None, StateKeys | None]:
        """The states just before and just after time t."""
        i = bisect.bisect_left(self._times, t)
        prev = self._states[i - 1] if i > 0 else None
        nxt = self._states[i] if i < len(self._states) else None
        return prev, nxt

    def until(self, t: float) -> list[StateKeys]:
        """The states at or before time t, in time order."""
        return self._states[:bisect.bisect_right(self._times, t)]

    def after(self, s: StateKeys) -> StateKeys | None:
        i = bisect.bisect_right(self._times, s.t)
        return self._states[i] if i < len(self._states) else None

    def add(self, s: StateKeys) -> None:
        i = bisect.bisect_left(self._times, s.t)
        self._times.insert(i, s.t)
        self._states.insert(i, s)

    def drop_while(self, pred) -> list[StateKeys]:
        """Remove the oldest states while pred(state) holds; returns them."""
        i = 0
        while i < len(self._states) and pred(self._states[i]):
            i += 1
        out = self._states[:i]
        del self._states[:i], self._times[:i]
        return out


@dataclass
class SegmentChain(Generic[N]):
    """Nodes sorted by time; `segments[(a, b)]` holds what links a to b."""
    _times: list[float] = field(default_factory=list)
    _nodes: list = field(default_factory=list)
    segments: dict = field(default_factory=dict)
    trimmed: bool = False   # older nodes were dropped (marginalized): no prior on a new first node

    def __len__(self) -> int:
        return len(self._nodes)

    @property
    def first(self):
        return self._nodes[0] if self._nodes else None

    @property
    def nodes(self) -> list:
        return self._nodes

    def insert(self, t: float, node: N):
        """Insert a node; returns (prev, next, replaced) where `replaced` is the
        segment that linked prev to next (None if there was none)."""
        i = bisect.bisect_left(self._times, t)
        prev = self._nodes[i - 1] if i > 0 else None
        nxt = self._nodes[i] if i < len(self._nodes) else None
        replaced = self.segments.pop((prev, nxt), None) if prev is not None and nxt is not None else None
        self._times.insert(i, t)
        self._nodes.insert(i, node)
        return prev, nxt, replaced

    def drop_while(self, pred) -> None:
        """Remove the oldest nodes while pred(node) holds, with their segments."""
        i = 0
        while i < len(self._nodes) and pred(self._nodes[i]):
            i += 1
        if not i:
            return
        gone = set(self._nodes[:i])
        del self._nodes[:i], self._times[:i]
        for seg in [seg for seg in self.segments if seg[0] in gone or seg[1] in gone]:
            del self.segments[seg]
        self.trimmed = True
