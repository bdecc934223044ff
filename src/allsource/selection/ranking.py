"""Heuristic sensor ranking (paper IV-A.1).

Order, high to low:
  tier 0  the motion source (IMU): it provides the process model;
  tier 1  absolute position sensors (global, observing position, >= 3 dof)
          whose signal is there (readings in at least `signal_min` of the
          expected slots of the window), e.g. GNSS fixes or a map-matching
          magnetometer: they are what bounds the drift over the horizon. An
          ambiguous one (several candidate peaks a fix) ranks lower within
          the tier (its quality), not below the relative sensors: its
          mixture resolves the peaks at the current estimate;
  tier 2  the rest, by score = dof x quality x signal, where dof and the
          kind of information come from the plugin's SensorInfo, signal is the
          fraction of expected readings present in the window (opportunistic
          sensors score low) and quality is a dynamic figure in (0, 1] (e.g.
          camera track length) from an optional hook.
Scores within 0.05 of each other are a tie (two side cameras are alike), broken
by the higher rate, then the id. `pins` ({sensor id: N}, from the
rig's `selection: {pins: ...}` block) puts a sensor at position N (1 = first)
whatever the heuristic says.

Quality hooks: a plugin class may define
    @classmethod
    def selection_quality(cls, config, measurements, window_s) -> float | None
or one can be registered here with @quality_hook("type"). None or no hook
means quality 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..registry import SensorRegistry, default_registry

QualityFn = Callable[[object, list, float], "float | None"]
_QUALITY: dict[str, QualityFn] = {}


def quality_hook(type_name: str):
    """Register a dynamic-quality function for a sensor type."""
    def deco(fn: QualityFn) -> QualityFn:
        _QUALITY[type_name] = fn
        return fn
    return deco


@dataclass(frozen=True)
class RankedSensor:
    id: str
    type: str
    tier: int
    score: float
    dof: int
    signal: float
    quality: float
    pinned: int | None = None

    def describe(self) -> str:
        why = {0: "motion source", 1: "absolute, signal present", 2: "by dof x quality x signal"}[self.tier]
        pin = f", pinned at {self.pinned}" if self.pinned else ""
        return (f"{self.id} ({self.type}): tier {self.tier} [{why}], dof {self.dof}, "
                f"quality {self.quality:.2f}, signal {self.signal:.2f}, score {self.score:.2f}{pin}")


def _signal(cfg, ms: list, window_s: float) -> float:
    """Fraction of the expected reading times that have a reading (capped at 1)."""
    if window_s <= 0:
        return 1.0
    times = {round(m.t_valid, 6) for m in ms}
    expected = max(1.0, cfg.rate_hz * window_s)
    return float(min(1.0, len(times) / expected))


def _quality(cls, cfg, ms: list, window_s: float) -> float:
    fn = getattr(cls, "selection_quality", None)
    q = None
    if fn is not None:
        q = fn(cfg, ms, window_s)
    elif cfg.type in _QUALITY:
        q = _QUALITY[cfg.type](cfg, ms, window_s)
    if q is None or not np.isfinite(q):
        return 1.0
    return float(np.clip(q, 1e-3, 1.0))


def score_sensors(rig, measurements=None, window_s: float | None = None,
                  available=None, registry: SensorRegistry | None = None,
                  signal_min: float = 0.8, pins: dict | None = None) -> list[RankedSensor]:
    """Rank the rig's sensors (or the `available` ones); `measurements` is the
    buffered window the signal and quality figures are taken from (None: the
    static properties only)."""
    reg = registry or default_registry()
    ids = [s.id for s in rig.sensors] if available is None else list(dict.fromkeys(available))
    unknown_ids = [i for i in ids if i not in {s.id for s in rig.sensors}]
    if unknown_ids:
        raise ValueError(f"available sensors not in the rig: {unknown_ids}")
    by_sensor: dict[str, list] = {i: [] for i in ids}
    if measurements is not None:
        for m in measurements:
            if m.sensor_id in by_sensor:
                by_sensor[m.sensor_id].append(m)
        if window_s is None:
            ts = [m.t_valid for m in measurements]
            window_s = (max(ts) - min(ts)) if ts else 0.0
    unknown = set(pins or {}) - {s.id for s in rig.sensors}
    if unknown:
        raise ValueError(f"pinned ranks for unknown sensors {sorted(unknown)}")
    out = []
    for i in ids:
        cfg = rig.sensor(i)
        cls = reg.get(cfg.type)
        info = cls.info
        if measurements is None:
            sig, q = 1.0, 1.0
        else:
            sig = _signal(cfg, by_sensor[i], window_s)
            q = _quality(cls, cfg, by_sensor[i], window_s)
        if info.factor_class == "motion":
            tier = 0
        elif info.information == "global" and "position" in info.observes and info.dof >= 3 and sig >= signal_min:
            tier = 1
        else:
            tier = 2
        pinned = (pins or {}).get(i)
        if pinned is not None and (not isinstance(pinned, int) or isinstance(pinned, bool) or pinned < 1):
            raise ValueError(f"sensor {i!r}: its pinned rank must be a positive integer, got {pinned!r}")
        out.append(RankedSensor(i, cfg.type, tier, info.dof * q * sig, info.dof, sig, q, pinned))
    free = sorted((r for r in out if r.pinned is None),
                  key=lambda r: (r.tier, -round(r.score / 0.05), -rig.sensor(r.id).rate_hz, r.id))
    pinned = sorted((r for r in out if r.pinned is not None), key=lambda r: (r.pinned, r.id))
    order = list(free)
    for r in pinned:
        order.insert(min(r.pinned - 1, len(order)), r)
    return order


def rank_sensors(rig, measurements=None, window_s=None, available=None, registry=None,
                 pins=None) -> list[str]:
    """Sensor ids, highest ranked first."""
    return [r.id for r in score_sensors(rig, measurements, window_s, available, registry, pins=pins)]


# ---------------------------------------------------------------- built-in quality hooks
# For plugin types that do not define selection_quality themselves. They read
# the documented value layouts of those types.

CAMERA_REF_FEATURE_FRAMES = 1000.0   # e.g. 100 features per frame tracked 10 frames


def camera_quality(cfg, ms, window_s):
    """sqrt(features per frame x observation-weighted mean track length in
    frames / 1000): many long tracks are the valuable ones (paper IV-C), with
    diminishing returns. Values are [track_id, ...], one reading per feature
    and frame."""
    if not ms:
        return None
    frames = len({round(m.t_valid, 6) for m in ms})
    counts: dict[int, int] = {}
    for m in ms:
        k = int(m.value[0])
        counts[k] = counts.get(k, 0) + 1
    L = np.fromiter(counts.values(), float)
    weighted_len = float((L * L).sum() / L.sum())
    return float(np.sqrt((len(ms) / frames) * weighted_len / CAMERA_REF_FEATURE_FRAMES))


def magnetometer_quality(cfg, ms, window_s):
    """1 / number of candidate peaks per fix (one of K is true: an ambiguous fix)."""
    if not ms:
        return None
    return 1.0 / float(np.mean([max(1, m.value.size // 3) for m in ms]))


quality_hook("camera")(camera_quality)
quality_hook("stereo_camera")(camera_quality)
quality_hook("magnetometer")(magnetometer_quality)
