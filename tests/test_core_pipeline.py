"""A reading flows one way through the stages, each visited once and in
order; so does a periodic update (the sequences docs/architecture.md draws)."""

import functools

import pytest

from allsource.core.assembly import Assembly
from allsource.core.factor_book import FactorBook
from allsource.core.innovation import InnovationGate
from allsource.core.intake import Intake
from allsource.core.scheduler import Scheduler
from allsource.core.solver import Solver
from allsource.estimator import Estimator
from allsource.measurement import Measurement as M
from allsource.rig import parse_rig

READING = [(Intake, "admit"), (Assembly, "attach"), (InnovationGate, "screen"), (FactorBook, "add")]
UPDATE = [(Intake, "advance"), (Scheduler, "tick"), (Assembly, "prepare"), (Assembly, "seal"),
          (Solver, "commit"), (Solver, "solution")]


@pytest.fixture
def visits(monkeypatch):
    seen = []
    for cls, name in {*READING, *UPDATE}:
        def recorded(*args, _f=getattr(cls, name), _n=f"{cls.__name__}.{name}", **kw):
            seen.append(_n)
            return _f(*args, **kw)
        monkeypatch.setattr(cls, name, functools.wraps(getattr(cls, name))(recorded))
    return seen


@pytest.fixture
def est():
    return Estimator(parse_rig({"origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": 500.0},
                                "sensors": [{"id": "gps", "type": "gps", "rate_hz": 5}]}))


def test_a_reading_visits_each_stage_once_in_order(est, visits):
    assert est.process(M.make("gps", 0.2, [0.0, 0.0, 0.0])) == []   # no update due yet
    assert visits == [f"{c.__name__}.{n}" for c, n in READING]
    assert est.factor_count() == 0 and len(est.book.pending) == 3   # two priors and the fix


def test_a_refused_reading_stops_at_the_intake(est, visits):
    est.process(M.make("gps", 0.2, [0.0, 0.0]))   # wrong size
    assert visits == ["Intake.admit"]
    assert est.rejections == {("gps", "wrong value size"): 1}


def test_a_periodic_update_visits_each_stage_once_in_order(est, visits):
    est.process(M.make("gps", 0.2, [0.0, 0.0, 0.0]))
    visits.clear()
    sols = est.advance(1.0)
    assert [v for v in visits if v != "FactorBook.add"] == [f"{c.__name__}.{n}" for c, n in UPDATE]
    # the motion segment's factors are made in prepare, none after the seal
    adds = [i for i, v in enumerate(visits) if v == "FactorBook.add"]
    assert adds and visits.index("Assembly.prepare") < min(adds) <= max(adds) < visits.index("Assembly.seal")
    assert len(sols) == 1 and est.factor_count() > 0 and not est.book.pending
