"""A candidate's replay on Scenario 1's first window (seed 21, simulated, the
experiments' camera caps): what it leaves out must not change its figures.

Measured on this window: Cholesky fails on IMU + Mag. at 12 s of the 20 s
(an indeterminate system) and QR does not; on IMU + Lidar2D both succeed and
their index and drift rate agree to 3e-9 (relative)."""

import numpy as np
import pytest

from allsource.selection.config import SelectionConfig
from allsource.selection.evaluate import evaluate_subset, replay_rig, replay_window

CFG = SelectionConfig(replay_params={"camera": {"selection": {"enabled": True, "max_stage1": 40,
                                                              "min_mature": 15}}})


@pytest.fixture(scope="module")
def window():
    from allsource.sim.scenario import load_scenario, simulate
    sc = load_scenario("scenario1")
    sc.route.duration_s, sc.seed = 25.0, 21
    res = simulate(sc)
    t0 = res.rig.initial.t
    return res.rig, [m for m in res.measurements if m.t_valid <= t0 + CFG.window_s + 1e-9], t0


def test_the_replay_leaves_the_integrity_monitor_off_and_its_estimate_the_same(window):
    rig, ms, t0 = window
    off = replay_rig(rig, ("imu", "lidar2d"), CFG, "QR")
    on = off.model_copy(update={"estimator": off.estimator.model_copy(update={
        "integrity": off.estimator.integrity.model_copy(update={"enabled": True})})})
    est_off, _ = replay_window(off, ms, CFG, t0)
    est_on, _ = replay_window(on, ms, CFG, t0)
    s_off = [s for s in est_off.solutions if s is not None]
    s_on = [s for s in est_on.solutions if s is not None]
    assert len(s_off) == len(s_on) >= 19
    assert all(s.integrity is None for s in s_off)          # the monitor did not run
    assert all(s.integrity is not None for s in s_on[1:])   # ... and here it did
    np.testing.assert_array_equal([s.pose.translation() for s in s_off], [s.pose.translation() for s in s_on])
    np.testing.assert_array_equal([s.position_cov for s in s_off], [s.position_cov for s in s_on])


def test_a_cholesky_failure_stops_the_replay(window):
    """Cholesky fails on IMU + Mag. (QR takes that update whole: a fallback, not a
    failed update); a window is judged with one factorization, so the replay stops."""
    rig, ms, t0 = window
    chol, _ = replay_window(replay_rig(rig, ("imu", "mag"), CFG, "CHOLESKY"), ms, CFG, t0)
    qr, _ = replay_window(replay_rig(rig, ("imu", "mag"), CFG, "QR"), ms, CFG, t0)
    assert chol.factorization_fallbacks == 1 and not chol.failed_updates
    last = max(s.t for s in chol.solutions if s is not None)
    assert last < t0 + 15.0          # stopped at the failure (12 s), not replayed to the end
    assert not qr.failed_updates
    assert max(s.t for s in qr.solutions if s is not None) >= t0 + CFG.window_s - 1e-6


def test_cholesky_first_gives_the_qr_figures(window):
    rig, ms, t0 = window
    chol_cfg = CFG.model_copy(update={"replay_factorization": "CHOLESKY"})
    # Cholesky fails on IMU + Mag.: the figures are those of the QR replay
    a, b = evaluate_subset(rig, ms, ("imu", "mag"), chol_cfg, t0), evaluate_subset(rig, ms, ("imu", "mag"), CFG, t0)
    assert a.ok and b.ok
    assert (a.index, a.drift_mps) == (b.index, b.drift_mps)
    # both succeed on IMU + Lidar2D: round-off apart
    a, b = (evaluate_subset(rig, ms, ("imu", "lidar2d"), chol_cfg, t0),
            evaluate_subset(rig, ms, ("imu", "lidar2d"), CFG, t0))
    assert a.ok and b.ok
    assert a.index == pytest.approx(b.index, rel=1e-6)
    assert a.drift_mps == pytest.approx(b.drift_mps, rel=1e-6)
    assert b.cpu_s > 0.0
