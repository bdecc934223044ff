"""Scenarios: a route, a rig and how each sensor is simulated, in one YAML.

`simulate(scenario)` returns the ground truth, the rig the estimator should
use (the scenario's sensors without their `sim` settings, and the initial
prior drawn around the true first state) and the measurement stream in
arrival order. Deterministic for a given seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..measurement import Measurement, sort_by_arrival, write_log
from ..registry import default_registry
from ..rig import (EstimatorConfig, InitialState, Origin, Rig, RigError, SensorConfig, SensorTypes, dump_rig,
                   parse_rig)
from ..sim_api import SimSettings
from ..trajectory_io import write_truth_meta, write_tum
from .trajectory import CityRoute, Truth, simulate_route


class SimSensor(SensorConfig):
    sim: SimSettings = Field(default_factory=SimSettings)


class Scenario(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    name: str
    seed: int = 0
    route: CityRoute = Field(default_factory=CityRoute)
    origin: Origin | None = None
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig)
    initial: InitialState = Field(default_factory=InitialState)
    sensors: list[SimSensor]
    schedule: dict[str, list[tuple[float, float]]] = Field(
        default_factory=dict, description="sensor id -> online windows [start, end) s")


@dataclass
class SimResult:
    scenario: Scenario
    truth: Truth
    rig: Rig
    measurements: list[Measurement]

    def write(self, out: str | Path) -> dict[str, Path]:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        paths = {"log": write_log(out / "measurements.parquet", self.measurements),
                 "rig": dump_rig(self.rig, out / "rig.yaml"),
                 "truth": write_tum(out / "truth.tum", self.truth.t, self.truth.p, self.truth.R)}
        paths["truth_meta"] = write_truth_meta(paths["truth"], "the simulated body pose in the rig's frame", True)
        return paths


def builtin_scenarios() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("allsource").joinpath("scenarios").iterdir()
                  if p.name.endswith(".yaml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") and p.exists():
        text, src = p.read_text(), str(p)
    else:
        f = resources.files("allsource").joinpath("scenarios", f"{name_or_path}.yaml")
        if not f.is_file():
            raise RigError(f"no scenario {name_or_path!r} (built-in: {', '.join(builtin_scenarios())})")
        text, src = f.read_text(), f"built-in scenario {name_or_path}"
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise RigError(f"invalid scenario {src}: not YAML ({e})") from None
    if not isinstance(data, dict):
        raise RigError(f"invalid scenario {src}: the top level must be a mapping")
    try:
        return Scenario.model_validate(data)
    except ValidationError as e:
        lines = [f"  {'.'.join(map(str, er['loc']))}: {er['msg']}" for er in e.errors()]
        raise RigError(f"invalid scenario {src}:\n" + "\n".join(lines)) from None


def _initial_prior(sc: Scenario, truth: Truth, rng: np.random.Generator) -> InitialState:
    """The prior on the first state: the truth, perturbed by the prior's own sigmas."""
    import gtsam
    ini = sc.initial
    R0 = truth.R[0] @ gtsam.Rot3.Expmap(rng.normal(0, np.radians(ini.rotation_sigma_deg), 3)).matrix()
    ypr = gtsam.Rot3(R0).ypr()
    return ini.model_copy(update={
        "t": float(truth.t[0]),
        "position": tuple(truth.p[0] + rng.normal(0, ini.position_sigma_m, 3)),
        "rpy_deg": tuple(np.degrees([ypr[2], ypr[1], ypr[0]])),
        "velocity": tuple(truth.v[0] + rng.normal(0, ini.velocity_sigma_mps, 3)),
    })


def make_rig(sc: Scenario, initial: InitialState, registry: SensorTypes | None = None) -> Rig:
    """The scenario's rig; with `registry`, its sensor types are checked too."""
    data = {"name": sc.name, "origin": sc.origin.model_dump() if sc.origin else None,
            "estimator": sc.estimator.model_dump(), "initial": initial.model_dump(),
            "sensors": [s.model_dump(exclude={"sim"}) for s in sc.sensors]}
    return parse_rig(data, f"scenario {sc.name}", registry)


def simulate(sc: Scenario, sensors: list[str] | None = None, registry: SensorTypes | None = None) -> SimResult:
    """Simulate the scenario (optionally only some of its sensors); `registry`: check the sensor
    types against it first."""
    rng = np.random.default_rng(sc.seed)
    truth = simulate_route(sc.route, rng)
    initial = _initial_prior(sc, truth, rng)
    registry = registry or default_registry()
    rig = make_rig(sc, initial, registry)
    ms: list[Measurement] = []
    for s in sc.sensors:
        # one stream per sensor, seeded by its position in the file: adding a
        # sensor does not change the others' noise
        srng = np.random.default_rng([sc.seed, sum(map(ord, s.id))])
        sim = s.sim
        windows = sc.schedule.get(s.id)
        if windows is not None:  # offline outside its windows
            off, t = [], float(truth.t[0])
            for a, b in sorted(windows):
                if a > t:
                    off.append((t, a))
                t = max(t, b)
            off.append((t, float(truth.t[-1]) + 1.0))
            sim = sim.model_copy(update={"dropouts": list(sim.dropouts) + off})
        # each type's own model (SensorPlugin.simulate)
        ms.extend(registry.simulator(s.type)(truth, rig.sensor(s.id), sim, rig, srng))
    if sensors is not None:
        rig = rig.with_sensors(sensors)
        keep = set(sensors)
        ms = [m for m in ms if m.sensor_id in keep]
    return SimResult(sc, truth, rig, sort_by_arrival(ms))
