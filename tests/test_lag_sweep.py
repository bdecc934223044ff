"""`allsource bench --sweep lag` (benchmarks/lag_sweep.py): one batch of a run per
lag, the refused ones with their reason, the figures those of the readings run
at that lag, the cache reused without timing it again, and the rule's pick (no
timing assertions)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from allsource.batch.table import read_table
from benchmarks import lag_sweep
from benchmarks.cli import app

runner = CliRunner()


def _entry(lag, rms, sigma, p50, failed=0):
    return {"lag_s": lag, "refused": None, "online_rms_m": rms, "position_sigma_m_median": sigma,
            "failed_updates": failed, "update_cpu_ms_scaled": {"p50": p50, "p99": 3 * p50}, "run_cpu_s_scaled": lag}


def test_parse_lags():
    assert lag_sweep.parse_lags(None) == [2.0, 5.0, 10.0, 20.0, 30.0]
    assert lag_sweep.parse_lags("10, 2,5,2") == [2.0, 5.0, 10.0]
    for bad in ("2,x", "0,5", "-1", ",", "nan"):
        with pytest.raises(ValueError, match="--lags"):
            lag_sweep.parse_lags(bad)


def test_rule_picks_the_shortest_lag_within_two_percent_of_the_longest():
    refused = {"lag_s": 1.0, "refused": "too short"}
    entries = [refused, _entry(2.0, 1.100, 1.0, 1.0), _entry(5.0, 1.019, 1.0, 2.0), _entry(10.0, 1.0, 1.0, 4.0)]
    rec = lag_sweep.recommend(entries, with_truth=True)
    # 1.100 is 10 % above the longest lag's RMS, 1.019 within 2 %
    assert rec["lag_s"] == 5.0 and rec["longest_lag_s"] == 10.0 and rec["criterion"] == "online_rms_m"
    assert rec["cost_ratio"] == pytest.approx(0.5) and rec["value_ratio"] == pytest.approx(1.019)
    assert rec["cost_ratio_p99"] == pytest.approx(0.5) and rec["run_cpu_ratio"] == pytest.approx(0.5)
    assert "2 %" in rec["rule"] and "RMS" in rec["rule"]
    # a lag with a failed update is no candidate, and the longest lag is the longest that ran cleanly
    entries[2]["failed_updates"] = 1
    assert lag_sweep.recommend(entries, with_truth=True)["lag_s"] == 10.0
    entries[3]["failed_updates"] = 2
    rec = lag_sweep.recommend(entries, with_truth=True)
    assert rec["lag_s"] == 2.0 and rec["longest_lag_s"] == 2.0 and rec["cost_ratio"] == 1.0
    # without a truth the spread decides: 1.03 is 3 % above 1.0
    spread = [_entry(2.0, None, 1.03, 1.0), _entry(5.0, None, 1.01, 2.0), _entry(10.0, None, 1.0, 4.0)]
    rec = lag_sweep.recommend(spread, with_truth=False)
    assert rec["lag_s"] == 5.0 and rec["criterion"] == "position_sigma_m_median" and "no truth" in rec["rule"]
    rec = lag_sweep.recommend([refused], with_truth=True)
    assert rec["lag_s"] is None and "no lag ran" in rec["reason"]


def _with_lag(rig, lag_s):
    return rig.model_copy(update={"estimator": rig.estimator.model_copy(update={"lag_s": lag_s})})


def test_sweep_on_a_short_demo_is_one_batch_with_the_figures_of_each_lag(tmp_path):
    from allsource.evaluation.metrics import Reference, error_stats
    from allsource.runner import run
    from allsource.sim.scenario import simulate
    from benchmarks.bench import _scenario
    inp, source = lag_sweep.scenario_input("demo", duration_s=30.0)
    rep = lag_sweep.run_sweep(inp, [10.0, 1.0, 2.0], tmp_path / "b", source)
    assert [e["lag_s"] for e in rep["lags"]] == [1.0, 2.0, 10.0] and rep["truth"] is True
    short, two, ten = rep["lags"]
    # the demo has no latency, 1 s states and 1 Hz output: it needs 2 s
    assert "too short" in short["refused"] and "= 2 s" in short["refused"] and "update_cpu_ms" not in short
    for e in (two, ten):
        assert e["refused"] is None and e["failed_updates"] == 0 and e["health"] == "ok"
        assert np.isfinite(e["online_rms_m"]) and 0.2 < e["online_rms_m"] < 3.0, e
        assert np.isfinite(e["online_nees"]) and len(e["coverage_3sigma"]) == 3
        assert e["updates"] >= 29 and e["timed_in_this_sweep"] and e["run_cpu_s"] > 0
        assert e["update_cpu_ms"]["p50"] <= e["update_cpu_ms"]["p99"] <= e["update_cpu_ms"]["max"]
        assert e["update_cpu_ms_scaled"]["p50"] > 0 and e["run_cpu_s_scaled"] > 0
    assert len(rep["anchor_ms"]) == 2 and min(rep["anchor_ms"]) > 0
    # the figures are those of the same readings run at that lag (the sweep's loop before the batch)
    sim = simulate(_scenario("demo", 30.0, None))
    for e in (two, ten):
        res = run(_with_lag(sim.rig, e["lag_s"]), sim.measurements, smoother="fixed_lag")
        t, p, R, C = res.online()
        st = error_stats(t, p, Reference.from_truth(sim.truth), R, C)
        assert e["online_rms_m"] == pytest.approx(st.rms_m, abs=1e-12)
        assert e["online_nees"] == pytest.approx(st.nees_mean, rel=1e-12)
        assert e["states_in_window"] == len(res.estimator.timeline) and e["updates"] == len(res.solutions)
    # a longer window holds more states; the longest lag agrees with itself
    assert ten["states_in_window"] > two["states_in_window"]
    assert ten["online_difference_to_longest_m"]["rms"] == 0.0 and two["online_difference_to_longest_m"]["n"] >= 29
    rec = rep["recommendation"]
    want = 2.0 if two["online_rms_m"] <= 1.02 * ten["online_rms_m"] else 10.0
    assert rec["lag_s"] == want and rec["longest_lag_s"] == 10.0
    assert rec["cost_ratio"] == pytest.approx(two["update_cpu_ms_scaled"]["p50"] / ten["update_cpu_ms_scaled"]["p50"]
                                              if want == 2.0 else 1.0)
    text = lag_sweep.table(rep)
    assert "refused" in text and f"suggested lag {want:g} s" in text
    # the batch: a row per lag in its table (the refused one failed with the estimator's reason), a summary
    rows = read_table(tmp_path / "b" / "results.parquet")
    assert [json.loads(r["overrides"]) for r in rows] == [{"estimator.lag_s": x} for x in (1.0, 2.0, 10.0)]
    assert [r["status"] for r in rows] == ["failed", "ok", "ok"] and "too short" in rows[0]["failure"]
    assert [r["rms_m"] for r in rows[1:]] == [two["online_rms_m"], ten["online_rms_m"]]
    assert (tmp_path / "b" / "summary.html").is_file() and rep["batch"]["ran"] == 3
    # again: the runs come from the cache with the same figures, and without scaled costs (another process's)
    again = lag_sweep.run_sweep(inp, [1.0, 2.0, 10.0], tmp_path / "b", source)
    assert again["batch"]["from_cache"] == 2 and again["batch"]["ran"] == 1   # a failed run is tried again
    for a, b in zip(again["lags"][1:], rep["lags"][1:]):
        assert a["online_rms_m"] == b["online_rms_m"] and a["update_cpu_ms"] == b["update_cpu_ms"]
        assert not a["timed_in_this_sweep"] and a["update_cpu_ms_scaled"] == {} and a["run_cpu_s_scaled"] is None
    assert again["recommendation"]["lag_s"] == want and again["recommendation"]["cost_ratio"] is None
    assert "from the batch's cache" in lag_sweep.table(again)


@pytest.mark.slow
def test_sweep_of_a_rig_and_log_with_and_without_truth(tmp_path):
    from allsource.sim.scenario import simulate
    from allsource.trajectory_io import write_truth_meta
    from benchmarks.bench import _scenario
    sim = simulate(_scenario("demo", 20.0, None), ["imu", "gps"])
    paths = sim.write(tmp_path / "sim")
    args = ["--sweep", "lag", "--lags", "2,10", "--rig", str(paths["rig"]), "--log", str(paths["log"])]
    r = runner.invoke(app, [*args, "--truth", str(paths["truth"]), "--out", str(tmp_path / "t.json")])
    assert r.exit_code == 0, r.output
    with_truth = json.loads((tmp_path / "t.json").read_text())
    assert (tmp_path / "t.batch" / "summary.html").is_file()
    # the files give the figures of the same readings simulated in the batch
    inp, source = lag_sweep.scenario_input("demo", ["imu", "gps"], 20.0)
    direct = lag_sweep.run_sweep(inp, [2.0, 10.0], tmp_path / "direct", source)
    for a, b in zip(with_truth["lags"], direct["lags"]):
        assert a["online_rms_m"] == pytest.approx(b["online_rms_m"], abs=1e-6)
        assert a["online_nees"] == pytest.approx(b["online_nees"], rel=1e-6)
    assert with_truth["source"]["truth"] == str(paths["truth"]) and with_truth["truth"] is True
    r = runner.invoke(app, [*args, "--out", str(tmp_path / "n.json")])
    assert r.exit_code == 0, r.output
    bare = json.loads((tmp_path / "n.json").read_text())
    assert bare["truth"] is False and "no truth given" in bare["notes"]
    assert all("online_rms_m" not in e and e["position_sigma_m_median"] > 0 for e in bare["lags"])
    assert bare["recommendation"]["criterion"] == "position_sigma_m_median"
    # a truth whose truth.json says another frame: the RMS after an SE(3) alignment, no NEES
    # (the frame is part of the runs' content key: the same-frame runs are not reused)
    write_truth_meta(paths["truth"], "another", False)
    r = runner.invoke(app, [*args, "--truth", str(paths["truth"]), "--out", str(tmp_path / "t.json")])
    assert r.exit_code == 0, r.output
    other = json.loads((tmp_path / "t.json").read_text())
    assert other["batch"]["from_cache"] == 0
    for a, b in zip(other["lags"], with_truth["lags"]):
        assert "se3" in a["rms_after"] and "online_nees" not in a
        assert a["online_rms_m"] <= b["online_rms_m"] + 1e-9   # the best-fitting frame errs no more


def test_sweep_options_refused_with_a_reason(tmp_path):
    out = str(tmp_path / "x.json")
    for args, msg in ((["--sweep", "speed"], "only 'lag'"),
                      (["--sweep", "lag", "--rig", "r.yaml"], "go together"),
                      (["--sweep", "lag", "--truth", "t.tum"], "goes with --rig"),
                      (["--sweep", "lag", "--lags", "2,a"], "--lags"),
                      (["--sweep", "lag", "--rig", "r.yaml", "--log", "l.csv", "--seed", "3"], "go with --scenario"),
                      (["--sweep", "lag", "--rig", str(tmp_path / "none.yaml"), "--log", "none.csv"], "none.yaml")):
        r = runner.invoke(app, [*args, "--out", out])
        assert r.exit_code == 2 and msg in r.output, (args, r.output)
