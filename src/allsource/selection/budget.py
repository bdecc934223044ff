"""Resource budget: a limit on the number of sensors (the paper: one unit
each) and, beyond the paper, per-sensor power and compute from the rig's
`cost` with a budget on each."""

from __future__ import annotations

from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field


class Budget(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    max_sensors: int | None = Field(None, ge=1)
    power_w: float | None = Field(None, ge=0)
    compute: float | None = Field(None, ge=0)

    def describe(self) -> str:
        parts = [f"<= {self.max_sensors} sensors" if self.max_sensors else None,
                 f"<= {self.power_w:g} W" if self.power_w is not None else None,
                 f"<= {self.compute:g} compute" if self.compute is not None else None]
        return ", ".join(p for p in parts if p) or "unlimited"


@dataclass(frozen=True)
class SubsetCost:
    n: int
    power_w: float
    compute: float


def subset_cost(rig, sensors) -> SubsetCost:
    cs = [rig.sensor(s).cost for s in sensors]
    return SubsetCost(len(cs), sum(c.power_w for c in cs), sum(c.compute for c in cs))


def within_budget(rig, sensors, budget: Budget, eps: float = 1e-9) -> bool:
    c = subset_cost(rig, sensors)
    if budget.max_sensors is not None and c.n > budget.max_sensors:
        return False
    if budget.power_w is not None and c.power_w > budget.power_w + eps:
        return False
    if budget.compute is not None and c.compute > budget.compute + eps:
        return False
    return True
