"""The bench's own machinery (no timing assertions: speed belongs to the bench)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from allsource.sim.scenario import load_scenario, simulate
from benchmarks.bench import replay, timed_run
from benchmarks.bench_raw import machine_anchor


def test_machine_anchor_runs_the_fixed_loop():
    a = machine_anchor(60)
    assert a["states"] == 60 and a["lag_s"] == 10.0
    assert 0 < a["update_cpu_p50_ms"] <= a["update_cpu_p99_ms"]


@pytest.mark.slow
def test_timed_run_takes_the_anchor_between_readings_and_leaves_it_out():
    sc = load_scenario("demo")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 30.0})})
    sim = simulate(sc, ["imu", "gps"])
    plain = timed_run(sim.rig, sim.measurements, "fixed_lag")
    anchored = timed_run(sim.rig, sim.measurements, "fixed_lag", anchor_every_s=10.0)
    t = [x[0] for x in anchored["anchors"]]
    # every 10 s of the stream from its first reading, and once after the run
    assert plain["anchors"] == [] and np.allclose(t, [0.0, 10.0, 20.0, 30.0, anchored["estimator"].clock], atol=0.011)
    # the anchor runs its own smoother: the estimate is the same as without it
    pa = [s.pose.translation() for s in plain["estimator"].solutions]
    pb = [s.pose.translation() for s in anchored["estimator"].solutions]
    assert len(pa) == len(pb) and np.max(np.abs(np.array(pa) - np.array(pb))) == 0.0


@pytest.mark.slow
def test_history_check_times_the_same_windows_from_a_late_start():
    from benchmarks.bench import history_check
    sc = load_scenario("demo")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 80.0})})
    sim = simulate(sc, ["imu", "gps"])
    main = timed_run(sim.rig, sim.measurements, "fixed_lag")
    h = history_check(sim, main, 20.0, window_s=20.0)
    assert h["windows_s"] == [[40.0, 60.0], [60.0, 80.0]]
    assert len(h["whole_p50_ms"]) == len(h["late_p50_ms"]) == 2
    assert all(x > 0 for x in h["whole_p50_ms"] + h["late_p50_ms"]) and h["whole_over_late"] > 0


def test_reporting_passes_every_reading_and_reports_stream_time():
    from types import SimpleNamespace

    from allsource.progress import reporting
    ms = [SimpleNamespace(t_arrival=0.5 * i) for i in range(10)]
    seen = []
    assert list(reporting(ms, seen.append, offset=100.0, every=4)) == ms
    assert seen == [100.0, 102.0, 104.0]


@pytest.mark.slow
def test_the_replay_refreshes_where_a_camera_run_did():
    """A camera rig refreshes its fixed-lag window (new slots for every factor):
    the replay must refresh at the same updates, or the run's later removals
    name slots of other factors (GTSAM then crashes the process). Replayed,
    the bare backend ends at the run's estimate."""
    sc = load_scenario("cameras")
    sc.route.duration_s = 15.0
    sim = simulate(sc)
    est = timed_run(sim.rig, sim.measurements, "fixed_lag", record=True)["estimator"]
    marks = sum(r.refresh for r in est.records)
    assert marks == est.backend.refreshes >= 2, marks
    b, cpu = replay(est)
    assert cpu > 0 and b.refreshes == marks
    a, r = est.backend.estimate(), b.estimate()
    keys = [k for k in a.keys() if chr(gtsam.Symbol(k).chr()) == "x"]
    assert keys and set(keys) <= set(r.keys())
    err = max(np.max(np.abs(a.atPose3(k).translation() - r.atPose3(k).translation())) for k in keys)
    assert err < 1e-9, err


def test_sensor_sets_parse_and_refuse_one_set():
    from benchmarks.bench import parse_sensor_sets
    assert parse_sensor_sets("imu,gps; imu,gps,baro") == [["imu", "gps"], ["imu", "gps", "baro"]]
    for bad in ("imu,gps", "imu,gps;", ";imu"):
        with pytest.raises(ValueError, match="two at least"):
            parse_sensor_sets(bad)


@pytest.mark.slow
def test_sensor_sets_alternate_in_one_process():
    from benchmarks.bench import run_sensor_sets
    rep = run_sensor_sets("demo", [["imu", "gps"], ["imu", "gps", "baro"]], duration_s=20.0, repeats=2)
    first, second = rep["sets"]
    assert first["sensors"] == ["imu", "gps"] and second["sensors"] == ["imu", "gps", "baro"]
    assert first["p50_over_first"] == 1.0 and second["p50_over_first"] > 0
    for row in rep["sets"]:
        assert len(row["update_cpu_p50_ms_per_run"]) == len(row["run_cpu_s"]) == 2
        assert row["states_in_window"] == 12 and row["rejections"] == 0   # the barometer on the grid
        assert 0.2 < row["online_rms_m"] < 3.0
