"""Many runs at once (`allsource batch PLAN.yaml`): a plan of inputs x variants
(plan.py), each run made by a worker (run.py) on a local pool, in this
process or on a Ray cluster (executors.py), cached under its content key so a
batch cut short resumes (driver.py), gathered in one table (table.py) and one
HTML page (summary.py)."""

from .driver import BatchResult, code_version, plan_runs, run_batch
from .plan import Plan, PlanError, RunSpec, expand, load_plan, parse_plan

__all__ = ["BatchResult", "Plan", "PlanError", "RunSpec", "code_version", "expand", "load_plan", "parse_plan",
           "plan_runs", "run_batch"]
