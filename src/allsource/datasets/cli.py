"""`allsource dataset ...`: list the real data sets and convert them.
Thin: every command calls into allsource.datasets."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(help="Real data sets: list them, convert them into a measurement log, rig and truth.",
                  no_args_is_help=True)
console = Console()


@app.command("list")
def list_() -> None:
    """The data sets a converter exists for, and whether their files are here."""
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


@app.command()
def convert(name: str = typer.Argument(..., help="data set name (see `allsource dataset list`)"),
            out: Path = typer.Option(..., "--out", "-o", help="output folder"),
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
