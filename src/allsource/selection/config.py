"""Settings of the selection (window, tree width, requirement, scaling)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from .budget import Budget


class IndexScaling(BaseModel):
    """Units of the observability index.

    sigma_min of an information matrix over rotations (rad), positions (m) and
    velocities (m/s) depends on the units. We express every error in metres:
    a rotation error of 1 rad counts as `rot_m_per_rad` metres (1 rad of
    heading at 10 m/s displaces the vehicle 100 m in 10 s, half the default
    window), a velocity error of 1 m/s as `vel_s` metres (the displacement it
    causes in that time). `none` leaves SI units as they are.
    """
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    mode: Literal["metres", "none"] = "metres"
    rot_m_per_rad: float = Field(100.0, gt=0)
    vel_s: float = Field(10.0, gt=0)

    def describe(self) -> str:
        if self.mode == "none":
            return "SI units (rad, m, m/s), unscaled"
        return (f"errors in metres: rotation x {self.rot_m_per_rad:g} m/rad, "
                f"velocity x {self.vel_s:g} s")


class SelectionConfig(BaseModel):
    """Everything the selection needs besides the rig and the window. A rig
    file can carry it as an optional top-level `selection:` block."""
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    window_s: float = Field(20.0, gt=0, description="length of the replayed window")
    max_nodes: int = Field(3, ge=1, description="K: nodes kept per tree level")
    branching: int = Field(3, ge=1, description="children per node (ternary: 3)")
    drift_requirement_mps: float | None = Field(
        10.0 / 600.0, gt=0, description="predicted drift rate must be below this (None: no requirement)")
    budget: Budget = Field(default_factory=Budget)
    index: Literal["velocity_3d", "velocity", "sigma_min"] = Field("velocity_3d", description=(
        "velocity_3d: 1 / trace of the velocity covariance at the window's end (after the window the "
        "position error grows by the velocity error times the time); velocity: the same over the "
        "horizontal axes only; sigma_min: the paper's smallest singular value of the grid states' joint "
        "information"))
    grid_dt: float = Field(1.0, gt=0, description="spacing of the common state grid for the index")
    grid_variables: Literal["pose_velocity", "pose"] = Field(
        "pose_velocity", description="variables of sigma_min (index: sigma_min)")
    scaling: IndexScaling = Field(default_factory=IndexScaling, description="units of sigma_min")
    replay_factorization: Literal["CHOLESKY", "QR", "rig"] = Field(
        "QR", description="iSAM2 factorization of the short replays. QR: on Scenario 1's windows Cholesky "
        "failed on most candidates (an indeterminate system: it squares the condition number) and each was "
        "replayed again with QR, while a QR replay costs no more and gives the figures of the others to "
        "1e-7; CHOLESKY: Cholesky first, replayed with QR if it fails; 'rig' keeps the rig's")
    locate: Literal["maximal", "all"] = Field(
        "maximal", description="maximal: only within-budget nodes with no within-budget superset in the "
        "tree (information only grows with sensors, so a superset that fits dominates; for a sensor-count "
        "budget k these are the level-k nodes, as in the paper); all: every node within budget")
    replay_params: dict[str, dict] = Field(default_factory=dict, description=(
        "sensor type -> params patch (deep-merged) for the short replays only, e.g. "
        "{camera: {selection: {max_stage1: 40, min_mature: 15}}} caps the features a camera uses "
        "per frame so the candidates' graphs build faster; the live estimator keeps the rig's"))
    workers: int = Field(3, ge=1, description=(
        "processes; 3 = one per candidate of a ternary level, so a level's candidates share the "
        "cores at once instead of running in two rounds on a 2-core machine"))
    executor: Literal["process", "serial", "ray"] = "process"
    pins: dict[str, int] = Field(default_factory=dict,
                                 description="sensor id -> fixed rank position (1 = first), over the heuristic")

    @classmethod
    def from_rig(cls, rig, **overrides) -> "SelectionConfig":
        """The rig's optional `selection:` block, with keyword overrides on top."""
        from pydantic import ValidationError
        from ..rig import RigError
        data = {**(getattr(rig, "selection", None) or {}), **overrides}
        try:
            return cls.model_validate(data)
        except ValidationError as e:
            lines = [f"  selection.{'.'.join(map(str, er['loc']))}: {er['msg']}" for er in e.errors()]
            raise RigError(f"invalid rig {rig.name}:\n" + "\n".join(lines)) from None
