"""Converters from real data sets into the measurement log, the rig and a
ground-truth trajectory. Each module has a `load_<name>(...)` taking paths
(defaulting to the gtsam wheel's Data/ and ../shared/data); `convert(name,
out_dir)` writes measurements.parquet, rig.yaml and truth.tum."""

from __future__ import annotations

from pathlib import Path

from typing import TYPE_CHECKING

from .paths import DatasetNotFound, gtsam_data_dir, shared_data_dir

if TYPE_CHECKING:
    from .base import Dataset


def __getattr__(name: str):
    # base.py imports numpy, pyarrow and the rig: only when used (`allsource --help` mounts this package's CLI)
    if name in ("Dataset", "GroundTruth", "write_dataset"):
        from . import base
        return getattr(base, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _loaders():
    from .comma2k19 import load_comma2k19
    from .euroc import load_euroc
    from .kitti import load_kitti
    from .librsf import load_m3500
    from .plaza import load_plaza
    from .rinex import load_urbannav_tst
    return {
        "kitti00": (load_kitti, {}, "KITTI 00: IMU 100 Hz + GPS (every 10th fix), gtsam example protocol"),
        "euroc_v101": (load_euroc, {}, "EuRoC V1_01_easy 30 s: IMU 200 Hz + monocular feature tracks 20 Hz"),
        "plaza1": (load_plaza, {"which": 1}, "Plaza 1: wheel odometry 5 Hz + ranges to 4 beacons"),
        "plaza2": (load_plaza, {"which": 2}, "Plaza 2: wheel odometry 10 Hz + ranges to 4 beacons"),
        "comma2k19": (load_comma2k19, {}, "comma2k19 example: IMU, magnetometer, CAN speed, u-blox fixes"),
        "m3500_heavy_tailed": (load_m3500, {"kind": "heavy-tailed"}, "libRSF M3500: planar twist odometry + "
                               "ranges with heavy-tailed errors"),
        "m3500_multimodal": (load_m3500, {"kind": "multimodal"}, "libRSF M3500, multimodal range errors"),
        "m3500_skewed": (load_m3500, {"kind": "skewed"}, "libRSF M3500, skewed range errors"),
        "urbannav_tst2": (load_urbannav_tst, {}, "UrbanNav TST 2020: static u-blox in an urban canyon, RINEX "
                          "(GPS, GLONASS, Galileo, BeiDou pseudo-ranges + Doppler), surveyed point"),
        "urbannav_tst2_mixture": (load_urbannav_tst, {"mixture": True}, "UrbanNav TST 2020 with the adaptive "
                                  "mixture on the pseudo-ranges"),
    }


def names() -> list[str]:
    return list(_loaders())


def describe() -> dict[str, str]:
    return {k: v[2] for k, v in _loaders().items()}


def load(name: str, **kwargs) -> Dataset:
    try:
        fn, defaults, _ = _loaders()[name]
    except KeyError:
        raise KeyError(f"unknown data set {name!r} (known: {', '.join(names())})") from None
    return fn(**{**defaults, **kwargs})


def convert(name: str, out_dir: str | Path, **kwargs) -> dict[str, Path]:
    """Convert a data set into out_dir: measurements.parquet, rig.yaml, truth.tum."""
    from .base import write_dataset
    return write_dataset(load(name, **kwargs), out_dir)


__all__ = ["Dataset", "GroundTruth", "DatasetNotFound", "convert", "load", "names", "describe",
           "write_dataset", "gtsam_data_dir", "shared_data_dir"]
