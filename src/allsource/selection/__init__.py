"""Constrained optimal sensor selection (paper section IV).

ranking -> ternary tree of candidate subsets -> budget filter -> each
candidate replayed over a short window (drift rate, index)
-> argmax index among those meeting the accuracy requirement. `policy`
re-runs it on the live estimator's buffered window when sensors come and go,
degrade (`health`) or the budget changes; `baselines` are the exhaustive
oracle and greedy selection it is judged against.
"""

from .budget import Budget
from .config import IndexScaling, SelectionConfig
from .ranking import rank_sensors
from .tree import Node, expand_tree

__all__ = ["Budget", "IndexScaling", "Node", "SelectionConfig", "expand_tree", "rank_sensors"]
