"""The input contract of the live API, by example and by property.

A bad reading is rejected with a counted, categorical reason; it never moves
the clock, never raises out of `process`, and never costs a good reading. The
property test mixes random junk of every kind into a valid stream and checks
exactly that against the clean run."""

import logging
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from allsource.estimator import Estimator
from allsource.measurement import Measurement as M
from allsource.rig import parse_rig
from benchmarks.contract import KINDS, RIG, T_END, good_stream, violations

def _good(t_end=T_END, t_first=0.01, odometer=False):
    return good_stream(t_end, t_first, odometer)


def _run(ms, rig=None):
    est = Estimator(parse_rig(rig or RIG))
    logging.disable(logging.CRITICAL)
    try:
        for m in ms:
            est.process(m)
        est.finish()
    finally:
        logging.disable(logging.NOTSET)
    return est


def _final(est):
    return est.solutions[-1].pose.translation()


@pytest.fixture(scope="module")
def clean():
    est = _run(_good())
    assert not est.rejections and not est.failed_updates
    return est


# ---------------------------------------------------------------- defects, by example

@pytest.mark.parametrize("t_first", [0.01, 0.05, 0.1])
def test_first_imu_sample_just_after_the_first_state_is_solved(t_first):
    # the segment from the first state to the first sample had no sample in it and
    # preintegrated zero time: every update failed and the run had no solution
    est = _run(_good(t_first=t_first))
    assert not est.failed_updates and not est.rejections
    assert len(est.solutions) == T_END
    assert np.linalg.norm(_final(est)) < 0.05


def test_a_rejected_reading_stamped_late_does_not_move_the_clock(clean):
    # too old for its own arrival time: refused before it can move the clock (before,
    # the next 300 s of good readings were "arrival time going backwards")
    ms = _good()
    ms.insert(300, M.make("gps", 0.5, [0.0, 0.0, 0.0], t_arrival=3.0 + 300))
    est = _run(ms)
    assert dict(est.rejections) == {("gps", "older than max_delay_s"): 1}
    assert len(est.solutions) == len(clean.solutions)
    np.testing.assert_allclose(_final(est), _final(clean), atol=1e-9)


def test_an_imu_sample_out_of_order_does_not_move_the_clock(clean):
    ms = _good()
    ms.insert(300, M.make("imu", 1.0, [0, 0, 9.81, 0, 0, 0], t_arrival=3.0 + 1.5))
    est = _run(ms)
    assert dict(est.rejections) == {("imu", "IMU sample not after the previous one"): 1}
    np.testing.assert_allclose(_final(est), _final(clean), atol=1e-9)


@pytest.mark.parametrize("lead", [3.0, 500.0])
def test_one_reading_stamped_in_the_future_loses_no_other_reading(clean, lead):
    # within max_clock_jump_s, so not a wrong clock on its own: it waits for a later
    # reading to confirm its time, and the two after it say otherwise
    ms = _good()
    ms.insert(300, M.make("gps", 3.0 + lead, [0.0, 0.0, 0.0]))
    est = _run(ms)
    assert sum(est.rejections.values()) == 1
    assert "ahead of the other readings" in next(iter(est.rejections))[1]
    assert len(est.solutions) == len(clean.solutions)
    np.testing.assert_allclose(_final(est), _final(clean), atol=1e-9)


def test_a_reading_after_a_real_gap_is_taken_once_its_time_is_confirmed():
    # the IMU stops at 5 s, the GPS goes silent for 10 s: the fixes after the gap wait until
    # three of them at the GPS's rate confirm the new time (no other sensor is there to)
    ms = [m for m in _good(t_end=25.0) if m.sensor_id == "gps" or m.t_valid < 5.0]
    ms = [m for m in ms if not 8.0 < m.t_valid < 18.0]
    est = _run(ms)
    assert not est.rejections
    assert max(s.t for s in est.solutions) >= 24.0


def test_two_wrongly_stamped_copies_do_not_confirm_each_other(clean):
    ms = _good()
    bad = M.make("gps", 3.0 + 4.0, [0.0, 0.0, 0.0])
    ms[300:300] = [bad, bad]
    est = _run(ms)
    assert sum(est.rejections.values()) == 2
    np.testing.assert_allclose(_final(est), _final(clean), atol=1e-9)


def test_a_held_reading_confirmed_by_advance_is_taken():
    est = Estimator(parse_rig(RIG))
    for m in _good(t_end=3.0):
        est.process(m)
    est.process(M.make("gps", 10.0, [0.0, 0.0, 0.0]))
    assert est.clock == pytest.approx(3.0)      # held: the clock did not move
    est.advance(10.0)
    assert est.clock == 10.0 and not est.rejections
    est.finish()
    assert est.solutions[-1].t == pytest.approx(10.0)   # the fix made its state


@pytest.mark.parametrize("t", [math.inf, math.nan, 1e5, 1.7e9])
def test_advance_refuses_a_time_it_would_never_come_back_from(t):
    est = Estimator(parse_rig(RIG))
    with pytest.raises(ValueError, match="advance"):
        est.advance(t)
    assert est.clock == 0.0


@pytest.mark.parametrize("bad,reason", [
    (M("gps", None, 3.0, np.zeros(3)), "time must be a real number"),
    (M("gps", "3.0", 3.0, np.zeros(3)), "time must be a real number"),
    (M(["gps"], 3.0, 3.0, np.zeros(3)), "sensor id must be a string"),
    (M("gps", 3.0, 3.0, np.array([1 + 1j, 0, 0])), "value must be real numbers"),
    (M("gps", 3.0, 3.0, np.array(["a", "b", "c"])), "value must be real numbers"),
    (M("gps", 3.0, 3.0, np.zeros(3), np.eye(3).ravel().astype(complex)), "covariance must be real numbers"),
])
def test_wrongly_typed_fields_are_rejected_with_a_reason(clean, bad, reason):
    ms = _good()
    ms.insert(300, bad)
    est = _run(ms)
    assert sum(est.rejections.values()) == 1
    assert reason == next(iter(est.rejections))[1]
    np.testing.assert_allclose(_final(est), _final(clean), atol=1e-9)


def test_rejection_reasons_are_categories_with_a_capped_sample():
    # 40 pressures out of range, each a different value: one counter, three examples
    ms = _good()
    for i in range(40):
        ms.insert(10 + 10 * i, M.make("baro", ms[10 + 10 * i].t_valid, [1e7 + i * 1000.0]))
    est = _run(ms)
    assert len(est.rejections) == 1
    (key, n), = est.rejections.items()
    assert n == 40 and "#" in key[1]
    ex = est.intake.ledger.examples[key]
    assert len(ex) == 3 and all("Pa out of range" in msg and "#" not in msg for _, msg in ex)


# ---------------------------------------------------------------- the contract, by property

GOOD = good_stream()


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(KINDS), st.integers(1, len(GOOD) - 1),
                          st.floats(3.0, 500.0)), min_size=1, max_size=12),
       st.one_of(st.none(), st.tuples(st.integers(50, 300), st.integers(301, 550))),
       st.sets(st.integers(1, len(GOOD) - 1), max_size=5))
def test_junk_mixed_into_a_stream_is_rejected_and_costs_no_good_reading(clean, junk, plug, advances):
    # no exception escapes, each junk reading is counted, no good reading is lost, and the
    # answer is the clean run's (with the same plug events) to 1e-9 m (benchmarks/contract.py)
    assert violations(GOOD, junk, plug, advances, clean) == []


# ---------------------------------------------------------------- Cholesky survives what QR does

def _cholesky(**initial):
    rig = {**RIG, "estimator": {"factorization": "CHOLESKY"}}
    if initial:
        rig["initial"] = initial
    return rig


def test_cholesky_without_a_fix_for_30_s_falls_back_to_qr_and_loses_nothing():
    # a 1e6 m initial sigma and no fix for 30 s: every Cholesky update failed, no solution
    ms = [m for m in _good(t_end=40.0) if m.sensor_id == "imu" or m.t_valid > 30]
    est = _run(ms, _cholesky(position_sigma_m=1e6))
    assert est.factorization_fallbacks == 1
    assert not est.rejections
    assert len(est.solutions) == 40
    assert np.linalg.norm(_final(est)) < 0.05


def test_a_fix_far_tighter_than_its_sensor_is_refused_as_a_unit_mistake(clean):
    ms = _good()
    ms.insert(300, M.make("gps", ms[299].t_valid, [0.0, 0, 0], covariance=np.eye(3) * 9e-18))  # 3e-9 m
    est = _run(ms)
    assert list(est.rejections) == [("gps", "covariance far below the sensor's noise (a variance given "
                                             "as a sigma? wrong units?)")]
    np.testing.assert_allclose(_final(est), _final(clean), atol=1e-9)


def test_cholesky_with_a_very_tight_fix_keeps_the_good_readings(clean):
    # a sensor that is that precise (the rig says so): Cholesky fails on it, QR does not
    rig = _cholesky()
    rig["sensors"] = [dict(s, noise={"sigma_h": 3e-6}) if s["id"] == "gps" else s for s in rig["sensors"]]
    ms = _good()
    ms.insert(300, M.make("gps", ms[299].t_valid, [0.0, 0, 0], covariance=np.eye(3) * 9e-18))
    est = _run(ms, rig)
    assert est.factorization_fallbacks == 1
    assert not est.rejections      # before: the update failed and its good readings were dropped
    assert len(est.solutions) == len(clean.solutions)
    assert np.linalg.norm(_final(est)) < 0.05


# ---------------------------------------------------------------- values inside the old contract

ODO_RIG = {**RIG, "sensors": RIG["sensors"] + [{"id": "odo", "type": "odometer", "rate_hz": 1}]}


@pytest.mark.parametrize("bad,reason", [
    (M.make("gps", 3.0, [1e11, 0, 0]), "beyond max_distance_m"),
    (M.make("gps", 3.0, [4.5e6, 0.6e6, 4.4e6]), "ECEF coordinates given as ENU?"),
    (M.make("gps", 3.0, [1000.0, 0, 0]), "beyond the innovation gate"),
    (M.make("gps", 3.0, [1000.0, 0, 0], covariance=np.eye(3) * 1e-16), "covariance far below"),
    (M.make("gps", 3.0, [0.0, 0, 0], covariance=[1e-16, 9e-9, 0, 0, 1, 0, 0, 0, 1]), "not symmetric"),
    (M.make("odo", 3.0, [1e11]), "beyond max_speed_mps"),
    (M.make("odo", 3.0, [40.0]), "beyond the innovation gate"),
])
def test_a_value_that_would_poison_the_estimate_is_refused(bad, reason):
    ms = _good(odometer=True)
    i = next(i for i, m in enumerate(ms) if m.t_arrival > 3.0)
    clean = _run(ms, ODO_RIG)
    ms.insert(i, bad)
    est = _run(ms, ODO_RIG)
    assert sum(est.rejections.values()) == 1
    (sid, why), = est.rejections
    assert sid == bad.sensor_id and reason in est.intake.ledger.examples[(sid, why)][0][1], est.intake.ledger.examples
    np.testing.assert_allclose(_final(est), _final(clean), atol=1e-9)


def test_readings_held_by_the_gate_are_all_taken_when_it_reopens():
    # a gate no fix can pass (its bound is ~1e-20): each fix is held, and refused when the next
    # fails in a way of its own (their difference is beyond the bound too), until
    # `innovation_gate_reopen` (5) are refused in a row; from then on each held fix goes in with
    # the next (two in a row: the estimate is the likelier culprit), the last one at the end
    rng = np.random.default_rng(3)
    ms = [M.make("gps", m.t_valid, rng.normal(0, 0.5, 3)) if m.sensor_id == "gps" else m
          for m in _good(t_end=13.0)]   # 13 fixes, all gated (the first against the prior)
    ungated = _run(ms, {**RIG, "estimator": {"innovation_gate_sigmas": None}})
    est = _run(ms, {**RIG, "estimator": {"innovation_gate_sigmas": 1e-9}})
    assert est.gate_overruled["gps"] == 8 and dict(est.rejections) == {("gps", "beyond the innovation gate"): 5}
    assert all("the next reading disagrees with it too" in ex for _, ex in
               est.intake.ledger.examples[("gps", "beyond the innovation gate")])
    # the 8 fixes taken, added late (they left the fixed-lag window linearized elsewhere): within
    # 4 cm of the ungated answer (measured 2.9 cm); with one fix alone it is 0.99 m off
    one_fix = _run([m for m in ms if m.sensor_id != "gps" or m.t_valid < 1.0])
    assert np.linalg.norm(_final(one_fix) - _final(ungated)) > 0.3
    np.testing.assert_allclose(_final(est), _final(ungated), atol=0.04)


def test_the_gate_can_be_turned_off():
    ms = _good()
    ms.insert(300, M.make("gps", ms[299].t_valid, [1000.0, 0, 0]))
    est = _run(ms, {**RIG, "estimator": {"innovation_gate_sigmas": None}})
    assert not est.rejections


def test_a_lone_gated_reading_is_taken_before_it_would_leave_the_window():
    # nothing after it says the estimate was right: it goes in before its state leaves
    ms = [m for m in _good(t_end=20.0) if m.sensor_id == "imu" or m.t_valid < 3.5]
    i = next(i for i, m in enumerate(ms) if m.t_arrival > 3.6)
    ms.insert(i, M.make("gps", ms[i - 1].t_valid, [30.0, 0, 0]))
    est = _run(ms)
    assert est.gate_overruled["gps"] == 1 and not est.rejections


def test_a_refused_copy_does_not_make_the_good_reading_a_duplicate(clean):
    # found by `allsource bench --contract`: a fix refused for its covariance, with the same
    # time and value as the good fix after it, was remembered, and the good one was then
    # refused as its duplicate
    ms = _good()
    i = next(i for i, m in enumerate(ms) if m.sensor_id == "gps" and m.t_valid > 2.0)
    g = ms[i]
    ms.insert(i, M.make("gps", g.t_valid, g.value, covariance=np.eye(3) * 1e-16))
    est = _run(ms)
    assert list(est.rejections) == [("gps", "covariance far below the sensor's noise (a variance given "
                                             "as a sigma? wrong units?)")]
    np.testing.assert_allclose(_final(est), _final(clean), atol=1e-9)


def test_a_per_reading_variance_may_be_one_number_or_a_diagonal():
    # a pseudo-range needed 16 entries, a Doppler 49, although only [0, 0] is used
    def with_cov(c):
        return [M.make("gps", m.t_valid, m.value, covariance=c) if m.sensor_id == "gps" else m for m in _good()]
    full = _run(with_cov(np.eye(3) * 9.0))
    for c in ([9.0], [9.0, 9.0, 9.0]):
        est = _run(with_cov(c))
        assert not est.rejections
        np.testing.assert_allclose(_final(est), _final(full), atol=1e-12)
    est = _run(with_cov([9.0, 9.0]))
    assert list(est.rejections) == [("gps", "bad covariance size or value")]
