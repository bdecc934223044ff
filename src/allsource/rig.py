"""The rig file: which sensors a vehicle carries and how the estimator runs.

YAML validated with pydantic. Conventions: the navigation frame is a local
ENU tangent plane at `origin`; the body frame is the IMU frame (x forward,
y left, z up); a sensor's `extrinsic` is the pose of the sensor in the body
frame (body -> sensor). Sensor-type-specific noise parameters live under
`noise` and are validated by that type's plugin, looked up in the sensor
registry the caller passes (`registry=`; without one, only the rig's own
structure is checked).
"""

from __future__ import annotations

import difflib
import math
import typing

from pathlib import Path
from typing import TYPE_CHECKING, Literal, Protocol

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

if TYPE_CHECKING:
    from .api import SensorPlugin

RIG_VERSION = 1


class RigError(ValueError):
    """A rig file that cannot be used; the message names the field and the reason."""


class _Strict(BaseModel):
    # NaN or inf in a rig (YAML's .nan / .inf) is always a mistake
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Extrinsic(_Strict):
    """Pose of the sensor in the body frame: translation (m) and roll-pitch-yaw (deg)."""
    translation: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="sensor position in the body frame, m (x forward, y left, z up)")
    rpy_deg: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="sensor orientation in the body frame: roll, pitch, yaw, deg")

    def pose3(self):
        import gtsam
        r = np.radians(self.rpy_deg)
        return gtsam.Pose3(gtsam.Rot3.Ypr(r[2], r[1], r[0]), np.asarray(self.translation, dtype=float))


RobustKind = Literal["huber", "cauchy", "tukey", "dcs", "geman_mcclure", "welsch", "fair",
                     "truncated_ls"]


class RobustLoss(_Strict):
    """An m-estimator wrapped around the sensor's Gaussian noise (threshold in sigmas)."""
    kind: RobustKind = Field(description="the m-estimator: huber, cauchy, tukey, dcs, geman_mcclure, welsch, "
                             "fair or truncated_ls")
    threshold: float = Field(1.345, gt=0, description="where the loss leaves the quadratic, in sigmas")


class Cost(_Strict):
    power_w: float = Field(1.0, ge=0, description="the sensor's power draw, W (the selection's budget)")
    compute: float = Field(1.0, ge=0, description="its computing cost, any unit the budget uses")


class SensorConfig(_Strict):
    id: str = Field(min_length=1, description="the name the log's sensor_id column uses")
    type: str = Field(min_length=1, description="the sensor type (allsource rig template lists them)")
    rate_hz: float = Field(gt=0, description="readings per second: set the sensor's real rate")
    latency_s: float = Field(0.0, ge=0, description="upper bound of the arrival delay")
    noise: dict = Field(default_factory=dict, description="the type's noise: set it from the datasheet")
    robust: RobustLoss | None = Field(None, description="a robust loss around the Gaussian noise (None: none)")
    mixture: dict | bool | None = Field(None, description=(
        "a Gaussian mixture on each row of the readings' whitened residual (units: the stated sigma), "
        "its components refitted by EM to the sensor's own residuals as the run goes: weight, mean, "
        "sigma of each (noise.scalar_mixture.MixtureParams; true: the defaults). Instead of `robust`; "
        "ranging and pseudorange take params.mixture"))
    extrinsic: Extrinsic = Field(default_factory=Extrinsic, description="pose of the sensor on the body "
                                 "(body -> sensor)")
    cost: Cost = Field(default_factory=Cost, description="what the sensor costs the selection's budget")
    enabled: bool = Field(True, description="false: in the rig, but its readings are not used")
    params: dict = Field(default_factory=dict, description="type-specific, non-noise settings")
    attach: Literal["own_state", "grid", "nearest", "composed"] | None = Field(
        None, description="own_state: a navigation state per reading; grid: the nearest state of the "
        "estimator's grid, within state_interval_s / 2, bridged by the state's velocity (the "
        "barometer; the full-history smoother gives it a state of its own); nearest: the nearest "
        "existing state within nearest_state_s (high-rate aiding, e.g. the 10 Hz magnetometer); "
        "composed: no state of its own, the readings between two consecutive states composed into "
        "one factor (wheel odometry); None: the sensor type's default")

    @property
    def has_mixture(self) -> bool:
        return self.mixture is not None and self.mixture is not False

    @property
    def reweighted(self) -> bool:
        """Its factors' weights change with the estimate: a redescending robust
        loss, the rig's `mixture`, or the type's own (`params.mixture`). Huber's
        and Fair's losses do not switch a reading off."""
        return ((self.robust is not None and self.robust.kind not in ("huber", "fair"))
                or (self.params or {}).get("mixture") not in (None, False) or self.has_mixture)

    @model_validator(mode="after")
    def _one_noise_shape(self):
        if self.has_mixture:
            if self.robust is not None:
                raise ValueError("robust and mixture are both set: a mixture already bounds what an "
                                 "outlier can do; choose one")
            from .noise.scalar_mixture import GENERIC_MIXTURE, make_mixture
            make_mixture(self.mixture, GENERIC_MIXTURE)
        return self


class Origin(_Strict):
    lat_deg: float = Field(ge=-90, le=90, description="latitude of the navigation frame's origin, deg")
    lon_deg: float = Field(ge=-180, le=180, description="longitude, deg")
    alt_m: float = Field(0.0, description="height above the WGS84 ellipsoid, m")


class InitialState(_Strict):
    """Prior on the first state (the paper assumes the initial pose known)."""
    t: float = Field(0.0, description="time of the first state, s (the log's clock)")
    position: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="east, north, up at the origin, m")
    rpy_deg: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="roll, pitch, yaw of the body, deg (yaw 0: facing east, 90: north)")
    velocity: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="east, north, up velocity, m/s")
    position_sigma_m: float = Field(0.5, gt=0, description="how well the start position is known, m")
    rotation_sigma_deg: float = Field(1.0, gt=0, description="how well the start attitude is known, deg")
    yaw_sigma_deg: float | None = Field(None, gt=0, description="heading sigma when it differs from "
                                        "rotation_sigma_deg (a robot that knows its roll and pitch, not "
                                        "where it faces: 180)")
    velocity_sigma_mps: float = Field(0.2, gt=0, description="how well the start velocity is known, m/s")
    accel_bias_sigma: float = Field(0.1, gt=0, description="prior on the IMU's accelerometer bias, m/s^2")
    gyro_bias_sigma: float = Field(0.005, gt=0, description="prior on the IMU's gyroscope bias, rad/s")


RELINEARIZE_DEFAULTS = {
    "fixed_lag": {"relinearize_rotation_rad": 0.005, "relinearize_translation_m": 0.01,
                  "relinearize_velocity_mps": 0.05, "relinearize_other": 0.05, "relinearize_skip": 1},
    "full": {"relinearize_rotation_rad": 0.02, "relinearize_translation_m": 1.0,
             "relinearize_velocity_mps": 0.2, "relinearize_other": 0.25, "relinearize_skip": 10},
}


class EstimatorConfig(_Strict):
    smoother: Literal["fixed_lag", "full"] = Field(
        "fixed_lag", description="fixed_lag: states older than lag_s behind the data horizon are "
        "marginalized (bounded cost and memory, for live runs); full: iSAM2 keeps the whole history")
    lag_s: float = Field(10.0, gt=0, description="fixed-lag window, s: at least the largest sensor latency "
                         "+ state_interval_s + one output period (see docs/architecture.md)")
    # bounded: each update costs a solve, each state a variable (1e6 Hz ran for minutes)
    output_rate_hz: float = Field(1.0, gt=0, le=100, description="periodic updates per second (at most 100)")
    state_interval_s: float = Field(1.0, ge=0.01, description="new state if no non-IMU reading for this long "
                                    "(at least 0.01 s)")
    state_merge_s: float = Field(1e-6, ge=0, description="readings closer than this share a state")
    # the bridge (velocity x dt) leaves out the acceleration: 1 cm at 1 m/s^2 over 0.15 s. Measured
    # on Scenario 2's 1 Hz states with a 10 Hz magnetometer, 60 s: RMS +0.5 % at 0.15 s, +3.6 % at 0.5 s
    nearest_state_s: float = Field(0.15, gt=0, description="a reading of a sensor that attaches to the "
                                   "nearest state uses one within this much (else it gets its own); "
                                   "it is attached once the data horizon is this far past it")
    max_delay_s: float = Field(10.0, gt=0, description="readings older than clock - this are rejected")
    # the innovation gate (core/innovation.py). 6 sigma: an estimator a few times overconfident
    # (NEES 5-10 after a long aiding loss) still takes its readings; KITTI's GPS fixes, with the
    # data set's optimistic IMU noise, reach 37 sigma: held 2 s, not refused
    innovation_gate_sigmas: float | None = Field(
        6.0, gt=0, description="a reading on one state's pose/velocity beyond this many sigmas of the "
        "predicted state (scaled by the sensor's recent median) is held until the sensor's next reading "
        "decides: refused if that one passes, taken if it fails too or after innovation_gate_hold_s "
        "(None: no gate)")
    innovation_gate_hold_s: float = Field(2.0, gt=0, description="longest wait for that decision")
    innovation_refuse_sigmas: float | None = Field(
        100.0, gt=0, description="beyond this many sigmas a reading is refused at once (None: never)")
    innovation_gate_reopen: int = Field(
        5, ge=0, description="after this many readings of one sensor in a row are refused at once, the "
        "next is taken (the estimate is then the likelier one to be wrong)")
    max_distance_m: float = Field(
        1e6, gt=0, description="position readings farther than this from the rig origin are refused "
        "(ECEF or unconverted values)")
    clock_confirm_s: float = Field(
        2.0, gt=0, description="a reading arriving more than this after the clock waits until a later "
        "reading (or advance()) confirms its time, and is refused if two later ones arrived well before "
        "it: one wrongly stamped reading cannot move the clock past every other sensor's")
    sensor_step_s: float = Field(
        0.5, gt=0, description="a reading arriving more than this after a clock another sensor's reading "
        "set waits as clock_confirm_s says: a step ahead in one sensor's clock refuses that sensor's "
        "readings, not every other sensor's")
    max_clock_jump_s: float = Field(
        600.0, gt=0, description="a reading arriving more than this after the clock is rejected (a wrong "
        "clock); across a real gap of that length call advance()")
    # iSAM2 relinearizes a variable when its update exceeds these (per component);
    # translation and velocity enter the factors almost linearly, rotation does not.
    # None: the smoother's default (RELINEARIZE_DEFAULTS): a window is small, so the fixed-lag
    # smoother relinearizes at every update with tight thresholds (a state must leave the window
    # at a converged linearization point), the full history every 10th with loose ones
    relinearize_rotation_rad: float | None = Field(None, gt=0, description="iSAM2 relinearizes a rotation "
                                                   "whose update exceeds this (None: the smoother's default)")
    relinearize_translation_m: float | None = Field(None, gt=0, description="the same for a position, m")
    relinearize_velocity_mps: float | None = Field(None, gt=0, description="the same for a velocity, m/s")
    relinearize_other: float | None = Field(None, gt=0, description="plugin-owned variables (sensor biases, "
                                            "landmarks); 0.1x this for the IMU bias")
    relinearize_skip: int | None = Field(None, ge=1, description="relinearize at every n-th update (None: the "
                                         "smoother's default)")
    # iSAM2 never relinearizes a variable of a marginal factor again: a landmark whose leaving
    # observations joined the marginal stayed where it was first triangulated while later frames
    # saw it, and IMU + cameras ran away (docs/cameras.md, "Under the fixed-lag backend"). A
    # refresh costs about one update, so `auto` turns it on only for the rigs that need it
    refresh_frozen: bool | Literal["auto"] = Field(
        "auto", description="fixed lag: when a variable of a marginal factor has moved from its "
        "linearization point by more than its relinearization threshold, the window starts afresh at "
        "the current estimate (the marginals keep their Jacobians). auto: on when a sensor type of the "
        "rig keeps variables observed after their first observers leave (cameras' landmarks)")
    anchor_heading: bool = Field(
        True, description="fixed lag, with the refresh: each refreshed marginal keeps its answer to a "
        "rotation of the whole map about the up axis (core/gauge.py), so the window gains no heading "
        "information that no reading gave. false: the marginals keep their Jacobians as they are, at "
        "about the same cost, and a rig of an IMU and relative sensors without a heading sensor can "
        "then drift unflagged (docs/cameras.md)")
    wildfire_threshold: float = Field(0.001, ge=0, description="iSAM2 stops propagating updates smaller than this")
    solution_covariance: Literal["position", "full"] = Field(
        "position", description="covariance reported with each solution: the position block, or the full "
        "9x9 of rotation, position and velocity (one joint marginal per update more)")
    # GTSAM reads a marginal from the Bayes tree through its root: where the root holds the
    # landmarks (a camera rig at a stop: 800-900 dimensions) it eliminates them again, cubic
    # in the root's size, for the newest pose alone (docs/cameras.md, "Cost of the `cameras`
    # scenario")
    covariance_readout: Literal["bayes_tree", "window"] = Field(
        "bayes_tree", description="how the newest state's position covariance is read: from the "
        "Bayes tree (GTSAM's marginal), or by eliminating the window's linear factors again with the "
        "states last and the newest state at the end (the same system, a few times faster when the "
        "window holds hundreds of landmarks, slower for a window of states alone)")
    optimizer: Literal["gauss_newton", "dogleg"] = Field(
        "gauss_newton", description="iSAM2's step: Gauss-Newton, or Powell's dogleg (a trust region: a "
        "step that would increase the error is shortened)")
    history: int | None = Field(
        None, ge=1, description="the newest solutions and marginalized states' estimates kept in memory "
        "(a live session's memory stays bounded); None: all of them for a batch run (allsource run "
        "writes the whole trajectory), 3600 for allsource live")
    factorization: Literal["CHOLESKY", "QR"] = Field(
        "QR", description="QR is slower but stays solvable when drift makes the system ill-conditioned")
    fixed_lag_order: Literal["smoother", "states_last"] = Field(
        "smoother", description="the fixed lag's elimination order. smoother: GTSAM's "
        "IncrementalFixedLagSmoother (iSAM2 puts the keys of each update's new factors last); "
        "states_last: the newest state's keys last, so that its covariance is read from the root "
        "clique and Cholesky holds, at the cost of re-eliminating the whole window when states leave "
        "(docs/architecture.md)")
    def resolved(self, smoother: str | None = None, robust: bool = False) -> "EstimatorConfig":
        """A copy with the relinearization settings left at None filled in for `smoother`.
        `robust`: a sensor has a robust loss or a mixture, whose weights change with the
        estimate: those need the tight thresholds whatever the backend (with the full
        history's 1 m and skip 10, Cauchy on libRSF's heavy-tailed ranges gave 28.4 m
        instead of 0.207 m)."""
        d = RELINEARIZE_DEFAULTS["fixed_lag" if robust else (smoother or self.smoother)]
        return self.model_copy(update={k: v for k, v in d.items() if getattr(self, k) is None})

    # constant-velocity process model (used when the rig has no IMU)
    cv_accel_sigma: float = Field(2.0, gt=0, description=(
        "white-acceleration density of the motion model without an IMU, m/s^2/sqrt(Hz): a ground robot's "
        "accelerations (0.5 fought a car's turns and made dead reckoning overconfident)"))
    cv_up_accel_sigma: float | None = Field(None, gt=0, description=(
        "the motion model's white-acceleration density along the up axis, m/s^2/sqrt(Hz) (None: "
        "cv_accel_sigma's): a ground vehicle accelerates up and down far less than it turns and brakes"))
    cv_rot_sigma_deg: float = Field(5.0, gt=0, description="rotation random walk, deg/sqrt(s)")
    integrity: "Integrity" = Field(default_factory=lambda: Integrity(), description=(
        "the integrity monitor's bounds (a run whose estimate disagrees with its data is flagged)"))
    planar: "Planar | None" = Field(None, description=(
        "ground robots and 2D data: every state's height, roll and pitch held by a soft prior (None: off)"))

    vertical_speed_sigma_mps: float | None = Field(None, gt=0, description=(
        "a ground vehicle whose road height is not known: every state's velocity along the navigation "
        "frame's up axis held near zero with this sigma (a road's grade times the speed: 5 % at 10 m/s is "
        "0.5 m/s), so the height follows the motion model as a slow random walk instead of wandering "
        "with each fix (None: off)"))

    def state_constraints(self) -> list:
        """What the estimator puts on every state it makes: callables from the
        state's keys to a factor (the plane, the vertical speed, when set)."""
        out = [self.planar.factor] if self.planar is not None else []
        if self.vertical_speed_sigma_mps is not None:
            from .factors.planar import vertical_speed_prior
            sigma = self.vertical_speed_sigma_mps
            out.append(lambda s: vertical_speed_prior(s.vel, sigma))
        return out


class Integrity(_Strict):
    """`estimator.integrity`: when the estimate is flagged inconsistent with its
    own data (core/integrity.py). The bounds are loose on purpose: a flag is a
    run not to trust, not a reading to doubt."""
    enabled: bool = Field(True, description="test every update (false: never flagged)")
    updates: int = Field(3, ge=1, description="inconsistent updates in a row that flag the run")
    residual_updates: int = Field(1, ge=1, description="the residuals tested: of the factors committed in "
                                  "the last this many updates")
    residual_chi2_dof: float = Field(25.0, gt=0, description="a sensor's recent factors beyond this "
                                     "chi-square per dof (whitened residuals at the estimate)")
    innovation_chi2_dof: float = Field(25.0, gt=0, description="a sensor's readings of one update beyond "
                                       "this median chi-square per dof against the predicted state")
    jump_chi2: float = Field(100.0, gt=0, description="the previous update's state moved by more than "
                             "this squared Mahalanobis distance (3 dof) of its reported covariance")


class Planar(_Strict):
    """`estimator.planar`: the plane the robot moves on."""
    z_m: float = Field(0.0, description="height of the plane in the navigation frame, m")
    z_sigma_m: float = Field(0.01, gt=0, description="how far each state may leave the plane, m")
    tilt_sigma_deg: float = Field(0.1, gt=0, description="roll and pitch sigma about level, deg")

    def factor(self, s):
        """The plane on one state's pose (`s`: its StateKeys)."""
        from .factors.planar import plane_factor
        return plane_factor(s.pose, self.z_m, self.z_sigma_m, math.radians(self.tilt_sigma_deg))


EstimatorConfig.model_rebuild()


class Rig(_Strict):
    version: int = Field(RIG_VERSION, description="the rig file format's version")
    name: str = Field("rig", description="the robot's name (in the outputs)")
    origin: Origin | None = Field(None, description="where the local east-north-up frame is anchored "
                                  "(geodetic fixes are converted there)")
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig, description="how the estimator runs")
    initial: InitialState = Field(default_factory=InitialState, description="the prior on the first state")
    sensors: list[SensorConfig] = Field(default_factory=list, description="what the robot carries, one "
                                        "entry per sensor")
    selection: dict = Field(default_factory=dict, description=(
        "optional sensor-selection settings (window_s, max_nodes, drift_requirement_mps, budget, "
        "pins: {sensor id: rank position}, ...), validated by allsource.selection.config"))

    @field_validator("version")
    @classmethod
    def _version(cls, v: int) -> int:
        if v != RIG_VERSION:
            raise ValueError(f"rig version {v} not supported (this reader reads {RIG_VERSION})")
        return v

    @model_validator(mode="after")
    def _unique_ids(self) -> "Rig":
        seen: set[str] = set()
        for s in self.sensors:
            if s.id in seen:
                raise ValueError(f"sensor id {s.id!r} appears twice")
            seen.add(s.id)
        return self

    def sensor(self, sensor_id: str) -> SensorConfig:
        for s in self.sensors:
            if s.id == sensor_id:
                return s
        raise KeyError(sensor_id)

    def with_sensors(self, ids) -> "Rig":
        """A copy with only the given sensors (in rig order)."""
        ids = set(ids)
        unknown = ids - {s.id for s in self.sensors}
        if unknown:
            raise RigError(f"unknown sensor ids {sorted(unknown)}")
        return self.model_copy(update={"sensors": [s for s in self.sensors if s.id in ids]})


def _model_at(model, loc) -> type[BaseModel] | None:
    """The pydantic model a location inside the rig refers to (None: not a model)."""
    cur = model
    for part in loc:
        if cur is None:
            return None
        if isinstance(part, int):
            continue   # a list item: the list's element type was taken with its field
        f = cur.model_fields.get(part) if isinstance(cur, type) and issubclass(cur, BaseModel) else None
        if f is None:
            return None
        cur = _inner_model(f.annotation)
    return cur if isinstance(cur, type) and issubclass(cur, BaseModel) else None


def _inner_model(ann):
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for a in typing.get_args(ann):
        m = _inner_model(a)
        if m is not None:
            return m
    return None


def _where(loc, data) -> str:
    """A location with the sensor's id: sensors.2 (gps).noise.sigma."""
    parts = []
    for i, p in enumerate(loc):
        parts.append(str(p))
        if i == 1 and loc[0] == "sensors" and isinstance(p, int) and isinstance(data, dict):
            sensors = data.get("sensors")
            if isinstance(sensors, list) and p < len(sensors) and isinstance(sensors[p], dict) \
                    and "id" in sensors[p]:
                parts[-1] += f" ({sensors[p]['id']})"
    return ".".join(parts) or "(top level)"


def _format_errors(e: ValidationError, source: str, data=None, model=None) -> str:
    lines = []
    for err in e.errors():
        loc = tuple(err["loc"])
        msg = err["msg"]
        if err["type"] == "extra_forbidden" and loc:
            owner = _model_at(model or Rig, loc[:-1])
            if owner is not None:
                valid = sorted(owner.model_fields)
                close = difflib.get_close_matches(str(loc[-1]), valid, n=1, cutoff=0.6)
                hint = f"did you mean {close[0]!r}? " if close else ""
                msg = f"unknown key {loc[-1]!r} ({hint}valid: {', '.join(valid)})"
        lines.append(f"  {_where(loc, data)}: {msg}")
    return f"invalid rig {source}:\n" + "\n".join(lines)


class SensorTypes(Protocol):
    """The sensor types a rig is checked against (registry.py's SensorRegistry)."""

    def names(self) -> list[str]: ...

    def get(self, type_name: str) -> type[SensorPlugin]: ...


def parse_rig(data: dict, source: str = "<dict>", registry: SensorTypes | None = None) -> Rig:
    """The rig of a mapping; with `registry`, each sensor's type-specific part is checked too."""
    if not isinstance(data, dict):
        raise RigError(f"invalid rig {source}: the top level must be a mapping")
    try:
        rig = Rig.model_validate(data)
    except ValidationError as e:
        raise RigError(_format_errors(e, source, data)) from None
    if registry is not None:
        check_types(rig, registry, source)
    return rig


def check_types(rig: Rig, registry: SensorTypes, source: str = "<dict>") -> None:
    """Type-specific validation by the plugins (known type, noise parameters, params)."""
    for i, s in enumerate(rig.sensors):
        try:
            registry.get(s.type)
        except KeyError:
            close = difflib.get_close_matches(s.type, registry.names(), n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise RigError(f"invalid rig {source}:\n  sensors.{i} ({s.id}).type: unknown sensor type "
                           f"{s.type!r} ({hint}known: {', '.join(registry.names())})") from None
        try:
            registry.get(s.type).validate_noise(s.noise)
        except ValidationError as e:
            raise RigError(_format_errors(e, source, model=registry.get(s.type).Noise).replace(
                "\n  ", f"\n  sensors.{i} ({s.id}).noise.")) from None
        try:  # the plugin checks its params when built: build it once here, not mid-run
            registry.get(s.type)(s, rig)
        except ValueError as e:
            raise RigError(f"invalid rig {source}:\n  sensors.{i} ({s.id}): {e}") from None


def load_rig(path: str | Path, registry: SensorTypes | None = None) -> Rig:
    path = Path(path)
    if path.suffix in (".parquet", ".csv"):
        raise RigError(f"{path}: a measurement log, not a rig (RIG and LOG in the wrong order?)")
    if path.is_dir():
        raise RigError(f"{path}: a folder, not a rig YAML file")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RigError(f"rig file not found: {path}") from None
    except UnicodeError:
        raise RigError(f"cannot read rig {path}: not UTF-8 text (a binary file? RIG and LOG in the "
                       "wrong order?)") from None
    except OSError as e:
        raise RigError(f"cannot read rig {path}: {e}") from None
    except yaml.YAMLError as e:
        raise RigError(f"invalid rig {path}: not YAML ({e})") from None
    return parse_rig(data, str(path), registry)


def dump_rig(rig: Rig, path: str | Path) -> Path:
    path = Path(path)
    path.write_text(yaml.safe_dump(rig.model_dump(mode="json"), sort_keys=False))
    return path
