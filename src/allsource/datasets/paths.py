"""Where the real data sets live by default (every loader also takes paths).

- the gtsam wheel's example data: `<gtsam package>/Data`;
- the larger shared folder: `$ALLSOURCE_DATA`, else `../shared/data` next to
  the project (or the current directory).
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
    here = Path(__file__).resolve()
    candidates = [Path.cwd().parent / "shared" / "data", Path.cwd() / "shared" / "data"]
    candidates += [p.parent / "shared" / "data" for p in here.parents]
    for c in candidates:
        if c.is_dir():
            return c
    return candidates[0]


def require(path: Path, what: str) -> Path:
    path = Path(path)
    if not path.exists():
        raise DatasetNotFound(f"{what}: {path} not found")
    return path
