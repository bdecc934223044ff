"""Where the real data sets live by default (every loader also takes paths).

- the gtsam wheel's example data: `<gtsam package>/Data`;
- the larger shared folder: `$ALLSOURCE_DATA`, else `shared/data` in the
  current directory or its parent, else beside a source checkout the package
  runs from (an installed package does not search above site-packages).
"""

from __future__ import annotations

import os
from pathlib import Path


class DatasetNotFound(FileNotFoundError):
    """A data file a converter needs is missing; the message names it."""


def gtsam_data_dir() -> Path:
    import gtsam
    return Path(gtsam.__file__).parent / "Data"


def shared_data_dir() -> Path:
    env = os.environ.get("ALLSOURCE_DATA")
    if env:
        return Path(env)
    candidates = [Path.cwd().parent / "shared" / "data", Path.cwd() / "shared" / "data"]
    checkout = Path(__file__).resolve().parents[3]     # src/allsource/datasets/paths.py -> the checkout
    if (checkout / "pyproject.toml").is_file():
        candidates.append(checkout.parent / "shared" / "data")
    for c in candidates:
        if c.is_dir():
            return c
    return candidates[0]


def require(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.exists():
        raise DatasetNotFound(f"{what}: {path} not found")
    return path
