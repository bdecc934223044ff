"""`allsource dataset ...`: list the real data sets and convert them.
Thin: every command calls into allsource.datasets."""

from __future__ import annotations

import math
from pathlib import Path

import typer

from ..progress import LazyConsole, help_example as _example

# imports inside the commands: `allsource --help` mounts this group (the pattern of allsource/cli.py)
app = typer.Typer(help="Real data sets: list them, convert them into a measurement log, rig and truth.",
                  no_args_is_help=True, epilog=_example("allsource dataset list"))
console = LazyConsole()


@app.command("list", epilog=_example("allsource dataset list"))
def list_() -> None:
    """The data sets a converter exists for, and whether their files are here."""
    from rich.table import Table
    from . import describe, load
    from .paths import DatasetNotFound, gtsam_data_dir, shared_data_dir
    t = Table("name", "contents", "available")
    for name, text in describe().items():
        try:
            load(name)
            ok = "yes"
        except (DatasetNotFound, FileNotFoundError) as e:
            ok = f"no: {e}"
        except Exception as e:  # noqa: BLE001 - shown to the user, not hidden
            ok = f"error: {type(e).__name__}: {e}"
        t.add_row(name, text, ok)
    console.print(t)
    console.print(f"gtsam data: {gtsam_data_dir()}\nshared data: {shared_data_dir()} "
                  "(set ALLSOURCE_DATA to point elsewhere)")


@app.command(epilog=_example("allsource dataset convert plaza1 --out out/plaza1"))
def convert(name: str = typer.Argument(..., help="data set name (see `allsource dataset list`)"),
            out: Path = typer.Option(Path("out/dataset"), "--out", "-o", help="output folder"),
            duration: float = typer.Option(None, help="keep only the first DURATION seconds")) -> None:
    """Write measurements.parquet, rig.yaml and truth.tum for data set NAME."""
    from . import convert as do_convert, names
    from .paths import DatasetNotFound
    if name not in names():
        console.print(f"[red]unknown data set {name!r}; known: {', '.join(names())}[/red]")
        raise typer.Exit(2)
    try:
        paths = do_convert(name, out, **({} if duration is None else {"duration_s": duration}))
    except (DatasetNotFound, FileNotFoundError, ValueError) as e:
        console.print(f"[red]{e}[/red]")
        raise typer.Exit(1)
    for k, p in paths.items():
        console.print(f"{k}: {p}")


def _robust_option(text: str) -> dict | None:
    """'cauchy:1.0' -> the rig's robust block; 'none' -> None."""
    from ..rig import RobustLoss
    if text.strip().lower() == "none":
        return None
    kind, _, thr = text.partition(":")
    try:
        return RobustLoss(kind=kind.strip().lower(), **({"threshold": float(thr)} if thr else {})).model_dump()
    except ValueError as e:
        raise ValueError(f"--robust {text!r}: KIND[:THRESHOLD] or none ({e})") from None


def _height_option(text: str | None) -> tuple[float, float] | None:
    """'7' or '7:5' -> (7.0, 5.0)."""
    if text is None:
        return None
    h, _, sig = text.partition(":")
    try:
        out = (float(h), float(sig) if sig else 5.0)
    except ValueError:
        out = (math.nan, math.nan)
    if not all(map(math.isfinite, out)) or out[1] <= 0:
        raise ValueError(f"--height {text!r}: HEIGHT[:SIGMA] in metres, sigma above 0")
    return out


@app.command(epilog=_example("allsource dataset rinex TST.obs --nav TST.20n --nav TST.20b --out out/rinex"))
def rinex(obs: Path = typer.Argument(..., help="RINEX 3 observation file"),
          nav: list[Path] = typer.Option(..., "--nav", help="broadcast navigation file (repeat for each)"),
          out: Path = typer.Option(Path("out/rinex"), "--out", "-o", help="output folder"),
          truth: Path = typer.Option(None, help="truth file, its layout detected: UrbanNav 2019 (week, seconds "
                                     "of week, lat, lon, height) or 2020, tow lat lon height, TUM, a CSV with "
                                     "a header"),
          mixture: bool = typer.Option(False, "--mixture", help="the adaptive Gaussian mixture on the pseudo-ranges"),
          robust: str = typer.Option("cauchy:1.0", help="robust loss on the pseudo-ranges and Doppler, "
                                     "KIND[:THRESHOLD in sigmas], or none (Gaussian)"),
          height: str = typer.Option(None, help="a ground vehicle: the ellipsoidal height (m) of the road its "
                                     "antenna stays near, HEIGHT[:SIGMA] (sigma 5 m), held by a soft plane"),
          ground_vehicle: bool = typer.Option(True, help="a ground vehicle: its vertical speed held near zero "
                                              "(sigma 0.3 m/s) and its up acceleration 0.3 m/s^2/sqrt(Hz), "
                                              "no road height needed; --no-ground-vehicle for a drone"),
          doppler: bool = typer.Option(True, help="Doppler as delta_range readings"),
          clock_per_system: bool = typer.Option(False, help="a receiver clock per constellation instead of "
                                                "one clock with an inter-system bias per other constellation"),
          signals: str = typer.Option(None, help="code signal per system instead of the default choice, "
                                      "e.g. G:C1C,C:C2I (systems G R E C J)"),
          keep_screened: bool = typer.Option(False, help="write the ranges the per-epoch fix's chi-square "
                                             "test screens out as readings too (default: left out, counted; "
                                             "kept with --height, whose plane lets the graph weigh them)"),
          elevation_mask: float = typer.Option(15.0, help="degrees"),
          cn0_mask: float = typer.Option(20.0, help="dB-Hz")) -> None:
    """Raw GNSS into a log and rig: corrected pseudo-ranges (one receiver clock, an inter-system bias per
    other constellation) and Doppler per satellite, each with its elevation / C/N0 sigma, and the per-epoch WLS fix (wls.csv)."""
    import numpy as np
    from ..gnss.rinex import RinexError, obs_time_span, parse_signals
    from ..gnss.solve import Settings
    from .base import write_dataset
    from .gnss_truth import read_truth
    from .rinex import GROUND_VEHICLE, load_rinex
    lla, local, t_range = None, None, None
    try:
        loss = _robust_option(robust)
        h = _height_option(height)
        if truth is not None:
            tr = read_truth(truth, obs_time_span(obs))
            console.print(f"truth: {tr.layout}")
            t_range = (float(tr.t.min()), float(tr.t.max()))
            if tr.lla is not None:
                lla = np.column_stack([tr.t, tr.lla])
            else:
                local = (tr.t, tr.local)
        # the fix screens without the road's height: with the plane, the graph's own loss does
        # better with every range (UrbanNav 2019: 2.96 / 3.89 m against 3.61 / 4.41 m screened)
        st = Settings(elevation_mask_deg=elevation_mask, cn0_mask=cn0_mask,
                      drop_screened=not keep_screened and h is None)
        ds = load_rinex(obs, nav, lla, t_range, st,
                        doppler=doppler, name=obs.stem, mixture=True if mixture else None,
                        signals=parse_signals(signals), truth_local=local, robust=loss, height=h,
                        vehicle=GROUND_VEHICLE if ground_vehicle else None, shared_clock=not clock_per_system)
        paths = write_dataset(ds, out)
    except (RinexError, ValueError, OSError) as e:
        console.print(f"[red]{e}[/red]")
        raise typer.Exit(2)
    for n in ds.notes:
        console.print(f"[yellow]{n}[/yellow]" if n.startswith("warning:") else n)
    for k, p in paths.items():
        console.print(f"{k}: {p}")
