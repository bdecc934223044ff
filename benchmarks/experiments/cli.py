"""`allsource experiment ...`: the paper's two experiments (the installed CLI
runs it as `python -m benchmarks.experiments.cli` in the source checkout).
Thin: every command is one library call."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import typer

from allsource.progress import help_example as _example

app = typer.Typer(help="The paper's experiments on the simulator (section V).", no_args_is_help=True,
                  add_completion=False, rich_markup_mode=None,
                  epilog=_example("allsource experiment scenario1 --seeds 21,22,23"))


def _quiet():
    # switched-off sensors' readings are rejected by the live estimator by design, and
    # candidate subsets without a shared clock sensor say so once per replay
    logging.getLogger("allsource.core").setLevel(logging.ERROR)
    logging.getLogger("allsource.sensors").setLevel(logging.ERROR)


def _seed_list(text: str) -> list[int]:
    from .seeds import parse_seeds
    try:
        return parse_seeds(text)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None


@app.command("scenario1", epilog=_example(
    "allsource experiment scenario1 --seed 21 --oracle none --out runs/scenario1"))
def scenario1(out: Path = typer.Option(Path("runs/scenario1"), help="output folder"),
              duration: Optional[float] = typer.Option(None, help="route length, s (default: the scenario's 420)"),
              requirement: float = typer.Option(0.075, help="drift-rate requirement, m/s"),
              oracle: str = typer.Option("full", help="full | window | none"),
              workers: int = typer.Option(3, min=1, help="processes for the candidates (full runs use at most 2)"),
              seed: Optional[int] = typer.Option(None),
              seeds: Optional[str] = typer.Option(None, help="comma-separated seeds: one full experiment each, "
                                                  "then the checks on the RMS means over them")):
    """Initial selection among 7 sensors: the tree (Fig. 6), regret, PNG."""
    _quiet()
    if oracle not in ("full", "window", "none"):
        raise typer.BadParameter("oracle must be full, window or none")
    if seeds is not None:
        if seed is not None or oracle != "full":
            raise typer.BadParameter("--seeds runs the full oracle per seed; it does not combine with --seed or --oracle")
        from .scenario1 import run_scenario1_seeds
        run_scenario1_seeds(out, _seed_list(seeds), duration, requirement, workers, echo=typer.echo)
        return
    from .scenario1 import run_scenario1
    run_scenario1(out, duration, requirement, workers, oracle, seed, echo=typer.echo)


@app.command("scenario2", epilog=_example("allsource experiment scenario2 --seed 22 --out runs/scenario2"))
def scenario2(out: Path = typer.Option(Path("runs/scenario2"), help="output folder"),
              duration: Optional[float] = typer.Option(None, help="route length, s (default: the scenario's 426)"),
              budgets: str = typer.Option("8,9", help="comma-separated sensor limits, one live run each"),
              workers: int = typer.Option(3, min=1, help="processes for the candidates (full runs use at most 2)"),
              seed: Optional[int] = typer.Option(None),
              seeds: Optional[str] = typer.Option(None, help="comma-separated seeds: one experiment each, "
                                                  "then the RMS per limit over them")):
    """Plug-and-play: re-selection at every availability change (Fig. 9)."""
    _quiet()
    try:
        ks = tuple(int(x) for x in budgets.split(",") if x.strip())
    except ValueError:
        raise typer.BadParameter(f"budgets must be integers, got {budgets!r}") from None
    if seeds is not None:
        if seed is not None:
            raise typer.BadParameter("give --seed or --seeds, not both")
        from .scenario2 import run_scenario2_seeds
        run_scenario2_seeds(out, _seed_list(seeds), duration, ks, workers, echo=typer.echo)
        return
    from .scenario2 import run_scenario2
    run_scenario2(out, duration, ks, workers=workers, seed=seed, echo=typer.echo)


@app.command("selection-index", epilog=_example(
    "allsource experiment selection-index --seeds 31,32 --duration 120 --out runs/selection-index"))
def selection_index(seeds: str = typer.Option(..., help="comma-separated seeds of Scenario 1"),
                    duration: Optional[float] = typer.Option(120.0, help="route length, s"),
                    out: Path = typer.Option(Path("runs/selection-index"), help="output folder (a folder per "
                                             "seed: its window figures and full-run cache, so a rerun resumes)"),
                    workers: int = typer.Option(1, min=1, help="processes for the window replays and full runs "
                                                "(full runs use at most 2)"),
                    full_runs_cache: Optional[Path] = typer.Option(
                        None, help="another full-runs folder of the same seed (e.g. scenario1's "
                        "OUT/full_runs), read only: its finished runs of this draw and code are reused"),
                    from_study: Optional[Path] = typer.Option(
                        None, help="a finished study's folder, read only: every index's tables from its window "
                        "figures and full runs, whatever code made them (no replay, no full run)")):
    """Candidate observability indices against the full-run RMS of every Scenario-1 subset:
    Spearman, and the tree, greedy and exhaustive selection with each index."""
    seed_list = _seed_list(seeds)
    if full_runs_cache is not None and len(seed_list) != 1:
        raise typer.BadParameter("a full-runs cache belongs to one seed: give one seed with --full-runs-cache")
    if from_study is not None and full_runs_cache is not None:
        raise typer.BadParameter("--from-study makes no run: it takes no --full-runs-cache")
    _quiet()
    from .selection_index import run_selection_index, tables_from_cache
    if from_study is not None:
        tables_from_cache(from_study, seed_list, out, duration, echo=typer.echo)
    else:
        run_selection_index(out, seed_list, duration, workers, full_runs_cache, echo=typer.echo)


@app.command("scenario1-timing", epilog=_example("allsource experiment scenario1-timing --workers 2"))
def scenario1_timing(workers: int = typer.Option(3, min=1), oracle: bool = typer.Option(True)):
    """Time Scenario 1's selection: whole tree, each budget, exhaustive oracle."""
    _quiet()
    from .scenario1 import time_selection
    time_selection(workers=workers, oracle=oracle, echo=typer.echo)


@app.command("scenario2-timing", epilog=_example("allsource experiment scenario2-timing --max-sensors 8"))
def scenario2_timing(max_sensors: int = typer.Option(8, min=1), oracle: bool = typer.Option(True),
                     workers: int = typer.Option(3, min=1)):
    """Time Scenario 2's initial selection: tree versus exhaustive oracle."""
    _quiet()
    from .scenario2 import time_initial_selection
    time_initial_selection(max_sensors, oracle=oracle, workers=workers, echo=typer.echo)


@app.command("speedup", epilog=_example("allsource experiment speedup --workers 2"))
def speedup(workers: int = typer.Option(3, min=1, help="processes for the candidates")):
    """Parallel evaluation: the Scenario-1 tree serially vs on a process pool (and Ray)."""
    _quiet()
    from .scenario1 import parallel_speedup
    parallel_speedup(workers=workers, echo=typer.echo)



@app.command("features", epilog=_example(
    "allsource experiment features --duration 180 --seeds 11,12,13 --out runs/features"))
def features_cmd(duration: float = typer.Option(180.0, help="s of the route"),
                 cap: int = typer.Option(100, help="features a frame the selection keeps"),
                 scenario: str = typer.Option("cameras", help="built-in scenario or YAML file (scenario1: all "
                                              "7 sensors, the paper's Fig. 8)"),
                 out: Optional[Path] = typer.Option(None, help="folder for the runs"),
                 seeds: Optional[str] = typer.Option(None, help="comma-separated seeds: the ratios over several "
                                                     "draws (needs --out)"),
                 selection: list[str] = typer.Option([], help="NAME=VALUE selection setting of the selection "
                                                     "run (e.g. min_mature=40); repeatable"),
                 tracker: list[str] = typer.Option([], help="NAME=VALUE simulated-camera sim.truth setting for "
                                                   "all runs (e.g. tracks_moving=150); repeatable")):
    """Measurement selection on the cameras (paper Fig. 8): RMS and update-time ratios with and
    without it."""
    import json
    from . import features
    try:
        seed_list = None if seeds is None else _seed_list(seeds)
        sel, trk = features.check_settings(scenario, selection, tracker, seed_list, out)
    except (ValueError, typer.BadParameter) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    _quiet()
    if seed_list is not None:
        features.run_seeds(duration, seed_list, cap, out, scenario, selection=sel, tracker=trk)
        return
    typer.echo(json.dumps(features.run(duration, cap, out, scenario, selection=sel, tracker=trk), indent=2))


@app.command("euroc-vio", epilog=_example("allsource experiment euroc-vio --frame-step 4"))
def euroc_vio_cmd(features: Optional[Path] = typer.Option(None, help="feature-track CSV (default: the shared "
                                                          "data's)"),
                  gt: Optional[Path] = typer.Option(None, help="ground truth (default: the shared data's)"),
                  imu_only: bool = typer.Option(False, "--imu-only", help="the IMU alone, for the baseline"),
                  frame_step: int = typer.Option(4, min=1, help="use every n-th camera frame (4: 5 Hz, near the "
                                                 "paper's 4 Hz cameras)")):
    """EuRoC V1_01_easy, first 30 s, IMU + monocular features: ATE and the stage counts."""
    import json
    from .euroc_vio import run
    typer.echo(json.dumps(run(None if features is None else str(features), None if gt is None else str(gt),
                              ("imu",) if imu_only else ("imu", "cam0"), frame_step=frame_step), indent=2))


if __name__ == "__main__":  # pragma: no cover
    app(prog_name="allsource experiment")
