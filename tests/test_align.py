"""evo-style evaluation: association, Umeyama alignment, ATE, RPE per distance,
cross-checked against evo itself (a test-only extra: pip install .[test-evo])."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from allsource.evaluation.align import (EvaluationError, associate, ate, ate_interpolated,
                                        interpolate_positions, path_pairs, rpe_per_distance, umeyama)


def _track(n=400, seed=0):
    """A smooth 3D path (t, p, R) with yaw along the motion."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 100, n)
    p = np.column_stack([30 * np.sin(t / 15), 20 * np.cos(t / 11) + t, 0.5 * np.sin(t / 7)])
    v = np.gradient(p, t, axis=0)
    yaw = np.arctan2(v[:, 1], v[:, 0])
    R = Rotation.from_euler("zyx", np.column_stack([yaw, 0.02 * rng.standard_normal(n),
                                                    0.02 * rng.standard_normal(n)])).as_matrix()
    return t, p, R


def test_umeyama_recovers_a_known_rigid_motion():
    _, p, _ = _track()
    Rt = Rotation.from_euler("zyx", [40, -10, 5], degrees=True).as_matrix()
    tt = np.array([5.0, -3.0, 2.0])
    al = umeyama(p, p @ Rt.T + tt)
    assert np.allclose(al.R, Rt, atol=1e-10) and np.allclose(al.t, tt, atol=1e-9)
    assert al.kind == "se3" and al.scale == 1.0
    sim = umeyama(p, 1.7 * p @ Rt.T + tt, with_scale=True)
    assert sim.scale == pytest.approx(1.7, rel=1e-10)


def test_umeyama_rejects_bad_input():
    with pytest.raises(EvaluationError):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(EvaluationError):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)))


def test_associate_nearest_within_max_diff_one_per_reference():
    t_ref = np.array([0.0, 1.0, 2.0, 3.0])
    t_est = np.array([0.004, 0.996, 1.003, 2.5, 3.02])
    ie, ir = associate(t_est, t_ref, max_diff=0.01)
    # 1.0 is claimed by 0.996 and 1.003: the closer (1.003) wins; 2.5 and 3.02 are too far
    assert ie.tolist() == [0, 2] and ir.tolist() == [0, 1]


def test_ate_none_and_se3_and_too_few_pairs():
    t, p, _ = _track()
    rng = np.random.default_rng(1)
    noise = 0.1 * rng.standard_normal(p.shape)
    Rt = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    est = (p + noise) @ Rt.T + [100, 0, 0]   # the estimate in another frame
    r_none, _, _ = ate(t, est, t, p, "none")
    r_se3, al, _ = ate(t, est, t, p, "se3")
    d = np.linalg.norm(noise, axis=1)
    assert r_none.rms_m > 50                      # frames differ: no alignment is meaningless
    # after SE(3) alignment the error is the noise: 0.1 * sqrt(3) = 0.173 m RMS, within 5 %
    assert r_se3.rms_m == pytest.approx(np.sqrt(np.mean(d ** 2)), rel=0.05)
    assert r_se3.align_kind == "se3" and "SE3" in r_se3.alignment
    assert r_none.alignment.startswith("none")
    with pytest.raises(EvaluationError):
        ate(t[:2], p[:2], t[:2], p[:2])
    with pytest.raises(EvaluationError):
        ate(t + 1000, p, t, p)  # no overlap in time


def test_ate_interpolated_matches_dense_reference():
    t, p, _ = _track(n=2001)
    sparse = slice(None, None, 10)
    # estimate = truth at the dense times; reference given at 1/10 of them: the
    # linear interpolation error of this smooth path stays below 2 cm
    r, _ = ate_interpolated(t, p, t[sparse], p[sparse], "none")
    assert r.rms_m < 0.02 and r.n >= 1990


def test_rpe_per_distance_of_a_scaled_path():
    t, p, R = _track()
    est = 1.01 * p  # 1 % scale error: every segment's displacement is 1 % long
    pairs = path_pairs(p, 10.0)
    assert len(pairs) > 10
    r = rpe_per_distance(est, p, 10.0)
    # displacement error = 1 % of the chord, chord <= delta (+ one step): 0.08..0.11 m
    assert 0.08 < r.rms_m < 0.11 and r.rms_percent == pytest.approx(100 * r.rms_m / 10.0)
    with pytest.raises(EvaluationError):
        rpe_per_distance(p[:3], p[:3], 1e6)


def test_interpolate_positions_hermite_is_exact_for_constant_acceleration():
    t = np.array([0.0, 1.0, 2.0])
    a = np.array([1.0, -2.0, 0.5])
    p = 0.5 * a * t[:, None] ** 2
    v = a * t[:, None]
    q = interpolate_positions([0.3, 1.7], t, p, v)
    assert np.allclose(q, 0.5 * a * np.array([[0.3], [1.7]]) ** 2, atol=1e-12)


# ------------------------------------------------------------------ evo cross-check
def _evo_ate_rpe(t, p_est, R_est, p_ref, R_ref, delta):
    evo = pytest.importorskip("evo", reason="evo is not installed (pip install .[test-evo])")
    del evo
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D

    def traj(p, R, tt):
        q = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]  # evo: w x y z
        return PoseTrajectory3D(positions_xyz=p, orientations_quat_wxyz=q, timestamps=tt)

    ref, est = traj(p_ref, R_ref, t), traj(p_est, R_est, t)
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=delta, delta_unit=metrics.Unit.meters,
                      all_pairs=False, pairs_from_reference=True)
    rpe.process_data((ref, est))
    return ape.get_all_statistics(), rpe.get_all_statistics(), est


def test_ate_and_rpe_match_evo_on_a_synthetic_trajectory():
    t, p, R = _track()
    rng = np.random.default_rng(2)
    Rt = Rotation.from_euler("zyx", [25, 3, -2], degrees=True).as_matrix()
    p_est = (p + np.cumsum(0.02 * rng.standard_normal(p.shape), axis=0)) @ Rt.T + [4, 5, 6]
    R_est = np.einsum("ij,njk->nik", Rt, R)
    ape, rpe, _ = _evo_ate_rpe(t, p_est, R_est, p, R, 10.0)
    ours, al, _ = ate(t, p_est, t, p, "se3", max_diff=0.01)
    # the same numbers to 1e-9 relative (same closed form, independent code)
    assert ours.rms_m == pytest.approx(ape["rmse"], rel=1e-9)
    assert ours.median_m == pytest.approx(ape["median"], rel=1e-9)
    assert ours.max_m == pytest.approx(ape["max"], rel=1e-9)
    r = rpe_per_distance(al.apply(p_est), p, 10.0, R_est=al.apply_rotations(R_est), R_ref=R)
    assert r.n > 10
    assert r.rms_m == pytest.approx(rpe["rmse"], rel=1e-9)


@pytest.mark.slow
@pytest.mark.needs_data("rosbags/ROS_example.bag")
def test_ate_matches_evo_on_a_ros_bag(shared_data):
    """S-PTAM against the ground truth of the ROS 1 example bag (real data)."""
    pytest.importorskip("rosbags")
    from allsource.ros.bags import read_poses
    bag = shared_data / "rosbags" / "ROS_example.bag"
    tg, pg, Rg = read_poses(bag, "groundtruth")
    ts, ps, Rs = read_poses(bag, "S-PTAM")
    # associate the two in our code, then hand the same pairs to evo
    ie, ir = associate(ts, tg, max_diff=0.01)
    assert len(ie) > 1000
    ape, _, _ = _evo_ate_rpe(ts[ie], ps[ie], Rs[ie], pg[ir], Rg[ir], 5.0)
    ours, _, _ = ate(ts, ps, tg, pg, "se3", max_diff=0.01)
    assert ours.n == len(ie)
    assert ours.rms_m == pytest.approx(ape["rmse"], rel=1e-9)
    assert ours.median_m == pytest.approx(ape["median"], rel=1e-9)


@pytest.mark.slow
@pytest.mark.needs_data("kitti00")
def test_eval_align_se3_on_kitti00_equals_evo_ape(shared_data, gtsam_data, tmp_path):
    """`allsource eval --align se3` on KITTI 00 (converted and run from the CLI)
    against evo_ape -a on the same two TUM files, through evo's own reader,
    association and Umeyama alignment: equal to 1e-6 m."""
    pytest.importorskip("evo", reason="evo is not installed (pip install .[test-evo])")
    import json
    from evo.core import metrics, sync
    from evo.tools import file_interface
    from typer.testing import CliRunner
    from allsource.cli import app
    run = CliRunner()
    r = run.invoke(app, ["dataset", "convert", "kitti00", "--out", str(tmp_path / "k")])
    assert r.exit_code == 0, r.output
    r = run.invoke(app, ["run", str(tmp_path / "k" / "rig.yaml"), str(tmp_path / "k" / "measurements.parquet"),
                         "--out", str(tmp_path / "r")])
    assert r.exit_code == 0, r.output
    est, ref = tmp_path / "r" / "estimate.tum", tmp_path / "k" / "truth.tum"
    r = run.invoke(app, ["eval", str(est), str(ref), "--align", "se3", "--json", str(tmp_path / "e.json")])
    assert r.exit_code == 0, r.output
    ours = json.loads((tmp_path / "e.json").read_text())["ate"]
    tr, te = file_interface.read_tum_trajectory_file(str(ref)), file_interface.read_tum_trajectory_file(str(est))
    tr, te = sync.associate_trajectories(tr, te, max_diff=0.01)
    te.align(tr, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((tr, te))
    st = ape.get_all_statistics()
    assert ours["n"] == len(tr.timestamps) >= 50   # the states within 0.01 s of a truth pose
    assert abs(ours["rms_m"] - st["rmse"]) < 1e-6 and abs(ours["median_m"] - st["median"]) < 1e-6
    assert abs(ours["max_m"] - st["max"]) < 1e-6
    # dataset convert recorded that KITTI's truth is in another frame: eval aligns by default
    r = run.invoke(app, ["eval", str(est), str(ref), "--json", str(tmp_path / "d.json")])
    dflt = json.loads((tmp_path / "d.json").read_text())["ate"]
    assert r.exit_code == 0 and dflt["align"] == "se3" and dflt["rms_m"] == ours["rms_m"]
