"""Re-selection on the live estimator: sensors going offline and coming back,
a degraded sensor (innovations out of bounds), frozen data, budget change."""

import numpy as np
import pytest

from allsource.core.estimator import Estimator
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
