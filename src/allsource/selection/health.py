"""Sensor health monitor: finds sensors that stopped (stale), whose data froze
(the same value again and again), or whose post-fit residuals leave their
statistical bounds (normalized innovation squared above the chi-square
quantile over a window). Findings feed the re-selection policy.

Innovations are taken from the factors the estimator holds for each sensor
(its factor book keeps the sensor id of every factor, so two sensors of one
type are told apart). The statistic over a sensor's factors of the last
`window_s` is sum(||whitened residual||^2) at the current estimate, against
chi2.ppf(1 - alpha, sum of their dimensions).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2


@dataclass(frozen=True)
class Finding:
    t: float
    sensor_id: str
    kind: str          # "stale", "frozen", "innovation", "recovered"
    detail: str


@dataclass
class _Track:
    rate_hz: float
    last_arrival: float | None = None
    last_value: np.ndarray | None = None
    repeats: int = 0


class HealthMonitor:
    def __init__(self, rig, window_s: float = 10.0, stale_periods: float = 3.0, stale_min_s: float = 1.0,
                 frozen_n: int = 5, alpha: float = 1e-4, min_factors: int = 3):
        self.window_s = window_s
        self.stale_periods, self.stale_min_s = stale_periods, stale_min_s
        self.frozen_n = frozen_n
        self.alpha = alpha
        self.min_factors = min_factors
        self.tracks = {s.id: _Track(s.rate_hz) for s in rig.sensors}
        self.degraded: dict[str, str] = {}     # sensor id -> kind
        self.findings: list[Finding] = []
        self.last_stat: dict[str, tuple[float, float]] = {}   # sensor -> (NIS, bound)

    def stale_after(self, sensor_id: str) -> float:
        return max(self.stale_periods / self.tracks[sensor_id].rate_hz, self.stale_min_s)

    # ---------------------------------------------------------------- inputs
    def observe(self, m) -> list[Finding]:
        tr = self.tracks.get(m.sensor_id)
        if tr is None:
            return []
        out = []
        tr.last_arrival = m.t_arrival
        v = np.asarray(m.value)
        if tr.last_value is not None and v.shape == tr.last_value.shape and np.array_equal(v, tr.last_value):
            tr.repeats += 1
        else:
            if tr.repeats + 1 >= self.frozen_n and self.degraded.get(m.sensor_id) == "frozen":
                out.append(self._recover(m.t_arrival, m.sensor_id, "values change again"))
            tr.repeats = 0
        tr.last_value = v
        if tr.repeats + 1 >= self.frozen_n and m.sensor_id not in self.degraded:
            out.append(self._flag(m.t_arrival, m.sensor_id, "frozen", f"{tr.repeats + 1} identical readings"))
        if self.degraded.get(m.sensor_id) == "stale":
            out.append(self._recover(m.t_arrival, m.sensor_id, "readings again"))
        return out

    def check(self, t: float, est=None) -> list[Finding]:
        """Staleness at time t, and the innovation test on the live estimator."""
        out = []
        for sid, tr in self.tracks.items():
            if tr.last_arrival is None or sid in self.degraded:
                continue
            if t - tr.last_arrival > self.stale_after(sid):
                out.append(self._flag(t, sid, "stale", f"no reading for {t - tr.last_arrival:.1f} s"))
        if est is not None:
            out += self._innovations(t, est)
        return out

    # ---------------------------------------------------------------- innovations
    def _innovations(self, t: float, est) -> list[Finding]:
        out = []
        values = None
        for sid in self.tracks:
            if sid not in est.active:
                continue
            factors = est.recent_factors(sid, t - self.window_s)
            if not factors:
                continue
            if values is None:
                values = est.estimate_values()
            stat, dim, n = 0.0, 0, 0
            for f in factors:
                if not all(values.exists(k) for k in f.keys()):
                    continue
                try:
                    r = np.asarray(f.whitenedError(values)) if hasattr(f, "whitenedError") else None
                except RuntimeError:
                    r = None
                if r is None:
                    e2 = 2.0 * f.error(values)
                    d = f.dim()
                else:
                    e2, d = float(r @ r), r.size
                stat += e2
                dim += d
                n += 1
            if n < self.min_factors or dim == 0:
                continue
            bound = float(chi2.ppf(1.0 - self.alpha, dim))
            self.last_stat[sid] = (stat, bound)
            if stat > bound and sid not in self.degraded:
                out.append(self._flag(t, sid, "innovation",
                                      f"NIS {stat:.1f} > {bound:.1f} (chi2 {dim} dof, alpha {self.alpha:g})"))
            elif stat <= bound and self.degraded.get(sid) == "innovation":
                out.append(self._recover(t, sid, f"NIS {stat:.1f} <= {bound:.1f}"))
        return out

    # ---------------------------------------------------------------- bookkeeping
    def _flag(self, t, sid, kind, detail) -> Finding:
        self.degraded[sid] = kind
        f = Finding(t, sid, kind, detail)
        self.findings.append(f)
        return f

    def _recover(self, t, sid, detail) -> Finding:
        self.degraded.pop(sid, None)
        f = Finding(t, sid, "recovered", detail)
        self.findings.append(f)
        return f

    @property
    def healthy(self) -> set[str]:
        return {s for s in self.tracks if s not in self.degraded}


__all__ = ["Finding", "HealthMonitor"]
