"""The intake against readings that are bad in ways the input contract's
junk kinds do not cover: numbers beyond the float range, readings refused
late that must not move the clock, ids that must not grow the ledger, and
sensors that repeat, duplicate or jump their stamps."""

from fractions import Fraction

import numpy as np
import pytest

from allsource.estimator import Estimator
from allsource.measurement import Measurement as M
from allsource.rig import parse_rig

RIG = {"origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": 500.0},
       "sensors": [{"id": "imu", "type": "imu", "rate_hz": 100},
                   {"id": "gps", "type": "gps", "rate_hz": 1},
                   {"id": "baro", "type": "barometer", "rate_hz": 5}]}


def _est(rig=RIG) -> Estimator:
    return Estimator(parse_rig(rig))


# ---------------------------------------------------------------- D1: huge numbers
@pytest.mark.parametrize("t", [10 ** 400, Fraction(10 ** 400), Fraction(-(10 ** 400))])
def test_a_time_beyond_the_float_range_is_a_counted_rejection(t):
    est = _est()
    assert est.process(M("gps", t, t, np.zeros(3))) == []
    assert est.rejections[("gps", "non-finite time")] == 1
    assert est.clock == 0.0


def test_huge_values_and_covariances_are_counted_rejections():
    est = _est()
    est.process(M("gps", 0.5, 0.5, [10 ** 400, 0, 0]))
    est.process(M("gps", 0.5, 0.5, np.zeros(3), [10 ** 400] * 3))
    assert est.rejections[("gps", "value must be real numbers")] == 1
    assert est.rejections[("gps", "covariance must be real numbers")] == 1


@pytest.mark.parametrize("t", [10 ** 400, Fraction(10 ** 400), float("inf")])
def test_advance_to_a_time_beyond_the_float_range_is_a_value_error(t):
    est = _est()
    with pytest.raises(ValueError, match="finite number of seconds"):
        est.advance(t)
    assert est.clock == 0.0


def test_a_fraction_time_is_taken_as_its_float():
    est = _est()
    est.process(M("gps", Fraction(1, 2), Fraction(1, 2), np.zeros(3)))
    est.advance(Fraction(3, 2))
    assert not est.rejections and est.clock == 1.5
    assert type(est.clock) is float
