"""`allsource bench ...`: the command line of the bench (the installed CLI
runs it as `python -m benchmarks.cli` in the source checkout). Thin: every
mode is one call into bench.py, contract.py, compare.py, bench_real.py or live_memory.py."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.markup import escape

app = typer.Typer(add_completion=False)
console = Console(width=max(Console().width, 110))


def _fail(msg: str) -> None:
    console.print(f"[red]error:[/red] {escape(msg)}", soft_wrap=True, markup=True, highlight=False)
    raise typer.Exit(2)


def _write(out: Path, rep, **dump) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rep, **dump))


def _sensor_list(s: Optional[str]):
    return None if not s else [x.strip() for x in s.split(",") if x.strip()]


@app.command()
def bench(out: Path = typer.Option(Path("out/bench.json"), help="JSON file to write"),
          scenario: str = typer.Option("demo", help="scenario to run: demo, scenario1, cameras, ... or a YAML file"),
          sensors: Optional[str] = typer.Option(None, help="comma-separated sensor ids (default: all)"),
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
          live_hours: float = typer.Option(0.0, help="instead: resident memory of a simulated live session of "
                                           "this many hours fed at full speed (benchmarks/live_memory.py)"),
          gnss: bool = typer.Option(False, "--gnss", help="instead: raw GNSS on UrbanNav TST (WLS, Gaussian, "
                                    "adaptive mixture)"),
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
                                                  "demo, Scenario 1 seeds 21-23, cameras seed 20 180 s)")):
    """Measure the estimator: per-update CPU and wall p50/p90/p99/max, real-time factor,
    memory over time, CustomFactor callbacks, replay ratio, overhead against a hand-written
    GTSAM loop (demo), delayed/in-order. Writes JSON."""
    if executors:
        from .batch_executors import compare_executors
        rep = compare_executors(executors, out.parent / "executors", echo=lambda s: console.print(s, soft_wrap=True))
        _write(out, rep, indent=2)
        console.print(f"wrote {out}")
        raise typer.Exit(0)
    if integrity:
        from .integrity import DEFAULT_RUNS, HEADER as INTEGRITY_HEADER, run_integrity
        console.print(INTEGRITY_HEADER, soft_wrap=True, highlight=False, markup=False)
        rep = run_integrity(DEFAULT_RUNS if integrity == "default" else integrity.split(";"),
                            echo=lambda s: console.print(s, soft_wrap=True, highlight=False, markup=False))
        _write(out, rep, indent=2)
        console.print(f"{rep['false_alarms']} of {len(rep['rows'])} runs flagged; wrote {out}")
        raise typer.Exit(0)
    if camera_subsets:
        from .camera_subsets import HEADER, run_camera_subsets, table
        console.print(HEADER, soft_wrap=True, highlight=False)
        rep = run_camera_subsets(21 if seed is None else seed, 120.0 if duration is None else duration,
                                 None if only is None else [x.strip() for x in only.split(";")],
                                 echo=lambda s: console.print(s, soft_wrap=True, highlight=False, markup=False))
        _write(out, rep, indent=2)
        (out.with_suffix(".md")).write_text(table(rep) + "\n")
        console.print(f"{rep['passed']} of {rep['subsets']} subsets pass, {rep['false_alarms']} flagged without "
                      f"leaving 3 sigma; wrote {out} and {out.with_suffix('.md')}")
        raise typer.Exit(0 if rep["passed"] == rep["subsets"] else 1)
    if against:
        from .compare import main as compare_main
        raise typer.Exit(compare_main([against]))
    if contract:
        from .contract import run_contract
        rep = run_contract(contract, seed or 0, echo=lambda s: console.print(s))
        _write(out, rep, indent=2, default=str)
        console.print(f"{rep['streams']} streams, {rep['junk_readings']} junk readings, "
                      f"{rep['violating_streams']} violating, {rep['wall_s']:.0f} s; wrote {out}")
        raise typer.Exit(1 if rep["violating_streams"] else 0)
    if late:
        from .contract import run_late
        rep = run_late(late, seed or 0, echo=lambda s: console.print(s))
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
        rep = run_live_memory(live_hours, echo=lambda s: console.print(s))
        _write(out, rep, indent=2)
        console.print(f"{rep['hours']:g} h in {rep['wall_s']:.0f} s: "
                      f"{rep.get('growth_after_30min_mb', float('nan')):+.1f} MB after minute 30 "
                      f"({rep.get('slope_mb_per_hour', float('nan')):+.2f} MB/h); wrote {out}")
        return
    if gnss:
        from .bench_real import run_gnss_bench
        try:
            rep = run_gnss_bench(echo=lambda s: console.print(s, soft_wrap=True))
        except FileNotFoundError as e:   # DatasetNotFound
            _fail(str(e))
        _write(out, rep, indent=2)
        console.print(f"wrote {out}")
        return
    if outage:
        from .bench import run_outage
        rep = run_outage(outage, echo=lambda s: console.print(s))
        _write(out, rep, indent=2)
        console.print(f"mean NEES {rep['mean_nees']:.2f}, pooled 3-sigma cover "
                      f"{[round(c, 3) for c in rep['pooled_coverage_3sigma']]}; wrote {out}")
        return
    from .bench import run_bench
    if real:
        from .bench_real import run_real_bench   # before the hours of runs
    kinds = {"fixed": ("fixed_lag",), "fixed_lag": ("fixed_lag",), "full": ("full",),
             "both": ("fixed_lag", "full")}
    if smoother not in kinds:
        _fail(f"--smoother must be fixed, full or both (got {smoother!r})")
    report = run_bench(scenario, _sensor_list(sensors), duration_s=duration, seed=seed,
                       smoothers=kinds[smoother], delayed=delayed, echo=lambda s: console.print(s))
    if real:
        report["real"] = run_real_bench(out_md=real_md, echo=lambda s: console.print(s))
    _write(out, report, indent=2)
    console.print_json(json.dumps({k: v for k, v in report.items() if k != "real"}))
    console.print(f"wrote {out}")


if __name__ == "__main__":  # pragma: no cover
    app(prog_name="allsource bench")
