"""Re-selection on the live estimator: sensors going offline and coming back,
a degraded sensor (innovations out of bounds), frozen data, budget change."""

import numpy as np
import pytest

from allsource.estimator import Estimator
from allsource.measurement import Measurement
from allsource.selection.budget import Budget
from allsource.selection.config import SelectionConfig
from allsource.selection.health import HealthMonitor
from allsource.selection.policy import LiveSelector
from allsource.sim.scenario import load_scenario, simulate


def _sim(duration, schedule=None):
    sc = load_scenario("demo")
    sc.route.duration_s = duration
    if schedule:
        sc.schedule = schedule
    return simulate(sc)


def test_offline_online_reselect_without_restart():
    res = _sim(70.0, {"gps": [(0.0, 35.0), (45.0, 70.0)]})
    est = Estimator(res.rig)
    cfg = SelectionConfig(budget=Budget(max_sensors=3), executor="serial", window_s=10.0)
    live = LiveSelector(est, cfg, settle_s=5.0)
    live.run(res.measurements)
    kinds = [(e.kind, e.sensor_id) for e in live.events]
    assert ("offline", "gps") in kinds and kinds.count(("online", "gps")) == 2
    off = next(e for e in live.events if e.kind == "offline")
    assert 35.0 < off.t <= 38.5          # stale after 3 periods of the 1 Hz GPS
    # start (t=10), offline (~38), back online (45 + 5 s settle): three selections
    assert len(live.reselections) == 3, [(r.t, r.chosen) for r in live.reselections]
    first, during, after = live.reselections
    assert "gps" in first.chosen and len(first.chosen) == 3
    assert "gps" not in during.chosen and "gps" not in during.available
    assert "gps" in after.chosen
    assert est.active == set(after.chosen)           # the same estimator, switched
    # the live run went on through the switches: one solution per second
    assert len([s for s in est.solutions if s is not None]) >= 68


def test_degraded_gps_is_dropped():
    res = _sim(60.0)
    ms = []
    for m in res.measurements:      # a 40 m step on the GPS from t = 30 s (a spoofer)
        if m.sensor_id == "gps" and m.t_valid >= 30.0:
            m = Measurement(m.sensor_id, m.t_valid, m.t_arrival, m.value + np.array([40.0, 0, 0]), m.covariance)
        ms.append(m)
    est = Estimator(res.rig)
    live = LiveSelector(est, SelectionConfig(budget=Budget(max_sensors=3), executor="serial", window_s=10.0),
                        health=HealthMonitor(res.rig, window_s=5.0))
    live.run(ms)
    deg = [e for e in live.events if e.kind == "degraded"]
    assert deg and deg[0].sensor_id == "gps" and 30.0 <= deg[0].t <= 36.0, live.events
    assert "innovation" in deg[0].detail
    r = next(r for r in live.reselections if any(e.kind == "degraded" for e in r.trigger))
    assert "gps" not in r.chosen and "gps" not in est.active


def test_frozen_and_stale_findings():
    res = _sim(5.0)
    hm = HealthMonitor(res.rig, frozen_n=5)
    v = np.array([101325.0])
    found = []
    for i in range(6):
        found += hm.observe(Measurement("baro", i * 0.2, i * 0.2, v))
    assert [f.kind for f in found] == ["frozen"] and found[0].sensor_id == "baro"
    rec = hm.observe(Measurement("baro", 1.4, 1.4, v + 1.0))
    assert [f.kind for f in rec] == ["recovered"]
    # baro at 5 Hz: stale after max(3 / 5, 1.0) = 1 s without a reading
    assert hm.check(2.3) == [] and [f.kind for f in hm.check(2.5)] == ["stale"]


def test_budget_change_reselects():
    res = _sim(40.0)
    est = Estimator(res.rig)
    live = LiveSelector(est, SelectionConfig(executor="serial", window_s=10.0))
    ms = res.measurements
    half = [m for m in ms if m.t_arrival < 25.0]
    for m in half:
        live.process(m)
    assert "gps" in est.active and len(est.active) == 5      # unlimited: everything
    live.set_budget(Budget(power_w=2.0))                       # power shortage: GPS (1.5 W) must go
    for m in ms[len(half):]:
        live.process(m)
    last = live.reselections[-1]
    assert last.trigger[0].kind == "budget" and "gps" not in last.chosen
    assert sum(res.rig.sensor(s).cost.power_w for s in est.active) <= 2.0


_GATE = None   # a multiprocessing Event the fake selection waits on (inherited by fork)


def _gated_select(rig, window, config, available, t0, registry):
    """A selection that finishes only once the test sets the gate (when the
    estimator has got to where the test wants it to be meanwhile)."""
    from allsource.selection.policy import _real_select_job
    if not _GATE.wait(60.0):
        raise RuntimeError("the estimator never got to where the test opens the gate")
    return _real_select_job(rig, window, config, available, t0, registry)


@pytest.mark.skipif("fork" not in __import__("multiprocessing").get_all_start_methods(), reason="needs fork")
def test_background_reselection_keeps_the_updates_going(monkeypatch):
    """The GPS goes offline; its re-selection runs in a worker that cannot finish until
    the live estimator has made three more periodic updates: so none of them waited.
    Its result is applied before the first update after it is ready."""
    import multiprocessing as mp

    import allsource.selection.policy as policy
    global _GATE
    _GATE = mp.get_context("fork").Event()
    monkeypatch.setattr(policy, "_real_select_job", policy._select_job, raising=False)
    monkeypatch.setattr(policy, "_select_job", _gated_select)
    res = _sim(60.0, {"gps": [(0.0, 30.0)]})
    est = Estimator(res.rig)
    cfg = SelectionConfig(budget=Budget(max_sensors=3), executor="serial", window_s=10.0)
    live = LiveSelector(est, cfg, settle_s=5.0, background=True)
    started = None
    for m in res.measurements:
        live.process(m)
        if live._running is None:
            started = None
            _GATE.clear()   # the next re-selection waits for its own three updates
            continue
        if started is None:
            started = len(est.solutions)
        if len(est.solutions) >= started + 3:
            _GATE.set()
            # the feed (not the estimator) waits for the worker now: on a slow machine the
            # stream would otherwise run out before the result is applied
            live._running["future"].result(timeout=60)
    live.close()
    est.finish()
    assert len(live.reselections) == 2, [(r.t, r.chosen) for r in live.reselections]
    for r in live.reselections:
        assert r.updates_meanwhile >= 3, r
        assert r.applied_t > r.t
    off = live.reselections[1]
    assert off.trigger[0].kind == "offline" and "gps" not in off.chosen
    assert est.active == set(off.chosen)
    # one solution per second throughout: no update was skipped or held back
    ticks = [s.t_update for s in est.solutions]
    assert ticks == sorted(set(ticks)) and len(ticks) >= 59


@pytest.mark.slow
def test_inline_and_background_choose_the_same():
    res = _sim(40.0, {"gps": [(0.0, 25.0)]})
    out = []
    for bg in (False, True):
        est = Estimator(res.rig)
        live = LiveSelector(est, SelectionConfig(budget=Budget(max_sensors=3), executor="serial", window_s=10.0),
                            settle_s=5.0, background=bg)
        live.run(res.measurements)
        out.append([([e.kind for e in r.trigger], r.chosen) for r in live.reselections])
    # not the times: an event that comes while the worker runs waits for it (how long
    # depends on the machine), and is answered on the window of that moment
    assert out[0] == out[1] and len(out[0]) == 2


@pytest.mark.slow
@pytest.mark.skipif("fork" not in __import__("multiprocessing").get_all_start_methods(), reason="needs fork")
def test_a_slow_worker_leaves_no_event_unanswered(monkeypatch):
    """A background re-selection that outlasts the rest of the stream (a loaded
    machine): the event that came meanwhile is still answered, at close, and the
    choices equal the inline run's. Before, it was dropped at the end of the stream.
    The worker cannot finish before the whole stream has been fed: it waits for an
    event the test sets only then."""
    import multiprocessing as mp

    import allsource.selection.policy as pol
    global _GATE
    res = _sim(40.0, {"gps": [(0.0, 25.0)]})
    out = []
    for bg in (False, True):
        est = Estimator(res.rig)
        live = LiveSelector(est, SelectionConfig(budget=Budget(max_sensors=3), executor="serial", window_s=10.0),
                            settle_s=5.0, background=bg)
        if bg:
            _GATE = mp.get_context("fork").Event()
            monkeypatch.setattr(pol, "_real_select_job", pol._select_job, raising=False)
            monkeypatch.setattr(pol, "_select_job", _gated_select)
            for m in res.measurements:
                live.process(m)
            assert live._running is not None     # the start's selection is still under way
            _GATE.set()
            live.close()
            est.finish()
        else:
            live.run(res.measurements)
        out.append([([e.kind for e in r.trigger], r.chosen) for r in live.reselections])
    assert out[0] == out[1] and [k for k, _ in out[1]] == [["start"], ["offline"]]

