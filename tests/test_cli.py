"""The command line, end to end on short runs."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from allsource.cli import app

runner = CliRunner()


@pytest.mark.slow
def test_simulate_run_eval(tmp_path):
    r = runner.invoke(app, ["simulate", "demo", "--out", str(tmp_path / "sim"), "--duration", "40",
                            "--sensors", "imu,gps,baro"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "sim" / "measurements.parquet").exists()
    r = runner.invoke(app, ["run", str(tmp_path / "sim" / "rig.yaml"), str(tmp_path / "sim" / "measurements.parquet"),
                            "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    est = np.loadtxt(tmp_path / "run" / "estimate.tum")
    # a state a second (41 over 40 s): the 5 Hz barometer attaches to the grid
    assert est.shape[1] == 8 and len(est) == 41
    r = runner.invoke(app, ["eval", str(tmp_path / "run" / "solutions.txt"), str(tmp_path / "sim" / "truth.tum"),
                            "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    assert "RMS" in r.output and (tmp_path / "run" / "position_error.png").exists()
    # the files the CLI wrote give the figure it printed: measured 1.33 m RMS, 100 % 3-sigma cover
    from allsource.evaluation.metrics import Reference, error_stats
    from allsource.trajectory_io import read_solutions, read_tum
    t, p, R, C = read_solutions(tmp_path / "run" / "solutions.txt")
    st = error_stats(t, p, Reference(*read_tum(tmp_path / "sim" / "truth.tum")), R, C)
    assert st.n == 40 and st.rms_m < 2.0, st
    assert f"{st.rms_m:.2f}" in r.output


def test_bad_inputs_give_clear_errors(tmp_path):
    bad = tmp_path / "rig.yaml"
    bad.write_text("sensors:\n  - {id: g, type: gps, rate_hz: -1}\n")
    log = tmp_path / "log.csv"
    log.write_text("sensor_id,t_valid,t_arrival,value\ng,1,1,0 0 0\n")
    r = runner.invoke(app, ["run", str(bad), str(log)])
    assert r.exit_code == 2 and "sensors.0 (g).rate_hz" in r.output
    r = runner.invoke(app, ["simulate", "no_such_scenario", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "no scenario" in r.output


@pytest.mark.slow
def test_bench_tiny(tmp_path):
    out = tmp_path / "bench.json"
    r = runner.invoke(app, ["bench", "--out", str(out), "--duration", "20", "--sensors", "imu,gps"])
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    assert set(rep["runs"]) == {"fixed_lag", "full"}
    for run in rep["runs"].values():
        for k in ["update_cpu_ms", "update_wall_ms", "real_time_factor", "rss_mb", "callbacks_per_update",
                  "replay_ratio"]:
            assert k in run
        assert set(run["update_cpu_ms"]) >= {"p50", "p90", "p99", "max"}
        assert run["replay_ratio"] > 1.0   # our run includes the bare backend's work
        assert run["updates"] >= 19 and run["rss_mb"][-1][1] > 50
        assert run["callbacks_per_update"]["max"] == 0   # IMU + GPS: GTSAM's own factors only
        assert run["online_rms_m"] < 3.0
    # the delayed run agrees with the in-order one (fixed lag; measured 0.0 m for IMU + GPS)
    assert rep["delayed"]["smoother"] == "fixed_lag"
    assert rep["delayed"]["max_trajectory_difference_m"] < 1e-6


def test_bench_of_a_few_seconds(tmp_path):
    """The bench end to end on 5 s of IMU + GPS, fixed lag only: every update timed and
    replayed, the machine's anchor taken (the figures belong to the bench, not here)."""
    out = tmp_path / "bench.json"
    r = runner.invoke(app, ["bench", "--out", str(out), "--duration", "5", "--sensors", "imu,gps",
                            "--smoother", "fixed", "--no-delayed"])
    assert r.exit_code == 0, r.output
    assert r.stdout.strip().splitlines() == [f"wrote {out}"]     # quiet on stdout: the runs' progress on stderr
    rep = json.loads(out.read_text())
    r = runner.invoke(app, ["bench", "--out", str(tmp_path / "again.json"), "--duration", "5", "--sensors", "imu,gps",
                            "--smoother", "fixed", "--no-delayed", "--print"])
    assert r.exit_code == 0 and json.loads(r.stdout)["runs"]["fixed_lag"]["updates"] == 5, r.stdout   # JSON alone
    assert set(rep["runs"]) == {"fixed_lag"} and "delayed" not in rep and rep["machine"]["anchor_before"]
    run = rep["runs"]["fixed_lag"]
    assert run["updates"] == 5 and run["failed_updates"] == 0 and run["rejections"] == 0
    assert 0 < run["update_cpu_ms"]["p50"] <= run["update_cpu_ms"]["max"] and run["replay_ratio"] > 1.0


def test_scenario1_seeds_option_rejects_bad_lists(tmp_path):
    from benchmarks.experiments.cli import app as experiments
    for bad, why in (("21,x", "integers"), ("", "distinct")):
        r = runner.invoke(experiments, ["scenario1", "--seeds", bad, "--out", str(tmp_path)])
        assert r.exit_code == 2 and why in r.output, r.output
    r = runner.invoke(experiments, ["scenario1", "--seeds", "1,2", "--seed", "3", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "--seed" in r.output
    # `allsource experiment` runs it in the checkout: the arguments, output and exit code pass through
    r = runner.invoke(app, ["experiment", "scenario1", "--seeds", "21,21", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "distinct" in r.output, r.output


@pytest.mark.slow
def test_bench_overhead_against_the_hand_written_loop(tmp_path):
    """On the demo's five sensors the bench runs bench_raw.py's hand-written GTSAM loop too.
    It builds the same graph (same factor types and window, the barometer on the nearest 1 Hz
    state), so it gives the same answer: measured 60 s, online RMS 1.180 m (estimator) and
    1.155 m (loop: it solves a state once the IMU reaches it, the estimator 0.1 s later, when
    no sample can fill a hole any more)."""
    out = tmp_path / "bench.json"
    r = runner.invoke(app, ["bench", "--out", str(out), "--duration", "60", "--smoother", "fixed", "--no-delayed"])
    assert r.exit_code == 0, r.output
    ov = json.loads(out.read_text())["overhead"]
    assert ov["raw_cpu_s"] > 0 and ov["estimator_cpu_s"] > 0 and ov["whole_run_ratio"] > 0
    assert abs(ov["estimator_rms_m"] - ov["raw_rms_m"]) < 0.05 * ov["raw_rms_m"], ov


@pytest.mark.slow
def test_bench_overhead_of_imu_and_gps_alone(tmp_path):
    """`--sensors imu,gps` gets the overhead against the loop too, which then builds IMU +
    GPS only: measured 60 s, online RMS 1.618 m (estimator) and 1.615 m (loop)."""
    out = tmp_path / "bench.json"
    r = runner.invoke(app, ["bench", "--out", str(out), "--duration", "60", "--sensors", "imu,gps",
                            "--smoother", "fixed", "--no-delayed"])
    assert r.exit_code == 0, r.output
    rep = json.loads(out.read_text())
    ov = rep["overhead"]
    assert rep["sensors"] == ["imu", "gps"] and ov["raw_cpu_s"] > 0 and ov["estimator_cpu_s"] > 0
    assert abs(ov["estimator_rms_m"] - ov["raw_rms_m"]) < 0.05 * ov["raw_rms_m"], ov


def test_benchmarks_need_a_source_checkout(tmp_path, monkeypatch):
    """benchmarks/ (the bench, experiments, real-data bench) is not installed: found from
    the current directory or beside an editable install, else a clear error."""
    import allsource.cli as cli
    root = cli._checkout()
    assert root is not None and (root / "benchmarks" / "experiments" / "features.py").is_file()
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli, "__file__", str(tmp_path / "src" / "allsource" / "cli.py"))
    assert cli._checkout() is None
    for cmd in (["bench", "--gnss", "--out", str(tmp_path / "g.json")], ["experiment", "scenario1"]):
        r = runner.invoke(app, cmd)
        assert r.exit_code == 2 and "source checkout" in r.output, r.output
    # --help outside a checkout: the command's own, naming every experiment and where they are
    import typer
    from benchmarks.experiments.cli import app as experiments
    r = runner.invoke(app, ["experiment", "--help"])
    text = " ".join(r.output.split())
    assert r.exit_code == 0 and "runs benchmarks/experiments/cli.py of a source checkout" in text, r.output
    names = typer.main.get_command(experiments).commands
    assert len(names) >= 7 and all(n in text for n in names), (sorted(names), text)
    monkeypatch.chdir(root / "docs")    # any folder inside a checkout finds it
    assert cli._checkout() == root


def test_run_refuses_an_unknown_sensor_id_before_any_update(tmp_path, monkeypatch):
    """A log whose odometer is spelt `odometr`: refused before the estimator starts,
    with the id meant and the rig sensor left without readings; --no-checks runs it."""
    from allsource.measurement import Measurement, read_log, write_log
    r = runner.invoke(app, ["simulate", "demo", "--out", str(tmp_path / "sim"), "--duration", "10",
                            "--sensors", "imu,gps,odom"])
    assert r.exit_code == 0, r.output
    ms = read_log(tmp_path / "sim" / "measurements.parquet")
    n_odom = sum(m.sensor_id == "odom" for m in ms)
    write_log(tmp_path / "log.parquet", [Measurement.make("odometr" if m.sensor_id == "odom" else m.sensor_id,
                                                          m.t_valid, m.value, m.t_arrival) for m in ms])
    import allsource.runner
    started = []
    real_run = allsource.runner.run
    monkeypatch.setattr(allsource.runner, "run", lambda *a, **k: started.append(1) or real_run(*a, **k))
    args = ["run", str(tmp_path / "sim" / "rig.yaml"), str(tmp_path / "log.parquet"), "--out", str(tmp_path / "run")]
    r = runner.invoke(app, args)
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and started == [], r.output
    assert f"error: odometr: not a sensor of the rig (did you mean 'odom'?): its {n_odom} readings" in text
    assert "the rig's odom gets no readings from this log" in text and "--no-checks runs it anyway" in text
    assert not (tmp_path / "run").exists()
    # overridden: it runs, then exits 1 (the unknown id lost all its readings)
    r = runner.invoke(app, args + ["--no-checks"])
    assert started == [1] and r.exit_code == 1 and (tmp_path / "run" / "solutions.csv").exists(), r.output


def _commands(group, path=()):
    """(path, click command) of every command under a click group."""
    for name, cmd in sorted(group.commands.items()):
        yield (*path, name), cmd
        if hasattr(cmd, "commands"):   # a group (typer's own click)
            yield from _commands(cmd, (*path, name))


def test_every_help_has_an_example_and_no_type_noise():
    """Each command's --help ends with a command line to run, flags show no `<bool>`, and
    no --out is required (folders default under out/, single files print unless --out)."""
    import typer
    from benchmarks.experiments.cli import app as experiments
    root = typer.main.get_command(app)
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0 and "Example:" in r.output and "<bool>" not in r.output
    seen = []
    for path, cmd in _commands(root):
        if path[0] in ("bench", "experiment"):   # the checkout's: checked below
            continue
        r = runner.invoke(app, [*path, "--help"])
        assert r.exit_code == 0, (path, r.output)
        assert "Example:" in r.output and f"allsource {' '.join(path)}" in r.output.split("Example:")[1], path
        assert "<bool>" not in r.output and "…" not in r.output, (path, r.output)
        for p in cmd.params:
            assert not (p.name == "out" and p.required), f"allsource {' '.join(path)}: --out is required"
        seen.append(path)
    assert {("run",), ("eval",), ("rig", "template"), ("bag", "convert"), ("dataset", "convert"),
            ("example",)} <= set(seen)
    for path, cmd in _commands(typer.main.get_command(experiments)):
        r = runner.invoke(experiments, [*path, "--help"])
        assert r.exit_code == 0 and f"allsource experiment {path[0]}" in r.output and "<bool>" not in r.output, path
    r = runner.invoke(app, ["bench", "--help"])
    assert r.exit_code == 0 and "allsource bench --startup" in r.output and "<bool>" not in r.output, r.output


def test_tables_are_whole_when_piped(tmp_path):
    """A 12-column table through a pipe on an 80-column setting: every column, no ellipsis."""
    import os
    import subprocess
    import sys
    from allsource.trajectory_io import write_tum
    t = np.arange(0.0, 20.0)
    p = np.c_[t, 0 * t, 0 * t]
    I = np.tile(np.eye(3), (len(t), 1, 1))
    write_tum(tmp_path / "truth.tum", t, p, I)
    write_tum(tmp_path / "a_rather_long_estimate_name.tum", t, p + 0.1, I)
    r = subprocess.run([sys.executable, "-m", "allsource.cli", "eval",
                        str(tmp_path / "a_rather_long_estimate_name.tum"), str(tmp_path / "truth.tum")], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "COLUMNS": "80"})
    assert r.returncode == 0, r.stderr
    header = next(line for line in r.stdout.splitlines() if "solution" in line)
    assert "…" not in r.stdout and all(c in header for c in ("RMS m", "horiz. m", "p90 m", "max m", "rot RMS"))
    assert any("a_rather_long_estimate_name.tum" in line and "0.17" in line for line in r.stdout.splitlines())


def test_help_and_version_import_none_of_the_heavy_libraries():
    """The start-up rule of cli.py: `--help` and `--version` load no numpy, gtsam, plotly,
    matplotlib, rich, ... (`allsource bench --startup` times them)."""
    from benchmarks.startup import heavy_imports
    assert heavy_imports(["--help"]) == []
    assert heavy_imports(["--version"]) == []
    # a sub-command's, a group's too (typer's own flags given False: cli._plain_flag_defaults)
    for args in (["run", "--help"], ["rig", "template", "--help"], ["dataset", "--help"]):
        assert heavy_imports(args) == [], args


def test_a_benchmark_killed_by_a_signal_says_so(monkeypatch):
    """A benchmark process that dies of a signal (a crash in a C++ library) is
    named, with the shell's exit code, not passed on as a bare negative code."""
    import subprocess
    class Killed:
        stdout = iter(())
        stderr = iter(())
        def wait(self):
            return -11
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: Killed())
    r = runner.invoke(app, ["bench", "--duration", "1"])
    assert r.exit_code == 139 and "died of SIGSEGV" in r.output, r.output
