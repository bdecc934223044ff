"""Scenario 1 over several seeds: the checks are made on RMS means."""

import math

import pytest

from benchmarks.experiments.seeds import aggregate, format_aggregate


def _result(rms: dict, tree: list, picks: dict):
    """A run_scenario1 result with only what aggregate reads."""
    return {"all_full_runs": [{"sensors": list(k), "rms_m": v, "error": None} for k, v in rms.items()],
            "tree": [{"level": len(s), "sensors": list(s), "max_index": m} for s, m in tree],
            "per_budget": [{"k": k, "chosen": list(c)} for k, c in picks.items()],
            "checks": {"max_index_node_is_best_of_level": "x", "median_regret": 1.0,
                       "lowest_rms_falls_with_level": True}}


def test_aggregate_judges_the_picks_on_the_means_over_seeds():
    subsets = [("i",), ("i", "a"), ("i", "b"), ("i", "a", "b")]
    # seed 1 favours a, seed 2 favours b; on the mean, b is the better fixed 2-subset
    rms1 = dict(zip(subsets, [100.0, 4.0, 6.0, 2.0]))
    rms2 = dict(zip(subsets, [120.0, 10.0, 5.0, 3.0]))
    tree = lambda pick: [(("i",), True), (("i", "a"), pick == "a"), (("i", "b"), pick == "b"),
                         (("i", "a", "b"), True)]
    picks = lambda p: {1: ("i",), 2: ("i", p), 3: ("i", "a", "b")}
    res = {1: _result(rms1, tree("a"), picks("a")), 2: _result(rms2, tree("b"), picks("b"))}
    agg = aggregate(res)
    lv = {r["level"]: r for r in agg["levels"]}
    # the policy took a in seed 1 (4 m) and b in seed 2 (5 m): 4.5 m, below both fixed subsets
    assert lv[2]["policy_rms_m"] == pytest.approx(4.5)
    assert set(lv[2]["best"]) == {"i", "b"} and lv[2]["best_rms_m"] == pytest.approx(5.5)
    assert lv[2]["win"]
    k = {r["k"]: r for r in agg["budgets"]}
    assert k[2]["regret"] == pytest.approx(4.5 / 5.5)
    assert k[1]["regret"] == pytest.approx(1.0) and k[3]["regret"] == pytest.approx(1.0)
    c = agg["checks"]
    assert c["wins"] == 3 and c["median_regret"] == pytest.approx(1.0)
    assert c["lowest_rms_per_level"] == pytest.approx([110.0, 5.5, 2.5]) and c["lowest_rms_falls_with_level"]
    assert "seed" in format_aggregate(agg)

    # the same picks, but seed 2 also took a (10 m): the policy now loses level 2
    res[2] = _result(rms2, tree("a"), picks("a"))
    agg = aggregate(res)
    r2 = next(r for r in agg["levels"] if r["level"] == 2)
    assert r2["policy_rms_m"] == pytest.approx(7.0) and not r2["win"]
    assert next(r for r in agg["budgets"] if r["k"] == 2)["regret"] == pytest.approx(7.0 / 5.5)


def test_aggregate_ignores_subsets_a_seed_could_not_run():
    rms = {("i",): 10.0, ("i", "a"): 1.0}
    ok = _result(rms, [(("i",), True), (("i", "a"), True)], {1: ("i",), 2: ("i", "a")})
    bad = _result({("i",): 12.0, ("i", "a"): math.nan}, [(("i",), True), (("i", "a"), True)],
                  {1: ("i",), 2: ("i", "a")})
    agg = aggregate({1: ok, 2: bad})
    assert [r["k"] for r in agg["budgets"]] == [1]   # no 2-subset ran in every seed
    assert [r["level"] for r in agg["levels"]] == [1]
    with pytest.raises(ValueError):
        aggregate({})


def test_scenario2_aggregate_means_per_limit():
    from benchmarks.experiments.seeds import aggregate_scenario2, format_aggregate_scenario2

    def res(r8, r9, answered=True):
        ch = [{"t": 60.0, "kind": "online", "sensor": "rng", "reselected_at": 60.0 if answered else None}]
        return {"runs": [{"max_sensors": 8, "rms_m": r8, "changes": ch},
                         {"max_sensors": 9, "rms_m": r9, "changes": ch}]}

    agg = aggregate_scenario2({1: res(0.40, 0.44), 2: res(0.60, 0.50), 3: res(0.50, 0.45)})
    assert [r["mean_rms_m"] for r in agg["limits"]] == pytest.approx([0.50, 0.46333333])
    c = agg["checks"]
    assert c["mean_rms_falls_with_the_limit"] and c["seeds_where_it_falls"] == 2 and c["every_change_answered"]
    assert "2 of 3 seeds" in format_aggregate_scenario2(agg)
    assert not aggregate_scenario2({1: res(0.4, 0.3, answered=False)})["checks"]["every_change_answered"]


def test_run_over_seeds_runs_each_seed_in_its_folder_and_writes_the_aggregate(tmp_path):
    import json

    from benchmarks.experiments.seeds import run_over_seeds
    seen = []

    def one(folder, seed):
        seen.append((folder.name, seed))
        return {"v": seed}

    agg = run_over_seeds(tmp_path, [3, 5], one, lambda r: {"sum": sum(x["v"] for x in r.values())},
                         lambda a: f"sum {a['sum']}", "demo", echo=lambda *a: None)
    assert seen == [("seed_3", 3), ("seed_5", 5)] and agg == {"sum": 8}
    assert json.loads((tmp_path / "demo_seeds.json").read_text()) == {"sum": 8}
    assert (tmp_path / "demo_seeds.txt").read_text() == "sum 8\n"
    with pytest.raises(ValueError):
        run_over_seeds(tmp_path, [], one, dict, str, "demo")


def _features_summary(imu, none, sel, t_none, t_sel, n_busy=10, busy_ratio=0.4):
    """A features.run summary with only what features.aggregate reads."""
    return {"IMU alone": {"rms_m": imu}, "IMU + cameras, no selection": {"rms_m": none},
            "IMU + cameras, selection (cap 100)": {"rms_m": sel},
            "rms_ratio_selection_over_none": sel / none, "time_ratio_selection_over_none": t_sel / t_none,
            "isam_time_ratio_selection_over_none": 0.9 * t_sel / t_none,
            "updates_over_cap": n_busy, "time_ratio_over_cap_updates": busy_ratio}


def test_features_aggregate_means_the_per_seed_ratios():
    from benchmarks.experiments.features import aggregate as feat_aggregate, format_aggregate as feat_format
    # seed 1: 10 % worse, half the time; seed 2: 10 % better, 0.6 of the time
    res = {1: _features_summary(100.0, 2.0, 2.2, 0.4, 0.2), 2: _features_summary(50.0, 3.0, 2.7, 0.5, 0.3)}
    agg = feat_aggregate(res)
    assert agg["mean"]["rms_ratio"] == pytest.approx(1.0)
    assert agg["mean"]["time_ratio"] == pytest.approx(0.55)
    assert agg["mean"]["isam_time_ratio"] == pytest.approx(0.495)
    assert agg["mean"]["no_selection_rms_m"] == pytest.approx(2.5)
    assert agg["standard_error"]["rms_ratio"] == pytest.approx(0.1)     # std 0.1414 / sqrt(2)
    c = agg["checks"]
    assert c["rms_at_most_5_percent_higher"] and not c["time_ratio_at_most_half"]
    assert c["seeds_meeting_both"] == 0            # seed 1 is 10 % worse, seed 2 too slow
    text = feat_format(agg)
    assert "0.550" in text and "seeds meeting both: 0 of 2" in text


@pytest.mark.slow
def test_features_seed_results_are_reused_only_for_the_same_code_and_settings(tmp_path):
    import json

    from benchmarks.experiments import features
    from benchmarks.experiments.seeds import load_draw
    sc = load_draw("cameras", 5.0, 12)
    stored = {"fingerprint": features._fingerprint(sc, 100), "marker": 1}
    (tmp_path / "features.json").write_text(json.dumps(stored))
    assert features.run(5.0, 100, tmp_path, seed=12, reuse=True) == stored
    # another seed (or cap, or code) does not match: the runs are made and the file replaced
    fresh = features.run(5.0, 100, tmp_path, seed=13, reuse=True)
    assert fresh["seed"] == 13 and "marker" not in fresh
    assert json.loads((tmp_path / "features.json").read_text())["fingerprint"] == fresh["fingerprint"]
    assert features._fingerprint(sc, 100) != features._fingerprint(sc, 50)


def test_features_cli_rejects_bad_seed_lists():
    from typer.testing import CliRunner
    from benchmarks.experiments.cli import app
    for bad in (["--seeds", "1,x", "--out", "o"], ["--seeds", "1,1", "--out", "o"], ["--seeds", "3"],
                ["--scenario", "no_such_scenario", "--seeds", "3", "--out", "o"],
                ["--selection", "min_mature=abc"], ["--selection", "no_such_setting=1"],
                ["--selection", "min_mature"], ["--selection", "enabled=false"],
                ["--tracker", "no_such_setting=1"], ["--tracker", "tracks_moving=many"],
                ["--tracker", "tracks_moving=-5"], ["--tracker", "tracks_moving=.nan"]):
        r = CliRunner().invoke(app, ["features", *bad])
        assert r.exit_code == 2 and "Traceback" not in r.output, (bad, r.output)   # before any run


@pytest.mark.slow
def test_features_selection_and_tracker_settings_reach_the_runs(tmp_path):
    from benchmarks.experiments import features
    from benchmarks.experiments.seeds import load_draw
    s = features.run(4.0, 100, tmp_path, seed=12, selection={"min_mature": 20}, tracker={"tracks_moving": 30})
    assert s["front_camera_max_available"] <= 30      # the tracker setting: 90 features a frame by default
    assert s["selection_settings"] == {"min_mature": 20} and s["tracker_settings"] == {"tracks_moving": 30}
    sc = load_draw("cameras", 4.0, 12)
    assert features._fingerprint(sc, 100, {"min_mature": 20}) != features._fingerprint(sc, 100)
    sel = features._set_selection(sc, True, 100, {"min_mature": 20})
    cams = [x for x in sel.sensors if x.type == "camera"]
    assert cams and all(x.params["selection"]["min_mature"] == 20 for x in cams)


def test_parse_seeds():
    from benchmarks.experiments.seeds import parse_seeds
    assert parse_seeds("21, 22,23") == [21, 22, 23]
    for bad in ("1,x", "1,1", "", ","):
        with pytest.raises(ValueError):
            parse_seeds(bad)
