"""The types a sensor plugin sees: the bottom layer of the package.

A plugin turns one Measurement plus the keys of the state(s) at its time(s)
into GTSAM factors. The core never names a concrete sensor: it only talks to
this interface, and to the `MotionModel` a plugin may provide (the IMU does;
without one the core uses constant velocity). `rig.py`, the sensor registry,
the plugins and the core all import from here, and this module imports none
of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, ClassVar, Literal, Protocol

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict

from .noise.robust import apply_robust

if TYPE_CHECKING:  # pragma: no cover
    from .measurement import Measurement
    from .rig import Rig, SensorConfig

FactorClass = Literal["motion", "unary", "binary", "extrinsic"]

# a per-reading sigma this far below the sensor's own is a unit or scaling mistake (a
# variance given as a sigma, mm as m): the reading would override everything else
SIGMA_FLOOR_RATIO = 1e-3


# no reading of any sensor is this large (ECEF coordinates ~1e7 m, Unix times ~2e9 s): a
# larger value is a corrupt reading (the input contract refuses it), and one such factor
# makes iSAM2's system indeterminate
VALUE_LIMIT = 1e12


class Reject(Exception):
    """A reading refused: args[0] is its counted reason (a category, no values),
    args[1] (optional) the detail with the values."""

InfoType = Literal["global", "differential"]


@dataclass(frozen=True)
class SensorInfo:
    """Static properties (paper Fig. 2), used by the selection heuristic."""
    factor_class: FactorClass
    information: InfoType
    observes: tuple[str, ...]  # e.g. ("position",), ("yaw",), ("speed",)
    dof: int                   # degrees of freedom of the state it constrains


@dataclass(frozen=True)
class StateKeys:
    """Keys of one navigation state: pose, velocity, and `motion`, the keys of
    the variables its motion model declares (in the order of
    `MotionModel.variables`; the IMU's bias, none with constant velocity)."""
    index: int
    t: float
    pose: int
    vel: int
    motion: tuple[int, ...] = ()


@dataclass(frozen=True)
class StateVariable:
    """A variable every state carries beyond pose and velocity, declared by the
    motion model (the IMU's bias).

    `symbol`: the character of its keys (not one the core uses for poses,
    velocities or plugin variables); `dim`: its tangent dimension;
    `threshold(cfg)`: iSAM2's relinearization threshold, a `dim`-vector, for a
    resolved EstimatorConfig; `value_type`: GTSAM's name of its type, which
    reads it (`Values.at<type>`, `calculateEstimate<type>`); `initial`: its
    value on the first state (a new state starts from the one before);
    `prior(key, initial)`: its prior on the first state (`initial`: the rig's
    InitialState); `between(k_a, k_b, dt)`: a factor that carries it from one
    state to the next where the model's own factors do not (constant velocity
    bridging a hole in the data).
    """
    symbol: str
    dim: int
    threshold: Callable[[Any], np.ndarray]
    value_type: str
    initial: Any
    prior: Callable[[int, Any], gtsam.NonlinearFactor]
    between: Callable[[int, int, float], gtsam.NonlinearFactor]
    # how moving the whole map moves it (core/gauge.py): "invariant" (a bias), or "velocity" /
    # "point" for a vector of the navigation frame
    gauge: str = "invariant"

    def read(self, values: gtsam.Values, key: int):
        """Its value in `values`."""
        return getattr(values, "at" + self.value_type)(key)

    @property
    def getter(self) -> str:
        """The name of the smoother's typed reader of it."""
        return "calculateEstimate" + self.value_type


@dataclass(frozen=True)
class BiasBlock:
    """A sensor-specific bias carried only on states with that sensor's readings.

    `initial` is the value inserted for a new block (a float or a vector);
    `prior` makes the first block determined; `between(k_a, k_b, dt)` returns
    the factor that links consecutive blocks (random walk or clock model).
    """
    initial: Any
    prior: Callable[[int], gtsam.NonlinearFactor]
    between: Callable[[int, int, float], gtsam.NonlinearFactor]


class Segment(Protocol):
    """The motion factors between two states, and the prediction they make."""

    factors: list

    def predict(self, pose: gtsam.Pose3, vel: np.ndarray, own: tuple) -> tuple[gtsam.Pose3, np.ndarray]:
        """State b from state a's estimate (the new state's initial value);
        `own`: state a's values of the model's declared variables."""


class MotionModel(Protocol):
    """Constraints between two arbitrary state times (fuse's motion-model role).

    The state graph owns the chain of segments; a late reading splits one by
    asking for two. `variables`: what each state carries beyond pose and
    velocity (the IMU's bias); the state graph makes their keys, their initial
    values and priors, and their relinearization thresholds.
    """

    variables: tuple[StateVariable, ...]

    def segment(self, a: StateKeys, b: StateKeys, horizon: float, live: bool) -> Segment | None:
        """The segment a -> b, or None while its data may still arrive (no
        reading valid before `horizon` can; `live`: the source is plugged in)."""

    def forget(self, ta: float, tb: float) -> None:
        """The segment ta -> tb was split: drop what was cached for it."""

    def purge(self, t: float) -> None:
        """No segment will start before t again: drop the data before it."""

    def propagate(self, pose: gtsam.Pose3, vel: np.ndarray, own: tuple, ta: float, tb: float):
        """(pose, velocity, F, Q) at tb from the state at ta (`own`: its values
        of the declared variables) with the data up to now (Estimator.predict).
        F (9x9) maps an error of the state at ta to one at tb and Q (9x9) is the
        noise added, both in [rotation (body frame), position, velocity
        (navigation frame)]."""


class FactorContext(Protocol):
    """What the estimator offers a plugin while it builds factors."""

    rig: "Rig"

    def state(self, t: float) -> StateKeys:
        """Keys of the state at time t, created (or inserted) if needed. For a
        sensor that attaches to the nearest state or to the grid, that state
        (see offset)."""

    def offset(self, t: float) -> float:
        """t minus the time of the state that state(t) gave: 0 for a reading with
        its own state; for one attached to the nearest state or to the grid, the
        interval the factor must bridge (with the state's velocity, say: for a
        grid reading the state has its estimate when `factors` runs)."""

    def bias_key(self, sensor_id: str, state: StateKeys) -> int:
        """Key of this sensor's bias block on `state`, created if needed."""

    def new_key(self, dim: int = 3, persistent: bool = False, gauge: str | None = None) -> int:
        """A fresh key for a variable the plugin owns (e.g. a landmark), of
        tangent dimension `dim` (3 for a Point3 or an OrientedPlane3). It leaves
        the fixed-lag window with the last state its factors touch (value() is
        None after that), unless `persistent` (a map variable: a beacon, a
        plane, which stays). `gauge`: how moving the whole map (a translation,
        a rotation about the up axis) moves the variable: "point" (a Point3 in
        the navigation frame), "invariant" (a bias, a clock), None (not known:
        a refreshed fixed-lag window then keeps the Jacobians of the marginals
        on it as they were made; core/gauge.py)."""

    def insert_value(self, key: int, value: Any) -> None:
        """Initial value for a variable the plugin created with new_key()."""

    def estimate(self, state: StateKeys):
        """(Pose3, velocity) of a state already solved or initialised, else None."""

    def value(self, key: int) -> Any:
        """Current value of a plugin-owned variable."""

    # for plugins with a before_update(ctx, horizon) hook (called at each
    # periodic update, before the commit; cameras use it)
    def add_factor(self, factor: gtsam.NonlinearFactor, t: float | None = None) -> Any:
        """Add a factor now (t: the time of validity of its reading); returns a
        handle for remove_factor."""

    def remove_factor(self, handle: Any) -> None:
        """Remove a factor added with add_factor (also once committed)."""

    def marginal_covariance(self, key: int) -> np.ndarray | None:
        """Marginal covariance of a committed variable, else None."""

    def in_window(self, state: StateKeys) -> bool:
        """False once the state has been marginalized (fixed-lag backend): a
        new factor must not touch it."""

    def states(self, until: float) -> list[StateKeys]:
        """The window's states up to time `until`, in time order (in before_update)."""

    @property
    def settled(self) -> float:
        """No state at or before this time will be created any more (in
        before_update: the horizon, or earlier while a nearest-state reading
        still waits for its neighbourhood)."""

    def leaving(self, state: StateKeys) -> bool:
        """True if the current update (in before_update) marginalizes the state."""

    def live(self, handle: Any) -> bool:
        """False once the factor was removed or marginalized."""


class NoiseParams(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class RosContext(Protocol):
    """What the bag converter offers a type's message conversion: one per
    mapped topic and sensor."""

    options: BaseModel | None   # the topic entry's own keys (RosMapping.options), validated
    memory: dict                # kept from one message of the topic to the next (relative poses)

    def local(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """ENU position (m) of a geodetic one at the mapping's origin; without
        an origin in the mapping, the first fix sets it."""


@dataclass(frozen=True)
class RosMapping:
    """How ROS messages feed a sensor type (allsource.ros.bags).

    `convert(msgtype, msg, t_valid, ctx)` returns (value, covariance or None),
    or the reason the message is refused (a string, counted per topic).
    """
    messages: tuple[str, ...]         # the message types it takes, e.g. "sensor_msgs/msg/Imu"
    convert: Callable[[str, Any, float, RosContext], Any]
    suggested: tuple[str, ...] = ()   # of those, the ones a mapping template offers it for
    options: type[BaseModel] | None = None   # keys a topic entry may add (a beacon's position)
    template_keys: str = ""           # what the mapping template writes of them, to edit
    starts_position: bool = False     # value[:3] is the body position: the first is the run's start


class SensorPlugin:
    """Base class of a sensor type. Subclasses set the class attributes and
    implement `factors` (and, for a motion source, `motion_model`)."""

    type_name: ClassVar[str]
    info: ClassVar[SensorInfo]
    Noise: ClassVar[type[NoiseParams]] = NoiseParams
    # the type's `params` model (None: the plugin reads config.params itself)
    Params: ClassVar[type[BaseModel] | None] = None
    value_size: ClassVar[int | None] = None  # None: variable length, checked by `check`
    # how a reading meets the timeline: "own_state" (paper III-C: a state at its time),
    # "grid" (the nearest state of the estimator's grid, within state_interval_s / 2; the
    # plugin's factors then bridge ctx.offset(t)), "nearest" (an existing state within
    # estimator.nearest_state_s, bridged the same way) or "composed" (no state of its own:
    # `factors` only records the reading, and before_update composes the readings between
    # consecutive states into one factor per segment, ctx.states and ctx.settled). The first
    # is the type's default; the rig may pick another
    attach_modes: ClassVar[tuple[str, ...]] = ("own_state",)
    # True: one reading per time of validity, each with noise of its own (a fix, not one of a
    # time's several ranges or features): a second reading at the same time is refused, and
    # so is a value repeated exactly for FROZEN_REPEATS readings in a row (a frozen receiver)
    one_reading_per_time: ClassVar[bool] = False
    # False: the readings' factors are not Gaussian (a mixture), so the core's innovation
    # gate, a chi-square test, does not apply to them
    gaussian: ClassVar[bool] = True
    # False: the rig's `mixture` (core/noise_mixtures.py) cannot wrap the type's factors; the
    # note says why (no factor per reading, or a mixture of its own)
    noise_mixture: ClassVar[bool] = True
    noise_mixture_note: ClassVar[str] = ""
    # True: the type's own variables stay observed after their first observers leave a fixed-lag
    # window (landmarks), so a linearization point frozen by the marginal goes stale; the
    # estimator's `refresh_frozen: auto` then refreshes the window (docs/cameras.md)
    refresh_frozen: ClassVar[bool] = False
    # What the rest of allsource takes from the type's module, each optional:
    # - simulate(truth, config, sim, rig, rng), a classmethod: the simulator model, the type's
    #   readings (a list of Measurement) along the ground truth (allsource.sim_api has its
    #   types and helpers); None: `allsource simulate` cannot drive the type
    simulate: ClassVar[Callable[..., list] | None] = None
    # the rig template's typical rate, Hz (the template says to set the real one); None: no entry
    template_rate_hz: ClassVar[float | None] = None
    # how ROS messages feed the type; None: it cannot be read from a bag
    ros: ClassVar[RosMapping | None] = None

    def __init__(self, config: "SensorConfig", rig: "Rig"):
        self.config = config
        self.rig = rig
        self.noise = self.validate_noise(config.noise)
        if self.Params is not None:
            try:
                self.params = self.Params.model_validate(config.params or {})
            except ValueError as e:   # pydantic's ValidationError is one
                raise ValueError(f"params: {e}") from None

    @property
    def id(self) -> str:
        return self.config.id

    @property
    def attach_mode(self) -> str:
        """How its readings meet the timeline: the rig's `attach`, else the type's default."""
        return self.config.attach or self.attach_modes[0]

    @classmethod
    def validate_noise(cls, noise: dict) -> NoiseParams:
        return cls.Noise.model_validate(noise or {})

    # --- per measurement -------------------------------------------------
    def check(self, m: "Measurement") -> str | None:
        """Type-specific validation; return a reason to reject, or None."""
        return None

    def times(self, m: "Measurement") -> tuple[float, ...]:
        """Times of the states this reading touches (unary: its own time)."""
        return (m.t_valid,)

    def factors(self, m: "Measurement", ctx: FactorContext) -> list[gtsam.NonlinearFactor]:
        raise NotImplementedError

    # --- optional hooks ----------------------------------------------------
    def motion_model(self):
        """A process model this sensor provides (the IMU); None for others."""
        return None

    def bias_block(self) -> BiasBlock | None:
        """This sensor's own bias block, if it has one."""
        return None

    def ingest(self, m: "Measurement") -> None:
        """Feed a reading to the motion model (motion sources only)."""
        raise NotImplementedError

    def take_reading(self, t: float, values: list[float]) -> bool:
        """A common reading in one step, for the types whose readings come at
        100-1000 Hz: a motion source's sample, fed to its motion model as `ingest`
        does, or a composed sensor's reading (`attach: composed`), recorded as
        `factors` records it. `t` is a float time of validity, `values` the
        reading's value as plain floats (a list of the caller's own), its noise the
        rig's. True: `check` would pass it and it was taken; False: nothing was
        done, and the reading goes the long way (`check`, then `ingest` or
        `factors`), which names any refusal. The default takes none."""
        return False

    def before_update(self, ctx: FactorContext, horizon: float) -> None:
        """Called at each periodic update before the commit, for plugins that
        batch their readings (cameras); no reading valid before `horizon` can
        still arrive."""
        return None

    def purge(self, t: float) -> None:
        """The states before t have left the window: drop what refers to them."""
        return None

    # --- helpers for subclasses -----------------------------------------------
    def noise_model(self, sigmas, m: "Measurement | None" = None) -> gtsam.noiseModel.Base:
        """Gaussian noise from the reading's covariance if it has one, else from
        `sigmas`; wrapped in the rig's robust loss when one is configured."""
        cov = None if m is None else m.covariance_matrix()
        if cov is not None:
            floor = SIGMA_FLOOR_RATIO * float(np.min(sigmas))
            least = float(np.sqrt(max(np.linalg.eigvalsh(cov).min(), 0.0)))
            if least < floor:
                raise Reject("covariance far below the sensor's noise (a variance given as a sigma? "
                             "wrong units?)", f"sigma {least:.3g} against the rig's {np.min(sigmas):.3g}")
            base = gtsam.noiseModel.Gaussian.Covariance(cov)
        else:
            base = gtsam.noiseModel.Diagonal.Sigmas(np.atleast_1d(np.asarray(sigmas, dtype=float)))
        return apply_robust(base, self.config.robust)
