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
from allsource.sensors.barometer import height_to_pressure_pa

RIG = {"origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": 500.0},
       "sensors": [{"id": "imu", "type": "imu", "rate_hz": 100},
                   {"id": "gps", "type": "gps", "rate_hz": 1},
                   {"id": "baro", "type": "barometer", "rate_hz": 5}]}
# the pressure at the origin's height: a barometer that agrees with the standing GPS (95 kPa,
# 40 m up, was 8 sigma of the bias prior away, which the innovation gate refused a reading of
# while the first readings were all on one state)
P_ORIGIN = height_to_pressure_pa(500.0)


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


# ---------------------------------------------------------------- D2: late refusals and the clock
def _good(t_end=8.0):
    """A standing IMU at 100 Hz and GPS fixes at 1 Hz at the origin, barometer at 5 Hz."""
    ms = []
    for k in range(1, int(t_end * 100) + 1):
        t = k / 100
        ms.append(M.make("imu", t, [0, 0, 9.81, 0, 0, 0]))
        if k % 100 == 1:
            ms.append(M.make("gps", t, [0.0, 0.0, 0.0]))
        if k % 20 == 5:
            ms.append(M.make("baro", t, [P_ORIGIN]))
    return ms


def _play(ms, rig=RIG):
    est = _est(rig)
    for m in ms:
        est.process(m)
    est.finish()
    return est


def _positions(est):
    return np.array([s.pose.translation() for s in est.solutions])


def _insert_after(ms, t, extra):
    i = next(i for i, m in enumerate(ms) if m.t_arrival > t)
    return ms[:i] + [extra] + ms[i:]


@pytest.mark.parametrize("kind", ["duplicate", "before_first_state"])
def test_a_reading_refused_late_arriving_ahead_does_not_move_the_clock(kind):
    good = _good()
    clean = _play(good)
    t = 3.005   # arrives 1.5 s ahead of the stream (within clock_confirm_s: not held)
    bad = (M.make("gps", 2.01, [0.0, 0.0, 0.0], t_arrival=t + 1.5) if kind == "duplicate"
           else M.make("gps", -1.0, [0.0, 0.0, 0.0], t_arrival=t + 1.5))
    est = _play(_insert_after(good, t, bad))
    reason = "duplicate reading (same time and value)" if kind == "duplicate" else "before the first state"
    assert dict(est.rejections) == {("gps", reason): 1}   # not one good reading lost
    assert len(est.solutions) == len(clean.solutions)
    assert np.abs(_positions(est) - _positions(clean)).max() <= 1e-9


def test_a_reading_older_than_the_window_after_the_updates_it_makes_due_is_refused_first():
    rig = dict(RIG, estimator={"lag_s": 3.0, "max_delay_s": 5.0})
    good = _good(10.0)
    clean = _play(good, rig)
    t = 7.005
    # inside the window now, behind it once the updates due at its arrival (1.5 s ahead) ran
    bad = M.make("baro", 4.6, [P_ORIGIN], t_arrival=t + 1.5)
    est = _play(_insert_after(good, t, bad), rig)
    assert dict(est.rejections) == {("baro", "older than the fixed-lag window"): 1}
    assert np.abs(_positions(est) - _positions(clean)).max() <= 1e-9


def test_a_sample_stamped_exactly_clock_confirm_s_ahead_is_held_and_refused():
    good = _good()
    clean = _play(good)
    t = 3.005
    ahead = M.make("imu", t + 2.0, [0, 0, 9.81, 0, 0, 0])   # exactly clock_confirm_s (2.0 s) ahead
    est = _play(_insert_after(good, t, ahead))
    assert dict(est.rejections) == {("imu", "arrival time ahead of the other readings' (a wrong clock?)"): 1}
    assert np.abs(_positions(est) - _positions(clean)).max() <= 1e-9


# ---------------------------------------------------------------- D8: unknown ids
def test_unknown_sensor_ids_keep_the_ledger_bounded():
    from allsource.core.ledger import OTHER_IDS, UNKNOWN_IDS_NAMED
    est = _est()
    for i in range(5000):
        est.process(M(f"junk{i}", 1.0, 1.0, np.zeros(3)))
    est.process(M("x" * 10 ** 6, 1.0, 1.0, np.zeros(3)))   # a megabyte id is not kept either
    keys = {sid for sid, _ in est.rejections}
    assert len(keys) == UNKNOWN_IDS_NAMED + 1 and OTHER_IDS in keys and "junk0" in keys
    assert sum(est.rejections.values()) == 5001
    assert est.rejections[(OTHER_IDS, "unknown sensor")] == 5001 - UNKNOWN_IDS_NAMED
    assert sum(len(v) for v in est.intake.ledger.examples.values()) <= 3 * len(keys)
    assert est.clock == 0.0   # the gps' readings still pass
    est.process(M.make("gps", 0.3, [0.0, 0.0, 0.0]))
    assert est.clock == 0.3 and sum(est.rejections.values()) == 5001


def test_the_runner_counts_received_unknown_ids_as_the_ledger_does():
    from allsource.core.ledger import OTHER_IDS
    from allsource.runner import run
    ms = _good(3.0) + [M.make(f"junk{i}", 3.0, [0.0]) for i in range(100)]
    res = run(parse_rig(RIG), ms)
    per = res.per_sensor()
    assert per[OTHER_IDS] == (80, {"unknown sensor": 80})
    assert per["junk0"] == (1, {"unknown sensor": 1}) and len(per) == 3 + 21


def test_the_start_check_names_many_unknown_ids_in_one_finding():
    from allsource.sanity import check_stream
    found = check_stream(parse_rig(RIG), _good(2.0) + [M.make(f"junk{i}", 1.0, [0.0]) for i in range(1000)])
    unknown = [f for f in found if "not in the rig" in f.message]
    assert len(found) == 1 and len(unknown) == 1 and "1000 sensor ids" in unknown[0].message


# ---------------------------------------------------------------- a covariance not known
@pytest.mark.parametrize("cov", [[np.nan] * 9, [0.0] * 9, [0.0, 0.0, 0.0], [np.nan], np.diag([4.0, 0.0, 4.0]).ravel()])
def test_a_covariance_of_nan_or_zero_falls_back_to_the_rigs_noise(cov):
    good = _good(4.0)
    clean = _play(good)
    est = _play([M.make("gps", m.t_valid, m.value, covariance=cov) if m.sensor_id == "gps" else m for m in good])
    assert not est.rejections
    assert dict(est.substituted) == {("gps", "covariance with a NaN or a zero variance: the rig's noise used"): 4}
    assert np.abs(_positions(est) - _positions(clean)).max() <= 1e-9


def test_a_negative_or_infinite_covariance_is_still_refused():
    est = _play(_good(2.0) + [M.make("gps", 2.0, [0.0, 0, 0], covariance=-np.eye(3)),
                              M.make("gps", 2.0, [0.0, 0, 0], covariance=[np.inf] * 3)])
    assert sum(est.rejections.values()) == 2 and not est.substituted


# ---------------------------------------------------------------- fixes repeated or doubled
def _noisy_gps(t_end, seed=3):
    """The stream with fixes of 0.5 m noise (as a working receiver's)."""
    rng = np.random.default_rng(seed)
    return [M.make("gps", m.t_valid, rng.normal(0.0, 0.5, 3)) if m.sensor_id == "gps" else m
            for m in _good(t_end)]


def test_a_second_fix_at_the_same_time_with_another_value_is_refused_and_the_first_kept():
    good = _noisy_gps(6.0)
    clean = _play(good)
    t = 3.01   # the fix at 3.01 s, again with another value, 0.1 s later
    est = _play(_insert_after(good, t + 0.1, M.make("gps", t, [5.0, 5.0, 0.0], t_arrival=t + 0.1)))
    assert dict(est.rejections) == {
        ("gps", "a second reading at the same time, with another value (the first is kept)"): 1}
    assert np.abs(_positions(est) - _positions(clean)).max() <= 1e-9


def test_a_frozen_receiver_repeating_one_fix_is_refused_from_the_20th_repeat():
    from allsource.core.input_gate import FROZEN_REPEATS
    good = _noisy_gps(40.0)
    frozen = [M.make("gps", m.t_valid, [30.0, 0.0, 0.0]) if m.sensor_id == "gps" and m.t_valid > 10 else m
              for m in good]   # from 10 s on the receiver repeats one fix, 30 m off
    est = _play(frozen)
    reason = f"value repeated exactly {FROZEN_REPEATS} times in a row or more (a frozen receiver?)"
    assert dict(est.rejections) == {("gps", reason): 30 - FROZEN_REPEATS + 1}
    assert not _play(good).rejections   # a working receiver's fixes: none refused


# ---------------------------------------------------------------- one sensor's clock steps
@pytest.mark.parametrize("step", [1.0, -1.0])
def test_a_step_in_one_sensors_clock_costs_that_sensor_only(step):
    good = _noisy_gps(10.0)
    # live: each fix comes when it comes, stamped by the stepped clock
    stepped = [M.make(m.sensor_id, m.t_valid + step, m.value) if m.sensor_id == "gps" and m.t_valid > 4.0 else m
               for m in good]
    est = _play(stepped)
    without = _play([m for m in good if not (m.sensor_id == "gps" and m.t_valid > 4.0)])
    reason = ("arrival time ahead of the other readings' (a wrong clock?)" if step > 0
              else "arrival time going backwards")
    assert dict(est.rejections) == {("gps", reason): 6}   # the GPS's six fixes after the step, by name
    assert np.abs(_positions(est) - _positions(without)).max() <= 1e-9   # every other reading taken


def test_a_sensor_left_alone_after_the_others_stop_sets_the_clock_itself():
    ms = [m for m in _noisy_gps(12.0) if m.sensor_id == "gps" or m.t_valid < 5.0]
    est = _play(ms)
    assert not est.rejections and max(s.t for s in est.solutions) >= 11.0


def test_re_sent_copies_of_a_fix_are_duplicates_not_a_frozen_receiver():
    good = _noisy_gps(6.0)
    fix = next(m for m in good if m.sensor_id == "gps" and m.t_valid > 2.0)
    copies = [M.make("gps", fix.t_valid, fix.value, t_arrival=fix.t_valid + k * 1e-4) for k in range(1, 31)]
    est = _play(sorted(good + copies, key=lambda m: m.t_arrival))
    assert dict(est.rejections) == {("gps", "duplicate reading (same time and value)"): 30}


def test_a_reading_held_far_ahead_does_not_age_out_the_duplicate_memory():
    """A fix 11 s ahead of the clock (held), then a re-sent copy of a fix already taken:
    the copy is still a duplicate (the memory ages on the confirmed clock, not on the
    held reading's arrival), and both are counted once."""
    from benchmarks.contract import good_stream, violations
    good = good_stream()
    assert violations(good, [("future", 103, 11.0), ("duplicate", 104, 3.0)], None, set()) == []
