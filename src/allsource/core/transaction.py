"""What one periodic update hands the solver (fuse's Transaction): the new
factors and values, the window stamps, the factor slots to remove and the
cutoff behind which states are marginalized."""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam

from .factor_book import FactorHandle


@dataclass
class Transaction:
    handles: list[FactorHandle] = field(default_factory=list)   # the new factors, in graph order
    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)  # initial values of the new keys
    stamps: dict[int, float] = field(default_factory=dict)       # window time of new or refreshed keys
    removed: list[int] = field(default_factory=list)             # backend slots of factors removed
    cutoff: float | None = None                                  # None: nothing leaves the window
    last: tuple[int, ...] = ()   # the newest solved state's keys after it (an ordering backend eliminates them last)
    refresh: bool = False    # in a solver's records only: the backend started afresh here
