"""The rig's `mixture` on any sensor type (SensorConfig.mixture).

Each factor a sensor's reading gives is wrapped (factors/whitened.py
`with_mixture`): a Gaussian mixture on each row of its whitened residual.
After every update, the readings whose keys were solved give their residuals
(at the current estimate, in sigmas, measured - predicted) to the sensor's
AdaptiveMixture, which refits the components by EM over its window of
residuals; every wrapped factor shares the components. The readings' factors
are not one Gaussian each, so the innovation gate does not apply to them."""

from __future__ import annotations

import gtsam
import numpy as np

from ..factors.whitened import with_mixture
from ..noise.scalar_mixture import GENERIC_MIXTURE, AdaptiveMixture, make_mixture


class NoiseMixtures:
    def __init__(self):
        self.by_sensor: dict[str, AdaptiveMixture] = {}
        self._pending: dict[str, list] = {}   # sensor -> (time of validity, inner factor) not learnt yet

    def add(self, sensor_id: str, raw) -> None:
        mix = make_mixture(raw, GENERIC_MIXTURE, f"sensor {sensor_id!r}: mixture")
        if mix is not None and mix.cfg.source != "stream":
            raise ValueError(f"sensor {sensor_id!r}: mixture: source {mix.cfg.source!r} is for a ranging or "
                             "pseudo-range sensor's params.mixture; the rig's mixture takes each residual once")
        if mix is not None:
            self.by_sensor[sensor_id] = mix
            self._pending[sensor_id] = []

    def __contains__(self, sensor_id: str) -> bool:
        return sensor_id in self.by_sensor

    def due(self) -> bool:
        """Readings wait for their residuals (only those of self-tuning mixtures are kept)."""
        return any(self._pending.values())

    def wrap(self, sensor_id: str, t: float, factors: list) -> list:
        """The reading's factors with the sensor's mixture on them. A factor
        that is not a NoiseModelFactor (a smart factor) cannot take one."""
        mix = self.by_sensor[sensor_id]
        out = []
        for f in factors:
            if not isinstance(f, gtsam.NoiseModelFactor):
                raise TypeError(f"sensor {sensor_id!r}: a {type(f).__name__} cannot take a noise mixture")
            if mix.cfg.adapt:   # a fixed mixture learns nothing from its residuals
                self._pending[sensor_id].append((t, f))
            out.append(with_mixture(f, mix.mixture))
        return out

    def learn(self, estimate: gtsam.Values, edge: float) -> None:
        """Residuals of the readings whose keys are solved; then refit where due.
        A reading older than the window's edge (never solved) is dropped."""
        for sid, pending in self._pending.items():
            if not pending:
                continue
            mix, keep = self.by_sensor[sid], []
            for t, f in pending:
                if all(estimate.exists(k) for k in f.keys()):
                    for r in -np.asarray(f.whitenedError(estimate), float):
                        mix.add(r)
                elif t >= edge:
                    keep.append((t, f))
            self._pending[sid] = keep
            mix.maybe_refit()

    def summary(self) -> dict:
        """Per sensor: the current components and the refits so far."""
        return {sid: {"weights": m.mixture.w.tolist(), "means": m.mixture.mu.tolist(),
                      "sigmas": m.mixture.sigma.tolist(), "refits": m.refits}
                for sid, m in self.by_sensor.items()}
