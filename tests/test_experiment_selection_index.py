"""`allsource experiment selection-index` on a tiny case: Scenario 1's IMU with
the lidar, the compass and the magnetometer (8 subsets), 12 s of route, an 8 s
window. With so few sensors more is clearly better: the lidar bounds the
position, the magnetometer fixes it, the compass the heading."""

import json
import math

import numpy as np
import pytest
from scipy.stats import spearmanr

from benchmarks.experiments import selection_index as si
from benchmarks.experiments.scenario1 import build_scenario1, full_runs_batch
from allsource.selection.config import SelectionConfig
from allsource.selection.select import select_sensors
from allsource.sim.scenario import simulate

IDS = ("imu", "lidar2d", "compass", "mag")


def _tiny():
    sc = build_scenario1(12.0, 5)
    sc.sensors = [s for s in sc.sensors if s.id in IDS]
    return sc


CFG = SelectionConfig(window_s=8.0, drift_requirement_mps=si.REQUIREMENT_MPS, executor="serial")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("selidx")
    return out, si.run_seed(out / "seed_5", _tiny(), CFG, echo=lambda *a: None)


def test_every_subset_with_the_imu_is_judged(study):
    _, r = study
    assert len(r["subsets"]) == 8 and all(x["sensors"][0] == "imu" for x in r["subsets"])
    assert all(x["error"] is None and math.isfinite(x["rms_m"]) for x in r["subsets"])
    rms = {frozenset(x["sensors"]): x["rms_m"] for x in r["subsets"]}
    # the IMU alone drifts metres in 12 s; with the lidar and the magnetometer it stays near 1 m
    assert rms[frozenset({"imu"})] > 5.0 and rms[frozenset(IDS)] < 1.5


def test_indices_are_the_selections_own(study):
    """The paper's sigma_min and the velocity index of the study are what
    `select_sensors` reports for the same subset on the same window."""
    _, r = study
    res = simulate(_tiny())
    fig = {frozenset(x["sensors"]): x for x in r["subsets"]}
    for index in ("sigma_min", "velocity", "velocity_3d"):
        sel = select_sensors(res.rig, res.measurements, CFG.model_copy(update={"index": index}), evaluate_all=True)
        for key, ev in sel.evals.items():
            assert ev.ok
            # the probe's own reading of the window end's covariance, rotated to the navigation frame
            want = 1.0 / fig[key]["vel_trace"] if index == "velocity_3d" else fig[key][index]
            assert want == pytest.approx(ev.index, rel=1e-7)


def test_spearman_sign_and_checks(study):
    _, r = study
    for name, x in r["indices"].items():
        assert -1.0 <= x["spearman"] <= 1.0, name
        t = x["tree"]["today"]
        assert t["n_levels"] == 4 and len(t["per_budget"]) == 4
        assert all(p["regret"] >= 1.0 - 1e-12 for p in t["per_budget"])
        assert t["per_budget"][-1]["regret"] == 1.0      # at k = 4 every method takes all sensors
        assert len(x["greedy"]["per_budget"]) == 4 and len(x["exhaustive"]["per_budget"]) == 4
    # more sensors clearly better: a larger velocity index, a lower RMS (measured -0.95)
    assert r["indices"]["velocity"]["spearman"] < -0.8
    assert r["indices"]["sigma_min"]["spearman"] < -0.8
    # the paper's ranking has no absolute tier: the magnetometer is not second there
    assert r["rankings"]["today"][:2] == ["imu", "mag"] and r["rankings"]["paper"][1] != "mag"


def test_aggregate_and_table(study):
    out, r = study
    agg = si.aggregate({5: r})
    assert agg["velocity"]["mean_spearman"] == r["indices"]["velocity"]["spearman"]
    assert agg["velocity"]["tree_today"]["levels_won"] == [r["indices"]["velocity"]["tree"]["today"]["levels_won"]]
    text = si.format_markdown({5: r}, agg)
    assert text.count("\n| {") == 8 and "| {IMU} |" in text and "picks per budget (velocity_3d index" in text
    assert json.loads((out / "seed_5" / "selection_index.json").read_text())["seed"] == 5


def test_full_runs_reused_from_another_folder(study, tmp_path):
    """A full-runs folder that listed the sensors in another order is reused,
    read only: the same rows, no run made again."""
    out, r = study
    src = out / "seed_5" / "full_runs"
    before = sorted(p.name for p in (src / "runs").iterdir())
    subsets = [tuple(reversed(x["sensors"])) for x in r["subsets"]]
    runs = full_runs_batch(_tiny(), subsets, tmp_path / "full_runs", 1, reuse=src)
    assert sorted(p.name for p in (src / "runs").iterdir()) == before
    rms = {frozenset(x["sensors"]): x["rms_m"] for x in r["subsets"]}
    assert {k: v.rms for k, v in runs.items()} == rms
    walls = sorted(json.loads(p.read_text())["run_wall_s"] for p in (src / "runs").glob("*/row.json"))
    assert sorted(json.loads(p.read_text())["run_wall_s"]
                  for p in (tmp_path / "full_runs" / "runs").glob("*/row.json")) == walls


def test_tables_from_the_caches_are_the_studys(study):
    """The seed's tables made again from its window figures and full-runs folder
    (read only, no replay) are the study's own."""
    out, r = study
    folder = out / "seed_5"
    window = json.loads((folder / "window.json").read_text())
    runs = si.cached_full_runs(folder / "full_runs", [w["sensors"] for w in window])
    again = si.seed_result(simulate(_tiny()), 5, window, runs, CFG, {})
    assert again["indices"] == r["indices"] and again["rankings"] == r["rankings"]
    with pytest.raises(ValueError, match="no full run of 1 subsets"):
        si.cached_full_runs(folder / "full_runs", [w["sensors"] for w in window] + [["imu", "cam_front"]])


def test_dead_reckoned_variance_by_hand():
    """IMU + Lidar2D on seed 33 (rounded): 376 m^2 of horizontal position
    variance 100 s ahead, 7.49 m/s, heading sd 0.99 deg (var 3.0e-4 rad^2).
    The heading adds (7.49 x 100)^2 x 3.0e-4 = 168.3003 m^2: 1 deg at 7.5 m/s
    is 13 m sideways after 100 s."""
    w = {"pos_cov_ahead_trace_xy": 376.0, "speed_mps": 7.49, "yaw_var": 3.0e-4}
    assert si.HORIZON_S == 100.0
    assert si.dead_reckoned_variance(w) == pytest.approx(544.3003, rel=1e-12)
    assert si.INDICES["dead_reckoning"][1](w, 120.0) == pytest.approx(1 / 544.3003, rel=1e-12)
    # no heading error: the position covariance ahead alone, as inv_pos_cov_ahead
    still = {**w, "yaw_var": 0.0}
    assert si.INDICES["dead_reckoning"][1](still, 120.0) == si.INDICES["inv_pos_cov_ahead"][1](still, 120.0)


def test_dead_reckoned_variance_in_3d():
    """The same, with the vertical: 376 m^2 horizontal and 2100 m^2 vertical ahead
    (a planar lidar sees no height) gives 2476 + 168.3003 m^2; window figures kept
    before the probe kept the vertical give no index (NaN), not a wrong one."""
    w = {"pos_cov_ahead_trace_xy": 376.0, "pos_cov_ahead_trace": 2476.0, "speed_mps": 7.49, "yaw_var": 3.0e-4}
    assert si.dead_reckoned_variance_3d(w) == pytest.approx(2644.3003, rel=1e-12)
    assert si.INDICES["dead_reckoning_3d"][1](w, 120.0) == pytest.approx(1 / 2644.3003, rel=1e-12)
    old = {k: v for k, v in w.items() if k != "pos_cov_ahead_trace"}
    assert math.isnan(si.INDICES["dead_reckoning_3d"][1](old, 120.0))
    assert math.isnan(si.INDICES["velocity_3d"][1](old, 120.0))


def test_tables_from_a_study_do_not_write_into_it(study):
    out, _ = study
    with pytest.raises(ValueError, match="read only"):
        si.tables_from_cache(out, [5], out)


def test_rank_one_fit_recovers_each_draws_correlation():
    """Draws whose rankings are the expected one plus noise of their own
    correlate as c_i c_j: the fit gives back each c_i."""
    c = np.array([0.95, 0.8, 0.6, 0.7, 0.9])
    R = np.outer(c, c)
    np.fill_diagonal(R, 1.0)
    assert si.rank_one_fit(R) == pytest.approx(c, abs=1e-6)


def test_expectation_study(study):
    """Three draws of the tiny case: the index that knew each subset's expected
    RMS (the other draws' geometric mean) is judged as the indices are. Where
    the other draws order the subsets as this one does, it is an oracle: every
    level won, regret 1 at every budget with no drift requirement in the way."""
    _, r = study
    rig = simulate(_tiny()).rig
    keys = [frozenset(x["sensors"]) for x in r["subsets"]]
    # more sensors, lower RMS, no two within the choice's 1 % tie
    base = {k: 10.0 / (1 + 2 * len(k)) * (1 + 0.03 * i) for i, k in enumerate(keys)}
    swap = {**base, keys[1]: base[keys[2]], keys[2]: base[keys[1]]}

    def draw(rms):
        return {"rankings": r["rankings"], "route_s": r["route_s"],
                "subsets": [{**x, "rms_m": rms[frozenset(x["sensors"])], "drift_mps": 0.0} for x in r["subsets"]]}
    per_seed = {1: draw(base), 2: draw({k: 2.0 * v for k, v in base.items()}), 3: draw(swap)}
    e = si.expectation_study(per_seed, {s: rig for s in per_seed}, CFG)
    R = np.array(e["between_draws"])
    assert np.diag(R) == pytest.approx(1.0) and R[0, 1] == pytest.approx(1.0) and R[0, 2] < 1.0
    # seed 1 from seeds 2 and 3: by hand
    loo = [-0.5 * (math.log(2 * base[k]) + math.log(swap[k])) for k in keys]
    assert e["per_seed"][1]["spearman"] == pytest.approx(
        spearmanr(loo, [base[k] for k in keys]).statistic, rel=1e-12)
    # seed 3 is judged by two draws of the base order, which it does not share
    assert -e["per_seed"][3]["spearman"] < 1.0
    t = e["per_seed"][1]["tree"]["today"]
    assert t["n_levels"] == 4 and [p["k"] for p in t["per_budget"]] == [1, 2, 3, 4]
    both = si.expectation_study({1: draw(base), 2: draw(base), 3: draw(base)}, {s: rig for s in (1, 2, 3)},
                                CFG.model_copy(update={"drift_requirement_mps": None}))
    for s in (1, 2, 3):
        t = both["per_seed"][s]["tree"]["today"]
        assert t["levels_won"] == t["n_levels"] and all(p["regret"] == 1.0 for p in t["per_budget"])
        # the expected RMS is then this draw's: each index is judged as on the draw itself
        for name in ("velocity_3d", "sigma_min"):
            x = si.INDICES[name][1]
            mine = [x(w, r["route_s"]) for w in r["subsets"]]
            assert both["per_seed"][s]["on_expected"][name]["spearman"] == pytest.approx(
                spearmanr(mine, [base[frozenset(w["sensors"])] for w in r["subsets"]]).statistic, rel=1e-12)
    assert si.expectation_study({1: draw(base), 2: draw(base)}, {1: rig, 2: rig}, CFG) is None


def test_adding_one_counts_by_hand():
    """Two sensors a and b beside the IMU. Adding a: 10 -> 5 and 4 -> 4.2 on
    seed 1 (one pair worse by over 2 %), 10 -> 6 and 4 -> 3.8 on seed 2 (none);
    on the geometric mean 4 -> sqrt(4.2 x 3.8) = 3.995: not worse."""
    k0, ka, kb, kab = (frozenset(x) for x in (("imu",), ("imu", "a"), ("imu", "b"), ("imu", "a", "b")))
    rms = {1: {k0: 10.0, ka: 5.0, kb: 4.0, kab: 4.2}, 2: {k0: 10.0, ka: 6.0, kb: 4.0, kab: 3.8}}
    a = si.adding_one(rms, [k0, ka, kb, kab], [1, 2])
    assert set(a) == {"a", "b"} and a["a"]["pairs"] == 2
    assert a["a"]["worse_per_seed"] == {1: 1, 2: 0} and a["a"]["worse_on_mean"] == 0
    assert a["a"]["mean_ratio_max"] == pytest.approx(math.sqrt(4.2 * 3.8) / 4.0, rel=1e-12)
    assert a["a"]["mean_ratio_median"] == pytest.approx(
        0.5 * (math.sqrt(0.5 * 0.6) + math.sqrt(4.2 * 3.8) / 4.0), rel=1e-12)
    # adding b: 10 -> 4 on both, 5 -> 4.2 and 6 -> 3.8: never worse
    assert a["b"]["worse_per_seed"] == {1: 0, 2: 0}
