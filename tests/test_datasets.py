"""Real-data converters and runs (skipped without the data).

The tests check what a source independent of this code supports: the data
sets' own ground truth and facts (counts, calibration files), a baseline the
test computes itself from the raw data (the fixes interpolated, dead
reckoning), or a loose bound with its reason. The figures themselves (ATE,
held-out error, real-time factor) are the real-data benchmark's
(benchmarks/bench_real.py, `allsource bench --real`).
"""

from __future__ import annotations

import numpy as np
import pytest

from allsource.evaluation.align import ate_interpolated


def _flat(p):
    p = np.asarray(p, float).copy()
    p[:, 2] = 0.0
    return p


# ------------------------------------------------------------------ KITTI 00
@pytest.mark.needs_data("kitti00")
def test_kitti_clock_offset_is_the_best(shared_data, gtsam_data):
    from allsource.datasets import kitti
    gps = kitti.read_gps(gtsam_data / "KittiGps_converted.txt")
    d = shared_data / "kitti00"

    def rms(t0):
        t, p, _ = kitti.read_ground_truth(d / "KITTI_00_gt.txt", d / "KITTI_00_gt_times.txt",
                                          d / "calibration.txt", t0=t0)
        return ate_interpolated(gps[:, 0], gps[:, 1:], t, p, "se3")[0].rms_m

    best = rms(kitti.KITTI_T0)
    # the fixes and the ground truth both come from the car's OXTS GPS/INS (near-RTK): once
    # the clocks agree they differ by decimetres, well under a metre; 50 ms off is worse
    assert best < 1.0
    assert best < rms(kitti.KITTI_T0 - 0.05) and best < rms(kitti.KITTI_T0 + 0.05)


@pytest.mark.slow
@pytest.mark.needs_data("kitti00")
def test_kitti00_imu_gps_gtsam_protocol(shared_data, gtsam_data):
    """IMU + a GPS fix every 10th epoch (gtsam's IMUKittiExampleGPS protocol); errors at
    the 422 held-out fixes and against the KITTI ground truth; it runs to the end."""
    from benchmarks.bench_real import _kitti_heldout, evaluate_run, CaseResult
    from allsource.datasets.kitti import load_kitti
    from allsource.runner import run
    ds = load_kitti(gtsam_data, shared_data)
    res = run(ds.rig, ds.measurements)
    a, _, _ = evaluate_run(res, ds.truth, "se3")
    cr = CaseResult("k", "kitti00", [], ds.duration_s, "", 0, 0, 0, None, "", res.wall_s, 0, 0, {})
    _kitti_heldout(cr, ds, res)
    h = cr.extra["heldout_fixes"]
    assert cr.extra["runs_to_end"] and not res.rejections
    assert h["n"] == 422
    # the IMU carries the car between fixes 10 s apart (~100 m at its speed): the fused track
    # must be far closer to the held-out fixes, and to the ground truth, than a cubic spline
    # through the used fixes (measured: spline 6.5 m RMS; the fused figures are the bench's)
    spline = h["spline_through_used_rms_m"]
    assert spline > 3.0
    assert h["rms_m"] < 0.5 * spline and a.rms_m < 0.5 * spline and a.align_kind == "se3"
    # the metadata's IMU noise is optimistic for this IMU: inflated (the bench's second KITTI
    # case), the run follows the held-out fixes more closely (measured ratio 0.68)
    ds2 = load_kitti(gtsam_data, shared_data,
                     imu_noise={"accel_noise_density": 0.02, "gyro_noise_density": 0.001})
    res2 = run(ds2.rig, ds2.measurements)
    _kitti_heldout(cr, ds2, res2)
    assert cr.extra["heldout_fixes"]["rms_m"] < 0.9 * h["rms_m"]


def test_gtsam_kitti_example_fails_where_ours_runs(gtsam_data):
    """The claim of the issue about gtsam 4.3.0's own example."""
    from benchmarks.bench_real import gtsam_kitti_example
    out = gtsam_kitti_example()
    assert "Indeterminate" in out["status"] and "x21" in out["status"]


# ------------------------------------------------------------------ Plaza
@pytest.mark.slow
@pytest.mark.parametrize("robust", [None, "huber"])
def test_plaza1_odometry_and_ranges(gtsam_data, robust):
    """First 600 s of Plaza 1 (of 1933 s: the full run takes ~3 min here, see
    docs/benchmarks.md), horizontal RMS against the ground truth."""
    from allsource.datasets.plaza import load_plaza
    from allsource.runner import run
    ds = load_plaza(1, gtsam_data, robust=robust, duration_s=600.0)
    assert ds.sensor_ids() == ["odometry", "level", "ranges"]
    res = run(ds.rig, ds.measurements)
    t, p, _ = res.smoothed()
    a, _ = ate_interpolated(t, _flat(p), ds.truth.t, _flat(ds.truth.p), "none")
    after = t > ds.extra["t_calib_end"]
    b, _ = ate_interpolated(t[after], _flat(p[after]), ds.truth.t, _flat(ds.truth.p), "none")
    # measured 600 s: 0.15-0.20 m; full run 0.20 m (plain and Huber alike); aim: below 1 m
    assert a.rms_m < 0.5 and b.rms_m < 0.5
    assert not res.rejections


def test_plaza_raw_ranges_are_long_in_proportion(gtsam_data):
    """The converter's range model, range = scale * true + offset, against a fit made
    here of every raw range of the 400 s to the ground-truth distance to its beacon
    (the converter fits the first 400 ranges): the ranges read long in proportion."""
    from allsource.datasets.plaza import load_plaza
    ds = load_plaza(1, gtsam_data, duration_s=400.0)
    raw = load_plaza(1, gtsam_data, range_calibration=None, duration_s=400.0)
    assert raw.extra["range_scale"] == 1.0
    r = np.array([m.value for m in raw.measurements if m.sensor_id == "ranges"])
    t = np.array([m.t_valid for m in raw.measurements if m.sensor_id == "ranges"])
    pos = np.column_stack([np.interp(t, raw.truth.t, raw.truth.p[:, i]) for i in range(2)])
    true = np.linalg.norm(pos - r[:, 1:3], axis=1)
    scale, offset = np.polyfit(true, r[:, 0], 1)
    assert len(r) > 500 and scale > 1.03      # long by a few per cent of the distance
    assert abs(ds.extra["range_scale"] - scale) < 0.02 and abs(ds.extra["range_offset_m"] - offset) < 0.5
    with pytest.raises(ValueError):
        load_plaza(3, gtsam_data)
    with pytest.raises(ValueError, match="unknown sensors"):
        load_plaza(1, gtsam_data, sensors=("sonar",))


# ------------------------------------------------------------------ comma2k19
def _dead_reckoning(ds):
    """CAN speed along the compass heading from the first fix, in the test: (t, ENU p)."""
    sp = np.array([(m.t_valid, m.value[0]) for m in ds.measurements if m.sensor_id == "speed"])
    cp = np.array([(m.t_valid, m.value[0]) for m in ds.measurements if m.sensor_id == "compass"])
    t, v = sp.T
    yaw = np.interp(t, cp[:, 0], np.unwrap(cp[:, 1]))
    dt = np.diff(t, prepend=t[0])
    step = np.column_stack([v * np.cos(yaw) * dt, v * np.sin(yaw) * dt, np.zeros(len(t))])
    return t, ds.extra["fixes"][1][0] + np.cumsum(step, axis=0)


@pytest.mark.slow
@pytest.mark.needs_data("comma2k19_example1")
def test_comma2k19_fusion_against_fixes(shared_data):
    """IMU + u-blox fixes + CAN speed + magnetometer vs comma's reference.

    The fixes' error is slowly wandering (lag-5 s autocorrelation 0.94 along
    track), which none of the other sensors observes, so fusion gains only a
    few per cent on them (the figures: the bench's comma2k19 case). What the test
    holds: fusing the fixes with more sensors is no worse than the fixes alone,
    and far better than dead reckoning on the car's own speed and heading."""
    from allsource.datasets.comma2k19 import load_comma2k19
    from allsource.runner import run
    ds = load_comma2k19(shared_data)
    assert ds.sensor_ids() == ["imu", "gnss", "speed", "compass"]
    res = run(ds.rig, ds.measurements)
    assert not res.rejections
    t, p, _ = res.smoothed()
    tf, pf = ds.extra["fixes"]
    ref = ds.truth

    def ate2(tt, pp):
        return ate_interpolated(tt, _flat(pp), ref.t, _flat(ref.p), "se3")[0].rms_m

    def ate3(tt, pp):
        return ate_interpolated(tt, pp, ref.t, ref.p, "se3")[0].rms_m

    assert ate2(t, p) <= ate2(tf, pf) and ate3(t, p) <= ate3(tf, pf)
    # dead reckoning over the minute's ~1 km drifts metres (measured 6.2 m after SE(3))
    assert ate2(t, p) < 0.1 * ate2(*_dead_reckoning(ds))
    # without the compass (the selection's choice under a 3-sensor budget): still no worse
    sub = ("imu", "gnss", "speed")
    r3 = run(ds.rig.with_sensors(sub), [m for m in ds.measurements if m.sensor_id in sub])
    t3, p3, _ = r3.smoothed()
    assert ate3(t3, p3) <= ate3(tf, pf)


@pytest.mark.needs_data("comma2k19_example1")
def test_comma2k19_compass_calibration(shared_data):
    from allsource.datasets.comma2k19 import load_comma2k19
    ds = load_comma2k19(shared_data, sensors=("compass",))
    yaw = np.array([m.value[0] for m in ds.measurements])
    # the car heads north the whole minute: the calibrated compass (ENU yaw, from east,
    # counter-clockwise) agrees with the course of comma's reference track
    vel = np.gradient(ds.truth.p[:, :2], ds.truth.t, axis=0)
    moving = np.linalg.norm(vel, axis=1) > 2.0
    course = np.median(np.arctan2(vel[moving, 1], vel[moving, 0]))
    assert abs(np.degrees(course) - 90.0) < 20.0
    assert abs(np.degrees(np.median(yaw) - course)) < 5.0
    with pytest.raises(ValueError):
        load_comma2k19(shared_data, sensors=("sonar",))


# ------------------------------------------------------------------ EuRoC reader
@pytest.mark.needs_data("euroc_v101")
def test_euroc_reader(shared_data, gtsam_data):
    from allsource.datasets.euroc import load_euroc
    ds = load_euroc(gtsam_data, shared_data)
    imu = [m for m in ds.measurements if m.sensor_id == "imu"]
    cam = [m for m in ds.measurements if m.sensor_id == "cam0"]
    assert len(imu) == 6001 and len(cam) == 13316
    assert len({int(m.value[0]) for m in cam}) == 307
    assert all(abs(m.value[1]) < 2 and abs(m.value[2]) < 2 for m in cam)  # normalised coordinates
    c = ds.rig.sensor("cam0")
    assert c.type == "camera" and c.params["units"] == "normalized"
    assert c.params["intrinsics"]["fx"] == pytest.approx(458.654)
    assert np.allclose(c.extrinsic.translation, [-0.0216401454975, -0.064676986768, 0.00981073058949])
    # EuRoC cam0 T_BS is ~90 deg about the body z axis (quaternion w 0.712, z 0.702)
    assert abs(c.extrinsic.rpy_deg[2] - 89.7) < 1.0
    assert ds.truth.same_frame is False and len(ds.truth.t) > 550
    assert ds.duration_s == pytest.approx(30.0, abs=0.1)
    # the camera issue's protocol: from the end of the standstill, its mean gyro removed. The
    # standstill ends before the Vicon ground truth first moves (by 5 mm: at 5.15 s), and
    # the bias removed is the mean of the raw gyro samples until then
    st = load_euroc(gtsam_data, shared_data, start="after_standstill", frame_step=4)
    t_still = st.rig.initial.t
    moved = np.linalg.norm(ds.truth.p - ds.truth.p[0], axis=1) > 0.005
    assert 1.0 < t_still <= ds.truth.t[np.argmax(moved)]
    still = np.array([m.value[3:6] for m in imu if m.t_valid <= t_still])
    assert np.allclose(st.extra["gyro_bias"], still.mean(axis=0), atol=1e-3)
    frames = {m.t_valid for m in st.measurements if m.sensor_id == "cam0"}
    assert 125 <= len(frames) <= 135  # 26.5 s of 20 Hz frames, every 4th
    with pytest.raises(ValueError):
        load_euroc(gtsam_data, shared_data, start="middle")


# ------------------------------------------------------------------ convert / CLI
def test_convert_writes_log_rig_and_truth(gtsam_data, tmp_path):
    from allsource.datasets import convert, load
    from allsource.trajectory_io import read_tum
    from allsource.measurement import read_log
    from allsource.rig import load_rig
    paths = convert("plaza2", tmp_path, duration_s=100.0)
    assert sorted(paths) == ["measurements", "rig", "truth", "truth_meta"]  # Plaza has no (t, p) extras
    from allsource.trajectory_io import read_truth_meta
    assert read_truth_meta(paths["truth"])["same_frame"] is True     # Plaza's truth is in the rig's frame
    ds = load("plaza2", duration_s=100.0)
    ms = read_log(paths["measurements"])
    assert len(ms) == len(ds.measurements)
    rig = load_rig(paths["rig"])
    assert [s.id for s in rig.sensors] == ["odometry", "level", "ranges"]
    t, p, R = read_tum(paths["truth"])
    assert len(t) == len(ds.truth.t) and np.allclose(p, ds.truth.p, atol=1e-6)


@pytest.mark.needs_data("kitti00")
def test_convert_kitti_writes_the_heldout_fixes(shared_data, gtsam_data, tmp_path):
    from allsource.datasets import convert
    paths = convert("kitti00", tmp_path, duration_s=60.0)
    held = np.loadtxt(paths["heldout"], delimiter=",", ndmin=2)
    assert held.shape == (53, 4) and "used" in paths


def test_dataset_cli(gtsam_data, tmp_path):
    from typer.testing import CliRunner
    from allsource.datasets.cli import app
    r = CliRunner().invoke(app, ["convert", "plaza2", "--out", str(tmp_path / "p2"), "--duration", "60"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "p2" / "measurements.parquet").exists()
    r = CliRunner().invoke(app, ["convert", "nosuch", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "unknown data set" in r.output


def test_unknown_dataset_and_missing_files(tmp_path):
    from allsource.datasets import load
    from allsource.datasets.paths import DatasetNotFound
    with pytest.raises(KeyError):
        load("nosuch")
    with pytest.raises(DatasetNotFound):
        load("kitti00", gtsam_dir=tmp_path)
    with pytest.raises(DatasetNotFound):
        load("comma2k19", shared_dir=tmp_path)


@pytest.mark.slow
@pytest.mark.needs_data("comma2k19_example1")
def test_real_bench_writes_the_table(shared_data, tmp_path):
    """The benchmark runs on a small case and writes its markdown (figures: docs/benchmarks.md)."""
    from benchmarks.bench_real import run_real_bench
    out = tmp_path / "benchmarks.md"
    rep = run_real_bench(out, only=["comma2k19"], quick=True, command="pytest", kitti_example=False,
                         selection_case=False)
    assert [c["dataset"] for c in rep["cases"]] == ["comma2k19", "comma2k19"] and not rep["skipped"]
    text = out.read_text()
    assert "Produced by `pytest`" in text and "| comma2k19 IMU+GNSS+speed+compass |" in text
    assert "fixes alone" in text and "SE3 Umeyama" in text
    c = rep["cases"][0]
    assert "rtf" in c and 0 < c["ate_rms_m"] < 0.35


@pytest.mark.slow
@pytest.mark.needs_data("comma2k19_example1")
def test_selection_on_comma2k19_sensors(shared_data):
    """The sensor selection (selection/) on the four real sensors, 3-sensor budget."""
    from benchmarks.bench_real import comma_selection
    sel = comma_selection(max_sensors=3)
    lv = sel["levels"]
    assert [n["sensors"] for n in lv[0]] == [["imu"]] and len(lv[-1]) == 1
    assert sorted(lv[-1][0]["sensors"]) == ["compass", "gnss", "imu", "speed"]
    assert len(sel["chosen"]) == 3 and {"imu", "gnss"} <= set(sel["chosen"])
    # with GNSS the predicted drift is ~0 (measured |drift| < 0.03 m/s); the IMU alone drifts (38 m/s)
    drift = {tuple(n["sensors"]): n["drift_mps"] for level in lv for n in level}
    assert drift[("imu",)] > 1.0 and abs(drift[("imu", "gnss")]) < 0.1


@pytest.mark.needs_data("librsf_ranging_m3500/M3500_heavy-tailed_Input.txt")
def test_m3500_reader_keeps_every_reading_of_the_window_with_its_variance(shared_data):
    """The first 60 s: one reading per odom2 / range2 line of the file in the window
    (counted here from the text), each with the variance the file gives it."""
    from allsource.datasets.librsf import load_m3500
    folder = shared_data / "librsf_ranging_m3500"
    ds = load_m3500("heavy-tailed", folder, duration_s=60)
    t0 = ds.truth.t[0]
    rows = [line.split() for line in (folder / "M3500_heavy-tailed_Input.txt").read_text().splitlines()]
    window = [r for r in rows if r and r[0] in ("odom2", "range2") and t0 < float(r[1]) <= t0 + 60]
    by = {k: [m for m in ds.measurements if m.sensor_id == k] for k in ("odometry", "ranges")}
    assert len(by["odometry"]) == sum(r[0] == "odom2" for r in window) >= 59
    assert len(by["ranges"]) == sum(r[0] == "range2" for r in window) > 0
    first = next(r for r in window if r[0] == "range2")
    m = by["ranges"][0]
    assert m.value[0] == pytest.approx(float(first[2]))
    assert m.covariance_matrix()[0, 0] == pytest.approx(float(first[3]))
    assert [s.type for s in ds.rig.sensors] == ["planar_odometer", "ranging"]


@pytest.mark.slow
@pytest.mark.needs_data("librsf_ranging_m3500/M3500_heavy-tailed_Input.txt")
def test_m3500_heavy_tailed_ranges_need_a_robust_loss(shared_data):
    """libRSF's M3500, heavy-tailed ranges, the first 600 s: planar twist odometry
    (earlier-frame steps) + ranges with their own variances, no IMU. A Cauchy loss
    gives 2D RMS 0.23 m online (measured 0.227; libRSF's adaptive mixture reaches
    0.23 m ATE over the whole set), plain least squares several times that
    (measured 0.99 m): the symmetric Gaussian cannot take the tails."""
    from allsource.estimator import Estimator
    from allsource.datasets.librsf import load_m3500
    from allsource.evaluation.metrics import Reference, error_stats
    out = {}
    for robust in (None, "cauchy"):
        ds = load_m3500("heavy-tailed", shared_data / "librsf_ranging_m3500", robust=robust, duration_s=600)
        assert [s.type for s in ds.rig.sensors] == ["planar_odometer", "ranging"]
        est = Estimator(ds.rig)
        est.run(ds.measurements)
        sols = [s for s in est.solutions if s is not None]
        assert len(sols) >= 599 and not est.failed_updates
        st = error_stats([s.t for s in sols], [s.pose.translation() for s in sols], Reference(ds.truth.t, ds.truth.p))
        out[robust] = st.horizontal_rms_m
    assert out["cauchy"] < 0.35, out
    assert out[None] > 2.5 * out["cauchy"], out
