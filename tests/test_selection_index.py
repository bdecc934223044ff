"""The selection's index against the exhaustive oracle on a fixed draw.

Scenario 1, seed 31, 120 s route (one of the held-out seeds of
docs/selection.md). The oracle's figures are the full-run RMS of these
subsets over the 120 s on the full history
(benchmarks/results/2026-12-21-selection-index.md):
  IMU + Lidar2D + Mag. 1.46 m, IMU + Cam.L + Lidar2D 1.64 m,
  IMU + Lidar2D 2.99 m, IMU + Cam.F 5.46 m.
The velocity index orders them as the oracle does; the paper's sigma_min puts
IMU + Cam.F above IMU + Lidar2D (0.0052 against 0.0050).
"""

import pytest

from allsource.selection.config import SelectionConfig
from allsource.selection.parallel import evaluate_many

ORACLE_ORDER = [("imu", "lidar2d", "mag"), ("imu", "cam_left", "lidar2d"), ("imu", "lidar2d"),
                ("imu", "cam_front")]


@pytest.fixture(scope="module")
def seed31():
    from allsource.sim.scenario import load_scenario, simulate
    sc = load_scenario("scenario1")
    sc.route.duration_s, sc.seed = 120.0, 31
    return simulate(sc)


def _indices(res, index):
    # the experiments' replay settings (benchmarks/experiments/scenario1.py)
    cfg = SelectionConfig(index=index, replay_params={
        "camera": {"selection": {"enabled": True, "max_stage1": 40, "min_mature": 15}}})
    evals = evaluate_many(res.rig, res.measurements, ORACLE_ORDER, cfg)
    assert all(e.ok for e in evals), [e.error for e in evals]
    return [e.index for e in evals]


@pytest.mark.slow
def test_velocity_index_orders_subsets_as_the_oracle(seed31):
    v = _indices(seed31, "velocity")
    assert v == sorted(v, reverse=True)
    # (m/s)^-2: horizontal velocity sigma 0.10, 0.16, 0.17, 0.42 m/s; the margins are
    # ~10 % of each figure (replays on another machine differ by round-off only)
    assert v == pytest.approx([96.2, 39.8, 35.7, 5.58], rel=0.1)


@pytest.mark.slow
def test_paper_index_misorders_lidar_and_front_camera(seed31):
    s = _indices(seed31, "sigma_min")
    assert s[3] > s[2]    # IMU + Cam.F above IMU + Lidar2D, though 5.46 m against 2.99 m
    assert s == pytest.approx([0.0290, 0.00699, 0.00500, 0.00517], rel=0.05)
