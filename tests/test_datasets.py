"""Real-data converters and the figures of issue 7 (skipped without the data).

Measured values (2-core shared machine, 2026-12-13) are in the comments next
to each margin.
"""

from __future__ import annotations

import numpy as np
import pytest

from allsource.evaluation.align import ate, ate_interpolated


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
    # fixes vs the IMU track of the ground truth: 0.362 m RMS after SE(3); 50 ms off is worse
    assert best < 0.40
    assert best < rms(kitti.KITTI_T0 - 0.05) and best < rms(kitti.KITTI_T0 + 0.05)


@pytest.mark.needs_data("kitti00")
def test_kitti00_imu_gps_gtsam_protocol(shared_data, gtsam_data):
    """IMU + a GPS fix every 10th epoch; errors at the held-out fixes and against
    the KITTI ground truth; it runs to the end, at least 20x real time."""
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
    # measured: held-out RMS 1.56 m (median 0.73), ground truth ATE 1.51 m after SE(3)
    assert h["rms_m"] < 2.0 and h["median_m"] < 1.0
    assert a.rms_m < 2.0 and a.align_kind == "se3"
    # speed is the bench's (docs/benchmarks.md: RTF ~550 for 468 s of data), not a test's
    # the metadata's IMU noise is optimistic for this IMU: inflated, the held-out
    # RMS drops to 0.91 m (ground truth 0.93 m)
    ds2 = load_kitti(gtsam_data, shared_data,
                     imu_noise={"accel_noise_density": 0.02, "gyro_noise_density": 0.001})
    res2 = run(ds2.rig, ds2.measurements)
    _kitti_heldout(cr, ds2, res2)
    # (fixed-lag smoother: held-out 1.20 m, ground truth 1.21 m; full history 1.19 / 1.19 m)
    assert cr.extra["heldout_fixes"]["rms_m"] < 1.25 and evaluate_run(res2, ds2.truth, "se3")[0].rms_m < 1.25


def test_gtsam_kitti_example_fails_where_ours_runs(gtsam_data):
    """The claim of the issue about gtsam 4.3.0's own example."""
    from benchmarks.bench_real import gtsam_kitti_example
    out = gtsam_kitti_example()
    assert "Indeterminate" in out["status"] and "x21" in out["status"]


# ------------------------------------------------------------------ Plaza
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
    """The converter's range model: range = scale * true + offset, scale ~1.07."""
    from allsource.datasets.plaza import load_plaza
    ds = load_plaza(1, gtsam_data, duration_s=400.0)
    assert 1.05 < ds.extra["range_scale"] < 1.09 and abs(ds.extra["range_offset_m"]) < 0.3
    raw = load_plaza(1, gtsam_data, range_calibration=None, duration_s=400.0)
    assert raw.extra["range_scale"] == 1.0
    with pytest.raises(ValueError):
        load_plaza(3, gtsam_data)
    with pytest.raises(ValueError, match="unknown sensors"):
        load_plaza(1, gtsam_data, sensors=("sonar",))


# ------------------------------------------------------------------ comma2k19
@pytest.mark.needs_data("comma2k19_example1")
def test_comma2k19_fusion_against_fixes(shared_data):
    """IMU + u-blox fixes + CAN speed + magnetometer vs comma's reference.

    The fixes' error is slowly wandering (lag-5 s autocorrelation 0.94 along
    track), which none of the other sensors observes, so fusion gains only a
    few per cent on them."""
    from allsource.datasets.comma2k19 import load_comma2k19
    from allsource.runner import run
    ds = load_comma2k19(shared_data)
    assert ds.sensor_ids() == ["imu", "gnss", "speed", "compass"]
    res = run(ds.rig, ds.measurements)
    t, p, _ = res.smoothed()
    tf, pf = ds.extra["fixes"]
    fused2, _ = ate_interpolated(t, _flat(p), ds.truth.t, _flat(ds.truth.p), "se3")
    fixes2, _ = ate_interpolated(tf, _flat(pf), ds.truth.t, _flat(ds.truth.p), "se3")
    fused3, _ = ate_interpolated(t, p, ds.truth.t, ds.truth.p, "se3")
    fixes3, _ = ate_interpolated(tf, pf, ds.truth.t, ds.truth.p, "se3")
    # measured horizontal: fused 0.175 m, fixes 0.185 m (ratio 0.95)
    assert fused2.rms_m < 0.98 * fixes2.rms_m
    # measured 3D: fused 0.247 m, fixes 0.257 m (ratio 0.96); with a 1 m vertical sigma on
    # the fixes it was 0.258 m, level with them
    assert fused3.rms_m < 0.99 * fixes3.rms_m and fused3.rms_m < 0.35
    assert not res.rejections   # (speed is the bench's: docs/benchmarks.md)
    # without it (the selection's choice under a 3-sensor budget, docs/benchmarks.md):
    # measured 0.245 m vs the fixes' 0.257 m (ratio 0.95)
    sub = ("imu", "gnss", "speed")
    r3 = run(ds.rig.with_sensors(sub), [m for m in ds.measurements if m.sensor_id in sub])
    t3, p3, _ = r3.smoothed()
    a3, _ = ate_interpolated(t3, p3, ds.truth.t, ds.truth.p, "se3")
    assert a3.rms_m < 0.97 * fixes3.rms_m


@pytest.mark.needs_data("comma2k19_example1")
def test_comma2k19_compass_calibration(shared_data):
    from allsource.datasets.comma2k19 import load_comma2k19
    ds = load_comma2k19(shared_data, sensors=("compass",))
    yaw = np.array([m.value[0] for m in ds.measurements])
    # the car heads north (ENU yaw ~88 deg) the whole minute; the calibrated compass agrees
    assert abs(np.degrees(np.median(yaw)) - 88.4) < 5.0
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
    # the camera issue's protocol: from the end of the ~3.5 s standstill, its mean gyro removed
    st = load_euroc(gtsam_data, shared_data, start="after_standstill", frame_step=4)
    assert st.rig.initial.t == pytest.approx(3.5, abs=0.05)
    assert np.allclose(st.extra["gyro_bias"], [-0.002, 0.021, 0.078], atol=2e-3)
    frames = {m.t_valid for m in st.measurements if m.sensor_id == "cam0"}
    assert 125 <= len(frames) <= 135  # 26.5 s of 20 Hz frames, every 4th
    with pytest.raises(ValueError):
        load_euroc(gtsam_data, shared_data, start="middle")


# ------------------------------------------------------------------ convert / CLI
def test_convert_writes_log_rig_and_truth(gtsam_data, tmp_path):
    from allsource.datasets import convert, load
    from allsource.evaluation.trajectory_io import read_tum
    from allsource.measurement import read_log
    from allsource.rig import load_rig
    paths = convert("plaza2", tmp_path, duration_s=100.0)
    assert sorted(paths) == ["measurements", "rig", "truth", "truth_meta"]  # Plaza has no (t, p) extras
    from allsource.evaluation.trajectory_io import read_truth_meta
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
