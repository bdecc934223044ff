"""`allsource batch`: the plan and its errors, the runs' content keys, the
results table, fault tolerance (a failing run and one over its limit are
recorded, the batch goes on), a batch killed halfway resumes with only what
is missing, the executors agree to 1e-9 m, and the summary page in a real
headless Chromium."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.csv as pacsv
import pytest
import yaml
from typer.testing import CliRunner

from allsource.batch import PlanError, expand, parse_plan, plan_runs, run_batch
from allsource.batch.plan import Variant, apply_variant, set_dotted
from allsource.batch.table import COLUMNS, read_table
from allsource.cli import app
from allsource.trajectory_io import read_solutions_csv

runner = CliRunner()
SEEDS_X_SUBSETS = {"name": "demo 2 x 2", "settings": {"time_limit_s": 300},
                   "inputs": [{"scenario": "demo", "seeds": "1-2", "duration_s": 20}],
                   "variants": {"sensors": [["imu", "gps"], ["imu", "gps", "baro"]]}}


def _write(path, plan):
    path.write_text(yaml.safe_dump(plan))
    return path


def _positions(out, key):
    return read_solutions_csv(out / "runs" / key / "solutions.csv")[1]


@pytest.fixture(scope="module")
def small_batch(tmp_path_factory):
    """2 seeds x 2 sensor subsets of 20 s of the demo, one run after another."""
    d = tmp_path_factory.mktemp("batch")
    plan, specs = plan_runs(_write(d / "plan.yaml", SEEDS_X_SUBSETS))
    return d, specs, run_batch(specs, d / "serial", plan.name, workers=1, progress=False)


# ---------------------------------------------------------------- the plan
@pytest.mark.parametrize("change, words", [
    (lambda p: p.update(inputs=[]), "inputs: Tuple should have at least 1 item"),
    (lambda p: p["inputs"][0].update(seeds="1-x"), "is not a range"),
    (lambda p: p["inputs"][0].update(seeds=[3, 3]), "distinct"),
    (lambda p: p["inputs"][0].update(logs="*.parquet"), "exactly one of scenario, logs or dataset"),
    (lambda p: p["inputs"].append({"rig": "r.yaml"}), "exactly one of scenario, logs or dataset"),
    (lambda p: p["inputs"].append({"scenario": "demo", "seed": 3}), "seed: Extra inputs are not permitted"),
    (lambda p: p["variants"].update(overrides={"estimator.lag_s": 5}), "lag_s: Input should be a valid list"),
    (lambda p: p["variants"].update(overrides={"estimator.lag_s": []}), "a list of values, at least one"),
    (lambda p: p["settings"].update(time_limit_s=-1), "greater than 0"),
    (lambda p: p["settings"].update(outages=[{"sensor": "gps", "from_s": 5, "to_s": 2}]), "must come after"),
])
def test_bad_plans_say_what_is_wrong(change, words):
    p = json.loads(json.dumps(SEEDS_X_SUBSETS))
    change(p)
    with pytest.raises(PlanError, match="invalid plan") as e:
        parse_plan(p, "plan.yaml")
    assert words in str(e.value)


@pytest.mark.parametrize("variants, words", [
    ({"overrides": {"estimator.no_such_key": [1]}}, "no_such_key"),
    ({"overrides": {"estimator.lag_s": ["long"]}}, "estimator.lag_s"),
    ({"overrides": {"sensors.lidar.noise.sigma_m": [1.0]}}, "no sensor with id 'lidar'"),
    ({"overrides": {"sensors.gps.noise.sigma_h": [-2.0]}}, "sigma_h"),
    ({"sensors": [["imu", "laser"]]}, "unknown sensor ids ['laser']"),
])
def test_variants_are_checked_on_the_rig_before_any_run(tmp_path, variants, words):
    p = {**SEEDS_X_SUBSETS, "variants": variants}
    with pytest.raises(PlanError, match="variant .* on demo seed 1") as e:
        expand(parse_plan(p), tmp_path, "code")
    assert words in str(e.value)


def test_inputs_that_are_not_there(tmp_path):
    with pytest.raises(PlanError, match="matches no file"):
        expand(parse_plan({"inputs": [{"logs": "fleet/*.parquet"}]}), tmp_path, "code")
    with pytest.raises(PlanError, match="unknown data set 'kitti99'"):
        expand(parse_plan({"inputs": [{"dataset": "kitti99"}]}), tmp_path, "code")
    with pytest.raises(PlanError, match=r"no sensors \['sonar'\]"):
        expand(parse_plan({"inputs": [{"scenario": "demo", "sensors": ["imu", "sonar"]}]}), tmp_path, "code")
    r = runner.invoke(app, ["batch", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "plan file not found" in r.output and "Traceback" not in r.output


def test_runs_are_inputs_times_variants_with_content_keys(tmp_path):
    plan = parse_plan({**SEEDS_X_SUBSETS, "variants": {**SEEDS_X_SUBSETS["variants"],
                                                       "overrides": {"estimator.lag_s": [8.0, 12.0]}}})
    specs = expand(plan, tmp_path, "code")
    assert len(specs) == 2 * 2 * 2 and len({s.key for s in specs}) == 8
    assert [s.input.seed for s in specs[:4]] == [1] * 4
    assert specs[0].variant.label == "estimator.lag_s=8.0, imu+gps"
    # the same plan and code give the same keys; other code or another limit-free setting other keys
    assert [s.key for s in expand(plan, tmp_path, "code")] == [s.key for s in specs]
    assert not {s.key for s in expand(plan, tmp_path, "other code")} & {s.key for s in specs}
    longer = parse_plan({**SEEDS_X_SUBSETS, "settings": {"time_limit_s": 9}})
    assert {s.key for s in expand(longer, tmp_path, "code")} == {
        s.key for s in expand(parse_plan(SEEDS_X_SUBSETS), tmp_path, "code")}
    # a log's key is its content's: the same bytes elsewhere are the same run, other bytes another
    for name, text in (("a", b"one"), ("b", b"one"), ("c", b"two")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "m.parquet").write_bytes(text)
        (tmp_path / name / "rig.yaml").write_text("name: r\nsensors: []\n")
    logs = expand(parse_plan({"inputs": [{"logs": "*/m.parquet"}]}), tmp_path, "code")
    assert len(logs) == 2 and [s.input.label for s in logs] == ["a/m.parquet", "c/m.parquet"]


def test_dotted_overrides_and_sensor_subsets(small_batch):
    _, specs, _ = small_batch
    from allsource.sim.scenario import load_scenario, make_rig
    sc = load_scenario("demo")
    rig = make_rig(sc, sc.initial)
    v = Variant(overrides=(("estimator.lag_s", 7.5), ("sensors.gps.noise.sigma_h", 3.0)), sensors=("imu", "gps"))
    r = apply_variant(rig.model_copy(update={"sensors": [s.model_copy(update={"enabled": False})
                                                          for s in rig.sensors]}), v)
    assert r.estimator.lag_s == 7.5 and r.sensor("gps").noise["sigma_h"] == 3.0
    assert [s.id for s in r.sensors] == ["imu", "gps"] and all(s.enabled for s in r.sensors)
    assert rig.sensor("gps").noise["sigma_h"] == 2.0   # the input's rig is left as it was
    d = {"sensors": [{"id": "gps", "noise": {}}]}
    with pytest.raises(KeyError, match="no such section"):
        set_dotted(d, "estimator.integrity.updates", 3)


# ---------------------------------------------------------------- a batch
def test_results_table_and_run_folders(small_batch):
    d, specs, res = small_batch
    out = d / "serial"
    assert res.ran == [s.key for s in specs] and res.reused == [] and not res.failed
    rows = read_table(out / "results.parquet")
    assert list(rows[0]) == list(COLUMNS) and [r["run"] for r in rows] == [s.key for s in specs]
    csv = pacsv.read_csv(out / "results.csv").to_pylist()
    assert [r["run"] for r in csv] == [r["run"] for r in rows]
    for r in rows:
        pos = _positions(out, r["run"])
        assert r["status"] == "ok" and r["failure"] is None and r["health"] == "ok"
        assert r["n_updates"] == len(pos) == 20 and r["n_judged"] == 20
        # the demo's IMU + GPS (+ barometer) over 20 s: metre-level, consistent
        assert 0.2 < r["rms_m"] < 3.0 and 0.3 < r["nees_mean"] < 10.0
        assert all(0.8 <= r[f"coverage_{a}"] <= 1.0 for a in "enu")
        assert r["real_time_factor"] > 1 and r["update_cpu_p99_ms"] >= r["update_cpu_p50_ms"] > 0
        assert r["update_cpu_max_ms"] >= r["update_cpu_p99_ms"] and r["run_cpu_s"] > 0
        # the 10 s window's states: one a second, with the barometer or without (its 5 Hz
        # readings attach to the grid; a state each made 56)
        assert r["states_in_window"] == 12
        assert 0.2 < r["position_sigma_median_m"] < 5.0   # metre-level, like the error
        assert r["aligned_rms_m"] is None   # the truth is in the rig's frame
        assert (out / r["report"]).is_file()
    # the barometer's variant holds the barometer's readings, the other not
    rec = {s.variant.sensors: json.loads((out / "runs" / s.key / "run.json").read_text()) for s in specs[:2]}
    assert "baro" not in rec[("imu", "gps")]["per_sensor"] and rec[("imu", "gps", "baro")]["per_sensor"]["baro"]


def test_a_truth_in_another_frame_is_aligned_first():
    """A truth whose frame is not the rig's: the RMS after the SE(3) alignment
    `allsource eval` makes, without NEES or coverage (they need the rig's frame)."""
    import gtsam
    from allsource.batch.run import accuracy
    t = np.arange(0.0, 60.0)
    p = np.column_stack([10 * np.cos(t / 10), 10 * np.sin(t / 10), 0.1 * t])
    R = np.repeat(np.eye(3)[None], len(t), axis=0)
    # the estimate: the truth in a frame turned 30 deg and shifted 5 m, 0.1 m off along x
    T = gtsam.Pose3(gtsam.Rot3.Yaw(np.radians(30)), np.array([5.0, 0.0, 0.0]))
    est = np.array([T.transformFrom(pi) + [0.1, 0, 0] for pi in p])
    C = np.repeat(np.eye(3)[None], len(t), axis=0)
    same = accuracy(t, est, R, C, (t, p, R), same_frame=True)
    other = accuracy(t, est, R, C, (t, p, R), same_frame=False)
    assert same["rms_m"] > 4.0 and same["nees_mean"] > 16.0 and "aligned_rms_m" not in same
    assert other == {"aligned_rms_m": pytest.approx(0.0, abs=0.1)}
    # nothing inside the truth's span or the window: no figures
    assert accuracy(t + 100.0, est, R, C, (t, p, R)) == {}
    assert accuracy(t, est, R, C, (t, p, R), window=(70.0, 80.0)) == {}


def test_a_failing_run_and_one_over_its_limit_are_recorded(tmp_path):
    """One demo run that finishes, one stopped at its limit, one log that cannot be
    read: the batch completes, the table says which failed and why, exit 1."""
    r = runner.invoke(app, ["simulate", "demo", "--duration", 20, "--out", str(tmp_path / "bad")])
    assert r.exit_code == 0, r.output
    log = tmp_path / "bad" / "measurements.parquet"
    log.write_bytes(log.read_bytes()[:1000])   # cut short: not a Parquet file any more
    plan = _write(tmp_path / "plan.yaml", {
        "name": "faults", "settings": {"report": False},
        "inputs": [{"scenario": "demo", "seeds": 1, "duration_s": 20},
                   {"scenario": "demo", "seeds": 2, "duration_s": 60, "time_limit_s": 0.2},
                   {"logs": "bad/measurements.parquet"}]})
    r = runner.invoke(app, ["batch", str(plan), "--out", str(tmp_path / "out"), "--workers", "2"])
    assert r.exit_code == 1, r.output
    rows = read_table(tmp_path / "out" / "results.parquet")
    assert [x["status"] for x in rows] == ["ok", "timeout", "failed"]
    assert rows[0]["rms_m"] > 0 and rows[1]["rms_m"] is None and rows[2]["rms_m"] is None
    assert rows[1]["failure"].startswith("over its time limit of 0.2 s")
    assert rows[2]["failure"].startswith("LogFormatError:") and "not a Parquet measurement log" in rows[2]["failure"]
    assert "1 finished, 2 failed" in r.output
    # only the finished run is cached: a rerun retries the other two
    assert sorted(p.name for p in (tmp_path / "out" / "runs").iterdir()) == [rows[0]["run"]]


@pytest.mark.slow
def test_a_batch_killed_halfway_resumes_with_what_is_missing(tmp_path):
    plan = _write(tmp_path / "plan.yaml", {**SEEDS_X_SUBSETS, "settings": {"report": False}})
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "allsource.cli", "batch", str(plan), "--out", str(out),
                          "--workers", "1"], start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and p.poll() is None:
            if len([f for f in (out / "runs").glob("*/row.json")]) >= 2:
                break
            time.sleep(0.1)
        assert p.poll() is None, "the batch ended before it could be killed"
        os.killpg(p.pid, signal.SIGKILL)
    finally:
        p.wait()
    done = {f.parent.name for f in (out / "runs").glob("*/row.json")}
    assert 2 <= len(done) < 4 and not (out / "results.parquet").exists()
    _, specs = plan_runs(plan)
    res = run_batch(specs, out, workers=1, progress=False)
    assert set(res.reused) == done and set(res.ran) == {s.key for s in specs} - done
    assert [r["status"] for r in res.rows] == ["ok"] * 4
    assert not list((out / "runs").glob(".tmp-*"))   # the run the kill cut short left nothing behind


@pytest.mark.slow
def test_a_pool_of_two_gives_the_serial_positions(small_batch):
    d, specs, serial = small_batch
    pool = run_batch(specs, d / "pool", workers=2, progress=False)
    assert sorted(pool.ran) == sorted(s.key for s in specs) and pool.reused == []
    for s in specs:
        np.testing.assert_allclose(_positions(d / "pool", s.key), _positions(d / "serial", s.key), rtol=0, atol=1e-9)
    assert [r["rms_m"] for r in pool.rows] == [r["rms_m"] for r in serial.rows]


@pytest.mark.slow
def test_ray_local_gives_the_serial_positions(small_batch):
    pytest.importorskip("ray", reason="ray is not installed (pip install 'allsource[ray]')")
    import ray
    d, specs, serial = small_batch
    try:
        res = run_batch(specs[:2], d / "ray", ray="local", progress=False)
    finally:
        ray.shutdown()
    assert sorted(res.ran) == sorted(s.key for s in specs[:2]) and not res.failed
    for s in specs[:2]:
        np.testing.assert_allclose(_positions(d / "ray", s.key), _positions(d / "serial", s.key), rtol=0, atol=1e-9)


@pytest.mark.slow
def test_summary_in_headless_chromium(small_batch):
    from test_report import _chromium
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (pip install playwright)")
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium on this machine (Debian: apt-get install chromium; or set ALLSOURCE_CHROMIUM)")
    d, specs, res = small_batch
    page_path = (d / "serial" / "summary.html").resolve()
    errors = []
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox", "--disable-gpu", "--no-first-run",
                                                               "--disable-background-networking"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(page_path.as_uri())
            assert json.loads(page.locator("body").get_attribute("data-figures")) == ["cost", "nees"]
            page.wait_for_function("document.querySelectorAll('.js-plotly-plot .main-svg').length >= 2",
                                   timeout=30000)
            cost = page.evaluate("() => document.getElementById('fig-cost')._fullData.map("
                                 "t => [t.name, Array.from(t.y)])")
            points = page.locator("[data-summary-figure] path.point").count()
            order = lambda: page.evaluate(  # noqa: E731
                "() => Array.from(document.querySelectorAll('table.runs tbody tr')).map(r => r.dataset.run)")
            before = order()
            page.locator("table.runs th", has_text="RMS m").click()
            up = order()
            page.locator("table.runs th", has_text="RMS m").click()
            down = order()
            links = page.evaluate("() => Array.from(document.querySelectorAll('table.runs a')).map(a => a.href)")
            # a run's own report, its plotly.js shared from the batch folder
            page.goto(links[0])
            page.wait_for_function("document.querySelectorAll('.js-plotly-plot .main-svg').length >= 5",
                                   timeout=30000)
        finally:
            browser.close()
    assert errors == []
    rms = {r["run"]: r["rms_m"] for r in res.rows}
    assert before == [s.key for s in specs]
    assert up == sorted(rms, key=rms.get) and down == up[::-1]
    # one trace per variant, each with its runs' RMS; every point drawn
    by_variant = {}
    for r in res.rows:
        by_variant.setdefault(r["variant"], []).append(r["rms_m"])
    assert {name: ys for name, ys in cost} == by_variant and points >= len(res.rows)
    assert len(links) == 4 and all(link.endswith("/report.html") for link in links)


def test_the_experiments_full_runs_through_batch_are_full_runs(tmp_path):
    """Scenario 1's oracle and tree nodes go through `batch`: its figures are those of
    selection.replay.full_run (full history, the subset alone), here on 20 s of the demo."""
    from allsource.evaluation.metrics import Reference
    from allsource.selection.replay import full_runs
    from allsource.sim.scenario import load_scenario, simulate
    from benchmarks.experiments.scenario1 import full_runs_batch
    sc = load_scenario("demo")
    sc = sc.model_copy(update={"seed": 4, "route": sc.route.model_copy(update={"duration_s": 20.0})})
    subsets = [("imu", "gps"), ("imu", "gps", "odom")]
    res = simulate(sc)
    old = full_runs(res.rig, res.measurements, subsets, Reference.from_truth(res.truth), workers=1)
    new = full_runs_batch(sc, subsets, tmp_path / "runs", workers=1)
    for o in old:
        n = new[frozenset(o.sensors)]
        assert n.error is None and n.stats.n == o.stats.n == 20
        assert (n.rms, n.stats.median_m, n.stats.p90_m, n.stats.max_m) == (
            o.rms, o.stats.median_m, o.stats.p90_m, o.stats.max_m)
    assert 0.1 < old[1].rms < old[0].rms < 3.0   # the odometer helps; metre level


def _crash_on_seed_2(spec, runs_dir):
    """A worker that dies in its run (as in a crash inside GTSAM), for seed 2 only."""
    from allsource.batch.run import run_one
    if spec.input.seed == 2:
        os._exit(11)
    return run_one(spec, runs_dir)


def test_a_run_that_kills_its_worker_fails_alone(tmp_path, monkeypatch):
    """Seeds 1-3 on a pool of 2, seed 2's worker dies: the pool breaks, seed 2 is
    recorded as failed, the runs beside it and after it finish."""
    from allsource.batch import executors
    monkeypatch.setattr(executors, "run_one", _crash_on_seed_2)
    plan = parse_plan({"inputs": [{"scenario": "demo", "seeds": "1-3", "duration_s": 10}],
                       "variants": {"sensors": [["imu", "gps"]]}, "settings": {"report": False}})
    res = run_batch(expand(plan, tmp_path, "code"), tmp_path / "out", workers=2, progress=False)
    assert [r["status"] for r in res.rows] == ["ok", "failed", "ok"]
    assert res.rows[1]["failure"].startswith("its worker process died during the run")
    assert res.rows[0]["rms_m"] > 0 and res.rows[2]["rms_m"] > 0
    assert not list((tmp_path / "out" / "runs").glob(".running-*"))


def test_ray_asked_for_without_ray_is_one_clear_error(tmp_path, monkeypatch):
    plan = _write(tmp_path / "plan.yaml", {"inputs": [{"scenario": "demo", "duration_s": 5}]})
    monkeypatch.setitem(sys.modules, "ray", None)   # import ray: ImportError, as where it is not installed
    r = runner.invoke(app, ["batch", str(plan), "--out", str(tmp_path / "o"), "--ray", "local"])
    assert r.exit_code == 2 and "pip install 'allsource[ray]'" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["batch", str(plan), "--out", str(tmp_path / "o"), "--ray", "local", "--workers", "2"])
    assert r.exit_code == 2 and "--workers or --ray, not both" in r.output
