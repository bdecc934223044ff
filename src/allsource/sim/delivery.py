"""Re-deliver a measurement stream with other arrival times (latency tests)."""

from __future__ import annotations

import numpy as np

from ..measurement import Measurement, sort_by_arrival
from ..rig import Rig
from ..registry import default_registry


def with_latency(rig: Rig, measurements: list[Measurement], max_latency_s: float, seed: int = 0,
                 sensors: list[str] | None = None, delayed: bool = True):
    """The same readings, the chosen sensors (default: all but the motion sources) arriving
    U(0, max_latency_s) after their validity time when `delayed`, at once
    otherwise. Both versions declare latency_s = max_latency_s in the rig so the
    estimator's decisions depend only on the data, not on the arrival order."""
    if sensors is None:
        reg = default_registry()
        sensors = [s.id for s in rig.sensors if reg.get(s.type).info.factor_class != "motion"]
    ids = set(sensors)
    rig2 = rig.model_copy(update={"sensors": [
        s.model_copy(update={"latency_s": max_latency_s}) if s.id in ids else s for s in rig.sensors]})
    rng = np.random.default_rng(seed)
    out = []
    for m in measurements:
        if m.sensor_id in ids:
            lat = rng.uniform(0.0, max_latency_s) if delayed else 0.0
            m = Measurement(m.sensor_id, m.t_valid, m.t_valid + lat, m.value, m.covariance)
        out.append(m)
    return rig2, sort_by_arrival(out)
