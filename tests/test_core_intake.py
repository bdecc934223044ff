"""The intake on its own: the clock, the holds ahead of it, the checks, and
the one ledger every refusal goes to; and duplicates, judged at attach."""

import math

import numpy as np
import pytest

from allsource.core.input_gate import Duplicates
from allsource.core.intake import AHEAD, Intake
from allsource.core.plugins import Plugins
from allsource.api import Reject
from allsource.estimator import Estimator
from allsource.measurement import Measurement as M
from allsource.rig import parse_rig
from allsource.registry import default_registry

RIG = {"origin": {"lat_deg": 48.0, "lon_deg": 11.0, "alt_m": 500.0},
       "sensors": [{"id": "gps", "type": "gps", "rate_hz": 1},
                   {"id": "baro", "type": "barometer", "rate_hz": 5}]}


@pytest.fixture
def intake():
    rig = parse_rig(RIG)
    cfg = rig.estimator.resolved()
    return Intake(cfg, rig.initial.t, Plugins(rig, default_registry(), cfg, cfg.smoother))


def _admit(intake, m):
    return list(intake.admit(m))


def test_a_reading_at_the_clock_passes_and_moves_it(intake):
    m = M.make("gps", 1.0, [0.0, 0.0, 0.0])
    assert _admit(intake, m) == [m]
    assert intake.clock == 1.0 and not intake.ledger.counts


def test_a_reading_far_ahead_is_held_until_another_sensor_confirms_it(intake):
    confirm = intake.cfg.clock_confirm_s
    ahead = M.make("gps", 50.0, [0.0, 0.0, 0.0])
    assert _admit(intake, ahead) == []             # held: the clock stays where the others are
    assert intake.clock == 0.0
    near = M.make("baro", 50.0 - 0.5 * confirm, [95000.0])   # another sensor, at about its time
    assert _admit(intake, near) == [ahead, near]   # the held one first, in arrival order
    assert intake.clock == 50.0 and not intake.ledger.counts


def test_a_held_reading_is_refused_after_two_contradicting_readings(intake):
    ahead = M.make("gps", 50.0, [0.0, 0.0, 0.0])
    assert _admit(intake, ahead) == []
    first = M.make("baro", 1.0, [95000.0])
    assert _admit(intake, first) == [first]        # well before it: the other clock goes on
    assert intake.ledger.counts[("gps", AHEAD)] == 0
    second = M.make("baro", 1.2, [95000.0])
    assert _admit(intake, second) == [second]
    assert intake.ledger.counts[("gps", AHEAD)] == 1
    assert intake.clock == 1.2
    assert _admit(intake, M.make("baro", 1.4, [95000.0]))   # nothing left held


def test_a_refused_reading_does_not_move_the_clock(intake):
    assert _admit(intake, M.make("gps", 1.0, [0.0, 0.0, 0.0]))
    for bad, reason in [(M.make("gps", 3.0, [np.nan, 0.0, 0.0]), "non-finite value"),
                        (M.make("gps", 3.0, [0.0, 0.0]), "wrong value size"),
                        (M.make("lidar", 3.0, [0.0]), "unknown sensor"),
                        (M(sensor_id="gps", t_valid=3.5, t_arrival=3.0, value=np.zeros(3)),
                         "valid after its arrival")]:
        assert _admit(intake, bad) == []
        assert intake.ledger.counts[(bad.sensor_id, reason)] == 1, intake.ledger.counts
        assert intake.clock == 1.0
    assert _admit(intake, M.make("gps", 0.5, [0.0, 0.0, 0.0])) == []   # going backwards
    assert intake.ledger.counts[("gps", "arrival time going backwards")] == 1
    assert sum(intake.ledger.counts.values()) == 5


def test_advance_confirms_a_held_reading_and_moves_the_clock(intake):
    ahead = M.make("gps", 20.0, [0.0, 0.0, 0.0])
    assert _admit(intake, ahead) == []
    assert list(intake.advance(19.0)) == [ahead]
    assert intake.clock == 20.0
    assert list(intake.advance(25.0)) == [] and intake.clock == 25.0
    with pytest.raises(ValueError, match="finite"):
        list(intake.advance(math.nan))


def test_the_ledger_keeps_a_few_examples_per_reason(intake):
    for k in range(5):
        _admit(intake, M.make("gps", 1.0 + k, [np.inf, 0.0, 0.0]))
    key = ("gps", "non-finite value")
    assert intake.ledger.counts[key] == 5
    assert [t for t, _ in intake.ledger.examples[key]] == [1.0, 2.0, 3.0]


def test_duplicates_remember_only_what_was_attached():
    d = Duplicates(max_delay_s=10.0)
    m = M.make("gps", 1.0, [1.0, 2.0, 3.0])
    d.check(m, clock=1.0)
    d.check(m, clock=1.0)   # checked twice, never attached: not a duplicate
    d.remember(m)
    with pytest.raises(Reject, match="duplicate"):
        d.check(M.make("gps", 1.0, [1.0, 2.0, 3.0]), clock=2.0)
    d.check(M.make("gps", 1.0, [1.0, 2.0, 3.5]), clock=2.0)   # another value
    d.check(M.make("gps", 1.0, [1.0, 2.0, 3.0]), clock=11.5)  # forgotten past max_delay_s


def test_a_duplicate_is_refused_and_counted_once():
    est = Estimator(parse_rig(RIG), smoother="full")
    gps = M.make("gps", 0.5, [0.0, 0.0, 0.0])
    est.process(gps)
    est.process(M.make("gps", 0.5, [0.0, 0.0, 0.0]))   # re-sent
    est.process(M.make("baro", 0.6, [95000.0]))
    assert est.rejections == {("gps", "duplicate reading (same time and value)"): 1}
    assert est.clock == 0.6
    est.finish()
    assert est.factor_count("gps") == 1 and est.factor_count("barometer") == 1


def _full_checks_pass(m, plugin, clock, cfg) -> bool:
    from allsource.core.input_gate import check_age, check_arrival, check_reading, unknown_covariance
    try:
        check_arrival(m, clock, cfg)
        if unknown_covariance(m):
            return False   # taken, but with the rig's noise: not as it is
        check_reading(m, plugin, True)
        check_age(m, clock, cfg)
    except Reject:
        return False
    return True


def test_the_cheap_test_of_a_reading_passes_only_what_every_check_passes(intake):
    """input_gate.passes, the intake's test of the common case, never takes a
    reading one of the checks would refuse or change: times, values and
    covariances at and past each bound, in every type the contract names."""
    from allsource.core.input_gate import VALUE_LIMIT, passes
    cfg, plugin = intake.cfg, intake.sensors.plugins["gps"]
    clock = 100.0
    times = [100.0, 99.0, 100.0 - 1e-9, 100.0 - 2e-9, 100.0 + cfg.max_clock_jump_s,
             100.0 + cfg.max_clock_jump_s + 1e-6, 100.0 - cfg.max_delay_s, 100.0 - cfg.max_delay_s - 1e-6,
             math.nan, math.inf, -math.inf, 100, 1e300]
    values = [np.zeros(3), np.full(3, VALUE_LIMIT), np.array([0.0, -VALUE_LIMIT, 1.0]),
              np.array([0.0, 0.0, VALUE_LIMIT * (1 + 1e-15)]), np.array([1.0, math.nan, 1.0]),
              np.array([math.nan, 1.0, 1.0]), np.array([1.0, 1.0, math.inf]), np.array([1e308, 1e308, -1e308]),
              np.zeros(3, np.float32), np.zeros(3, int), np.zeros(3, complex), np.zeros(2), np.zeros(4),
              np.zeros((3, 1)), np.array([0.0, 0.0, 0.0], ">f8"), [0.0, 0.0, 0.0], np.empty(0)]
    covariances = [None, np.ones(3), np.zeros(3)]
    taken = 0
    for tv in times:
        for ta in times:
            for v in values:
                for c in covariances:
                    m = M("gps", tv, ta, v, c)
                    if passes(m, plugin, clock, cfg):
                        taken += 1
                        assert _full_checks_pass(m, plugin, clock, cfg), m
    plain = M("gps", 100.0, 100.0, np.zeros(3))
    assert passes(plain, plugin, clock, cfg) and taken > 10


def _junk_stream():
    """The demo's IMU + GPS over 30 s, every 7th GPS fix and every 500th IMU
    sample re-sent, and copies of every 5th GPS fix as if valid 9.999 s before
    their arrival (delayed, within max_delay_s: they split segments)."""
    from dataclasses import replace

    from allsource.sim.scenario import load_scenario, simulate
    sc = load_scenario("demo")
    sim = simulate(sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 30.0})}), ["imu", "gps"])
    out, n_gps, n_imu = [], 0, 0
    for m in sim.measurements:
        out.append(m)
        if m.sensor_id == "gps":
            n_gps += 1
            if n_gps % 7 == 0:
                out.append(m)
            if m.t_valid > 14.0 and n_gps % 5 == 0:
                out.append(replace(m, t_valid=m.t_arrival - 9.999))
        elif n_imu % 500 == 0:
            out.append(m)
        n_imu += m.sensor_id == "imu"
    return sim.rig, out


def test_a_screened_reading_is_refused_for_what_the_full_checks_refuse(monkeypatch):
    """Nearly every reading reaches the assembly screened (refusal() passed on the
    same window) and skips the repeated checks; the same stream with the checks
    repeated at attach gives the same refusals and the same estimate. (The IMU's
    common samples go through the stages too here, not in one step.)"""
    from allsource.core.assembly import Assembly
    rig, stream = _junk_stream()
    monkeypatch.setattr(Estimator, "_quick", lambda self, m: False)
    attach = Assembly.attach
    screened = []

    def counted(self, m, screened_=False):
        screened.append(screened_)
        attach(self, m, screened_)

    def runs():
        est = Estimator(rig, smoother="fixed_lag")
        for m in stream:
            est.process(m)
        est.finish()
        return est.rejections, est.trajectory()[-1][1].translation()

    monkeypatch.setattr(Assembly, "attach", lambda self, m, screened=False: counted(self, m, screened))
    fast, p_fast = runs()
    assert sum(screened) > 0.95 * len(screened)
    monkeypatch.setattr(Assembly, "attach", lambda self, m, screened=False: attach(self, m, False))
    full, p_full = runs()
    assert fast == full == {("gps", "duplicate reading (same time and value)"): 4,
                            ("imu", "IMU sample not after the previous one"): 7}
    assert np.array_equal(p_fast, p_full)


def _with_junk(measurements, sensor, junk, every):
    """After every `every`-th reading of the sensor past 12 s, a junk copy of it
    (the junk makers in turn)."""
    out, n = [], 0
    for m in measurements:
        out.append(m)
        if m.sensor_id == sensor and m.t_valid > 12.0:
            n += 1
            if n % every == 0:
                out.append(junk[(n // every) % len(junk)](m))
    return out


def _imu_junk_stream():
    """The demo's IMU + GPS over 30 s with junk IMU samples among the good ones:
    a NaN, one beyond the accelerometer's and one beyond the gyro's range, a value
    beyond the contract's limit, a re-sent sample, one out of order, int and
    float32 copies, one with a covariance, one of five values, one far ahead of the
    clock and one older than max_delay_s."""
    from dataclasses import replace

    from allsource.sim.scenario import load_scenario, simulate
    sc = load_scenario("demo")
    sim = simulate(sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 30.0})}), ["imu", "gps"])
    junk = [lambda m: replace(m, value=np.r_[m.value[:2], math.nan, m.value[3:]]),
            lambda m: replace(m, value=np.r_[200.0, m.value[1:]]),
            lambda m: replace(m, value=np.r_[m.value[:4], -40.0, m.value[5]]),
            lambda m: replace(m, value=np.r_[m.value[:3], 1e13, m.value[4:]]),
            lambda m: m,
            lambda m: replace(m, t_valid=m.t_valid - 0.02),
            lambda m: replace(m, t_valid=m.t_valid + 0.004, t_arrival=m.t_arrival + 0.004, value=m.value.astype(np.float32)),
            lambda m: replace(m, covariance=np.full(6, 1e-4), t_valid=m.t_valid + 0.005, t_arrival=m.t_arrival + 0.005),
            lambda m: replace(m, value=m.value[:5]),
            lambda m: replace(m, t_valid=m.t_valid + 30.0, t_arrival=m.t_arrival + 30.0),
            lambda m: replace(m, t_valid=m.t_valid - 20.0)]
    return sim.rig, _with_junk(sim.measurements, "imu", junk, 97)


def _one_step_and_the_long_way(monkeypatch, rig, stream, sensor):
    """The stream run with Estimator._quick and with it turned off: each run's
    refusals, final position and velocity, and which of the sensor's readings
    the one-step path took."""
    quick = Estimator._quick
    taken = []

    def counted(self, m):
        ok = quick(self, m)
        if m.sensor_id == sensor:
            taken.append(ok)
        return ok

    def run():
        est = Estimator(rig, smoother="fixed_lag")
        for m in stream:
            est.process(m)
        est.finish()
        return est.rejections, est.trajectory()[-1][1].translation(), est.trajectory()[-1][2]

    monkeypatch.setattr(Estimator, "_quick", counted)
    fast = run()
    monkeypatch.setattr(Estimator, "_quick", lambda self, m: False)
    return fast, run(), taken


def test_the_motion_sources_common_sample_is_taken_as_the_stages_take_it(monkeypatch):
    """Nearly every IMU sample is taken in one step (Estimator._quick); with that
    step off, every sample going through the stages one by one, the same junk
    samples are refused for the same reasons and the estimate is the same, bit
    for bit."""
    (fast, p_fast, v_fast), (full, p_full, v_full), taken = _one_step_and_the_long_way(
        monkeypatch, *_imu_junk_stream(), "imu")
    assert sum(taken) > 0.95 * len(taken) and len(taken) > 2900
    assert fast == full
    reasons = {r for _, r in fast}
    assert sum(fast.values()) >= 10 and len(reasons) >= 7 and {"non-finite value", "older than max_delay_s",
                                                               "IMU sample not after the previous one"} <= reasons
    assert np.array_equal(p_fast, p_full) and np.array_equal(v_fast, v_full)


def test_the_imus_take_sample_takes_only_what_its_checks_pass():
    """ImuSensor.take_reading against check and the contract's value test, at and
    past every bound, and a sample not after the last one."""
    from allsource.core.input_gate import VALUE_LIMIT
    rig = parse_rig({"sensors": [{"id": "imu", "type": "imu", "rate_hz": 100}]})
    cfg = rig.estimator.resolved()
    plugin = Plugins(rig, default_registry(), cfg, cfg.smoother).plugins["imu"]
    ar, gr = plugin.noise.accel_range_mps2, plugin.noise.gyro_range_radps
    t, taken = 0.0, 0
    for x in [0.0, ar, -ar, ar * (1 + 1e-15), -ar * (1 + 1e-15), math.nan, math.inf, -math.inf, VALUE_LIMIT * 2]:
        for axis in range(6):
            v = np.zeros(6)
            v[axis] = x if axis < 3 else x * gr / ar
            for dt in (1e-3, 0.0, -1e-3):
                m = M("imu", t + dt, t + dt, v)
                a = v.tolist()
                ok_before = plugin.check(m) is None and math.isfinite(sum(a)) and max(map(abs, a)) <= VALUE_LIMIT
                took = plugin.take_reading(m.t_valid, a)
                assert took == ok_before, (x, axis, dt)
                if took:
                    taken += 1
                    t = m.t_valid
    assert taken == 18   # 0 and the two bounds on each axis, once each (the same time again is not after)


def _wheel_junk_stream():
    """`ground_robot` over 30 s, IMU + GPS + 100 Hz planar odometry (composed), with
    junk odometry readings among the good ones: a NaN, too fast, too fast a turn, a
    value beyond the contract's limit, a re-sent reading, the same time with another
    value, one with a covariance, one of two values, one far ahead of the clock and
    one older than max_delay_s."""
    from dataclasses import replace

    from allsource.sim.scenario import load_scenario, simulate
    sc = load_scenario("ground_robot")
    sim = simulate(sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 30.0})}),
                   ["imu", "gps", "wheel100"])
    junk = [lambda m: replace(m, value=np.r_[math.nan, m.value[1:]]),
            lambda m: replace(m, value=np.r_[80.0, m.value[1:]]),
            lambda m: replace(m, value=np.r_[m.value[:2], 12.0]),
            lambda m: replace(m, value=np.r_[m.value[:2], 1e13]),
            lambda m: m,
            lambda m: replace(m, value=m.value + 0.01),
            lambda m: replace(m, covariance=np.full(3, 1e-4), t_valid=m.t_valid + 0.004,
                              t_arrival=m.t_arrival + 0.004),
            lambda m: replace(m, value=m.value[:2]),
            lambda m: replace(m, t_valid=m.t_valid + 30.0, t_arrival=m.t_arrival + 30.0),
            lambda m: replace(m, t_valid=m.t_valid - 20.0)]
    return sim.rig, _with_junk(sim.measurements, "wheel100", junk, 53)


def test_a_composed_sensors_common_reading_is_taken_as_the_stages_take_it(monkeypatch):
    """Nearly every 100 Hz odometry reading is taken in one step (Estimator._quick,
    the planar odometer's take_reading); with that step off, the same junk readings
    are refused for the same reasons and the estimate is the same, bit for bit."""
    (fast, p_fast, v_fast), (full, p_full, v_full), taken = _one_step_and_the_long_way(
        monkeypatch, *_wheel_junk_stream(), "wheel100")
    assert sum(taken) > 0.95 * len(taken) and len(taken) > 2900
    assert fast == full
    reasons = {r for s, r in fast if s == "wheel100"}
    assert len(reasons) >= 6 and {"non-finite value", "older than max_delay_s",
                                  "duplicate reading (same time and value)"} <= reasons
    assert np.array_equal(p_fast, p_full) and np.array_equal(v_fast, v_full)


def test_the_planar_odometers_take_reading_takes_only_what_its_checks_pass():
    """PlanarOdometerSensor.take_reading (composed) against check and the contract's
    value test, at and past each bound; own_state takes none."""
    from allsource.core.input_gate import VALUE_LIMIT
    for attach in ("composed", "own_state"):
        rig = parse_rig({"sensors": [{"id": "odo", "type": "planar_odometer", "rate_hz": 100, "attach": attach}]})
        cfg = rig.estimator.resolved()
        plugin = Plugins(rig, default_registry(), cfg, cfg.smoother).plugins["odo"]
        vmax, wmax = plugin.noise.max_speed_mps, plugin.noise.max_rate_radps
        taken = 0
        for v in ([0.0, 0.0, 0.0], [vmax, 0.0, 0.0], [0.0, -vmax, wmax], [vmax * 0.6, vmax * 0.8, -wmax],
                  [vmax * 0.6, vmax * 0.81, 0.0], [vmax * (1 + 1e-15), 0.0, 0.0], [0.0, 0.0, wmax * (1 + 1e-15)],
                  [math.nan, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, -math.inf], [2 * VALUE_LIMIT, 0.0, 0.0]):
            m = M("odo", 1.0 + taken, 1.0 + taken, np.array(v))
            ok = (plugin.check(m) is None and math.isfinite(sum(v)) and max(map(abs, v)) <= VALUE_LIMIT
                  and attach == "composed")
            took = plugin.take_reading(m.t_valid, list(v))
            assert took == ok, (attach, v)
            taken += took
        assert taken == (4 if attach == "composed" else 0)
