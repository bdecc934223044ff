"""A progress bar with the time left, on stderr, for the commands that run
longer than a few seconds (rich; nothing is drawn when stderr is not a terminal).
It redraws only when the caller reports progress: rich's refresh thread would
take the interpreter lock in the middle of the updates the bench times (10 %
on Scenario 1's median update)."""

from __future__ import annotations

from contextlib import contextmanager

PIPE_WIDTH = 10_000   # piped output is read by programs and pagers: never truncate a table


def help_example(*lines: str) -> str:
    """A command's --help epilog: command lines shown as written (click's \\b keeps them unwrapped)."""
    return "Example:\n\n\b\n" + "\n".join(f"  {x}" for x in lines)


class LazyConsole:
    """A rich Console made on first use (importing rich costs a tenth of a second, which
    `--help` should not pay): as wide as the terminal (at least 110 columns), or
    PIPE_WIDTH when the output is not a terminal."""

    def __init__(self, stderr: bool = False):
        self._stderr, self._console = stderr, None

    def __getattr__(self, name):
        if self._console is None:
            from rich.console import Console
            probe = Console(stderr=self._stderr)
            width = max(probe.width, 110) if probe.is_terminal else PIPE_WIDTH
            self._console = Console(stderr=self._stderr, width=width)
        return getattr(self._console, name)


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


__all__ = ["LazyConsole", "help_example", "progress_bar", "reporting"]
