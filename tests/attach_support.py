"""What the attachment tests share (nearest state, grid): a short simulated
route, a rig with one sensor's `attach` changed, the online figures, and in
order against delayed delivery of one run (a reading's state and factors must
not depend on when it arrives)."""

from __future__ import annotations

import numpy as np

from allsource.evaluation.metrics import Reference, error_stats
from allsource.runner import run
from allsource.sim.delivery import with_latency
from allsource.sim.scenario import load_scenario, simulate


def short_route(name: str, seconds: float, sensors: list[str], **update):
    """Scenario `name` simulated over its first `seconds`, with `sensors`."""
    sc = load_scenario(name)
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": seconds}), **update})
    return simulate(sc, sensors)


def with_attach(rig, sensor_id: str, mode: str):
    return rig.model_copy(update={"sensors": [s.model_copy(update={"attach": mode}) if s.id == sensor_id else s
                                              for s in rig.sensors]})


def online_stats(est, truth):
    sols = est.solutions
    return error_stats([s.t for s in sols], [s.pose.translation() for s in sols], Reference.from_truth(truth),
                       None, [s.position_cov for s in sols])


def runs_in_both_orders(sim, max_latency_s: float, seed: int):
    """(in-order run, delayed run, the largest distance between their smoothed
    positions at the same times); the two must have the same state times."""
    r_in = run(*with_latency(sim.rig, sim.measurements, max_latency_s, seed=seed, delayed=False))
    r_d = run(*with_latency(sim.rig, sim.measurements, max_latency_s, seed=seed, delayed=True))
    a = {round(t, 6): p.translation() for t, p, _ in r_in.estimator.trajectory(batch=True)}
    b = {round(t, 6): p.translation() for t, p, _ in r_d.estimator.trajectory(batch=True)}
    assert a.keys() == b.keys()
    return r_in, r_d, max(np.linalg.norm(a[t] - b[t]) for t in a)
