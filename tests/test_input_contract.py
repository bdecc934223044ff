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

from allsource.core.estimator import Estimator
from allsource.measurement import Measurement as M
from allsource.rig import parse_rig

RIG = {"origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": 500.0},
       "sensors": [{"id": "imu", "type": "imu", "rate_hz": 100},
                   {"id": "gps", "type": "gps", "rate_hz": 1},
                   {"id": "baro", "type": "barometer", "rate_hz": 5}]}
T_END = 6.0


def _good(t_end=T_END, t_first=0.01, odometer=False):
    """A standing IMU at 100 Hz from t_first and GPS fixes at 1 Hz at the origin
    (and odometer readings of zero speed at 1 Hz)."""
    ms = []
    k0 = int(round(t_first * 100))
    for k in range(k0, int(t_end * 100) + 1):
        t = k / 100
        ms.append(M.make("imu", t, [0, 0, 9.81, 0, 0, 0]))
        if (k - k0) % 100 == 0:
            ms.append(M.make("gps", t, [0.0, 0.0, 0.0]))
        if odometer and (k - k0) % 100 == 50:
            ms.append(M.make("odo", t, [0.0]))
    return ms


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
    # a GPS-only stretch with a 10 s silence: the fix after it waits for the next one
    ms = [m for m in _good(t_end=20.0) if m.sensor_id == "gps" or m.t_valid < 5.0]
    ms = [m for m in ms if not 8.0 < m.t_valid < 18.0]
    est = _run(ms)
    assert not est.rejections
    assert max(s.t for s in est.solutions) >= 19.0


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
    ex = est.gate.examples[key]
    assert len(ex) == 3 and all("Pa out of range" in msg and "#" not in msg for _, msg in ex)


# ---------------------------------------------------------------- the contract, by property

def _junk(kind: str, t: float, lead: float):
    """One bad reading of a kind, valid time t (a good reading's)."""
    return {
        "nan_time": M("gps", math.nan, t, np.zeros(3)),
        "none_time": M("gps", None, t, np.zeros(3)),
        "list_id": M(["gps"], t, t, np.zeros(3)),
        "unknown_sensor": M.make("lidar", t, [0.0, 0.0, 0.0]),
        "complex": M("gps", t, t, np.array([1j, 0, 0])),
        "nan_value": M.make("gps", t, [math.nan, 0, 0]),
        "huge_value": M.make("gps", t, [1e300, 0, 0]),
        "wrong_size": M.make("gps", t, [0.0, 0.0]),
        "two_d": M("gps", t, t, np.zeros((1, 3))),
        "bad_cov": M.make("gps", t, [0.0, 0, 0], covariance=-np.eye(3)),
        "valid_after_arrival": M.make("gps", t + 1.0, [0.0, 0, 0], t_arrival=t),
        "too_old": M.make("gps", t - 50.0, [0.0, 0, 0], t_arrival=t),
        "too_old_late_stamp": M.make("gps", t - 50.0, [0.0, 0, 0], t_arrival=t + lead),
        "future": M.make("gps", t + lead, [0.0, 0, 0]),
        "imu_range": M.make("imu", t, [500.0, 0, 9.81, 0, 0, 0]),
        "baro_range": M.make("baro", t, [1e7]),
        "wrong_clock": M.make("gps", t, [0.0, 0, 0], t_arrival=1.7e9),
    }[kind]


KINDS = ["nan_time", "none_time", "list_id", "unknown_sensor", "complex", "nan_value", "huge_value",
         "wrong_size", "two_d", "bad_cov", "valid_after_arrival", "too_old", "too_old_late_stamp",
         "future", "imu_range", "baro_range", "wrong_clock"]
GOOD = _good()


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.sampled_from(KINDS), st.integers(1, len(GOOD) - 1),
                          st.floats(3.0, 500.0)), min_size=1, max_size=12))
def test_junk_mixed_into_a_stream_is_rejected_and_costs_no_good_reading(clean, junk):
    ms = list(GOOD)
    for kind, i, lead in sorted(junk, key=lambda j: -j[1]):   # from the back: indices stay valid
        ms.insert(i, _junk(kind, GOOD[i - 1].t_arrival, lead))
    est = _run(ms)                                            # no exception escapes
    assert sum(est.rejections.values()) == len(junk), dict(est.rejections)   # each one refused
    assert not est.failed_updates
    assert len(est.solutions) == len(clean.solutions)       # no good reading lost
    np.testing.assert_allclose(_final(est), _final(clean), atol=1e-9)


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
    assert sid == bad.sensor_id and reason in est.gate.examples[(sid, why)][0][1], est.gate.examples
    np.testing.assert_allclose(_final(est), _final(clean), atol=1e-9)


def test_readings_held_by_the_gate_are_all_taken_when_it_reopens():
    # a gate no fix can pass (its bound is ~1e-20): each run of five held fixes ends with the
    # sixth, and all six go in (a held reading is refused only when a later one passes).
    # Nothing is lost: the answer is the ungated one
    rng = np.random.default_rng(3)
    ms = [M.make("gps", m.t_valid, rng.normal(0, 0.5, 3)) if m.sensor_id == "gps" else m
          for m in _good(t_end=13.0)]   # 13 fixes: the first ungated (nothing solved yet), 2 x 6
    ungated = _run(ms, {**RIG, "estimator": {"innovation_gate_sigmas": None}})
    est = _run(ms, {**RIG, "estimator": {"innovation_gate_sigmas": 1e-9}})
    assert est.gate_overruled["gps"] == 12 and not est.rejections
    # the same fixes, added late (they left the fixed-lag window linearized elsewhere): within
    # 2 cm of the ungated answer; with the held fixes lost it is 0.5 m off
    one_fix = _run([m for m in ms if m.sensor_id != "gps" or m.t_valid < 1.0])
    assert np.linalg.norm(_final(one_fix) - _final(ungated)) > 0.3
    np.testing.assert_allclose(_final(est), _final(ungated), atol=0.02)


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
