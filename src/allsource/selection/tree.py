"""Ternary tree expansion of candidate subsets (paper IV-A.2, Fig. 4).

Level 1 is the highest-ranked sensor alone (the IMU). Each level is made from
the previous one in three steps:
  generate  every node gets up to `branching` (3) children, each adding one of
            the highest-ranked sensors not yet in it;
  merge     children with the same subset become one node (it keeps every
            parent);
  prune     only the `max_nodes` (K) nodes with the best overall ranking stay.
The overall ranking of a subset compares the rank positions of its members,
best first, lexicographically: the subset whose best differing member ranks
higher wins (so {1,2,5} beats {1,3,4}). Expansion stops at the level that
holds all sensors, which is a single node.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Node:
    level: int
    sensors: tuple[str, ...]          # in rank order
    ranks: tuple[int, ...]            # rank positions (0 = best), ascending
    parents: tuple[tuple[str, ...], ...] = ()

    @property
    def key(self) -> frozenset:
        return frozenset(self.sensors)

    def label(self, short: dict[str, str] | None = None) -> str:
        return "{" + ", ".join((short or {}).get(s, s) for s in self.sensors) + "}"


@dataclass
class LevelSteps:
    """The three steps that made one level (for inspection and tests)."""
    generated: list[tuple[str, ...]] = field(default_factory=list)
    merged: list[Node] = field(default_factory=list)
    pruned: list[Node] = field(default_factory=list)


def _node(sensors, rank_of, level, parents=()) -> Node:
    ordered = tuple(sorted(sensors, key=rank_of.__getitem__))
    return Node(level, ordered, tuple(rank_of[s] for s in ordered), tuple(parents))


def expand_level(nodes: list[Node], ranking: list[str], max_nodes: int = 3,
                 branching: int = 3) -> LevelSteps:
    """One level of the tree from the nodes of the level above."""
    rank_of = {s: i for i, s in enumerate(ranking)}
    steps = LevelSteps()
    merged: dict[frozenset, list[tuple[str, ...]]] = {}
    order: list[frozenset] = []
    for n in nodes:
        missing = [s for s in ranking if s not in n.key][:branching]
        for s in missing:
            child = tuple(sorted(n.sensors + (s,), key=rank_of.__getitem__))
            steps.generated.append(child)
            k = frozenset(child)
            if k not in merged:
                merged[k] = []
                order.append(k)
            merged[k].append(n.sensors)
    level = (nodes[0].level + 1) if nodes else 1
    steps.merged = [_node(k, rank_of, level, merged[k]) for k in order]
    steps.pruned = sorted(steps.merged, key=lambda n: n.ranks)[:max_nodes]
    return steps


def expand_tree(ranking: list[str], max_nodes: int = 3, branching: int = 3) -> list[list[Node]]:
    """Levels of the tree (level 1 first); the last level is all sensors."""
    if not ranking:
        raise ValueError("no sensors to select from")
    if len(set(ranking)) != len(ranking):
        raise ValueError(f"ranking names a sensor twice: {ranking}")
    rank_of = {s: i for i, s in enumerate(ranking)}
    levels = [[_node((ranking[0],), rank_of, 1)]]
    while len(levels[-1][0].sensors) < len(ranking):
        levels.append(expand_level(levels[-1], ranking, max_nodes, branching).pruned)
    return levels


def tree_nodes(levels: list[list[Node]]) -> list[Node]:
    return [n for lv in levels for n in lv]
