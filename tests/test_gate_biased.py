"""The innovation gate on readings whose factors touch a bias block (the
barometer's offset): tested against the state and the bias predicted
together, so one wild reading cannot move the estimate, nor make the gate
refuse the good readings after it."""

import dataclasses

import numpy as np
import pytest

from allsource.evaluation.metrics import Reference, error_stats
from allsource.runner import run
from allsource.sim.scenario import load_scenario, simulate


@pytest.fixture(scope="module")
def demo60():
    sc = load_scenario("demo")
    sim = simulate(sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 60.0})}))
    return sim


def _rms(sim, ms):
    res = run(sim.rig, ms)
    t, p, R, C = res.online()
    return error_stats(t, p, Reference.from_truth(sim.truth), R, C).rms_m, dict(res.rejections)


@pytest.mark.slow
def test_barometer_outliers_are_gated(demo60):
    """One reading of 1.5e5 Pa moved the position 195 m down (online RMS 78 m
    against 1.18 m, the good GPS and odometer readings then refused); 5 % of the
    readings 500-5000 Pa off. Measured: 1.178 m clean, 1.178 m with the one
    reading, 1.187 m with the 5 %: every bad reading refused, no other."""
    sim = demo60
    clean, rej = _rms(sim, sim.measurements)
    assert not rej and clean < 1.3
    ms = list(sim.measurements)
    i = next(i for i, m in enumerate(ms) if m.sensor_id == "baro" and m.t_valid > 20)
    ms[i] = dataclasses.replace(ms[i], value=np.array([1.5e5]))
    one, rej = _rms(sim, ms)
    assert one <= 1.5 * clean, (one, clean)
    assert rej == {"baro: far beyond the innovation gate": 1}
    rng = np.random.default_rng(1)
    ms = list(sim.measurements)
    baro = [i for i, m in enumerate(ms) if m.sensor_id == "baro"]
    bad = rng.choice(baro, int(0.05 * len(baro)), replace=False)
    for i in bad:
        ms[i] = dataclasses.replace(ms[i], value=ms[i].value + rng.choice([-1, 1]) * rng.uniform(500, 5000))
    five, rej = _rms(sim, ms)
    assert five <= 1.5 * clean, (five, clean)
    assert set(rej) <= {"baro: far beyond the innovation gate", "baro: beyond the innovation gate"}
    assert sum(rej.values()) == len(bad), rej


def _demo(seed: int, outliers: bool, duration_s: float | None = None):
    """The demo's five sensors (400 s); with 5 % of the GPS fixes moved 50-500 m."""
    sc = load_scenario("demo")
    if duration_s is not None:
        sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": duration_s})})
    out = {"outlier_rate": 0.05, "outlier_m": [50.0, 500.0]}
    sensors = [s.model_copy(update={"sim": s.sim.model_copy(update={"truth": {**s.sim.truth, **out}})})
               if outliers and s.id == "gps" else s for s in sc.sensors]
    return simulate(sc.model_copy(update={"seed": seed, "sensors": sensors}))


@pytest.mark.slow
@pytest.mark.parametrize("seed, duration_s, limit", [(11, 200.0, 1.1), (16, 200.0, 1.1)])
def test_gnss_outliers_with_the_gate_alone(seed, duration_s, limit):
    """5 % of the fixes moved 50-500 m (the simulator's outlier option), no
    robust loss, the demo's five sensors over 200 s: within `limit` of the
    clean run (measured 1.012x on seed 11; all ten seeds 11-20 over 400 s:
    `allsource bench --gnss-outliers 11-20`, 0.969-1.065x).
    Only GPS readings refused. Seed 16 over 200 s has two outliers in a row
    (113 and 114 s): taken as "the estimate is the likelier culprit", they
    put it 20 m off (RMS 3.50 m against 1.02 m clean); they disagree with each
    other as much as with the estimate, so both are refused (1.01 m)."""
    clean = _demo(seed, False, duration_s)
    bad = _demo(seed, True, duration_s)
    r_clean, _ = _rms(clean, clean.measurements)
    r_bad, rej = _rms(bad, bad.measurements)
    assert r_bad <= limit * r_clean, (r_bad, r_clean)
    assert {k.split(":")[0] for k in rej} <= {"gps"}, rej


@pytest.mark.slow
def test_the_bench_sweep_gives_the_runs_figures(tmp_path):
    """`bench --gnss-outliers` through the batch: its figures are a direct run's."""
    from benchmarks.gate_sweep import run_gate_sweep
    rep = run_gate_sweep("13", tmp_path, duration_s=60.0, workers=1)
    (row,) = rep["seeds"]
    for outliers, key in ((False, "rms_clean_m"), (True, "rms_outliers_m")):
        sim = _demo(13, outliers, 60.0)
        rms, rej = _rms(sim, sim.measurements)
        assert abs(row[key] - rms) < 1e-9, (key, row[key], rms)
        assert sum(rej.values()) == sum((row["refused"] if outliers else row["refused_clean"]).values())
    assert row["refused"] and set(row["refused"]) == {"gps"} and not row["refused_clean"]
    assert rep["passed"] == 1 and row["ratio"] == row["rms_outliers_m"] / row["rms_clean_m"]


class _NoCache(dict):
    def get(self, key, default=None):
        return default


def _gated_run(rig, ms, cache: bool):
    from allsource.estimator import Estimator
    est = Estimator(rig, smoother="full")
    if not cache:
        est.innovation._joint_cache = _NoCache()
    backend, reads = est.solver.backend, []
    joint = backend.joint_marginal_covariance
    backend.joint_marginal_covariance = lambda keys: reads.append(keys) or joint(keys)
    for m in ms:
        est.process(m)
    sols = [s for s in est.solutions if s is not None]
    return np.array([s.pose.translation() for s in sols]), np.array([s.position_cov for s in sols]), len(reads), est


def test_readings_between_two_updates_share_the_latest_states_joint_marginal():
    """Scenario 2's barometer (25 Hz, a state per reading, a bias block) is
    gated against the latest solved state propagated to each reading: the
    joint marginal of that state and the bias is read once per update, and
    the estimate is the same as when it is read for every reading. Measured
    over the first 6 s: 5 reads against 125."""
    from allsource.sim.scenario import load_scenario
    sc = load_scenario("scenario2")
    sc.route.duration_s = 6.0
    sim = simulate(sc)
    keep = {"imu", "baro", "pseudorange"}
    rig = sim.rig.with_sensors(keep)
    rig = rig.model_copy(update={"sensors": [s.model_copy(update={"enabled": True}) for s in rig.sensors]})
    ms = [m for m in sim.measurements if m.sensor_id in keep]
    p1, c1, n1, est = _gated_run(rig, ms, cache=True)
    p0, c0, n0, _ = _gated_run(rig, ms, cache=False)
    assert sum(est.innovation._nis.get("baro", ())) > 0   # the barometer's readings were gated
    np.testing.assert_array_equal(p1, p0)
    np.testing.assert_array_equal(c1, c0)
    assert len(p1) >= 5 and n1 < n0 / 10, (n1, n0)
