"""Shared test fixtures."""

from __future__ import annotations

import os
from pathlib import Path

import gtsam
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
# the real data sets: $ALLSOURCE_DATA (as the library's loaders), else ../shared/data
SHARED_DATA = Path(os.environ.get("ALLSOURCE_DATA") or ROOT.parent / "shared" / "data")
GTSAM_DATA = Path(gtsam.__file__).parent / "Data"


def pytest_configure(config):
    config.addinivalue_line("markers", "needs_data(*paths): files or folders under ../shared/data the test reads")


@pytest.fixture
def shared_data(request, monkeypatch) -> Path:
    """The real data folder ($ALLSOURCE_DATA, else ../shared/data), or a skip
    with the reason when it (or a path the test's `needs_data` marker names)
    is absent. Loaders that look the folder up themselves are pointed at the
    same one."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent")
    marker = request.node.get_closest_marker("needs_data")
    for rel in marker.args if marker else ():
        if not (SHARED_DATA / rel).exists():
            pytest.skip(f"real data {SHARED_DATA / rel} is absent")
    monkeypatch.setenv("ALLSOURCE_DATA", str(SHARED_DATA))
    return SHARED_DATA


@pytest.fixture
def gtsam_data() -> Path:
    if not GTSAM_DATA.is_dir():
        pytest.skip(f"the gtsam wheel has no Data/ folder at {GTSAM_DATA}")
    return GTSAM_DATA


def cli_run_and_eval(folder: Path) -> dict:
    """`allsource run` on a converted folder's rig and log, then `allsource eval` against
    its truth, as a user does: eval's stats."""
    import json
    from typer.testing import CliRunner
    from allsource.cli import app
    r = CliRunner().invoke(app, ["run", str(folder / "rig.yaml"), str(folder / "measurements.parquet"),
                                 "--out", str(folder / "run")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["eval", str(folder / "run" / "solutions.txt"), str(folder / "truth.tum"),
                                 "--json", str(folder / "e.json")])
    assert r.exit_code == 0, r.output
    return json.loads((folder / "e.json").read_text())["stats"]


def numerical_jacobians(f, args, eps=1e-6):
    """Central differences of f(*args) -> vector, w.r.t. each argument on its
    manifold: Pose3 / Rot3 by retract (GTSAM's right perturbation), vectors
    and floats additively."""
    out = []
    for i, a in enumerate(args):
        if hasattr(a, "retract"):
            dim = len(a.localCoordinates(a))
            plus = lambda d: a.retract(d)  # noqa: E731
        else:
            a = np.atleast_1d(np.asarray(a, float))
            dim = a.size
            scalar = np.ndim(args[i]) == 0
            plus = (lambda d: float(a[0] + d[0])) if scalar else (lambda d: a + d)  # noqa: E731
        cols = []
        for j in range(dim):
            d = np.zeros(dim); d[j] = eps
            fp = f(*[plus(d) if k == i else x for k, x in enumerate(args)])
            fm = f(*[plus(-d) if k == i else x for k, x in enumerate(args)])
            cols.append((np.asarray(fp) - np.asarray(fm)) / (2 * eps))
        out.append(np.column_stack(cols))
    return out
