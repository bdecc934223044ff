"""In order against delayed delivery of one simulated run, the check the
attachment tests share: a reading's state and factors must not depend on when
it arrives."""

from __future__ import annotations

import numpy as np

from allsource.runner import run
from allsource.sim.delivery import with_latency


def runs_in_both_orders(sim, max_latency_s: float, seed: int):
    """(in-order run, delayed run, the largest distance between their smoothed
    positions at the same times); the two must have the same state times."""
    r_in = run(*with_latency(sim.rig, sim.measurements, max_latency_s, seed=seed, delayed=False))
    r_d = run(*with_latency(sim.rig, sim.measurements, max_latency_s, seed=seed, delayed=True))
    a = {round(t, 6): p.translation() for t, p, _ in r_in.estimator.trajectory(batch=True)}
    b = {round(t, 6): p.translation() for t, p, _ in r_d.estimator.trajectory(batch=True)}
    assert a.keys() == b.keys()
    return r_in, r_d, max(np.linalg.norm(a[t] - b[t]) for t in a)
