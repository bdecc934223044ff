"""What every converter returns, and writing it to disk."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..measurement import Measurement, sort_by_arrival, write_log
from ..rig import Rig, dump_rig


@dataclass
class GroundTruth:
    """Reference trajectory: times (N,), positions (N,3), rotations (N,3,3)
    (None: position-only truth, written as a 4-column TUM file).

    `frame` says what it is the pose of and in which frame; `same_frame` is
    True when it is expressed in the rig's navigation frame (no alignment is
    needed to compare), False when an SE(3) alignment must be estimated."""
    t: np.ndarray
    p: np.ndarray
    R: np.ndarray | None
    frame: str = ""
    same_frame: bool = False

    def __iter__(self):
        return iter((self.t, self.p, self.R))


@dataclass
class Dataset:
    """A converted data set. Unpacks as (rig, measurements, truth)."""
    name: str
    rig: Rig
    measurements: list[Measurement]
    truth: GroundTruth
    notes: list[str] = field(default_factory=list)
    extra: dict = field(default_factory=dict)

    def __iter__(self):
        return iter((self.rig, self.measurements, self.truth))

    @property
    def duration_s(self) -> float:
        ts = [m.t_valid for m in self.measurements]
        return float(max(ts) - min(ts)) if ts else 0.0

    def sensor_ids(self) -> list[str]:
        return [s.id for s in self.rig.sensors if s.enabled]


def write_dataset(ds: Dataset, out_dir: str | Path) -> dict[str, Path]:
    """measurements.parquet, rig.yaml, truth.tum in out_dir, plus one CSV
    (t, x, y, z) per (times, positions) pair in ds.extra (e.g. KITTI's
    held-out fixes)."""
    from ..trajectory_io import write_truth_meta, write_tum
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "measurements": write_log(out / "measurements.parquet", sort_by_arrival(ds.measurements)),
        "rig": dump_rig(ds.rig, out / "rig.yaml"),
        "truth": write_tum(out / "truth.tum", *ds.truth),
    }
    paths["truth_meta"] = write_truth_meta(paths["truth"], ds.truth.frame, ds.truth.same_frame)
    for key, val in ds.extra.items():
        if (isinstance(val, tuple) and len(val) == 2 and np.ndim(val[0]) == 1
                and np.shape(val[1]) == (len(val[0]), 3)):
            paths[key] = out / f"{key}.csv"
            np.savetxt(paths[key], np.column_stack(val), fmt="%.9f", delimiter=",", header="t,x,y,z")
    return paths
