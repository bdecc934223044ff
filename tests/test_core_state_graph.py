"""The state graph and its timeline on their own: a late reading splits a
motion segment, fillers are made only once no reading for their span can
still arrive, and a state's keys leave with the window."""

import math
from types import SimpleNamespace

import pytest

from allsource.core.factor_book import FactorBook
from allsource.core.state_graph import StateGraph
from allsource.core.timeline import Timeline
from allsource.estimator import Estimator
from allsource.rig import parse_rig

RIG = {"origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": 500.0},
       "estimator": {"state_interval_s": 0.5},
       "sensors": [{"id": "gps", "type": "gps", "rate_hz": 1}]}


@pytest.fixture
def graph():
    est = Estimator(parse_rig(RIG))   # for its resolved settings and motion model (constant velocity)
    g = StateGraph(est.cfg, est.motion, FactorBook())
    g.create_first_state(est.rig.initial)
    return g


def _times(g):
    return [s.t for s in g.timeline]


def test_the_timeline_keeps_states_by_time_and_merges_near_ones():
    tl = Timeline(merge_tol=1e-3)
    for i, t in enumerate([2.0, 0.0, 1.0]):
        tl.add(SimpleNamespace(index=i, t=t))
    assert [s.t for s in tl] == [0.0, 1.0, 2.0]
    assert tl.find(1.0005).t == 1.0 and tl.find(1.01) is None
    assert [s.t for s in tl.neighbours(1.5)] == [1.0, 2.0]
    assert [s.t for s in tl.drop_while(lambda s: s.t < 1.5)] == [0.0, 1.0]
    assert tl.first.t == 2.0


def test_a_late_state_splits_its_segment(graph):
    g = graph
    a, b = g.timeline.first, g.state_at(1.0)
    g.build_segments(math.inf, live=False)
    old = g.segments[(a.index, b.index)]
    assert old and all(h in g.book.pending for h in old)
    assert not g.awaiting
    c = g.state_at(0.4)   # a late reading, between the two
    assert _times(g) == [0.0, 0.4, 1.0]
    assert (a.index, b.index) not in g.segments
    assert all(h.removed and h not in g.book.pending for h in old)
    assert g.awaiting == {(a.index, c.index), (c.index, b.index)}
    g.build_segments(math.inf, live=False)
    assert not g.awaiting
    assert all(g.segments[k] for k in [(a.index, c.index), (c.index, b.index)])
    assert g.state_at(0.4) is c   # found, not made again
    assert g.n_states == 3


def test_fillers_are_made_only_up_to_the_horizon(graph):
    g = graph
    g.make_fillers(horizon=1.2)   # every 0.5 s up to it, none past it
    assert _times(g) == [0.0, 0.5, 1.0]
    g.make_fillers(horizon=1.2)
    assert _times(g) == [0.0, 0.5, 1.0]
    g.state_at(1.3)   # a reading's own state: the next filler counts from it
    g.make_fillers(horizon=2.0)
    assert _times(g) == [0.0, 0.5, 1.0, 1.3, 1.8]


def test_forgetting_drops_the_states_and_their_pending_factors(graph):
    g = graph
    for t in (1.0, 2.0):
        g.state_at(t)
    g.build_segments(math.inf, live=False)
    first = g.timeline.first
    g.committed.update([first.pose, first.vel])
    lost = g.forget([first.pose, first.vel], edge=0.5)
    assert _times(g) == [1.0, 2.0] and g.edge == 0.5
    assert not g.is_live(first.pose) and first.index not in g.by_index
    assert lost and all(first.pose in h.keys or first.vel in h.keys for h in lost)
    assert all(k[0] != first.index for k in g.segments)
