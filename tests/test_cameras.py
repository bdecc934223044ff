"""Cameras: fixed-landmark factors, track bookkeeping, maturity stages,
maturity-based selection, simulated mono and stereo cameras."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from allsource.estimator import Estimator
from allsource.evaluation.metrics import Reference, error_stats
from allsource.factors.fixed_projection import fixed_projection_error, fixed_stereo_error
from allsource.measurement import Measurement
from allsource.sim.scenario import load_scenario, simulate
from allsource.vision.selection import SelectionParams, is_keyframe, length_threshold, select
from allsource.vision.tracks import TrackStore
from allsource.api import StateKeys

from conftest import numerical_jacobians

K5 = np.array([400.0, 410.0, 0.5, 320.0, 240.0])
B_P_C = gtsam.Pose3(gtsam.Rot3.Ypr(-np.pi / 2, 0.02, -np.pi / 2), np.array([1.5, 0.1, 1.3]))
POSE = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, 0.05, -0.02), np.array([3.0, 4.0, 1.0]))
POINT = np.array([20.0, 8.0, 3.0])


# ------------------------------------------------------------------ stage-3 factors
def test_fixed_projection_matches_gtsam_projection_factor():
    K = gtsam.Cal3_S2(*K5)
    z = np.array([300.0, 200.0])
    f = gtsam.GenericProjectionFactorCal3_S2(z, gtsam.noiseModel.Unit.Create(2), 1, 2, K, B_P_C)
    v = gtsam.Values()
    v.insert(1, POSE)
    v.insert(2, POINT)
    J = [None]
    e = fixed_projection_error(POSE, POINT, z, K5, B_P_C, J)
    np.testing.assert_allclose(e, f.unwhitenedError(v), atol=1e-9)
    # GTSAM's own Jacobian w.r.t. the pose equals ours
    np.testing.assert_allclose(J[0], f.linearize(v).jacobian()[0][:, :6], rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("stereo", [False, True])
def test_fixed_projection_jacobians_numerically(stereo):
    z = np.array([300.0, 280.0, 200.0]) if stereo else np.array([300.0, 200.0])

    def f(pose):
        if stereo:
            return fixed_stereo_error(pose, POINT, z, K5, 0.3, B_P_C)
        return fixed_projection_error(pose, POINT, z, K5, B_P_C)

    J = [None]
    if stereo:
        fixed_stereo_error(POSE, POINT, z, K5, 0.3, B_P_C, J)
    else:
        fixed_projection_error(POSE, POINT, z, K5, B_P_C, J)
    (Jn,) = numerical_jacobians(f, [POSE])
    np.testing.assert_allclose(J[0], Jn, rtol=1e-5, atol=1e-5)


def test_fixed_stereo_matches_gtsam_stereo_factor():
    Ks = gtsam.Cal3_S2Stereo(*K5, 0.3)
    z = gtsam.StereoPoint2(300.0, 280.0, 200.0)
    f = gtsam.GenericStereoFactor3D(z, gtsam.noiseModel.Unit.Create(3), 1, 2, Ks, False, False, B_P_C)
    v = gtsam.Values()
    v.insert(1, POSE)
    v.insert(2, POINT)
    e = fixed_stereo_error(POSE, POINT, z.vector(), K5, 0.3, B_P_C)
    np.testing.assert_allclose(e, f.unwhitenedError(v), atol=1e-9)


# ------------------------------------------------------------------ selection
def test_length_threshold_meets_the_cap():
    lengths = [1, 2, 2, 3, 5, 5, 5, 8]
    assert length_threshold(lengths, 10) == 1        # all fit
    assert length_threshold(lengths, 4) == 4         # 5, 5, 5, 8 are the only ones >= 4
    assert length_threshold(lengths, 3) == 6         # ties at 5 would exceed 3: only the 8 is kept
    rng = np.random.default_rng(0)
    lengths = rng.integers(1, 60, 260)
    thr = length_threshold(lengths, 100)
    assert np.sum(lengths >= thr) <= 100 < np.sum(lengths >= thr - 1)


def test_select_mature_only_and_cap():
    p = SelectionParams(max_stage1=3, min_mature=2)
    keep, fs = select([2, 3, 1, 1], [4, 9, 20, 1], p)          # two mature: only those
    assert keep.tolist() == [True, True, False, False] and fs.selected == 2
    p10 = SelectionParams(max_stage1=3, min_mature=2, max_total=10)
    keep, fs = select([2, 1, 1, 1, 1, 1], [4, 1, 7, 2, 9, 7], p10)  # one mature, five stage-1 > cap 3
    assert keep.tolist() == [True, False, True, False, True, True] and fs.length_threshold == 3
    # the total cap (default: max_stage1) keeps stage 3 first, then the longest tracks
    keep, fs = select([2, 1, 1, 1, 1, 1], [4, 1, 7, 2, 9, 7], p)
    assert keep.tolist() == [True, False, True, False, True, False] and fs.selected == 3  # ties: first
    keep, fs = select([2, 2, 3, 2, 2], [5, 9, 2, 7, 1], p)  # mature alone over the cap
    assert keep.tolist() == [False, True, True, True, False] and fs.selected == 3
    keep, fs = select([1] * 6, [1, 2, 1, 1, 1, 1], p)  # ties below the threshold fill the cap
    assert keep.tolist() == [True, True, True, False, False, False] and fs.length_threshold == 2
    keep, _ = select([1] * 6, [1] * 6, SelectionParams(enabled=False))
    assert keep.all()


def test_mature_features_suffice_alone_once_they_fill_the_budget():
    p = SelectionParams(max_stage1=3)                    # min_mature: the budget, 3
    keep, fs = select([2, 2, 1, 1], [4, 9, 20, 1], p)   # two mature: the rays still fit, all used
    assert keep.tolist() == [True, True, True, False] and fs.selected == 3
    keep, fs = select([2, 2, 3, 1], [4, 9, 2, 20], p)   # three mature fill it: no ray
    assert keep.tolist() == [True, True, True, False]
    keep, _ = select([2, 2, 1, 1], [4, 9, 20, 1], SelectionParams(max_stage1=3, max_total=2))
    assert keep.tolist() == [True, True, False, False]  # the budget is max_total when given


def test_keyframes_skip_frames_taken_from_the_same_place():
    p = SelectionParams()                     # 5 sigmas of median image motion, 10 shared tracks, 1 s
    rng = np.random.default_rng(3)
    base = {k: rng.uniform(0, 600, 2) for k in range(150)}   # over the budget of 100
    last = (10.0, base)
    still = {k: z + rng.normal(0, 1.0, 2) for k, z in base.items()}     # standing: noise only
    moved = {k: z + np.array([8.0, 0.0]) for k, z in base.items()}      # 8 px of parallax
    assert is_keyframe(p, 10.25, still, None, 1.0)                      # the first frame
    assert not is_keyframe(p, 10.25, still, last, 1.0)
    assert is_keyframe(p, 10.25, moved, last, 1.0)
    assert not is_keyframe(p, 10.25, moved, last, 2.0)                  # 8 px is 4 sigmas of 2 px
    assert not is_keyframe(p, 10.75, still, last, 1.0) and is_keyframe(p, 11.0, still, last, 1.0)
    new_scene = {k + 100: z for k, z in still.items()}                  # no shared tracks
    assert is_keyframe(p, 10.25, new_scene, last, 1.0)
    assert is_keyframe(SelectionParams(enabled=False), 10.25, still, last, 1.0)
    assert is_keyframe(SelectionParams(keyframe_min_parallax_sigmas=None), 10.25, still, last, 1.0)
    # a frame within the budget is always used: skipping it would save little and drop the
    # little vision there is (a stop facing an empty street corner)
    few = dict(list(still.items())[:100])
    assert is_keyframe(p, 10.25, few, last, 1.0)
    assert not is_keyframe(SelectionParams(max_stage1=99), 10.25, few, last, 1.0)
    assert not is_keyframe(SelectionParams(keyframe_min_features=0), 10.25, few, last, 1.0)
    assert is_keyframe(SelectionParams(max_stage1=50, max_total=100), 10.25, few, last, 1.0)
    # a rate cap: within keyframe_min_interval_s of the last used frame nothing is used, parallax or not
    capped = SelectionParams(keyframe_min_interval_s=0.5)
    assert not is_keyframe(capped, 10.25, moved, last, 1.0) and not is_keyframe(capped, 10.25, few, last, 1.0)
    assert is_keyframe(capped, 10.5, moved, last, 1.0) and not is_keyframe(capped, 10.5, still, last, 1.0)


@pytest.mark.slow
def test_the_landmark_budget_holds_at_every_update():
    """maturity.max_landmarks: never more landmarks observed within the window than
    the budget, per camera, while landmarks keep being made as old ones leave."""
    from benchmarks.experiments.scenario1 import build_scenario1
    res = simulate(build_scenario1(40.0, seed=21))
    keep = ["imu", "cam_front", "compass", "lidar2d", "mag"]
    rig = res.rig.with_sensors(keep)
    rig = rig.model_copy(update={"sensors": [
        s.model_copy(update={"params": {**s.params, "maturity": {"max_landmarks": 5}}}) if s.type == "camera" else s
        for s in rig.sensors]})
    est = Estimator(rig)
    eng = est.plugins["cam_front"].engine
    seen = []
    for m in (m for m in res.measurements if m.sensor_id in keep):
        if est.process(m):
            seen.append(eng.landmarks_in_window)
    est.finish()
    assert max(seen) == 5, seen                 # the budget is used, never exceeded
    assert eng.stage_counts[2] > 20             # and turned over (measured: 37 landmarks in 40 s)


# ------------------------------------------------------------------ tracks
def _state(i, t):
    return StateKeys(i, t, gtsam.symbol("x", i), gtsam.symbol("v", i))


def test_track_store_continuity_and_reused_ids():
    ts = TrackStore()
    s0, s1, s2 = _state(0, 0.0), _state(1, 0.25), _state(2, 0.5)
    ts.add(7, s0, [1, 2]); ts.add(8, s0, [3, 4])
    assert ts.check(7, 0.0) == "track id twice in one frame"
    ts.add(8, s1, [3, 5])        # 7 is missing from frame 1: its track ends
    ts.add(7, s2, [1, 2])        # 7 again: a new track (continuous tracks only)
    ts.add(8, s2, [3, 6])
    decided = list(ts.decide_until(1.0))
    assert [f.t for f, _ in decided] == [0.0, 0.25, 0.5]
    assert [len(e) for _, e in decided] == [0, 1, 0]
    assert ts.alive[8].length == 3 and ts.alive[7].length == 1
    assert ts.check(9, 0.25) == "frame older than one already decided"


def test_a_track_whose_observations_all_left_the_window_is_over():
    """No frame for a whole window (seed 22 of Scenario 1 hit it): purging the old
    observations leaves a live track with none; it ends, and its id starts afresh."""
    ts = TrackStore()
    ts.add(7, _state(0, 0.0), [1, 2])
    for f, _ in ts.decide_until(0.0):
        for tr in f.tracks:
            tr.obs[-1].used = True      # what the camera's selection does with a decided frame
    ts.purge(10.0)                      # the fixed-lag window moved past its only frame
    assert 7 not in ts.alive
    ts.add(7, _state(1, 11.0), [1, 2])  # before: IndexError on the empty track
    decided = list(ts.decide_until(11.0))
    assert [f.t for f, _ in decided] == [11.0] and ts.alive[7].length == 1


def test_a_reanchored_observation_projects_as_the_original():
    """At the estimates, the factor moved onto a staying body (through their
    relative pose) has the error of the factor on the leaving body, and the
    landmark is a variable of it (it can be relinearized)."""
    from allsource.vision.maturity import CameraModel, MaturityEngine, MaturityParams
    from allsource.vision.tracks import Observation
    for baseline in (None, 0.3):
        cam = CameraModel(gtsam.Cal3_S2(*K5), B_P_C, 1.0, baseline)
        eng = MaturityEngine(cam, MaturityParams())
        leaving, stay = _state(0, 0.0), _state(1, 1.0)
        stay_pose = POSE.compose(gtsam.Pose3(gtsam.Rot3.Ypr(0.1, -0.03, 0.02), np.array([9.0, 0.5, 0.2])))
        cams = cam.camera_poses(POSE)
        zs = [np.asarray(gtsam.PinholeCameraCal3_S2(P, cam.K).project(POINT)) + 0.7 for P in cams]
        z = np.array([zs[0][0], zs[1][0], zs[0][1]]) if baseline else zs[0]
        o = Observation(leaving, z)
        v = gtsam.Values()
        v.insert(leaving.pose, POSE)
        v.insert(stay.pose, stay_pose)
        v.insert(gtsam.symbol("l", 0), gtsam.Point3(POINT))
        before = eng.projection_factor(o, gtsam.symbol("l", 0)).unwhitenedError(v)
        o.host, o.rel = stay, stay_pose.between(POSE)
        f = eng.projection_factor(o, gtsam.symbol("l", 0))
        assert list(f.keys()) == [stay.pose, gtsam.symbol("l", 0)]
        np.testing.assert_allclose(f.unwhitenedError(v), before, atol=1e-9)
        assert np.linalg.norm(before) > 0.5   # the check is not on a zero error


@pytest.mark.slow
def test_no_landmark_is_frozen_while_staying_states_observe_it():
    """Under the fixed lag, a landmark that stays keeps no factor on the states
    that leave (re-anchored), so iSAM2 never holds a landmark that staying
    states observe at its first linearization point (their factors would be
    linearized there for good, even once its track has ended); with the
    leaving observations in the marginal, 137 such landmarks at once in these
    25 s (measured)."""
    from allsource.vision import maturity
    sc, ids = _scenario(25.0, maturity={"leaving_observations": "reanchor"})
    sc = sc.model_copy(update={"seed": 16})
    for s in sc.sensors:
        if s.type == "camera":
            s.params["selection"] = {**s.params["selection"], "enabled": False}
    res = simulate(sc, ids)
    est = Estimator(res.rig)
    engines = [p.engine for p in est.plugins.values() if isinstance(getattr(p, "engine", None),
                                                                      maturity.MaturityEngine)]
    worst, updates = 0, 0
    for m in res.measurements:
        if not est.process(m):
            continue
        updates += 1
        frozen = est.backend.frozen()
        observed = 0
        for eng in engines:
            for tr in eng._landmarks.values():
                if tr.landmark in frozen and any(o.handle is not None and o.handle.live
                                                 for o in (*tr.obs, *tr.reanchored)):
                    observed += 1
        worst = max(worst, observed)
    moved = sum(eng.reanchored_observations for eng in engines)
    assert updates >= 20
    assert moved > 1000, moved          # 13,261 measured
    assert worst == 0, worst


@pytest.mark.slow
def test_no_frozen_variable_stays_stale_under_the_fixed_lag():
    """With the default `marginal` (leaving observations in the marginal, the
    landmarks they see frozen) and `refresh_frozen`, after every update no
    variable of a marginal factor is further from its linearization point than
    its relinearization threshold: the window starts afresh at the current
    estimate when one is (cameras seed 16, 25 s, no selection; measured: 10
    refreshes, at most 0.85 of a threshold after an update; without them
    frozen variables end up to 5.3 thresholds away)."""
    from allsource.core.state_graph import relinearize_threshold_vectors

    def worst(refresh: bool):
        sc, ids = _scenario(25.0)
        sc = sc.model_copy(update={"seed": 16, "estimator": sc.estimator.model_copy(
            update={"refresh_frozen": refresh})})
        for s in sc.sensors:
            if s.type == "camera":
                s.params["selection"] = {**s.params["selection"], "enabled": False}
        res = simulate(sc, ids)
        est = Estimator(res.rig)
        th = relinearize_threshold_vectors(est.cfg, est.motion.variables)
        out, landmarks = 0.0, 0   # landmarks: frozen landmarks, summed over the updates
        for m in res.measurements:
            if not est.process(m):
                continue
            delta = est.backend._isam.getDelta()
            for k in est.backend.frozen():
                ch = chr(gtsam.Symbol(k).chr())
                landmarks += ch == "l"
                if delta.exists(k):
                    out = max(out, float(np.max(np.abs(delta.at(k)) / th[ch])))
        return out, landmarks, getattr(est.backend, "refreshes", 0)

    stale, landmarks, refreshes = worst(True)
    assert stale <= 1.0, stale
    assert refreshes >= 5, refreshes
    stale, landmarks, refreshes = worst(False)
    assert refreshes == 0 and landmarks > 1000, landmarks   # 1,910 measured
    assert stale > 3.0, stale


def test_the_refresh_runs_after_the_solution_and_the_next_update_is_made_in_it():
    """A refresh runs once its update's solution is made (`Solver.after_solution`),
    so the solution's latency does not carry the batch. The next update is made
    in the refreshed window, as when the refresh ran inside the update: run
    both ways (cameras, 20 s), every solution of an update that did not refresh
    and the final smoothed trajectory are the same to 1e-9 m; a refreshing
    update's solution is read from the window before the refresh."""
    sc = load_scenario("cameras")
    sc.route.duration_s = 20.0
    sim = simulate(sc)

    def run(inside: bool):
        est = Estimator(sim.rig)
        solver = est.solver
        if inside:   # the refresh before the solution is read, inside the update's latency
            solution, after = solver.solution, solver.after_solution
            solver.solution = lambda t: (after(), solution(t))[1]
            solver.after_solution = lambda: None
        refreshed, n = [], 0
        for m in sim.measurements:
            for sol in est.process(m):
                refreshed.append(est.backend.refreshes > n)
                n = est.backend.refreshes
        est.finish()
        return est, refreshed

    after, refreshed = run(False)
    inside, refreshed_inside = run(True)
    assert refreshed == refreshed_inside and sum(refreshed) >= 3, refreshed
    sols_a, sols_i = list(after.solutions), list(inside.solutions)
    assert len(sols_a) == len(sols_i)
    same = [i for i, r in enumerate(refreshed) if not r]
    for i in same:
        np.testing.assert_allclose(sols_a[i].pose.translation(), sols_i[i].pose.translation(), atol=1e-9)
    # those that refreshed were read before it (measured: up to 1.1 m apart here; over seed
    # 20's 180 s their RMS is 0.738 m read before the refresh, 0.733 m after)
    moved = [float(np.max(np.abs(sols_a[i].pose.translation() - sols_i[i].pose.translation())))
             for i, r in enumerate(refreshed) if r]
    assert max(moved) > 1e-6, moved
    # the work after the solution is timed apart: the refreshing updates have it
    assert all(sols_a[i].after_cpu_s > 0 for i, r in enumerate(refreshed) if r)
    ta, ti = after.trajectory(), inside.trajectory()
    assert len(ta) == len(ti)
    assert max(float(np.max(np.abs(a[1].translation() - b[1].translation()))) for a, b in zip(ta, ti)) < 1e-9


@pytest.mark.slow
def test_imu_and_one_camera_hold_under_the_fixed_lag():
    """Scenario 1 seed 21, IMU + front camera, its rig (5 s window), 120 s:
    with the frozen landmarks refreshed the online RMS stays at metres
    (measured 5.3 m); frozen, the window runs away (776 m)."""
    def rms(refresh: bool) -> float:
        sc = load_scenario("scenario1")
        sc = sc.model_copy(update={"seed": 21, "route": sc.route.model_copy(update={"duration_s": 120.0}),
                                   "estimator": sc.estimator.model_copy(update={"refresh_frozen": refresh})})
        res = simulate(sc, ["imu", "cam_front"])
        sols = [s for s in Estimator(res.rig).run(res.measurements) if s is not None]
        t = np.array([s.t for s in sols])
        p = np.array([s.pose.translation() for s in sols])
        return error_stats(t, p, Reference.from_truth(res.truth)).rms_m

    assert rms(True) < 8.0
    assert rms(False) > 100.0


# ------------------------------------------------------------------ system (simulated)
def _scenario(duration, cams=("cam_front", "cam_left", "cam_right"), **params):
    sc = load_scenario("cameras")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": duration})})
    sensors = []
    for s in sc.sensors:
        if s.type == "camera":
            p = dict(s.params)
            for k, v in params.items():
                p[k] = {**p.get(k, {}), **v}
            s = s.model_copy(update={"params": p})
        sensors.append(s)
    return sc.model_copy(update={"sensors": sensors}), ["imu", *cams]


def _run(sc, ids):
    res = simulate(sc, ids)
    est = Estimator(res.rig)
    sols = [s for s in est.run(res.measurements) if s is not None]
    ref = Reference.from_truth(res.truth)
    st = error_stats([s.t for s in sols], [s.pose.translation() for s in sols], ref)
    return st.rms_m, est


@pytest.fixture(scope="module")
def runs_30s():
    sc, ids = _scenario(30.0)
    imu_rms, _ = _run(sc, ["imu"])
    cam_rms, est = _run(sc, ids)
    return imu_rms, cam_rms, est


@pytest.mark.slow
def test_cameras_beat_imu_alone(runs_30s):
    imu_rms, cam_rms, est = runs_30s
    # real-time (1 Hz) solution, measured (seed 11, 30 s): IMU alone 15.9 m, IMU + 3 cameras
    # 2.2 m (the smoothed trajectory: ~1 m, mostly the initial position prior); require 5x better
    assert cam_rms < 0.2 * imu_rms, (imu_rms, cam_rms)
    assert cam_rms < 3.0
    assert not est.rejections


@pytest.mark.slow
def test_tracks_reach_stage_2_and_factors_are_in_the_graph(runs_30s):
    _, _, est = runs_30s
    front = est.plugins["cam_front"]
    assert front.engine.stage_counts[2] > 200       # measured 853 in 30 s
    assert est.factor_count("camera") > 1000
    # all features of a frame share a state: one state per 4 Hz frame (+ the first)
    assert est.n_states == pytest.approx(30 * 4 + 1, abs=2)


def test_stage_3_relative_criterion_adds_pose_only_factors():
    # the marginal criterion (default) is exercised on EuRoC below; in the simulator the
    # marginal carries the 0.5 m initial prior, so test the transition with `relative`
    sc, ids = _scenario(12.0, ("cam_left",), maturity={"stage3_uncertainty": "relative", "stages": 3})
    rms, est = _run(sc, ids)
    eng = est.plugins["cam_left"].engine
    assert eng.stage_counts[3] > 10, eng.stage_counts       # measured 28
    n_fixed = sum(1 for h in est.book.live.values() if isinstance(h.factor, gtsam.CustomFactor)
                  and len(h.keys) == 1 and h.tag == "camera")
    assert n_fixed > 20     # one pose-only factor per observation; measured 48
    assert rms < 3.5, rms   # measured 2.45 m (IMU alone over these 12 s: 2.3 m)


@pytest.mark.slow
def test_selection_caps_stage1_features_when_stopped(runs_30s):
    # the car stops at ~24 s: the tracker gives 260 features while still; the cap is 100
    _, _, est = runs_30s
    log = est.plugins["cam_front"].frame_log
    assert max(f.available for f in log) > 200          # paper Fig. 8: > 200 when stopped
    capped = 0
    skipped = [f for f in log if not f.keyframe]
    assert skipped and all(f.selected == 0 for f in skipped)
    # standing still (260 features) one frame a second is used; skipped frames: the 5 s stop
    # and the slow seconds of starting and braking while over the budget (measured 18 of 121
    # frames; 27 when frames within the budget were skipped too)
    still = [f for f in log if f.available >= 260]
    kf_still = [f for f in still if f.keyframe]
    assert len(still) >= 16 and len(kf_still) <= (still[-1].t - still[0].t) + 1
    for f in log:
        if not f.keyframe:
            continue
        if f.mature >= 100:                              # enough stage-2/3 to fill the budget: only those
            assert f.selected == 100
        elif f.stage1 > 100:                             # longest stage-1 tracks, at most the cap
            assert f.selected - f.mature <= 100 and f.length_threshold is not None
            capped += 1
        else:
            assert f.selected == f.available
    assert sum(f.selected < f.available for f in log) > 20   # measured 24 of 121 frames
    # the cap fires (measured 6 frames); no frame of these 30 s has 100 landmarks, so the
    # mature-only rule is covered by test_mature_features_suffice_alone_once_they_fill_the_budget
    assert capped > 0


def test_features_the_selection_never_uses_get_no_landmark():
    # moving, 90 features a frame, at most 30 used (the longest): the others are well
    # triangulated too (metres of baseline), but must cost nothing
    sc, ids = _scenario(8.0, ("cam_front",), selection={"max_stage1": 30, "min_mature": 1000})
    _, est = _run(sc, ids)
    cam = est.plugins["cam_front"]
    assert max(f.selected for f in cam.frame_log) <= 30 < max(f.available for f in cam.frame_log)
    alive = list(cam.tracks.alive.values())
    never_used = [tr for tr in alive if len(tr.obs) >= 6 and not any(o.used for o in tr.obs)]
    assert len(never_used) > 10, len(never_used)   # measured 18 of the 90 alive at the end
    assert all(tr.stage == 1 and tr.landmark is None for tr in never_used)
    assert cam.engine.stage_counts[2] > 20      # the used ones do mature (measured 116)


def test_fig8_figure_of_a_short_camera_run(tmp_path):
    """The features figure (paper Fig. 8) from a real frame log and update times."""
    from allsource.evaluation.vision_plots import plot_feature_selection
    sc, ids = _scenario(4.0, ("cam_front",))
    rms, est = _run(sc, ids)
    log = est.plugins["cam_front"].frame_log
    times = {"IMU + front camera": ([s.t_update for s in est.solutions], [s.wall_s for s in est.solutions])}
    assert len(log) >= 16 and len(times["IMU + front camera"][0]) >= 4
    png = plot_feature_selection(tmp_path / "fig8.png", log, times, "cam_front", {"IMU + front camera": rms})
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 10_000


@pytest.mark.slow
def test_stereo_camera_beats_imu_alone():
    sc = load_scenario("cameras")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 15.0})})
    front = next(s for s in sc.sensors if s.id == "cam_front")
    stereo = front.model_copy(update={"id": "stereo", "type": "stereo_camera",
                                      "params": {**front.params, "baseline_m": 0.5}})
    sc = sc.model_copy(update={"sensors": [sc.sensors[0], stereo]})
    imu_rms, _ = _run(sc, ["imu"])
    rms, est = _run(sc, ["imu", "stereo"])
    # measured (15 s): IMU alone 2.9 m, IMU + stereo 0.93 m (0.9 m of it the initial prior)
    assert rms < 0.4 * imu_rms, (imu_rms, rms)
    assert est.plugins["stereo"].engine.stage_counts[2] > 50


def test_bad_camera_readings_are_counted_rejections():
    sc, ids = _scenario(3.0, ("cam_front",))
    res = simulate(sc, ids)
    est = Estimator(res.rig)
    bad = [Measurement.make("cam_front", 1.0, [-3, 100.0, 100.0]),        # negative track id
           Measurement.make("cam_front", 1.0, [5.5, 100.0, 100.0]),       # not an integer
           Measurement.make("cam_front", 1.0, [5, 5000.0, 100.0]),        # outside the image
           Measurement.make("cam_front", 1.0, [5, 100.0])]                # wrong size
    for m in sorted(res.measurements + bad, key=lambda m: m.t_arrival):
        est.process(m)
    est.finish()
    reasons = {r for (_, r) in est.rejections}
    assert est.rejections.total() == 4, est.rejections
    assert "feature outside the image" in reasons and "track id must be a non-negative integer" in reasons


def test_invalid_camera_params_are_a_clear_error():
    sc, ids = _scenario(2.0, ("cam_front",))
    res = simulate(sc, ids)
    rig = res.rig
    cam = rig.sensor("cam_front").model_copy(update={"params": {"units": "pixels"}})
    rig = rig.model_copy(update={"sensors": [rig.sensors[0], cam]})
    with pytest.raises(ValueError, match="pixel units need params.intrinsics"):
        Estimator(rig)


# ------------------------------------------------------------------ real data
@pytest.mark.slow
@pytest.mark.needs_data("euroc_v101/V101_gt.txt")
def test_euroc_v101_imu_plus_monocular_features_ate(shared_data, gtsam_data):
    from benchmarks.experiments.euroc_vio import run
    gt = shared_data / "euroc_v101" / "V101_gt.txt"
    feats = gtsam_data / "eqvio_processed_30s.csv"
    if not gt.exists() or not feats.exists():
        pytest.skip(f"EuRoC files absent: {gt}, {feats}")
    # camera frames at 5 Hz (every 4th of the 20 Hz tracks; the paper's cameras run at 4 Hz)
    r = run(feats, gt, frame_step=4)
    imu = run(feats, gt, sensors=("imu",))
    # measured: smoothed ATE 0.038 m (SE(3) aligned), real time 0.10 m; IMU alone 4.6 m.
    # Aim <= 0.2 m: margin 0.1 m for the smoothed, 0.2 m for the real-time solution
    assert r["ate_smoothed_rms_m"] < 0.1, r
    assert r["ate_realtime_rms_m"] < 0.2, r
    assert imu["ate_smoothed_rms_m"] > 10 * r["ate_smoothed_rms_m"], imu
    assert r["stages"][2] > 50 and r["duration_s"] > 25
    assert r["stages"][3] > 20      # measured 43: the 1 cm initial prior lets marginals get small


@pytest.mark.slow
def test_features_experiment_runs_and_plots_fig8(tmp_path):
    # the long comparison is a script (allsource experiment features); here a tiny case
    from benchmarks.experiments.features import run
    s = run(duration=6.0, cap=50, out=tmp_path)
    assert (tmp_path / "fig8_features.png").stat().st_size > 10_000
    assert (tmp_path / "features.json").exists()
    # measured (seed 11, 6 s): IMU alone 1.21 m, no selection 1.066 m, selection 1.049 m;
    # the front camera saw up to 90 features and kept 50; CPU time ratio 0.77 (on a quiet machine)
    assert s["IMU alone"]["rms_m"] > s["IMU + cameras, no selection"]["rms_m"]
    assert s["front_camera_max_available"] > 50 and s["front_camera_max_selected"] == 50
    assert s["updates_over_cap"] > 0
    assert 0.9 < s["rms_ratio_selection_over_none"] < 1.1, s["rms_ratio_selection_over_none"]
    # fewer landmarks is where the time goes (measured 131 vs 169 front-camera promotions); the
    # time ratio itself is too noisy at 6 s for a test (it is the experiment's figure)
    promoted = [s[k]["stages"]["cam_front"][2] for k in ("IMU + cameras, selection (cap 50)",
                                                          "IMU + cameras, no selection")]
    assert promoted[0] < 0.9 * promoted[1], promoted
    assert s["time_ratio_selection_over_none"] > 0
    for k in ("IMU + cameras, selection (cap 50)", "IMU + cameras, no selection"):
        assert 0 < s[k]["isam_mean_s"] < s[k]["update_mean_s"], s[k]   # the commit is part of the update


@pytest.mark.slow
def test_imu_plus_one_camera_is_consistent():
    """The position covariance must cover the error. Absolute landmark priors
    centred on the current triangulation once summed to a position fix the data
    never gave (50 m: NEES 26, 3-sigma cover 19 % east); Scenario 1's route,
    where a lone camera drifts metres, shows it within 90 s."""
    from benchmarks.experiments.scenario1 import build_scenario1
    res = simulate(build_scenario1(90.0, seed=21))
    keep = {"imu", "cam_front"}
    rig = res.rig.with_sensors(sorted(keep))
    # the camera's own defaults and a 10 s window: Scenario 1's real-time budgets (20 features,
    # two frames a second, 5 s) are for the whole rig; a lone camera under them drifts away in
    # the fixed-lag window (docs/benchmarks.md, the open problem)
    def plain(s):
        if s.type != "camera":
            return s.model_copy(update={"enabled": True})
        params = {k: v for k, v in s.params.items() if k not in ("selection", "maturity")}
        params["selection"] = {"min_mature": 30, "keyframe_min_features": 0}
        return s.model_copy(update={"enabled": True, "params": params})
    rig = rig.model_copy(update={"sensors": [plain(s) for s in rig.sensors],
                                 "estimator": rig.estimator.model_copy(update={"lag_s": 10.0})})
    est = Estimator(rig)
    sols = [s for s in est.run([m for m in res.measurements if m.sensor_id in keep]) if s is not None]
    st = error_stats([s.t for s in sols], [s.pose.translation() for s in sols], Reference.from_truth(res.truth),
                     None, [s.position_cov for s in sols])
    # measured with the refreshed window (the default for a camera rig), its marginals anchored
    # to the gauge (core/gauge.py): RMS 6.88 m, NEES 5.68 (3 is ideal), 3-sigma cover
    # 92 / 100 / 100 %. Read at the new point as they are, the marginals gained information on
    # the unobservable heading and position: 5.38 m, NEES 11.2, cover 74 / 81 / 100 %. The
    # frozen window gave 6.79 m, NEES 5.52, cover 92 / 100 / 100 %
    assert st.rms_m < 9.0, st
    assert st.nees_mean < 8.0, st
    assert min(st.coverage_3sigma) >= 0.85, st


@pytest.mark.slow
def test_a_failed_update_with_cameras_is_rebuilt_and_the_run_goes_on():
    # iSAM2 raising once mid-run (as on an indeterminate system): the rebuild drops that
    # update's camera factors, the cameras later replace smart factors it dropped, and the
    # run goes on to the end (measured, seed 11, 10 s: RMS 1.75 m against 1.83 m unfailed)
    import logging

    from benchmarks.experiments.seeds import load_draw

    class FailFourth:
        def __init__(self, backend):
            self.backend, self.calls = backend, 0

        def update(self, *args, **kw):
            self.calls += 1
            if self.calls == 4:
                raise RuntimeError("Indeterminate linear system detected near x9")
            return self.backend.update(*args, **kw)

        def __getattr__(self, name):
            return getattr(self.backend, name)

    res = simulate(load_draw("cameras", 10.0, 11))
    res.rig.estimator.factorization = "QR"   # Cholesky's fallback is rebuilt with every factor
    ref = Reference.from_truth(res.truth)
    rms = {}
    for fail in (False, True):
        est = Estimator(res.rig)
        if fail:
            est.backend = FailFourth(est.backend)
        logging.disable(logging.CRITICAL)
        try:
            sols = [s for s in est.run(res.measurements) if s is not None]
        finally:
            logging.disable(logging.NOTSET)
        rms[fail] = error_stats(np.array([s.t for s in sols]), np.array([s.pose.translation() for s in sols]),
                                ref).rms_m
        assert sols[-1].t == pytest.approx(10.0)
    assert est.rebuilds == 1 and len(est.failed_updates) == 1
    assert est.rejections[("camera", "dropped: iSAM2 update failed")] > 100   # measured 673
    assert rms[True] < 1.2 * rms[False], rms


def test_a_triangulation_that_comes_out_nan_is_rejected(monkeypatch):
    """NaN passes every comparison: a degenerate set of rays once became a landmark
    at NaN, and every factor on it poisoned the window (cameras scenario, seed 16)."""
    import allsource.vision.maturity as mat
    from allsource.vision.maturity import CameraModel, MaturityEngine, MaturityParams
    from allsource.vision.tracks import Observation, Track
    cam = CameraModel(gtsam.Cal3_S2(400, 400, 0, 320, 240), gtsam.Pose3(), 1.0)
    eng = MaturityEngine(cam, MaturityParams())
    tr = Track(0, 7)
    for i in range(5):   # a 2 m baseline, plenty of parallax for a point 10 m ahead
        s = _state(i, 0.25 * i)
        u = 320 + 400 * (1.0 - 0.5 * i) / 10.0   # the point (1, 0, 10), cameras along x
        tr.obs.append(Observation(s, np.array([u, 240.0]), used=True))

    class Ctx:
        def in_window(self, s):
            return True

        def estimate(self, s):
            return gtsam.Pose3(gtsam.Rot3(), np.array([0.5 * s.index, 0.0, 0.0])), np.zeros(3)

    assert eng.triangulate(tr, Ctx()) is not None   # the real thing works
    monkeypatch.setattr(mat.gtsam, "triangulatePoint3", lambda *a: np.array([np.nan, np.nan, np.nan]))
    assert eng.triangulate(tr, Ctx()) is None and eng.rejected_triangulations == 1


@pytest.mark.slow
def test_a_cholesky_failure_falls_back_to_qr_for_one_window_only():
    """Cholesky fails on an ill-conditioned window (cameras seed 15 at 44 s): the
    update is redone by QR, and the first refresh once that window's states have
    all left starts the window with Cholesky again. Injected here: one failed
    update at 5 s. The run ends with Cholesky, its online RMS within 1.3x of the
    clean run's (the rebuild after the failure moves the window by up to 0.7 m
    for a few seconds: measured 0.17 m RMS apart)."""
    sc = load_scenario("cameras")
    sc.route.duration_s = 25.0
    sc.estimator.factorization = "CHOLESKY"
    sim = simulate(sc)

    def run(inject: bool):
        est = Estimator(sim.rig)
        b = est.backend
        update, failed = b.update, []

        def failing(graph, values, stamps, removed, cutoff=None, last=()):
            if inject and not failed and stamps and max(stamps.values()) >= 5.0:
                failed.append(max(stamps.values()))
                raise RuntimeError("Indeterminant linear system detected while working near variable x20")
            return update(graph, values, stamps, removed, cutoff, last)
        b.update = failing
        sols = [s for s in est.run(sim.measurements) if s is not None]
        return est, error_stats([s.t for s in sols], [s.pose.translation() for s in sols], ref).rms_m

    ref = Reference.from_truth(sim.truth)
    clean, rms0 = run(False)
    est, rms1 = run(True)
    assert clean.factorization_fallbacks == 0 and est.factorization_fallbacks == 1
    assert est.backend._isam.params().getFactorization() == "CHOLESKY"
    assert est.backend.refreshes > 0
    assert rms1 < 1.3 * rms0, (rms0, rms1)


@pytest.mark.slow
def test_the_window_readout_gives_the_bayes_trees_covariance():
    """`covariance_readout: window` (the cameras scenario's) reads the newest pose's
    covariance by eliminating the window again with the states last: at every update
    it is the Bayes tree's marginal to 1e-5 relative (cameras seed 20, 40 s, the stop
    from 35 s in it; measured at most 2e-7, the two eliminations' rounding on an
    ill-conditioned window), and the positions are those of the Bayes tree's readout."""
    sc, ids = _scenario(40.0)
    sc = sc.model_copy(update={"seed": 20})
    res = simulate(sc, ids)
    runs = {}
    for readout in ("window", "bayes_tree"):
        rig = res.rig.model_copy(update={"estimator": res.rig.estimator.model_copy(
            update={"covariance_readout": readout})})
        est = Estimator(rig)
        worst, checked = 0.0, 0
        for m in res.measurements:
            if est.process(m) and readout == "window":
                s = est.solver.latest_solved()
                window = est.solver.position_covariance(s)
                R = est.backend.value(s.pose, "calculateEstimatePose3").rotation().matrix()
                tree = R @ est.backend.marginal_covariance(s.pose)[3:, 3:] @ R.T
                worst = max(worst, float(np.abs(window - tree).max() / np.abs(tree).max()))
                checked += 1
        est.finish()
        runs[readout] = np.array([s.pose.translation() for s in est.solutions])
        if readout == "window":
            assert checked >= 35, checked
            assert worst <= 1e-5, worst
    assert runs["window"].shape == runs["bayes_tree"].shape
    assert np.array_equal(runs["window"], runs["bayes_tree"])


def test_a_camera_shares_one_noise_model_per_dimension():
    """Every projection factor of a camera gets the same (robust) model: one per dimension."""
    from allsource.noise.robust import apply_robust
    from allsource.rig import RobustLoss
    from allsource.vision.maturity import CameraModel
    robust = RobustLoss(kind="huber", threshold=2.0)
    cam = CameraModel(gtsam.Cal3_S2(400, 400, 0, 320, 240), gtsam.Pose3(), 1.5,
                      robust=lambda base: apply_robust(base, robust))
    n2 = cam.noise(2)
    assert cam.noise(2) is n2 and cam.noise(3) is not n2
    assert n2.dim() == 2 and cam.noise(3).dim() == 3
    # the shared model whitens as a fresh one does: a 3-sigma residual, Huber-weighted above 2
    fresh = apply_robust(gtsam.noiseModel.Isotropic.Sigma(2, 1.5), robust)
    r = np.array([4.5, 0.0])
    assert n2.loss(n2.mahalanobisDistance(r)) == pytest.approx(fresh.loss(fresh.mahalanobisDistance(r)), rel=1e-12)
    assert n2.mahalanobisDistance(r) == pytest.approx(3.0, rel=1e-12)


def test_the_cached_context_keeps_methods_and_reads_properties_afresh():
    """The maturity engine's context wrapper binds a method once but reads a property each time."""
    from allsource.vision.maturity import _CachedEstimates

    class Ctx:
        settled = 1.0
        calls = 0

        def estimate(self, state):
            Ctx.calls += 1
            return ("pose", state.index)

        def in_window(self, state):
            return state.index > 0

    inner = Ctx()
    ctx = _CachedEstimates(inner)
    s = StateKeys(3, 0.0, 10, 11)
    assert ctx.in_window(s) and "in_window" in vars(ctx)
    assert ctx.estimate(s) == ctx.estimate(s) == ("pose", 3) and Ctx.calls == 1
    assert ctx.settled == 1.0
    inner.settled = 2.0
    assert ctx.settled == 2.0 and "settled" not in vars(ctx)


def _triangulate_one_track(eng, track, ctx):
    """The per-track triangulation that triangulate_many replaced (the reference)."""
    p, K = eng.p, eng.cam.K.K()
    used = [o for o in track.obs if o.used is not None and not o.consumed and ctx.in_window(o.state)]
    if len(used) < p.stage2_min_observations:
        return None, False
    rows = []
    for o in used:
        est = ctx.estimate(o.state)
        if est is None:
            return None, False
        P = est[0].compose(eng.cam.body_P_cam)
        rows.append((P.rotation().matrix(), np.asarray(P.translation(), float), P, np.asarray(o.z[:2], float)))
    R, C, Z = (np.asarray([r[k] for r in rows]) for k in (0, 1, 3))
    rays = np.einsum("nij,nj->ni", R, np.column_stack([Z, np.ones(len(Z))]) @ np.linalg.inv(K).T)
    rays /= np.linalg.norm(rays, axis=1)[:, None]
    if np.degrees(np.arccos(np.clip(rays @ rays[0], -1.0, 1.0).min())) < p.stage2_min_parallax_deg:
        return None, False
    try:
        pt = np.asarray(gtsam.triangulatePoint3([r[2] for r in rows], eng.cam.K, [r[3] for r in rows], 1e-9, True))
    except RuntimeError:
        return None, True
    if not np.all(np.isfinite(pt)):
        return None, True
    pc = np.matmul((pt[None] - C)[:, None, :], R)[:, 0]
    if np.any(pc[:, 2] < p.min_depth_m) or np.any(np.linalg.norm(pc, axis=1) > p.max_distance_m):
        return None, True
    uv = (pc / pc[:, 2:3]) @ K.T
    if np.sqrt(np.mean(np.sum(np.square(uv[:, :2] - Z), axis=1))) > p.stage2_max_reprojection * eng.cam.sigma:
        return None, True
    return pt, False


def test_the_batched_triangulation_equals_the_per_track_one():
    """triangulate_many computes all tracks' rays and checks at once: the same
    points bit for bit and the same rejections as one track at a time, on tracks
    that end at every check (too few rays, an unsolved state, too little
    parallax, too far, a 15 px outlier, undecided or consumed observations)."""
    from allsource.vision.maturity import CameraModel, MaturityEngine, MaturityParams
    from allsource.vision.tracks import Observation, Track
    rng = np.random.default_rng(5)
    cam = CameraModel(gtsam.Cal3_S2(*K5), B_P_C, 1.0)
    bodies = {i: gtsam.Pose3(gtsam.Rot3.Ypr(0.02 * i, 0.01 * np.sin(i), 0.0), np.array([0.8 * i, 0.1 * i, 0.0]))
              for i in range(12)}

    class Ctx:
        def in_window(self, s):
            return s.index >= 1

        def estimate(self, s):
            return None if s.index == 11 else (bodies[s.index], np.zeros(3))

    tracks = []
    for uid in range(120):
        kind = uid % 6   # 1: no baseline, 2: too far, 3: an outlier, 4: undecided, 5: consumed ray
        first = int(rng.integers(0, 5))
        n = int(rng.integers(2, 8)) if kind else 1 + int(rng.integers(3, 7))
        ids = range(first, first + n) if kind != 1 else [first] * n   # kind 1: no baseline
        dist = 50.0 if kind == 2 else rng.uniform(10.0, 40.0)
        side = 70.0 if kind == 2 else rng.uniform(-8, 8)   # kind 2: 86 m away, beyond max_distance_m
        X = bodies[first].compose(B_P_C).transformFrom(np.array([side, rng.uniform(-4, 4), dist]))
        tr = Track(uid, uid)
        for k, i in enumerate(ids):
            P = bodies[i].compose(B_P_C)
            z = gtsam.PinholeCameraCal3_S2(P, cam.K).project(X) + rng.normal(0.0, 0.7, 2)
            if kind == 3 and k == 1:
                z = z + np.array([15.0, 0.0])   # an outlier
            o = Observation(_state(i, 0.25 * i), z, used=bool(rng.random() < 0.8))
            o.used = None if kind == 4 and k == n - 1 else o.used
            o.consumed = kind == 5 and k == 0
            tr.obs.append(o)
        tracks.append(tr)

    eng = MaturityEngine(cam, MaturityParams())
    got = eng.triangulate_many(tracks, Ctx())
    ref = [_triangulate_one_track(eng, tr, Ctx()) for tr in tracks]
    for g, (r, _) in zip(got, ref):
        assert (g is None) == (r is None)
        if g is not None:
            np.testing.assert_array_equal(g, r)
    assert eng.rejected_triangulations == sum(rej for _, rej in ref)
    # every outcome occurs (measured: 16 points, 16 rejected after triangulating, 88 not tried)
    rejected_kinds = {tr.uid % 6 for tr, (_, rej) in zip(tracks, ref) if rej}
    assert sum(g is not None for g in got) >= 10 and {2, 3} <= rejected_kinds, rejected_kinds
    assert any(r is None and not rej for r, rej in ref)
