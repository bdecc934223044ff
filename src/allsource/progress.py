"""A progress bar with the time left, on stderr, for the commands that run
longer than a few seconds (rich; nothing is drawn when stderr is not a terminal)."""

from __future__ import annotations

from contextlib import contextmanager


@contextmanager
def progress_bar(description: str, total: float, enabled: bool = True):
    """Yields update(done): call it with the amount done so far (same unit as total)."""
    if not enabled:
        yield lambda done: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f} %"),
                  TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(), transient=True,
                  console=Console(stderr=True)) as p:
        task = p.add_task(description, total=max(total, 1e-9))
        yield lambda done: p.update(task, completed=min(done, total))


__all__ = ["progress_bar"]
