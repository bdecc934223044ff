"""What `allsource run` writes: smoothed TUM and KITTI, online TUM, the
per-update CSV with named columns and, asked for, the full covariance."""

import csv

import numpy as np
import pytest
from typer.testing import CliRunner

from allsource.cli import app
from allsource.trajectory_io import read_solutions, read_tum

runner = CliRunner()


@pytest.mark.slow
def test_run_writes_tum_kitti_online_and_a_named_csv(tmp_path):
    r = runner.invoke(app, ["simulate", "demo", "--out", str(tmp_path / "sim"), "--duration", "30",
                            "--sensors", "imu,gps"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["run", str(tmp_path / "sim" / "rig.yaml"), str(tmp_path / "sim" / "measurements.parquet"),
                            "--out", str(tmp_path / "run"), "--full-covariance"])
    assert r.exit_code == 0, r.output
    run = tmp_path / "run"
    t, p, R = read_tum(run / "estimate.tum")
    k = np.loadtxt(run / "estimate.kitti", ndmin=2)
    assert k.shape == (len(t), 12)
    np.testing.assert_allclose(k[:, [3, 7, 11]], p, atol=1e-6)           # the translation column
    np.testing.assert_allclose(k[:, [0, 1, 2]], R[:, 0, :], atol=1e-6)   # the first row of R
    to, po, _ = read_tum(run / "online.tum")
    ts, ps, _, C = read_solutions(run / "solutions.txt")
    np.testing.assert_allclose(to, ts)
    np.testing.assert_allclose(po, ps, atol=1e-6)
    with open(run / "solutions.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(ts) == 30
    assert {"t", "x", "qw", "vz", "cov_rx_rx", "cov_x_y", "cov_vz_vz"} <= set(rows[0])
    assert len(rows[0]) == 12 + 45 + 1                                      # 9x9 upper triangle, health
    assert {r["health"] for r in rows} == {"ok"}
    # the full covariance's position block is the position covariance solutions.txt holds
    last = rows[-1]
    Cp = np.array([[float(last[f"cov_{a}_{b}" if f"cov_{a}_{b}" in last else f"cov_{b}_{a}"]) for b in "xyz"]
                   for a in "xyz"])
    np.testing.assert_allclose(Cp, C[-1], rtol=1e-6, atol=1e-12)
    assert all(float(last[f"cov_{n}_{n}"]) > 0 for n in ("rx", "ry", "rz", "x", "y", "z", "vx", "vy", "vz"))


@pytest.mark.slow
def test_plot_a_run_against_its_truth(tmp_path):
    r = runner.invoke(app, ["simulate", "demo", "--out", str(tmp_path / "sim"), "--duration", "20",
                            "--sensors", "imu,gps"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["run", str(tmp_path / "sim" / "rig.yaml"), str(tmp_path / "sim" / "measurements.parquet"),
                            "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["plot", str(tmp_path / "run" / "solutions.txt"), "--ref", str(tmp_path / "sim" / "truth.tum"),
                            "--out", str(tmp_path / "p")])
    assert r.exit_code == 0, r.output
    for name in ("trajectory.png", "position_error.png"):
        assert (tmp_path / "p" / name).stat().st_size > 10_000
    r = runner.invoke(app, ["plot", str(tmp_path / "run" / "estimate.tum"), "--out", str(tmp_path / "q")])
    assert r.exit_code == 0 and (tmp_path / "q" / "trajectory.png").exists(), r.output
