"""Ternary tree expansion (paper Fig. 4) and the 7-sensor tree of section V-A."""

import pytest

from allsource.selection.tree import Node, expand_level, expand_tree, tree_nodes


def test_fig4_generate_merge_prune():
    # Fig. 4: a level made in three steps; parents (A,B) and (B,C) both make (A,B,C)
    ranking = ["A", "B", "C", "D", "E"]
    rank = {s: i for i, s in enumerate(ranking)}
    level2 = [Node(2, p, tuple(rank[s] for s in p)) for p in [("A", "B"), ("A", "C"), ("B", "C")]]
    steps = expand_level(level2, ranking, max_nodes=3)
    # generate: every parent adds the 3 highest-ranked sensors it lacks
    assert steps.generated == [("A", "B", "C"), ("A", "B", "D"), ("A", "B", "E"),
                               ("A", "B", "C"), ("A", "C", "D"), ("A", "C", "E"),
                               ("A", "B", "C"), ("B", "C", "D"), ("B", "C", "E")]
    # merge: 9 children, 7 distinct subsets; (A,B,C) keeps its three parents
    assert len(steps.merged) == 7
    abc = next(n for n in steps.merged if n.sensors == ("A", "B", "C"))
    assert set(abc.parents) == {("A", "B"), ("A", "C"), ("B", "C")}
    # prune: the 3 best-ranked subsets survive
    assert [n.sensors for n in steps.pruned] == [("A", "B", "C"), ("A", "B", "D"), ("A", "B", "E")]
    assert all(n.level == 3 for n in steps.pruned)


PAPER_RANKING = ["IMU", "Cam.F", "Lidar2D", "Cam.L", "Cam.R", "Compass", "Mag."]


def test_scenario1_tree_from_paper_ranking():
    levels = expand_tree(PAPER_RANKING, max_nodes=3)
    got = [[set(n.sensors) for n in lv] for lv in levels]
    I, F, Li, L, R, C, M = PAPER_RANKING
    assert got == [
        [{I}],
        [{I, F}, {I, Li}, {I, L}],
        [{I, F, Li}, {I, F, L}, {I, F, R}],
        [{I, F, Li, L}, {I, F, Li, R}, {I, F, Li, C}],
        [{I, F, Li, L, R}, {I, F, Li, L, C}, {I, F, Li, L, M}],
        [{I, F, Li, L, R, C}, {I, F, Li, L, R, M}, {I, F, Li, L, C, M}],
        [set(PAPER_RANKING)],
    ]
    # the paper's two level-5 candidates (V-A.1) are both in the tree
    lv5 = [set(n.sensors) for n in levels[4]]
    assert {I, F, L, R, Li} in lv5 and {I, F, L, Li, C} in lv5
    assert len(tree_nodes(levels)) == 17
    assert all(n.sensors[0] == I for n in tree_nodes(levels))


def test_tree_width_and_last_level():
    ranking = [f"s{i}" for i in range(11)]
    for k in (1, 2, 3, 5):
        levels = expand_tree(ranking, max_nodes=k)
        assert len(levels) == 11
        assert all(len(lv) <= k for lv in levels)
        assert [len(n.sensors) for lv in levels for n in lv[:1]] == list(range(1, 12))
        assert len(levels[-1]) == 1 and set(levels[-1][0].sensors) == set(ranking)
        # no subset twice on a level
        assert all(len({n.key for n in lv}) == len(lv) for lv in levels)


def test_tree_bad_input():
    with pytest.raises(ValueError, match="no sensors"):
        expand_tree([])
    with pytest.raises(ValueError, match="twice"):
        expand_tree(["imu", "gps", "imu"])
