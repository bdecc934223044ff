"""Selection end to end on a short simulated run with the five basic types."""

import math

import pytest

from allsource.evaluation.metrics import Reference
from allsource.selection.baselines import all_subsets, greedy, oracle_window
from allsource.selection.budget import Budget
from allsource.selection.config import SelectionConfig
from allsource.selection.parallel import evaluate_many
from allsource.selection.replay import full_run
from allsource.selection.select import select_sensors
from allsource.sim.scenario import load_scenario, simulate


@pytest.fixture(scope="module")
def demo():
    sc = load_scenario("demo")
    sc.route.duration_s = 60.0
    return simulate(sc)


@pytest.mark.slow
def test_selection_with_count_budget(demo):
    cfg = SelectionConfig(budget=Budget(max_sensors=3), drift_requirement_mps=0.15, executor="serial")
    sel = select_sensors(demo.rig, demo.measurements, cfg, evaluate_all=True)
    assert [r.id for r in sel.ranking][:2] == ["imu", "gps"]
    assert len(sel.chosen) <= 3 and sel.chosen[0] == "imu" and "gps" in sel.chosen
    # located: the level-3 nodes (every smaller node has a superset that fits)
    assert [len(s) for s in sel.candidates] == [3, 3, 3]
    allc = select_sensors(demo.rig, demo.measurements, cfg.model_copy(update={"locate": "all"}))
    assert len(allc.candidates) == 7 and allc.chosen == sel.chosen   # levels 1-3
    # the chosen node meets the requirement and has the largest index of those that do
    ch = sel.eval_of(sel.chosen)
    assert ch.drift_mps < 0.15 and sel.reason.startswith("max index among nodes meeting")
    assert ch.index >= (1 - 1e-3) * max(sel.evals[frozenset(s)].index for s in sel.meeting)
    # information only grows along the tree: every node's index >= its parents' (1 %: linearisation points and round-off differ)
    for lv in sel.levels[1:]:
        for n in lv:
            for p in n.parents:
                assert sel.eval_of(n).index >= sel.evals[frozenset(p)].index * (1 - 1e-2)
    # IMU alone drifts fastest; GPS stops the drift (measured 1.25 vs 0.17 m/s)
    assert sel.eval_of(("imu",)).drift_mps > 1.0 > 0.3 > sel.eval_of(("imu", "gps")).drift_mps
    assert "velocity (3-D)" in sel.index_note
    paper = select_sensors(demo.rig, demo.measurements, cfg.model_copy(update={"index": "sigma_min"}))
    assert "common grid" in paper.index_note and "m/rad" in paper.index_note
    assert paper.eval_of(paper.chosen).index < 1.0 < ch.index   # sigma_min in metres; (m/s)^-2
    # and on the whole 60 s the chosen subset beats the IMU alone by far
    ref = Reference.from_truth(demo.truth)
    chosen = full_run(demo.rig, demo.measurements, sel.chosen, ref)
    alone = full_run(demo.rig, demo.measurements, ("imu",), ref)
    # measured: chosen {imu, gps, baro} 1.34 m, IMU alone 21.9 m
    assert chosen.rms < 2.0 and alone.rms > 10 * chosen.rms, (chosen.rms, alone.rms)


def test_power_budget_excludes_gps(demo):
    # imu 1 W + gps 1.5 W > 2 W: GPS cannot be afforded, the rest can
    cfg = SelectionConfig(budget=Budget(power_w=2.0), executor="serial")
    sel = select_sensors(demo.rig, demo.measurements, cfg)
    assert sel.excluded == ["gps"] and all("gps" not in n.sensors for lv in sel.levels for n in lv)
    assert "gps" not in sel.chosen and sel.chosen[0] == "imu"
    assert sel.reason.startswith("no node meets")      # without GNSS nothing keeps 1 cm/s
    # odometer adds nothing to the worst (cross-track) direction: a tie on the
    # index (within 1 %), broken by drift (0.72 with it vs 1.08 m/s without)
    assert set(sel.chosen) == {"imu", "baro", "compass", "odom"}, sel.reason
    # nothing fits at all: an empty answer with the reason, not a crash
    sel = select_sensors(demo.rig, demo.measurements, SelectionConfig(budget=Budget(power_w=0.5)))
    assert sel.chosen == () and "no tree node fits" in sel.reason


def test_rig_selection_block_is_the_default_config(demo):
    rig = demo.rig.model_copy(update={"selection": {"budget": {"max_sensors": 2}, "executor": "serial"}})
    sel = select_sensors(rig, demo.measurements)
    assert sel.chosen == ("imu", "gps") and sel.config.budget.max_sensors == 2


def test_process_pool_matches_serial(demo):
    subsets = [("imu",), ("imu", "gps"), ("imu", "odom", "compass")]
    a = evaluate_many(demo.rig, demo.measurements, subsets, SelectionConfig(executor="serial"))
    b = evaluate_many(demo.rig, demo.measurements, subsets, SelectionConfig(executor="process", workers=2))
    for x, y in zip(a, b):
        assert x.sensors == y.sensors and x.ok and y.ok
        # workers run one BLAS thread: round-off differs (measured 1e-8 relative)
        assert x.index == pytest.approx(y.index, rel=1e-6) and x.drift_mps == pytest.approx(y.drift_mps, rel=1e-6)


def test_ray_requested_but_absent(demo):
    try:
        import ray  # noqa: F401
        pytest.skip("ray is installed; this checks the message when it is not")
    except ImportError:
        pass
    with pytest.raises(RuntimeError, match="ray is not installed"):
        evaluate_many(demo.rig, demo.measurements, [("imu",), ("imu", "gps")], SelectionConfig(executor="ray"))


@pytest.mark.slow
def test_baselines_agree_with_tree_on_small_rig(demo):
    cfg = SelectionConfig(budget=Budget(max_sensors=3), drift_requirement_mps=0.15, executor="serial")
    orc = oracle_window(demo.rig, demo.measurements, cfg)
    # 1 + 4 + 6 subsets with the IMU and at most 3 sensors
    assert len(orc.evals) == 11 == len(all_subsets("imu", ["gps", "baro", "compass", "odom"], cfg.budget, demo.rig))
    sel = select_sensors(demo.rig, demo.measurements, cfg)
    best_tree = sel.eval_of(sel.chosen).index
    best_orc = max(e.index for e in orc.evals if e.drift_mps < 0.15)
    assert best_tree >= 0.99 * best_orc     # the tree finds the oracle's index here (within 1 %)
    g = greedy(demo.rig, demo.measurements, cfg)
    assert len(g.chosen) == 3 and g.chosen[:2] == ("imu", "gps")
    assert all(math.isfinite(e.index) for e in g.steps)


def test_bad_candidate_is_reported_not_raised(demo):
    e = evaluate_many(demo.rig, demo.measurements, [("imu", "sonar")], SelectionConfig(executor="serial"))[0]
    assert not e.ok and "sonar" in e.error


def test_full_run_cache_resumes_and_checks_the_scenario(demo, tmp_path):
    from allsource.selection.replay import RunCache, full_runs
    ref = Reference.from_truth(demo.truth)
    subsets = [("imu",), ("imu", "gps")]
    cache = RunCache(tmp_path / "runs.jsonl", "scenario-a")
    first = full_runs(demo.rig, demo.measurements, subsets[:1], ref, workers=1, cache=cache)
    # a new cache on the same file (a resumed experiment) has the first run and only does the second
    again = RunCache(tmp_path / "runs.jsonl", "scenario-a")
    assert again.get(("imu",)).rms == first[0].rms and again.get(("imu", "gps")) is None
    both = full_runs(demo.rig, demo.measurements, subsets, ref, workers=1, cache=again)
    # measured: IMU alone 21.9 m, IMU + GPS 1.62 m
    assert both[0].rms == first[0].rms and both[1].rms < 2.5 and both[0].rms > 10.0
    assert len((tmp_path / "runs.jsonl").read_text().splitlines()) == 3   # fingerprint + 2 runs
    # another scenario must not reuse these figures
    other = RunCache(tmp_path / "runs.jsonl", "scenario-b")
    assert other.get(("imu",)) is None


def test_run_cache_fingerprint_covers_the_inputs():
    from allsource.selection.replay import RunCache
    a = RunCache.fingerprint_of("scenario", 100)
    assert a == RunCache.fingerprint_of("scenario", 100) != RunCache.fingerprint_of("scenario", 101)


def test_run_cache_fingerprint_reads_only_the_code_a_full_run_executes():
    from allsource.selection.replay import RunCache
    names = {f.as_posix().rsplit("allsource/", 1)[-1] for f in RunCache.run_sources()}
    assert {"core/estimator.py", "sensors/camera.py", "sim/scenario.py", "selection/replay.py"} <= names
    assert not names & {"selection/select.py", "selection/evaluate.py", "experiments/scenario1.py", "cli.py"}
