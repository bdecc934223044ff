"""benchmarks/compare.py: the before-and-after checks on synthetic solutions,
and one comparison of this checkout with itself."""

import subprocess

import numpy as np
import pytest

from benchmarks.compare import (COST_LIMIT, ROOT, compare, compare_online, cost_ratio, evaluate,
                                online_passes, trajectory_difference)


def _solutions(n=50, seed=3):
    rng = np.random.default_rng(seed)
    t = np.arange(1.0, n + 1.0)
    return {"t_update": t + 0.01, "t": t, "p": rng.normal(0, 100, (n, 3)),
            "cov": np.tile(np.eye(3), (n, 1, 1)) * rng.uniform(0.1, 2, (n, 1, 1))}


def _moved(sol, i, dp):
    p = np.array(sol["p"])
    p[i, 2] += dp
    return dict(sol, p=p)


def test_identical_solutions_pass():
    a = _solutions()
    c = compare_online(a, {k: np.array(v) for k, v in a.items()})
    assert c == {"updates": [50, 50], "same_times": True, "max_dp_m": 0.0, "max_dcov_m2": 0.0}
    assert online_passes(c)


def test_a_position_2e_9_m_off_fails():
    a = _solutions()
    c = compare_online(a, _moved(a, 17, 2e-9))
    assert c["same_times"] and c["max_dp_m"] == pytest.approx(2e-9, rel=0.05)   # at |p| ~ 100 m
    assert not online_passes(c)
    assert online_passes(compare_online(a, _moved(a, 17, 5e-10)))


def test_other_update_times_or_counts_fail():
    a = _solutions()
    shifted = dict(a, t_update=a["t_update"] + np.r_[np.zeros(49), 1e-6])
    assert not online_passes(compare_online(a, shifted))
    short = {k: v[:-1] for k, v in a.items()}
    c = compare_online(a, short)
    assert c["updates"] == [50, 49] and not c["same_times"] and c["max_dp_m"] == float("inf")


def test_trajectory_difference_matches_states_by_time():
    a = {"t": [0.0, 1.0, 2.0], "p": [[0, 0, 0], [1, 0, 0], [2, 0, 0]]}
    b = {"t": [2.0, 0.0, 1.0 + 1e-8], "p": [[2, 0, 3e-7], [0, 0, 0], [1, 0, 0]]}
    d = trajectory_difference(a, b)
    assert d["same_states"] and d["max_dp_m"] == pytest.approx(3e-7)
    d = trajectory_difference(a, {"t": [0.0, 1.0], "p": [[0, 0, 0], [1, 0, 0]]})
    assert not d["same_states"] and d["states"] == [3, 2] and d["max_dp_m"] == 0.0


def test_cost_ratio_is_of_the_medians_over_rounds():
    base = [{"p50": 10.0, "p99": 20.0, "anchor": 0.5}, {"p50": 30.0, "p99": 25.0, "anchor": 0.5},
            {"p50": 12.0, "p99": 22.0, "anchor": 0.5}]
    head = [{"p50": 12.6, "p99": 23.1, "anchor": 0.6}, {"p50": 11.0, "p99": 24.2, "anchor": 0.5},
            {"p50": 13.0, "p99": 22.0, "anchor": 0.5}]
    r = cost_ratio(base, head)
    assert r["p50_ratio"] == pytest.approx(12.6 / 12.0)   # one slow base round moves nothing
    assert r["p99_ratio"] == pytest.approx(23.1 / 22.0)
    assert r["p50_ratio_anchored"] == pytest.approx(22.0 / 24.0)   # medians of 21, 22, 26 and 20, 60, 24
    assert r["base_p50_ms"] == [10.0, 30.0, 12.0] and r["p50_ratio"] <= COST_LIMIT


def _worker_outputs(cpu_ms, dp_delayed=0.0, violating=0):
    """What one tree's workers return (compare_worker.py), made up."""
    sol = {k: np.asarray(v).tolist() for k, v in _solutions().items()}
    anchor = {"anchor_module": "anchor", "anchor_before_ms": 0.5, "anchor_after_ms": 0.5}
    online = [dict(anchor, workloads={"demo": dict(sol, cpu_s=[1e-3 * ms] * 50)}) for ms in cpu_ms]
    traj = {"t": [0.0, 1.0], "p": [[0.0, 0, 0], [1.0, 0, 0]]}
    late = {"t": [0.0, 1.0], "p": [[0.0, 0, 0], [1.0, 0, dp_delayed]]}
    checks = dict(anchor, delayed={"sensors": ["imu", "gps"], "max_latency_s": 2.0,
                                   "in_order": dict(traj, rejections=0), "delayed": dict(late, rejections=0)},
                  contract={"module": "contract", "streams": 10, "junk_readings": 40,
                            "violating_streams": violating, "examples": [], "wall_s": 1.0})
    return {"online": online, "checks": checks}


def _verdicts(res):
    return {c["check"]: c["pass"] for c in res["checks"]}


def test_evaluate_passes_only_when_every_check_does():
    res = evaluate({"base": _worker_outputs([5.0, 6.0]), "head": _worker_outputs([5.1, 6.2])}, 10)
    assert res["pass"] and res["online"]["demo"]["max_dp_m"] == 0.0
    assert res["cost"]["demo"]["p50_ratio"] == pytest.approx(5.65 / 5.5)
    assert len(res["checks"]) == 6 and res["anchor_range_ms"] == [0.5, 0.5]
    res = evaluate({"base": _worker_outputs([5.0, 6.0]),
                    "head": _worker_outputs([5.8, 6.0], dp_delayed=2e-6, violating=1)}, 10)
    assert not res["pass"]
    assert _verdicts(res) == {"demo: online positions": True, "demo: per-update CPU p50, head / base": False,
                              "base: in-order against delayed": True, "base: contract, violating streams": True,
                              "head: in-order against delayed": False, "head: contract, violating streams": False}


@pytest.mark.slow
def test_this_checkout_against_itself():
    """HEAD against itself (two checkouts) on 20 s of both routes: the same code
    gives the very same solutions, and every check but the (timing) cost one passes.
    (Over the whole of Scenario 1, two processes of the same code were seen to
    differ by 6e-11 m from t = 91 s on: this is exact only on a short run.)"""
    res = compare("HEAD", "HEAD", rounds=1, duration_s=20.0, contract_n=5)
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout
    assert res["base"]["commit"] == res["head"]["commit"] == head.strip()
    for name in ("demo", "scenario1"):
        c = res["online"][name]
        assert c["same_times"] and c["updates"][0] >= 19 and c["max_dp_m"] == 0.0 and c["max_dcov_m2"] == 0.0
    assert {k: v for k, v in _verdicts(res).items() if "CPU" not in k} == {
        "demo: online positions": True, "scenario1: online positions": True,
        "base: in-order against delayed": True, "base: contract, violating streams": True,
        "head: in-order against delayed": True, "head: contract, violating streams": True}
    assert res["delayed"]["base"]["max_dp_m"] == res["delayed"]["head"]["max_dp_m"] <= 1e-6
    assert res["contract"]["head"]["streams"] == 5
    worktrees = subprocess.run(["git", "-C", str(ROOT), "worktree", "list"], capture_output=True, text=True).stdout
    assert "allsource-compare-" not in worktrees   # the temporary checkout is gone
