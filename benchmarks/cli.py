"""`allsource bench ...`: the command line of the bench (the installed CLI
runs it as `python -m benchmarks.cli` in the source checkout). Thin: every
mode is one call into bench.py, contract.py, compare.py, bench_real.py, lag_sweep.py or live_memory.py."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Optional

import typer
from rich.markup import escape

from allsource.progress import LazyConsole, help_example

app = typer.Typer(add_completion=False, rich_markup_mode=None)
console = LazyConsole()            # stdout: the one line that says what was written (or the JSON, --print)
log = LazyConsole(stderr=True)     # the progress of the runs, the tables beside them and the errors


def _fail(msg: str) -> None:
    log.print(f"[red]error:[/red] {escape(msg)}", soft_wrap=True, markup=True, highlight=False)
    raise typer.Exit(2)


def _write(out: Path, rep, **dump) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rep, **dump))


def _sensor_list(s: Optional[str]):
    return None if not s else [x.strip() for x in s.split(",") if x.strip()]


@app.command(epilog=help_example("allsource bench --duration 60 --smoother fixed --out out/bench.json",
                                 "allsource bench --startup --out out/startup.json",
                                 "allsource bench --contract 1000 --out out/contract.json",
                                 "allsource bench --sweep lag --lags 2,5,10,30 --out out/lags.json",
                                 "allsource bench --sensors 'imu,gps;imu,gps,baro,compass,odom' --out out/sets.json",
                                 "allsource bench --sweep lag --rig rig.yaml --log log.csv --truth truth.tum"))
def bench(out: Path = typer.Option(Path("out/bench.json"), help="JSON file to write"),
          print_json: bool = typer.Option(False, "--print", help="also print the JSON on stdout"),
          startup: bool = typer.Option(False, "--startup", help="instead: the wall time of `allsource --help`, "
                                       "`--version` and `run --help` (fresh processes of the installed "
                                       "command), the interpreter's own start and the machine anchor"),
          scenario: str = typer.Option("demo", help="scenario to run: demo, scenario1, cameras, ... or a YAML file"),
          sensors: Optional[str] = typer.Option(None, help="comma-separated sensor ids (default: all); "
                                                "several sets ';'-separated: instead, fixed-lag runs of each "
                                                "set alternated in one process, per-update CPU against the "
                                                "first set's"),
          duration: Optional[float] = typer.Option(None, help="set the route to this many seconds"),
          seed: Optional[int] = typer.Option(None, help="the scenario's random seed"),
          smoother: str = typer.Option("both", help="fixed (fixed-lag), full (full history), or both"),
          delayed: bool = typer.Option(True, help="also time in-order against delayed delivery"),
          real: bool = typer.Option(False, "--real", help="also benchmark the real data sets (in the JSON)"),
          real_md: Optional[Path] = typer.Option(None, help="with --real: also write the real-data table "
                                                 "(markdown) here"),
          contract: int = typer.Option(0, help="instead: check the input contract on this many random streams "
                                       "with junk (benchmarks/contract.py); exit 1 on a violation"),
          late: int = typer.Option(0, help="instead: this many random streams with readings refused late "
                                   "(re-sent copies, before the first state, older than the window) arriving up "
                                   "to 3 s ahead (benchmarks/contract.py); exit 1 when one differs from the clean run"),
          unknown_ids: int = typer.Option(0, help="instead: this many readings of sensor ids never seen "
                                          "before: the rate they are refused at and the memory kept"),
          outage: int = typer.Option(0, help="instead: covariance consistency over a 120 s GPS loss, this many "
                                     "seeds of the demo (IMU + GPS)"),
          gnss_outliers: Optional[str] = typer.Option(None, help="instead: the innovation gate alone against "
                                                      "5 % of the GPS fixes moved 50-500 m, the demo on these "
                                                      "seeds (e.g. 11-20), clean and with the outliers "
                                                      "(benchmarks/gate_sweep.py); exit 1 when a seed fails"),
          live_hours: float = typer.Option(0.0, help="instead: resident memory of a simulated live session of "
                                           "this many hours fed at full speed (benchmarks/live_memory.py)"),
          gnss: bool = typer.Option(False, "--gnss", help="instead: raw GNSS on UrbanNav TST (WLS, Gaussian, "
                                    "adaptive mixture)"),
          lockstep: Optional[str] = typer.Option(None, help="instead: the scenario's rig (fixed lag) and the rig "
                                                 "with these estimator settings, a JSON object (e.g. "
                                                 "'{\"factorization\": \"QR\"}'), fed the same stream reading by "
                                                 "reading in one process: per-update and run CPU, RMS and their "
                                                 "ratios, timed at the same moments (benchmarks/lockstep.py)"),
          against: Optional[str] = typer.Option(None, help="instead: figures unchanged against this git revision "
                                                "(benchmarks/compare.py: online positions, delayed delivery, "
                                                "contract, per-update cost); JSON under benchmarks/results/"),
          camera_subsets: bool = typer.Option(False, "--camera-subsets", help="instead: Scenario 1 (--seed, "
                                              "default 21; --duration, default 120 s), every subset with the "
                                              "IMU and a camera, fixed lag and full history, with the "
                                              "integrity monitor's flags (benchmarks/camera_subsets.py)"),
          only: Optional[str] = typer.Option(None, help="with --camera-subsets: only these subsets "
                                             "(';'-separated, each its comma-separated ids in the rig's order)"),
          executors: Optional[Path] = typer.Option(None, help="instead: this batch plan from scratch serially, "
                                                   "on a pool of 2 and on Ray local: wall times, the pool's "
                                                   "speedup, positions compared (benchmarks/batch_executors.py)"),
          integrity: Optional[str] = typer.Option(None, help="instead: the integrity monitor on good runs "
                                                  "(false alarms, statistics against their bounds, its cost): "
                                                  "';'-separated name[:seed[:duration_s]], or 'default' (the "
                                                  "demo, Scenario 1 seeds 21-23, cameras seed 20 180 s)"),
          sweep: Optional[str] = typer.Option(None, help="instead: 'lag': online RMS and per-update cost at "
                                              "each of --lags, on --scenario or on --rig/--log, and the "
                                              "shortest lag within 2 % of the longest's RMS "
                                              "(benchmarks/lag_sweep.py)"),
          lags: Optional[str] = typer.Option(None, help="with --sweep lag: comma-separated window lengths, s "
                                             "(default 2,5,10,20,30)"),
          rig: Optional[Path] = typer.Option(None, help="with --sweep lag: your rig YAML (with --log)"),
          log_file: Optional[Path] = typer.Option(None, "--log", help="with --sweep lag: your measurement log "
                                                  "(with --rig)"),
          truth: Optional[Path] = typer.Option(None, help="with --sweep lag --rig: ground truth, TUM (as "
                                               "`allsource eval` reads it); without it, cost and the "
                                               "solution's own spread only")):
    """Measure the estimator: per-update CPU and wall p50/p90/p99/max, real-time factor,
    memory over time, CustomFactor callbacks, replay ratio, overhead against a hand-written
    GTSAM loop (demo), delayed/in-order. Writes JSON to --out; the progress goes to stderr."""
    if sweep is not None:
        _lag_sweep(sweep, lags, rig, log_file, truth, scenario, _sensor_list(sensors), duration, seed,
                   out, print_json)
        return
    if startup:
        from .startup import run_startup
        try:
            rep = run_startup(echo=lambda s: log.print(s, soft_wrap=True, highlight=False, markup=False))
        except (FileNotFoundError, subprocess.CalledProcessError) as e:
            _fail(str(e))
        _done(out, rep, print_json, f"--help median {rep['wall']['help']['median_s']:.3f} s, --version "
              f"{rep['wall']['version']['median_s']:.3f} s (python alone {rep['wall']['python']['median_s']:.3f} s)")
        return
    if executors:
        from .batch_executors import compare_executors
        rep = compare_executors(executors, out.parent / "executors",
                                echo=lambda s: log.print(s, soft_wrap=True, highlight=False, markup=False))
        _done(out, rep, print_json)
        return
    if integrity:
        from .integrity import DEFAULT_RUNS, HEADER as INTEGRITY_HEADER, run_integrity
        log.print(INTEGRITY_HEADER, soft_wrap=True, highlight=False, markup=False)
        rep = run_integrity(DEFAULT_RUNS if integrity == "default" else integrity.split(";"),
                            echo=lambda s: log.print(s, soft_wrap=True, highlight=False, markup=False))
        _write(out, rep, indent=2)
        console.print(f"{rep['false_alarms']} of {len(rep['rows'])} runs flagged; wrote {out}")
        raise typer.Exit(0)
    if camera_subsets:
        from .camera_subsets import HEADER, run_camera_subsets, table
        log.print(HEADER, soft_wrap=True, highlight=False)
        rep = run_camera_subsets(21 if seed is None else seed, 120.0 if duration is None else duration,
                                 None if only is None else [x.strip() for x in only.split(";")],
                                 echo=lambda s: log.print(s, soft_wrap=True, highlight=False, markup=False))
        _write(out, rep, indent=2)
        (out.with_suffix(".md")).write_text(table(rep) + "\n")
        console.print(f"{rep['passed']} of {rep['subsets']} subsets pass, {rep['false_alarms']} flagged without "
                      f"leaving 3 sigma; wrote {out} and {out.with_suffix('.md')}")
        raise typer.Exit(0 if rep["passed"] == rep["subsets"] else 1)
    if lockstep is not None:
        from .lockstep import run_lockstep
        try:
            rep = run_lockstep(scenario, duration, seed, _sensor_list(sensors), json.loads(lockstep),
                               echo=lambda s: log.print(s, soft_wrap=True, highlight=False, markup=False))
        except (ValueError, json.JSONDecodeError) as e:   # pydantic's ValidationError is a ValueError
            _fail(f"--lockstep: {e}")
        _done(out, rep, print_json)
        return
    if against:
        from .compare import main as compare_main
        raise typer.Exit(compare_main([against]))
    if contract:
        from .contract import run_contract
        rep = run_contract(contract, seed or 0, echo=lambda s: log.print(s))
        _write(out, rep, indent=2, default=str)
        console.print(f"{rep['streams']} streams, {rep['junk_readings']} junk readings, "
                      f"{rep['violating_streams']} violating, {rep['wall_s']:.0f} s; wrote {out}")
        raise typer.Exit(1 if rep["violating_streams"] else 0)
    if late:
        from .contract import run_late
        rep = run_late(late, seed or 0, echo=lambda s: log.print(s))
        _write(out, rep, indent=2, default=str)
        console.print(f"{rep['streams']} streams, {rep['late_readings']} late readings, "
                      f"{rep['differing_streams']} differing from the clean run, {rep['wall_s']:.0f} s; wrote {out}")
        raise typer.Exit(1 if rep["differing_streams"] else 0)
    if unknown_ids:
        from .contract import run_unknown_ids
        rep = run_unknown_ids(unknown_ids)
        _write(out, rep, indent=2)
        console.print(f"{rep['readings']} readings of unknown ids: {rep['readings_per_s']:,.0f} refused a second "
                      f"({rep['readings_per_cpu_s']:,.0f} a CPU second), "
                      f"peak resident memory +{rep['peak_rss_growth_mb']:.1f} MB, {rep['ledger_keys']} ledger keys; "
                      f"wrote {out}")
        return
    if live_hours:
        from .live_memory import run_live_memory
        rep = run_live_memory(live_hours, echo=lambda s: log.print(s))
        _write(out, rep, indent=2)
        console.print(f"{rep['hours']:g} h in {rep['wall_s']:.0f} s: "
                      f"{rep.get('growth_after_30min_mb', float('nan')):+.1f} MB after minute 30 "
                      f"({rep.get('slope_mb_per_hour', float('nan')):+.2f} MB/h); wrote {out}")
        return
    if gnss:
        from .bench_real import run_gnss_bench
        try:
            rep = run_gnss_bench(echo=lambda s: log.print(s, soft_wrap=True))
        except FileNotFoundError as e:   # DatasetNotFound
            _fail(str(e))
        _write(out, rep, indent=2)
        console.print(f"wrote {out}")
        return
    if outage:
        from .bench import run_outage
        rep = run_outage(outage, echo=lambda s: log.print(s))
        _write(out, rep, indent=2)
        console.print(f"mean NEES {rep['mean_nees']:.2f}, pooled 3-sigma cover "
                      f"{[round(c, 3) for c in rep['pooled_coverage_3sigma']]}; wrote {out}")
        return
    if gnss_outliers:
        from .gate_sweep import run_gate_sweep
        rep = run_gate_sweep(gnss_outliers, out.parent / "gnss_outliers", duration, echo=lambda s: log.print(s))
        _write(out, rep, indent=2)
        console.print(f"{rep['passed']} of {len(rep['seeds'])} seeds within {rep['limit']:g}x their clean RMS "
                      f"({rep['ratio_min']:.3f}-{rep['ratio_max']:.3f}x); wrote {out}")
        raise typer.Exit(0 if rep["passed"] == len(rep["seeds"]) else 1)
    if sensors and ";" in sensors:
        _sensor_sets(sensors, scenario, duration, seed, out, print_json)
        return
    from .bench import run_bench
    if real:
        from .bench_real import run_real_bench   # before the hours of runs
    kinds = {"fixed": ("fixed_lag",), "fixed_lag": ("fixed_lag",), "full": ("full",),
             "both": ("fixed_lag", "full")}
    if smoother not in kinds:
        _fail(f"--smoother must be fixed, full or both (got {smoother!r})")
    report = run_bench(scenario, _sensor_list(sensors), duration_s=duration, seed=seed,
                       smoothers=kinds[smoother], delayed=delayed, echo=lambda s: log.print(s))
    if real:
        report["real"] = run_real_bench(out_md=real_md, echo=lambda s: log.print(s))
    _done(out, report, print_json)


def _lag_sweep(sweep, lags, rig, log_file, truth, scenario, sensors, duration, seed, out, print_json) -> None:
    from . import lag_sweep
    if sweep != "lag":
        _fail(f"--sweep knows only 'lag' (got {sweep!r})")
    if (rig is None) != (log_file is None):
        _fail("--rig and --log go together")
    if truth is not None and rig is None:
        _fail("--truth goes with --rig and --log (a scenario has its own)")
    if rig is not None and (sensors or duration is not None or seed is not None):
        _fail("--sensors, --duration and --seed go with --scenario, not with --rig and --log")
    try:
        lag_values = lag_sweep.parse_lags(lags)
        if rig is not None:
            inp, source = lag_sweep.log_input(rig, log_file, truth)
        else:
            inp, source = lag_sweep.scenario_input(scenario, sensors, duration, seed)
        # the runs' batch beside the JSON: its table, summary and cache (a rerun reuses them)
        rep = lag_sweep.run_sweep(inp, lag_values, out.parent / f"{out.stem}.batch", source,
                                  echo=lambda s: log.print(s, soft_wrap=True, highlight=False, markup=False))
    except (ValueError, OSError) as e:   # PlanError, RigError, a missing log, a bad truth file
        _fail(str(e))
    rec = rep["recommendation"]
    _done(out, rep, print_json, "no lag ran" if rec["lag_s"] is None else f"suggested lag {rec['lag_s']:g} s")


def _sensor_sets(sensors, scenario, duration, seed, out, print_json) -> None:
    from .bench import parse_sensor_sets, run_sensor_sets
    try:
        sets = parse_sensor_sets(sensors)
        rep = run_sensor_sets(scenario, sets, duration, seed, echo=lambda s: log.print(s))
    except ValueError as e:   # a bad set, an unknown sensor id
        _fail(str(e))
    a = rep["machine"]
    _done(out, rep, print_json, "; ".join(f"{','.join(r['sensors'])}: p50 {r['update_cpu_ms']['p50']:.2f} ms "
                                          f"({r['p50_over_first']:.2f}x)" for r in rep["sets"])
          + f"; anchor {a['anchor_before']['update_cpu_p50_ms']:.2f}-{a['anchor_after']['update_cpu_p50_ms']:.2f} ms")


def _done(out: Path, rep: dict, print_json: bool, summary: str = "") -> None:
    """Write the JSON; stdout says where, or with --print holds the JSON alone (for a pipe)."""
    _write(out, rep, indent=2)
    if print_json:
        print(json.dumps(rep, indent=2))
    (log if print_json else console).print(f"{summary}; wrote {out}" if summary else f"wrote {out}",
                                           soft_wrap=True, highlight=False)


if __name__ == "__main__":  # pragma: no cover
    app(prog_name="allsource bench")
