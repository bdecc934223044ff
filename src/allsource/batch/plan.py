"""A batch plan: runs x inputs x variants, validated before any run starts.

```yaml
name: demo-seeds
settings: {time_limit_s: 600, smoother: fixed_lag, report: true}
inputs:
  - scenario: demo            # simulated: built-in name or YAML file
    seeds: 1-8                # a range, a list, or one seed
    duration_s: 60
  - logs: "fleet/*/measurements.parquet"   # logs on disk, by glob
    rig: "{dir}/rig.yaml"     # {dir}: the log's folder
  - dataset: kitti00          # `allsource dataset list`
variants:
  overrides: {estimator.lag_s: [5, 10], sensors.gps.noise.sigma_h: [1.0, 2.0]}
  sensors: [[imu, gps], [imu, gps, baro]]
```

Every combination of the override values and sensor subsets is one variant, run
on every input. Paths are relative to the plan's folder.
"""

from __future__ import annotations

import glob
import hashlib
import itertools
import json
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import (BaseModel, ConfigDict, Discriminator, Field, Tag, ValidationError, field_validator,
                      model_validator)

from ..rig import Rig, RigError, load_rig, parse_rig


class PlanError(ValueError):
    """A plan that cannot be run, with what is wrong and where."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Outage(_Strict):
    """A sensor switched off from `from_s` to `to_s` (arrival time)."""
    sensor: str
    from_s: float
    to_s: float

    @model_validator(mode="after")
    def _order(self) -> "Outage":
        if self.to_s <= self.from_s:
            raise ValueError(f"outage of {self.sensor}: to_s ({self.to_s}) must come after from_s ({self.from_s})")
        return self


class Settings(_Strict):
    """How every run is made and judged."""
    time_limit_s: float = Field(3600.0, gt=0, description="a run still going after this is stopped and "
                                "recorded as over its limit (checked at each update)")
    smoother: Literal["fixed_lag", "full"] | None = Field(None, description="the rig's when not given")
    outages: tuple[Outage, ...] = ()
    window_s: tuple[float, float] | None = Field(None, description="judge only the solutions inside "
                                                  "(from, to), s: e.g. an outage and what follows")
    report: bool = Field(True, description="an HTML report per run (plotly.js shared by the batch's runs)")


def _seeds(v) -> tuple[int, ...]:
    if isinstance(v, int):
        return (v,)
    if isinstance(v, str):
        out: list[int] = []
        for part in v.split(","):
            a, sep, b = part.strip().partition("-")
            try:
                out += list(range(int(a), int(b) + 1)) if sep else [int(a)]
            except ValueError:
                raise ValueError(f"seeds: {v!r} is not a range (1-8), a list (1,3,5) or a seed") from None
        v = out
    v = tuple(int(x) for x in v)
    if not v or len(set(v)) != len(v):
        raise ValueError(f"seeds must be distinct integers, at least one (got {list(v)})")
    return v


class ScenarioInput(_Strict):
    """Simulated drives: one per seed."""
    scenario: str
    seeds: tuple[int, ...] = (1,)
    duration_s: float | None = Field(None, gt=0, le=86400)
    sensors: tuple[str, ...] | None = Field(None, description="sensors simulated (default: all)")
    time_limit_s: float | None = Field(None, gt=0, description="this input's runs' limit (else the settings')")

    @field_validator("seeds", mode="before")
    @classmethod
    def _norm_seeds(cls, v):
        return _seeds(v)


class LogsInput(_Strict):
    """Logs on disk, by glob, each with its rig (and its truth when there is one)."""
    logs: str
    rig: str = "{dir}/rig.yaml"
    truth: str | None = Field("{dir}/truth.tum", description="used where the file exists; null: none")
    time_limit_s: float | None = Field(None, gt=0)


class DatasetInput(_Strict):
    """A data set converter's output (`allsource dataset list`), with its options."""
    dataset: str
    options: dict[str, Any] = Field(default_factory=dict)
    time_limit_s: float | None = Field(None, gt=0)


class Variants(_Strict):
    overrides: dict[str, list] = Field(default_factory=dict, description="dotted rig key -> values "
                                       "(sensors.<id>.<key> names a sensor by id)")
    sensors: tuple[tuple[str, ...], ...] | None = Field(None, description="sensor subsets (default: all)")

    @field_validator("overrides")
    @classmethod
    def _lists(cls, v: dict) -> dict:
        for k, vals in v.items():
            if not vals:
                raise ValueError(f"overrides.{k}: a list of values, at least one")
        return v


def _input_kind(v) -> str | None:
    if isinstance(v, dict):
        kinds = [k for k in ("scenario", "logs", "dataset") if k in v]
        return kinds[0] if len(kinds) == 1 else None
    return {ScenarioInput: "scenario", LogsInput: "logs", DatasetInput: "dataset"}.get(type(v))


# an input is told by its one key: scenario, logs or dataset (an error names the one it is)
AnyInput = Annotated[Union[Annotated[ScenarioInput, Tag("scenario")], Annotated[LogsInput, Tag("logs")],
                           Annotated[DatasetInput, Tag("dataset")]],
                     Discriminator(_input_kind, custom_error_type="input_kind", custom_error_message=(
                         "an input has exactly one of scenario, logs or dataset"))]


class Plan(_Strict):
    name: str = "batch"
    settings: Settings = Field(default_factory=Settings)
    inputs: tuple[AnyInput, ...] = Field(min_length=1)
    variants: Variants = Field(default_factory=Variants)


# ---------------------------------------------------------------- one run
class Variant(_Strict):
    overrides: tuple[tuple[str, Any], ...] = ()
    sensors: tuple[str, ...] | None = None

    @property
    def label(self) -> str:
        parts = [f"{k}={v}" for k, v in self.overrides]
        if self.sensors is not None:
            parts.append("+".join(self.sensors))
        return ", ".join(parts) or "as is"


class RunInput(_Strict):
    """One input, as a worker finds it: a simulation to make, or files to read
    (paths the workers see)."""
    kind: Literal["scenario", "log", "dataset"]
    label: str
    scenario: dict | None = None        # the Scenario, seed and duration set
    sim_sensors: tuple[str, ...] | None = None
    log: str | None = None
    rig: str | None = None
    truth: str | None = None
    dataset: str | None = None
    options: dict[str, Any] = Field(default_factory=dict)
    seed: int | None = None


class RunSpec(_Strict):
    key: str                  # the content key: the cache folder's name
    input: RunInput
    variant: Variant
    settings: Settings


def set_dotted(data: dict, key: str, value) -> None:
    """Set `key` (a.b.c; sensors.<id> picks a sensor by id) in a rig's mapping;
    KeyError when a level is missing, so a typo is caught (pydantic catches a
    wrong leaf)."""
    *path, leaf = key.split(".")
    node: Any = data
    for i, part in enumerate(path):
        if isinstance(node, list):
            match = [s for s in node if isinstance(s, dict) and s.get("id") == part]
            if not match:
                raise KeyError(f"{'.'.join(path[:i + 1])}: no sensor with id {part!r} "
                               f"(ids: {', '.join(str(s.get('id')) for s in node)})")
            node = match[0]
        elif isinstance(node, dict) and isinstance(node.get(part), (dict, list)):
            node = node[part]
        elif isinstance(node, dict) and part in node and node[part] is None:
            node[part] = {}
            node = node[part]
        else:
            raise KeyError(f"{'.'.join(path[:i + 1])}: no such section in the rig")
    if not isinstance(node, dict):
        raise KeyError(f"{key}: not a rig setting")
    node[leaf] = value


def apply_variant(rig: Rig, variant: Variant, registry=None) -> Rig:
    """The rig with the variant's overrides and only its sensors (all enabled)."""
    if variant.overrides:
        data = rig.model_dump(mode="json")
        for k, v in variant.overrides:
            set_dotted(data, k, v)
        rig = parse_rig(data, f"the rig with {variant.label}", registry)
    if variant.sensors is not None:
        rig = rig.with_sensors(variant.sensors)
        rig = rig.model_copy(update={"sensors": [s.model_copy(update={"enabled": True}) for s in rig.sensors]})
    return rig


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p if isinstance(p, bytes) else json.dumps(p, sort_keys=True, default=str).encode())
        h.update(b"\0")
    return h.hexdigest()


def _file_digest(path: str | None) -> str | None:
    if path is None:
        return None
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def content_key(inp: RunInput, variant: Variant, settings: Settings, code: str) -> str:
    """What a run's result depends on: the input's content (a log's, rig's and
    truth's bytes, the truth's frame; a simulation's scenario and seed), the variant, the settings that
    change the result (not the time limit) and the code (`code`)."""
    if inp.kind == "log":
        from ..trajectory_io import read_truth_meta
        ident = {"log": _file_digest(inp.log), "rig": _file_digest(inp.rig), "truth": _file_digest(inp.truth),
                 "truth_frame": None if inp.truth is None else read_truth_meta(inp.truth)}
    else:
        ident = inp.model_dump(exclude={"label"})
    return _digest(code, ident, variant.model_dump(), settings.model_dump(exclude={"time_limit_s"}))[:20]


def _resolve(pattern: str, base: Path, log: Path | None = None) -> Path:
    p = Path(pattern.replace("{dir}", str(log.parent)) if log is not None else pattern)
    return p if p.is_absolute() else base / p


def _expand_input(inp, base: Path, registry) -> list[tuple[RunInput, Rig | None]]:
    """The runs an input makes, each with the rig the variants are checked on
    (None for a data set: its rig is known once it is loaded)."""
    if isinstance(inp, ScenarioInput):
        from ..sim.scenario import load_scenario, make_rig
        scen = _resolve(inp.scenario, base) if inp.scenario.endswith((".yaml", ".yml")) else inp.scenario
        sc = load_scenario(scen)
        if inp.duration_s is not None:
            sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": inp.duration_s})})
        if inp.sensors is not None:
            unknown = set(inp.sensors) - {s.id for s in sc.sensors}
            if unknown:
                raise PlanError(f"scenario {inp.scenario}: no sensors {sorted(unknown)} "
                                f"(it has {', '.join(s.id for s in sc.sensors)})")
        rig = make_rig(sc, sc.initial, registry)
        if inp.sensors is not None:
            rig = rig.with_sensors(inp.sensors)
        return [(RunInput(kind="scenario", label=f"{sc.name} seed {seed}", seed=seed,
                          scenario=sc.model_copy(update={"seed": seed}).model_dump(mode="json"),
                          sim_sensors=inp.sensors), rig) for seed in inp.seeds]
    if isinstance(inp, LogsInput):
        logs = sorted(Path(p) for p in glob.glob(str(_resolve(inp.logs, base)), recursive=True))
        if not logs:
            raise PlanError(f"logs: {inp.logs!r} matches no file (relative to {base})")
        out = []
        for log in logs:
            rig_path = _resolve(inp.rig, base, log)
            try:
                rig = load_rig(rig_path, registry)
            except RigError as e:
                raise PlanError(f"log {log}: {e}") from None
            truth = _resolve(inp.truth, base, log) if inp.truth is not None else None
            out.append((RunInput(kind="log", label=str(log.relative_to(base) if log.is_relative_to(base) else log),
                                 log=str(log.resolve()), rig=str(rig_path.resolve()),
                                 truth=str(truth.resolve()) if truth is not None and truth.is_file() else None),
                        rig))
        return out
    from .. import datasets
    if inp.dataset not in datasets.names():
        raise PlanError(f"dataset: unknown data set {inp.dataset!r} (known: {', '.join(datasets.names())})")
    return [(RunInput(kind="dataset", label=inp.dataset, dataset=inp.dataset, options=inp.options), None)]


def variants_of(v: Variants) -> list[Variant]:
    keys = sorted(v.overrides)
    grid = itertools.product(*(v.overrides[k] for k in keys)) if keys else [()]
    subsets = v.sensors if v.sensors is not None else (None,)
    return [Variant(overrides=tuple(zip(keys, vals)), sensors=s) for vals in grid for s in subsets]


def expand(plan: Plan, base: Path, code: str, registry=None) -> list[RunSpec]:
    """Every run of the plan, in order (inputs, then variants), each variant
    checked on each input's rig first: a bad key or value is a PlanError here,
    not a failure in every run. Identical runs are made once."""
    from ..registry import default_registry
    registry = registry or default_registry()
    variants = variants_of(plan.variants)
    specs, seen = [], set()
    for raw in plan.inputs:
        settings = plan.settings
        if raw.time_limit_s is not None:
            settings = settings.model_copy(update={"time_limit_s": raw.time_limit_s})
        checked: set[tuple] = set()
        for inp, rig in _expand_input(raw, base, registry):
            for var in variants:
                if rig is not None and var not in checked:
                    try:
                        apply_variant(rig, var, registry)
                    except (RigError, KeyError) as e:
                        raise PlanError(f"variant {var.label} on {inp.label}: {e}") from None
                    checked.add(var)
                key = content_key(inp, var, settings, code)
                if key not in seen:
                    seen.add(key)
                    specs.append(RunSpec(key=key, input=inp, variant=var, settings=settings))
    return specs


def _format(e: ValidationError, source: str) -> str:
    lines = [f"  {'.'.join(map(str, er['loc'])) or '(top level)'}: {er['msg']}" for er in e.errors()]
    return f"invalid plan {source}:\n" + "\n".join(lines)


def parse_plan(data, source: str = "<dict>") -> Plan:
    if not isinstance(data, dict):
        raise PlanError(f"invalid plan {source}: the top level must be a mapping")
    try:
        return Plan.model_validate(data)
    except ValidationError as e:
        raise PlanError(_format(e, source)) from None


def load_plan(path: str | Path) -> Plan:
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PlanError(f"plan file not found: {path}") from None
    except (OSError, UnicodeError) as e:
        raise PlanError(f"cannot read plan {path}: {e}") from None
    except yaml.YAMLError as e:
        raise PlanError(f"invalid plan {path}: not YAML ({e})") from None
    return parse_plan(data, str(path))


__all__ = ["DatasetInput", "LogsInput", "Outage", "Plan", "PlanError", "RunInput", "RunSpec", "ScenarioInput",
           "Settings", "Variant", "Variants", "apply_variant", "content_key", "expand", "load_plan",
           "parse_plan", "set_dotted", "variants_of"]
