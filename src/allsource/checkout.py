"""The source checkout's `benchmarks/` (the paper's experiments, the real-data
benchmark): not part of the installed library. Found in the current directory
or a parent, or beside the source the package runs from (an editable install);
its root is put on sys.path so `import benchmarks` works."""

from __future__ import annotations

import sys
from pathlib import Path


class NoCheckout(RuntimeError):
    """The command needs the repository's benchmarks/ folder."""


def benchmarks_root() -> Path | None:
    here = Path.cwd().resolve()
    candidates = [here, *here.parents]
    source = Path(__file__).resolve().parents[2]     # src/allsource/checkout.py -> the checkout
    candidates.append(source)
    for c in candidates:
        if (c / "benchmarks" / "__init__.py").is_file() and (c / "pyproject.toml").is_file():
            return c
    return None


def import_benchmarks(module: str):
    """`benchmarks.<module>`, or NoCheckout naming what to do."""
    import importlib
    root = benchmarks_root()
    if root is None:
        raise NoCheckout("this command runs the benchmarks/ folder of a source checkout: run it from "
                         "a clone of the repository (git clone ...; cd allsource)")
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return importlib.import_module(f"benchmarks.{module}")
