"""A progress bar with the time left, on stderr, for the commands that run
longer than a few seconds (rich; nothing is drawn when stderr is not a terminal).
It redraws only when the caller reports progress: rich's refresh thread would
take the interpreter lock in the middle of the updates the bench times (10 %
on Scenario 1's median update)."""

from __future__ import annotations

from contextlib import contextmanager


@contextmanager
def progress_bar(description: str, total: float, enabled: bool = True):
    """Yields update(done, description=None): call it with the amount done so far
    (same unit as total), and a new description when it changes."""
    from rich.console import Console
    console = Console(stderr=True)
    if not enabled or not console.is_terminal:
        yield lambda done, description=None: None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f} %"),
                  TimeElapsedColumn(), TextColumn("left"), TimeRemainingColumn(), transient=True,
                  console=console, auto_refresh=False) as p:
        task = p.add_task(description, total=max(total, 1e-9))

        def update(done, description=None):
            p.update(task, completed=min(done, total),
                     **({} if description is None else {"description": description}))
            p.refresh()
        yield update


def reporting(measurements, update, offset: float = 0.0, every: int = 2000):
    """The readings, in order, calling update(offset + arrival time) every
    `every` of them: a stream's progress for progress_bar."""
    for i, m in enumerate(measurements):
        if i % every == 0:
            update(offset + m.t_arrival)
        yield m


__all__ = ["progress_bar", "reporting"]
