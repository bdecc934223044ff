"""Command-line interface. Thin: every command is a call into the library.

Start-up stays cheap (`allsource --help` and `--version` in well under 0.5 s; `allsource
bench --startup` measures it), so follow this pattern in every command and sub-command group:
- at the top of this module (and of a group's module mounted here, e.g. allsource.datasets.cli),
  import only the standard library and typer; numpy, gtsam, matplotlib, plotly, pandas, rich
  and allsource's own modules are imported inside the command that uses them;
- print through `console` (stdout) and `errors` (stderr): each makes its rich Console on first
  use, as wide as the terminal, or unbounded when the output is piped (no truncated tables);
- help is click's plain format (no rich: no `<bool>` on the flags; a group added with
  `app.add_typer` inherits it); each command and group passes `epilog=_example(...)`, a
  command line it can be run with (tests/test_cli.py checks every one);
- `--out` is never required: a command that writes a folder defaults to `out/<command>`, one
  that writes a single text file (a template, a schema) prints it unless given `--out FILE`,
  and missing parent folders are made.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Optional

import typer

from .progress import LazyConsole, help_example as _example

app = typer.Typer(help="allsource: plug-and-play factor-graph navigation on GTSAM.", no_args_is_help=True,
                  rich_markup_mode=None, epilog=_example("allsource demo", "allsource run --help"))
console = LazyConsole()
errors = LazyConsole(stderr=True)   # errors and refusals: stderr, as tools do


def _fail(msg: str, code: int = 2) -> None:
    from rich.markup import escape
    errors.print(f"[red]error:[/red] {escape(msg)}", soft_wrap=True, markup=True, highlight=False)   # one line
    raise typer.Exit(code)



def _checkout() -> Path | None:
    """The source checkout that holds benchmarks/ (not installed): the current
    directory or a parent, or the one this package runs from (an editable install)."""
    here = Path.cwd().resolve()
    for c in (here, *here.parents, Path(__file__).resolve().parents[2]):
        if (c / "benchmarks" / "__init__.py").is_file() and (c / "pyproject.toml").is_file():
            return c
    return None


def _run_in_checkout(ctx: typer.Context, module: str) -> None:
    """`python -m benchmarks.<module> ARGS` in a process of its own, the checkout
    importable there; its output and exit code are the command's. Outside a
    checkout, --help is this command's own (which names the sub-commands)."""
    import os
    import subprocess
    import sys
    args = ctx.args
    root = _checkout()
    if root is None and (not args or "--help" in args):
        print(ctx.get_help())
        print(f"\n(runs benchmarks/{module.replace('.', '/')}.py of a source checkout: from a clone of the "
              "repository, `allsource " + ctx.info_name + " --help` gives each option)")
        raise typer.Exit(0)
    if root is None:
        _fail("this command runs the benchmarks/ folder of a source checkout: run it from "
              "a clone of the repository (git clone ...; cd allsource)")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH")]))
    cmd = [sys.executable, "-P", "-m", f"benchmarks.{module}", *args]   # -P: the checkout's, not the cwd's
    try:
        sys.stdout.fileno(), sys.stderr.fileno()
        inherit = True
    except (AttributeError, OSError, ValueError):   # captured streams (a test runner, a notebook)
        inherit = False
    if inherit:
        sys.stdout.flush()
        code = subprocess.run(cmd, env=env).returncode
    else:
        import threading
        p = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        err = threading.Thread(target=lambda: sys.stderr.writelines(p.stderr))
        err.start()
        for line in p.stdout:
            sys.stdout.write(line)
        err.join()
        code = p.wait()
    if code < 0:   # killed by a signal: say which, and exit as a shell would (128 + signal)
        import signal
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        _fail(f"benchmarks/{module.replace('.', '/')}.py died of {name}", 128 - code)
    raise typer.Exit(code)


# the commands run in the checkout take every argument as it is, --help included
_PASS_THROUGH = {"allow_extra_args": True, "ignore_unknown_options": True, "help_option_names": []}


def _out_dir(out: Path) -> None:
    """Fail before the work when the output folder cannot be made."""
    for p in (out, *out.parents):
        if p.exists() and not p.is_dir():
            _fail(f"--out {out}: {p} is a file, not a folder")


def _emit(text: str, out: Optional[Path]) -> None:
    """Print a generated file, or write it to `out`."""
    if out is None:
        print(text, end="" if text.endswith("\n") else "\n")
    else:
        _out_dir(out.parent)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        console.print(f"wrote {out}")


def _sensor_table(res) -> None:
    from rich.table import Table
    t = Table(title="readings per sensor")
    for c in ("sensor", "received", "accepted", "rejected", "reasons"):
        t.add_column(c, justify="right" if c in ("received", "accepted", "rejected") else "left")
    for sid, (n, rej) in sorted(res.per_sensor().items()):
        bad = sum(rej.values())
        t.add_row(sid, str(n), str(max(n - bad, 0)) if n else "", str(bad),
                  "; ".join(f"{r} ({k})" for r, k in sorted(rej.items(), key=lambda x: -x[1])))
    console.print(t)


def _sensor_list(s: Optional[str]):
    return None if not s else [x.strip() for x in s.split(",") if x.strip()]


def _installed_version(name: str) -> str:
    """A distribution's version from its NAME-VERSION.dist-info folder, beside the package
    or in this environment's site-packages (an editable install); importlib.metadata only
    when there is none (it costs a tenth of a second to import)."""
    import importlib.util
    import sysconfig
    spec = importlib.util.find_spec(name)   # finds the package without importing it
    places = [Path(spec.origin).parents[1]] if spec is not None and spec.origin else []
    for d in (*places, Path(sysconfig.get_paths()["purelib"])):
        for info in sorted(d.glob(f"{name}-*.dist-info")):
            return info.name[len(name) + 1:-len(".dist-info")]
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


def _version(value: bool) -> None:
    if value:
        print(f"allsource {_installed_version('allsource')} (gtsam {_installed_version('gtsam')})")
        raise typer.Exit()


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="log every rejection reason"),
          version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="print the version and exit")):
    logging.basicConfig(level=logging.INFO if verbose else logging.ERROR, format="%(levelname)s %(name)s: %(message)s")


@app.command(epilog=_example("allsource simulate demo --out out/sim --duration 60 --sensors imu,gps"))
def simulate(scenario: str = typer.Argument("demo", help="built-in scenario name or a YAML file"),
             out: Path = typer.Option(Path("out/sim"), help="output folder"),
             sensors: Optional[str] = typer.Option(None, help="comma-separated sensor ids to keep"),
             seed: Optional[int] = typer.Option(None, help="override the scenario's seed"),
             duration: Optional[float] = typer.Option(None, help="override the route's duration, s")):
    """Simulate a scenario: writes measurements.parquet, rig.yaml and truth.tum."""
    import math
    if duration is not None and not (math.isfinite(duration) and 0 < duration <= 86400):
        _fail(f"--duration must be a number of seconds in (0, 86400] (got {duration})")
    _out_dir(out)
    from .rig import RigError
    from .registry import default_registry
    from .sim.scenario import load_scenario, simulate as sim
    try:
        sc = load_scenario(scenario)
        if seed is not None:
            sc = sc.model_copy(update={"seed": seed})
        if duration is not None:
            sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": duration})})
        res = sim(sc, _sensor_list(sensors), default_registry())
    except (RigError, ValueError) as e:
        _fail(str(e))
    paths = res.write(out)
    console.print(f"simulated {sc.name}: {res.truth.duration:.0f} s, {res.truth.distance() / 1000:.2f} km, "
                  f"{len(res.measurements)} readings")
    for k, p in paths.items():
        console.print(f"  {k}: {p}")


RUN_FILES = ("estimate.tum", "estimate.kitti", "online.tum", "solutions.txt", "solutions.csv", "run.json")


@app.command(epilog=_example("allsource run out/sim/rig.yaml out/sim/measurements.parquet --out out/run",
                             "allsource run rig.yaml log.csv --smoother full --no-checks"))
def run(rig: Path = typer.Argument(..., help="rig YAML"), log: Path = typer.Argument(..., help="measurement log"),
        out: Path = typer.Option(Path("out/run"), help="output folder"),
        smoother: Optional[str] = typer.Option(None, help="fixed (fixed-lag, bounded; the rig's default) "
                                               "or full (whole history: the offline answer)"),
        max_rejected: float = typer.Option(0.5, help="exit 1 when a sensor loses more than this share "
                                           "of its readings"),
        checks: bool = typer.Option(True, help="check the log against the rig first (time base, rates, "
                                    "IMU units and axes, geodetic GPS): refuse on an error"),
        full_covariance: bool = typer.Option(False, "--full-covariance", help="report the 9x9 rotation-position-"
                                             "velocity covariance of each solution (solutions.csv)"),
        select: bool = typer.Option(False, "--select", help="live sensor selection (the rig's selection: block): "
                                    "re-selects as sensors come, go or degrade"),
        mcap: Optional[Path] = typer.Option(None, help="also write the solutions as a Foxglove MCAP file "
                                            "(the foxglove extra)"),
        foxglove_port: Optional[int] = typer.Option(None, help="serve the solutions to Foxglove on this "
                                                    "WebSocket port while the run goes"),
        rerun: Optional[Path] = typer.Option(None, help="also write a Rerun recording (.rrd; the rerun extra)"),
        allow_inconsistent: bool = typer.Option(False, "--allow-inconsistent", help="exit 0 even when the "
                                                "integrity monitor flagged the estimate inconsistent (else exit 3)")):
    """Run the estimator on a log: writes estimate.tum and estimate.kitti (smoothed), online.tum,
    solutions.csv (per update, named columns), solutions.txt (what `eval` reads) and run.json
    (per-sensor counts, update latency, selections: what `report` reads)."""
    kinds = {None: None, "fixed": "fixed_lag", "fixed_lag": "fixed_lag", "full": "full"}
    if smoother not in kinds:
        _fail(f"--smoother must be fixed or full (got {smoother!r})")
    _out_dir(out)
    from .evaluation.run_record import run_record, write_run_record
    from .measurement import LogFormatError, read_log, sort_by_arrival
    from .rig import RigError, load_rig
    from .runner import run as run_estimator
    from .registry import default_registry
    from .trajectory_io import write_kitti, write_solutions, write_solutions_csv, write_tum
    try:
        r = load_rig(rig, default_registry())
        ms = sort_by_arrival(read_log(log))
    except (RigError, LogFormatError, OSError) as e:
        _fail(str(e))
    if not ms:
        _fail(f"{log}: the log has no readings")
    if checks:
        from .sanity import check_stream
        found = check_stream(r, ms)
        for f in found:
            errors.print(f"[{'red' if f.level == 'error' else 'yellow'}]{f}[/]", soft_wrap=True, highlight=False)
        if any(f.level == "error" for f in found):
            errors.print(f"{log} does not fit {rig} (see above); --no-checks runs it anyway", soft_wrap=True)
            raise typer.Exit(2)
    if full_covariance:
        r = r.model_copy(update={"estimator": r.estimator.model_copy(update={"solution_covariance": "full"})})
    try:
        from .viz import SinkError, make_sinks
        sinks = make_sinks(r, mcap, foxglove_port, rerun)
    except SinkError as e:
        _fail(str(e))
    try:
        res = run_estimator(r, ms, progress=True, smoother=kinds[smoother], select=select, sinks=sinks)
    except (ValueError, RigError) as e:   # a rig the estimator refuses (a lag shorter than a latency)
        _fail(str(e))
    out.mkdir(parents=True, exist_ok=True)
    previous = [n for n in RUN_FILES if (out / n).exists()]
    if previous:   # a scratch folder by default: overwritten, but not without a word
        errors.print(f"[yellow]note:[/yellow] {out}/ held a previous run: overwriting {', '.join(previous)}",
                     soft_wrap=True, highlight=False)
    ts, ps, Rs = res.smoothed()
    write_tum(out / "estimate.tum", ts, ps, Rs)
    write_kitti(out / "estimate.kitti", ps, Rs)
    to, po, Ro, _ = res.online()
    write_tum(out / "online.tum", to, po, Ro)
    write_solutions(out / "solutions.txt", res.solutions)
    write_solutions_csv(out / "solutions.csv", res.solutions)
    write_run_record(out / "run.json", run_record(res, r, rig_file=str(rig), log_file=str(log),
                                                 smoother=res.estimator.smoother))
    rt = (ms[-1].t_arrival - ms[0].t_arrival) / res.wall_s if ms else 0.0
    walls = 1e3 * res.update_walls
    console.print(f"{len(ms)} readings, {len(res.solutions)} updates in {res.wall_s:.1f} s wall "
                  f"(real-time factor {rt:.1f}; update wall time p50 {_pct(walls, 50):.1f} ms, p99 "
                  f"{_pct(walls, 99):.1f} ms); wrote {out}/: estimate.tum, estimate.kitti (smoothed), "
                  "online.tum, solutions.csv, solutions.txt (per update), run.json; "
                  f"`allsource report {out}` makes the HTML page", soft_wrap=True)
    for rs in res.reselections:
        console.print(f"selection at {rs.t:.1f} s ({', '.join(e.kind for e in rs.trigger)}): "
                      f"{{{', '.join(rs.chosen)}}}", soft_wrap=True)
    if res.rejections:
        _sensor_table(res)
    est = res.estimator
    _health(est)
    lossy = res.lossy_sensors(max_rejected)
    if lossy:
        errors.print(f"[red]error:[/red] {', '.join(lossy)} lost more than {max_rejected:.0%} of the readings "
                      "(see the reasons above)")
        raise typer.Exit(1)
    if est.health != "ok" and not allow_inconsistent:
        raise typer.Exit(3)


def _health(est) -> None:
    """Say so when the integrity monitor flagged the run."""
    if est.health != "ok":
        from rich.markup import escape
        console.print(f"[red]error:[/red] the estimate is {est.health} from t={est.health_since:.1f} s: "
                      f"{escape(est.health_reason)}; the solutions from then on are flagged (health in "
                      "solutions.csv and run.json)", soft_wrap=True, highlight=False)


@app.command("eval", epilog=_example("allsource eval out/run/solutions.txt out/sim/truth.tum",
                                     "allsource eval bag1/run/estimate.tum bag1/truth.tum --align se3 --json ate.json"))
def evaluate(estimate: Path = typer.Argument(..., help="solutions.txt (per update) or a TUM file"),
             truth: Path = typer.Argument(..., help="ground truth, TUM"),
             out: Optional[Path] = typer.Option(None, help="folder for the error plot"),
             align: Optional[str] = typer.Option(None, help="none (same frame), se3, sim3 or posyaw (translation "
                                                 "+ yaw) before the absolute trajectory error (default: what the "
                                                 "truth's truth.json says, else none)"),
             max_diff: float = typer.Option(0.01, help="largest time difference of an associated pair, s"),
             json_out: Optional[Path] = typer.Option(None, "--json", help="also write the figures, at full "
                                                     "precision, as JSON")):
    """Errors of an estimate against ground truth, associated by time; with --align,
    the absolute trajectory error after the best-fit alignment (as evo_ape -a)."""
    from .evaluation.align import EvaluationError, ate
    from .evaluation.metrics import Reference, consistency_warnings, error_stats, position_errors
    from .evaluation.plots import plot_error_bounds
    from .evaluation.report import stats_table
    from .trajectory_io import read_solutions, read_truth_meta, read_tum
    if align is None:
        meta = read_truth_meta(truth)
        align = "se3" if meta is not None and not meta["same_frame"] else "none"
        if align == "se3":
            console.print(f"{truth.with_suffix('.json').name}: the truth ({meta.get('frame', '?')}) is not in the "
                          "rig's frame: --align se3", soft_wrap=True, highlight=False)
    if align not in ("none", "se3", "sim3", "posyaw"):
        _fail(f"--align must be none, se3, sim3 or posyaw (got {align!r})")
    try:
        tt, pt, Rt = read_tum(truth)
        ref = Reference(tt, pt, Rt)
        try:
            t, p, R, C = read_solutions(estimate)
        except ValueError:
            t, p, R = read_tum(estimate)
            C = None
        best, _, _ = ate(t, p, tt, pt, "se3", max_diff)
        res, al, _ = ate(t, p, tt, pt, align, max_diff)
        st = error_stats(t, p, ref, R, C) if align == "none" else None
    except (OSError, ValueError, IndexError, EvaluationError) as e:
        _fail(f"cannot evaluate {estimate} against {truth}: {e}")
    ate_text = (f"median {res.median_m:.3f} m, p90 {res.p90_m:.3f} m, max {res.max_m:.3f} m over the {res.n} "
                f"estimate times with a truth pose within --max-diff {max_diff:g} s")
    if st is not None:   # same frame: the headline is the error at every estimate time
        console.print(stats_table({estimate.name: st}, f"{estimate.name} against {truth.name}, the truth "
                                  f"interpolated at each of the {st.n} estimate times"))
        console.print(f"[bold]position error RMS {st.rms_m:.3f} m[/bold] (the table's RMS: {st.n} estimate times, "
                      "the truth interpolated at each)", soft_wrap=True, highlight=False)
        for w in consistency_warnings(st):
            console.print(f"[yellow]warning:[/yellow] {w}", soft_wrap=True, highlight=False)
        console.print(f"for comparison, the ATE as evo_ape computes it (pairs, no interpolation): RMS "
                      f"{res.rms_m:.3f} m, {ate_text}",
                      soft_wrap=True, highlight=False)
    else:                # another frame: the headline is the error after the alignment
        console.print(f"[bold]ATE RMS {res.rms_m:.3f} m[/bold] after the {align} alignment ({res.alignment}): "
                      f"{ate_text}", soft_wrap=True, highlight=False)
    if res.n < 0.5 * len(t):
        console.print(f"[yellow]note:[/yellow] only {res.n} of {len(t)} estimate times have a truth pose within "
                      f"--max-diff {max_diff:g} s: the ATE is over those"
                      + (" (the headline RMS uses every time)" if st is not None else "")
                      + "; raise --max-diff for more pairs", soft_wrap=True, highlight=False)
    if align == "none" and best.rms_m < 0.5 * res.rms_m:
        console.print(f"[yellow]warning:[/yellow] the best-fit SE(3) alignment ({best.alignment}) brings the "
                      f"RMS from {res.rms_m:.3f} to {best.rms_m:.3f} m: estimate and truth in different "
                      "frames? Try --align se3", soft_wrap=True, highlight=False)
    if json_out is not None:
        json_out.write_text(json.dumps({"ate": {"alignment": res.alignment, "align": align, "n": res.n,
                                                "rms_m": res.rms_m, "median_m": res.median_m, "p90_m": res.p90_m,
                                                "max_m": res.max_m},
                                        "stats": None if st is None else st.as_dict()}, indent=2))
    if out is not None:
        if C is None:
            console.print(f"[yellow]warning:[/yellow] {estimate.name} has no covariance: no error-bound plot "
                          "(solutions.txt has one)", soft_wrap=True, highlight=False)
        else:
            out.mkdir(parents=True, exist_ok=True)
            plot_error_bounds(out / "position_error.png", t, position_errors(t, p, ref), C, estimate.name)


@app.command(epilog=_example("allsource plot out/run/solutions.txt --ref out/sim/truth.tum --out out/plot"))
def plot(estimate: Path = typer.Argument(..., help="TUM file or solutions.txt"),
         ref: Optional[Path] = typer.Option(None, help="reference trajectory (TUM)"),
         align: str = typer.Option("none", help="with --ref: none, se3, sim3 or posyaw before plotting"),
         out: Path = typer.Option(Path("out/plot"), help="output folder")):
    """Plot a trajectory (top view), against a reference if given; with a
    solutions.txt and a reference, also the error with its 3-sigma bounds."""
    from .evaluation.align import EvaluationError, ate
    from .evaluation.metrics import Reference, position_errors
    from .evaluation.plots import plot_error_bounds, plot_trajectory
    from .trajectory_io import read_solutions, read_tum
    _out_dir(out)
    try:
        try:
            t, p, R, C = read_solutions(estimate)
        except ValueError:
            t, p, R = read_tum(estimate)
            C = None
        reference = None
        if ref is not None:
            reference = Reference(*read_tum(ref))
            if align != "none":
                _, al, _ = ate(t, p, reference.t, reference.p, align, 0.05)
                p = al.apply(p)
    except (OSError, ValueError, IndexError, EvaluationError) as e:
        _fail(f"cannot plot {estimate}: {e}")
    out.mkdir(parents=True, exist_ok=True)
    paths = [plot_trajectory(out / "trajectory.png", reference, {estimate.name: p}, estimate.name)]
    if reference is not None and C is not None and align == "none":
        paths.append(plot_error_bounds(out / "position_error.png", t, position_errors(t, p, reference), C,
                                       estimate.name))
    for q in paths:
        console.print(f"wrote {q}")


@app.command(epilog=_example("allsource report out/run --truth out/sim/truth.tum"))
def report(run_dir: Path = typer.Argument(..., help="the --out folder of `allsource run` (or `demo`)"),
           truth: Optional[Path] = typer.Option(None, help="ground truth, TUM (default: RUN_DIR/truth.tum "
                                                "when there is one)"),
           out: Optional[Path] = typer.Option(None, help="HTML file to write (default: RUN_DIR/report.html)"),
           title: Optional[str] = typer.Option(None, help="page title")):
    """One self-contained HTML page of a run (works offline): the trajectory from above, the error
    with its 3-sigma bounds per axis and the NEES (with a truth), each sensor's accepted and rejected
    readings, the update latency, and the ternary tree of each selection (`run --select`)."""
    from .evaluation.html_report import ReportError, write_report
    if truth is not None and not truth.is_file():
        _fail(f"{truth}: no such truth file")
    try:
        path = write_report(run_dir, out, truth, title)
    except (ReportError, OSError) as e:
        _fail(str(e))
    console.print(f"wrote {path}")


@app.command(epilog=_example("allsource demo", "allsource demo --sensors imu,gps --out out/demo2"))
def demo(out: Path = typer.Option(Path("out/demo"), help="output folder"),
         sensors: Optional[str] = typer.Option(None, help="comma-separated sensor ids (default: all)")):
    """Simulate, run and evaluate the built-in demo scenario; prints a table, writes plots."""
    from .evaluation.metrics import Reference
    from .evaluation.report import evaluate_run, stats_table, write_plots
    from .evaluation.run_record import run_record, write_run_record
    from .runner import run as run_estimator
    from .sim.scenario import load_scenario, simulate as sim
    from .trajectory_io import write_solutions, write_solutions_csv, write_tum
    sc = load_scenario("demo")
    res = sim(sc, _sensor_list(sensors))
    res.write(out)
    ids = [s.id for s in res.rig.sensors]
    console.print(f"demo: {res.truth.duration:.0f} s, {res.truth.distance() / 1000:.2f} km, sensors {', '.join(ids)}, "
                  f"{len(res.measurements)} readings")
    run_res = run_estimator(res.rig, res.measurements, progress=True)
    ref = Reference.from_truth(res.truth)
    stats = evaluate_run(run_res, ref)
    console.print(stats_table(stats, f"demo ({', '.join(ids)})"))
    _health(run_res.estimator)
    rt = res.truth.duration / run_res.wall_s
    console.print(f"run time {run_res.wall_s:.1f} s wall, real-time factor {rt:.1f}, "
                  f"update wall time p50 {1e3 * float(_pct(run_res.update_walls, 50)):.1f} ms")
    ts, ps, Rs = run_res.smoothed()
    write_tum(out / "estimate.tum", ts, ps, Rs)
    write_solutions(out / "solutions.txt", run_res.solutions)
    write_solutions_csv(out / "solutions.csv", run_res.solutions)
    write_run_record(out / "run.json", run_record(run_res, res.rig, scenario="demo",
                                                  smoother=run_res.estimator.smoother))
    for p in write_plots(out, run_res, ref, "demo"):
        console.print(f"  plot: {p}")
    (out / "metrics.json").write_text(json.dumps({k: v.as_dict() for k, v in stats.items()}, indent=2))
    try:
        from .evaluation.html_report import write_report
        console.print(f"  report: {write_report(out, title='allsource demo')}")
    except ImportError:   # plotly is not installed
        console.print("  (no HTML report: plotly is not installed)")


EXAMPLES = {"quickstart": "docs/quickstart.md: a log of IMU, geodetic GNSS fixes and wheel speed (log.csv), "
                          "its truth (truth.tum) and the script that wrote them (quickstart_log.py)"}


@app.command(epilog=_example("allsource example quickstart --out mine"))
def example(name: str = typer.Argument(..., help=f"one of: {', '.join(EXAMPLES)}"),
            out: Path = typer.Option(Path("out/example"), help="output folder")):
    """The files a walk-through of the docs starts from, shipped with the package (no checkout
    needed). quickstart: a simulated 120 s drive as your logger would write it, log.csv and
    truth.tum, and quickstart_log.py, the stand-in logger that made them, to read, edit and rerun."""
    if name not in EXAMPLES:
        _fail(f"unknown example {name!r} (known: {', '.join(EXAMPLES)})")
    _out_dir(out)
    import shutil
    from . import quickstart_log
    info = quickstart_log.make(out)
    shutil.copyfile(quickstart_log.__file__, out / "quickstart_log.py")
    console.print(f"wrote {out}/log.csv ({info['readings']} readings), {out}/truth.tum and {out}/quickstart_log.py "
                  f"(the logger's stand-in: python3 {out}/quickstart_log.py --out {out} writes them again); the robot "
                  f"starts at t={info['t0']:g} s at {quickstart_log.ORIGIN} (lat, lon, alt), facing east",
                  soft_wrap=True, highlight=False)


def _pct(a, q):
    import numpy as np
    return np.percentile(a, q) if len(a) else float("nan")


@app.command(epilog=_example("allsource batch examples/batch/demo16.yaml --out out/batch",
                             "allsource batch plan.yaml --out out/batch --ray local"))
def batch(plan: Path = typer.Argument(..., help="the plan: inputs x variants (docs/batch.md)"),
          out: Path = typer.Option(Path("out/batch"), help="output folder (its runs/ is the cache: a batch cut "
                                   "short resumes there)"),
          workers: Optional[int] = typer.Option(None, min=1, help="local processes (default: one per CPU; 1: "
                                                "one run after another in this process)"),
          ray: Optional[str] = typer.Option(None, help="run on the Ray cluster at this address instead ('local' "
                                            "starts one on this machine, 'auto' joins this node's; the ray "
                                            "extra)")):
    """Many runs at once: every input (logs, simulated seeds, data sets) under every variant (rig
    overrides, sensor subsets). Writes results.parquet and results.csv (a row per run: accuracy,
    coverage, NEES, real-time factor, per-update p50/p99, rejections, health, failure), summary.html
    and each run's folder with its report. A failed run or one over its time limit is recorded and
    the batch goes on (exit 1 at the end)."""
    from .batch import PlanError, plan_runs, run_batch
    from .rig import RigError
    if workers is not None and ray is not None:
        _fail("--workers or --ray, not both (Ray places the runs on the cluster's CPUs)")
    _out_dir(out)
    try:
        p, specs = plan_runs(plan)
    except (PlanError, RigError) as e:
        _fail(str(e))
    try:
        res = run_batch(specs, out, p.name, workers=workers, ray=ray)
    except RuntimeError as e:   # --ray without ray installed
        _fail(str(e))
    console.print(f"{len(specs)} runs ({len(res.reused)} from the cache) in {res.wall_s:.1f} s: "
                  f"{len(specs) - len(res.failed)} finished, {len(res.failed)} failed; wrote "
                  f"{res.paths['parquet']}, {res.paths['csv']}, {res.paths['summary']}", soft_wrap=True)
    for r in res.failed:
        errors.print(f"[red]{r['status']}:[/red] {r['input']} ({r['variant']}): {r['failure']}",
                     soft_wrap=True, highlight=False, markup=True)
    if res.failed:
        raise typer.Exit(1)


@app.command(context_settings=_PASS_THROUGH, add_help_option=False,
             epilog=_example("allsource bench --duration 60 --smoother fixed --out out/bench.json",
                             "allsource bench --startup --out out/startup.json"))
def bench(ctx: typer.Context):
    """Measure the estimator: per-update CPU and wall p50/p90/p99/max, real-time factor,
    memory over time, replay ratio, overhead against a hand-written GTSAM loop, delayed against
    in-order; --contract, --outage, --real, --gnss, --startup (`allsource bench --help`). Writes
    JSON to --out; stdout only says where. Runs the source checkout's benchmarks/."""
    _run_in_checkout(ctx, "cli")


@app.command(epilog=_example("allsource live rig.yaml --predict < readings.jsonl",
                             "allsource live rig.yaml --tcp 7000"))
def live(rig: Path = typer.Argument(..., help="rig YAML"),
         predict: bool = typer.Option(False, "--predict", help="also write a prediction at each IMU reading's time"),
         socket_path: Optional[Path] = typer.Option(None, "--socket", help="serve on this Unix socket "
                                                    "instead of stdin/stdout"),
         tcp: Optional[int] = typer.Option(None, help="serve on this TCP port of 127.0.0.1 instead"),
         foxglove_port: Optional[int] = typer.Option(None, help="also serve the solutions to Foxglove on this "
                                                     "WebSocket port (the foxglove extra)")):
    """Drive the estimator from any robot stack without ROS (docs/live.md): JSON lines in, one
    per reading ({"sensor": id, "t": t_valid, "value": [...], optional "t_arrival", "cov"}),
    {"advance": t} or {"finish": true}; JSON lines out: "ready" (the protocol version), one
    "solution" per update, with --predict one "prediction" per IMU reading, one "refused" per
    refused reading and one "error" per bad line (each with its line number; errors also on
    stderr). The finish (or the end of stdin) writes the last solutions and "rejections". A socket
    serves one client at a time; one that goes away leaves the estimator's state to the next."""
    import sys
    from .estimator import Estimator
    from .live import live_rig, read_lines, run_lines, serve
    from .rig import RigError, load_rig
    from .registry import default_registry
    if socket_path is not None and tcp is not None:
        _fail("--socket or --tcp, not both")
    from .viz import SinkError, make_sinks
    try:
        est = Estimator(live_rig(load_rig(rig, default_registry())))
        sinks = make_sinks(est.rig, foxglove_port=foxglove_port)
    except (RigError, ValueError, SinkError) as e:
        _fail(str(e))
    try:
        if socket_path is None and tcp is None:
            def write(d):
                sys.stdout.write(json.dumps(d) + "\n")
                sys.stdout.flush()
            try:
                run_lines(est, read_lines(sys.stdin.buffer), write, predict, sinks=sinks)
            except BrokenPipeError:
                sys.stderr.write("error: the reader of the answers went away\n")
                raise typer.Exit(1)
            return
        try:
            serve(est, tcp if tcp is not None else str(socket_path), predict,
                  ready=lambda where: sys.stderr.write(f"listening on {where}\n"), sinks=sinks)
        except (OSError, ValueError) as e:
            _fail(f"cannot serve on {tcp if tcp is not None else socket_path}: {e}")
    finally:
        for sk in sinks:
            sk.close()


@app.command("ros", epilog=_example("allsource ros rig.yaml --map map.yaml",
                                         "allsource ros rig.yaml --map map.yaml --odom-topic /odom"))
def ros_node(rig: Path = typer.Argument(..., help="rig YAML"),
             map: Path = typer.Option(..., "--map", help="topic mapping YAML, as `allsource bag template` writes"),
             name: str = typer.Option("allsource", help="node name: its topics and services are under /NAME"),
             map_frame: str = typer.Option("map", help="the navigation frame (ENU at the rig's origin)"),
             odom_frame: str = typer.Option("odom", help="the odometry frame: equal to the map frame "
                                            "unless --odom-topic"),
             odom_topic: Optional[str] = typer.Option(None, help="a mapped topic of the robot's own odometry "
                                                      "(it publishes odom -> base): the node publishes map -> odom "
                                                      "only"),
             base_frame: Optional[str] = typer.Option(None, help="the body frame (default: the mapping's "
                                                      "base_frame, base_link)"),
             predict: bool = typer.Option(True, help="publish ~prediction at each IMU reading"),
             reorder_s: float = typer.Option(0.25, help="stamps on another clock than ROS time: readings are "
                                             "taken in stamp order, each once one stamped this much later came")):
    """Run as a ROS 1 node (docs/ros.md): the mapping's topics in; ~odometry at each update,
    ~prediction at each IMU reading, TF map -> odom -> base, /diagnostics out; ~set_pose and
    ~plug/SENSOR (std_srvs/SetBool) in."""
    from .node.logic import Frames
    from .registry import default_registry
    from .rig import RigError, load_rig
    from .ros.bags import BagError, load_mapping
    try:
        from .node.ros1 import run as run_node
        mapping = load_mapping(map)
        rig_ = load_rig(rig, default_registry())
    except (ImportError, BagError, RigError) as e:
        _fail(str(e))
    frames = Frames(map_frame, odom_frame, base_frame or mapping.base_frame, odom_topic)
    try:
        run_node(rig_, mapping, frames, name, predict, reorder_s)
    except (ImportError, ValueError) as e:
        _fail(str(e))


bag_app = typer.Typer(help="ROS 1 / ROS 2 bags.", no_args_is_help=True,
                      epilog=_example("allsource bag info nav2_turtlebot.mcap"))
app.add_typer(bag_app, name="bag")


def _bag(bag: Path) -> Path:
    """The bag as given, else a bare name found in the data folder's rosbags/ (where the
    example bags of docs/quickstart.md are), else an error that says where that is."""
    if bag.exists():
        return bag
    from .datasets.paths import shared_data_dir
    where = shared_data_dir() / "rosbags"
    if len(bag.parts) == 1 and (where / bag).exists():
        errors.print(f"note: no {bag} here: reading the example bag {where / bag}", soft_wrap=True,
                     highlight=False, markup=False)
        return where / bag
    held = sorted(x.name for x in where.iterdir()) if where.is_dir() else []
    _fail(f"bag not found: {bag} (the example bags are looked for in the data folder's rosbags/, {where}: "
          + (f"it holds {', '.join(held)})" if held else "not there; set ALLSOURCE_DATA to the data folder)"))


@bag_app.command("info", epilog=_example("allsource bag info nav2_turtlebot.mcap"))
def bag_info(bag: Path = typer.Argument(..., help="a .bag, .mcap or ROS 2 bag folder")):
    """Topics, message types, counts, rates and the time span of a bag."""
    from rich.table import Table
    try:
        from .ros.bags import BagError, bag_info as info
    except ImportError as e:
        _fail(f"bag support needs the ros extra (pip install 'allsource[ros]'): {e}")
    try:
        d = info(_bag(bag))
    except BagError as e:
        _fail(str(e))
    t = Table(title=f"{bag.name}: {d['duration_s']:.1f} s from {d['start_s']:.3f} (receive time)")
    for c in ("topic", "type", "messages", "rate Hz", "from s", "to s", "readable"):
        t.add_column(c, justify="left" if c in ("topic", "type") else "right")
    for name, x in sorted(d["topics"].items()):
        t.add_row(name, x["type"], str(x["count"]), "-" if x["rate_hz"] is None else f"{x['rate_hz']:.2f}",
                  "-" if x["first_s"] is None else f"{x['first_s'] - d['start_s']:.2f}",
                  "-" if x["last_s"] is None else f"{x['last_s'] - d['start_s']:.2f}", "yes" if x["supported"] else "")
    console.print(t)


@bag_app.command("template", epilog=_example("allsource bag template nav2_turtlebot.mcap --out map.yaml"))
def bag_template(bag: Path = typer.Argument(..., help="a .bag, .mcap or ROS 2 bag folder"),
                 out: Optional[Path] = typer.Option(None, help="write here instead of printing")):
    """A topic mapping for `bag convert`: each readable topic with its likely sensor type."""
    try:
        from .ros.bags import BagError, mapping_template
    except ImportError as e:
        _fail(f"bag support needs the ros extra (pip install 'allsource[ros]'): {e}")
    try:
        text = mapping_template(_bag(bag))
    except BagError as e:
        _fail(str(e))
    _emit(text, out)


@bag_app.command("convert", epilog=_example(
    "allsource bag convert nav2_turtlebot.mcap --map map.yaml --truth-topic /amcl_pose --out bag"))
def bag_convert(bag: Path = typer.Argument(..., help="a .bag, .mcap or ROS 2 bag folder"),
                map: Path = typer.Option(..., "--map", help="topic mapping YAML (docs/datasets.md)"),
                truth_topic: Optional[str] = typer.Option(None, help="a pose topic to write as truth.tum; "
                                                          "its first pose is the initial state"),
                out: Path = typer.Option(Path("out/bag"), help="output folder")):
    """A bag as a measurement log, a starting rig and (with --truth-topic) a truth file."""
    try:
        from .ros.bags import BagError, convert
    except ImportError as e:
        _fail(f"bag support needs the ros extra (pip install 'allsource[ros]'): {e}")
    from .measurement import write_log
    from .rig import RigError, dump_rig
    from .trajectory_io import write_truth_meta, write_tum
    _out_dir(out)
    try:
        bag = _bag(bag)
        res, rig, truth = convert(bag, map, truth_topic, bag.stem)
    except (BagError, RigError) as e:
        _fail(str(e))
    out.mkdir(parents=True, exist_ok=True)
    write_log(out / "measurements.parquet", res.measurements)
    dump_rig(rig, out / "rig.yaml")
    if truth is not None:
        write_tum(out / "truth.tum", *truth)
        # the rig starts at the truth topic's first pose: the estimate is in its frame
        write_truth_meta(out / "truth.tum", f"{truth_topic} of {bag.name}", True)
    counts = ", ".join(f"{k} {v}" for k, v in sorted(res.counts.items()))
    console.print(f"{bag.name}: {len(res.measurements)} readings ({counts}); wrote {out}/measurements.parquet, "
                  f"{out}/rig.yaml" + (f", {out}/truth.tum" if truth is not None else ""), soft_wrap=True)


rig_app = typer.Typer(help="Rig files: a template to start from, the JSON Schema.", no_args_is_help=True,
                      epilog=_example("allsource rig template imu,gps,odometer"))
app.add_typer(rig_app, name="rig")


@rig_app.command("template", epilog=_example("allsource rig template imu,gps,odometer --out mine/rig.yaml"))
def rig_template(types: str = typer.Argument(..., help="comma-separated sensor types, e.g. imu,gps,odometer"),
                 out: Optional[Path] = typer.Option(None, help="write here instead of printing")):
    """A rig with one sensor per type, every key at its default, each explained."""
    from .rig_template import template
    try:
        text = template(_sensor_list(types) or [])
    except ValueError as e:
        _fail(str(e))
    _emit(text, out)


@rig_app.command("schema", epilog=_example("allsource rig schema --out rig.schema.json"))
def rig_schema(out: Optional[Path] = typer.Option(None, help="write here instead of printing")):
    """The rig's JSON Schema (for editor completion, e.g. the YAML language server)."""
    from .rig_template import schema
    _emit(json.dumps(schema(), indent=2), out)


@app.command(context_settings=_PASS_THROUGH, add_help_option=False,
             epilog=_example("allsource experiment scenario1 --seeds 21,22,23",
                             "allsource experiment scenario2 --seed 22"))
def experiment(ctx: typer.Context):
    """The paper's experiments on the simulator: scenario1 (the ternary tree, Fig. 6), scenario2
    (live re-selection, Fig. 9), selection-index (candidate indices against the exhaustive
    oracle), scenario1-timing, scenario2-timing, speedup, features (the cameras' measurement
    selection, Fig. 8), euroc-vio. Runs the source checkout's benchmarks/."""
    _run_in_checkout(ctx, "experiments.cli")


def _mount_optional() -> None:
    """Sub-commands that live with their modules."""
    import importlib
    try:
        app.add_typer(importlib.import_module("allsource.datasets.cli").app, name="dataset")
    except ModuleNotFoundError as e:
        logging.getLogger(__name__).warning("'allsource dataset' unavailable: %s", e)


_mount_optional()


def _plain_flag_defaults() -> dict:
    """click's default_map giving typer's own flags (help, completion) False when not given:
    typer passes a bool flag's False as it is, but coerces their None through pydantic, whose
    import would cost every sub-command's --help a tenth of a second. Each group's help flag
    too, so this runs after every group is added."""
    groups = {g.name: {"help": False} for g in app.registered_groups if g.name}
    return {"help": False, "install_completion": False, "show_completion": False, **groups}


app.info.context_settings = {**(app.info.context_settings or {}), "default_map": _plain_flag_defaults()}

if __name__ == "__main__":  # pragma: no cover
    app()
