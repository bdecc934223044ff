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


def test_live_reads_json_lines_and_writes_solutions_and_predictions(tmp_path):
    import json
    from benchmarks.contract import RIG, good_stream
    from allsource.rig import dump_rig, parse_rig
    rig = dump_rig(parse_rig(RIG), tmp_path / "rig.yaml")
    lines = [json.dumps({"sensor": m.sensor_id, "t": m.t_valid, "value": m.value.tolist()})
             for m in good_stream(t_end=3.0)]
    lines.insert(150, "{not json")                                    # reported, skipped
    lines.insert(160, json.dumps({"sensor": "gps", "t": "x", "value": [0, 0, 0]}))   # rejected, counted
    lines.append(json.dumps({"advance": 4.0}))
    r = runner.invoke(app, ["live", str(rig), "--predict"], input="\n".join(lines) + "\n")
    assert r.exit_code == 0, r.output
    out = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
    sols = [d for d in out if d["type"] == "solution"]
    preds = [d for d in out if d["type"] == "prediction"]
    assert len(sols) >= 3 and len(preds) > 100
    assert all(abs(x) < 0.1 for x in sols[-1]["position"]) and len(sols[-1]["quaternion_xyzw"]) == 4
    assert "line 151: skipped" in r.stderr and any(d["type"] == "error" and d["line"] == 151 for d in out)
    assert out[-1]["type"] == "rejections" and any("time must be a real number" in k for k in out[-1]["counts"])


@pytest.mark.parametrize("kind", ["unix", "tcp"])
def test_live_over_a_local_socket(tmp_path, kind):
    """The same JSON lines over a Unix socket or TCP on 127.0.0.1: the answers come
    back on the connection, a bad line gets an error object, and the run equals
    the stdin one (the final position to 1e-9 m)."""
    import json
    import socket
    import threading
    from benchmarks.contract import RIG, good_stream
    from allsource.estimator import Estimator
    from allsource.live import run_lines, serve
    from allsource.rig import parse_rig
    stream = [json.dumps({"sensor": m.sensor_id, "t": m.t_valid, "value": m.value.tolist()})
              for m in good_stream(t_end=3.0)]
    stream.insert(100, "[1, 2]")
    ref = []
    run_lines(Estimator(parse_rig(RIG)), stream, ref.append, errors=lambda s: None)
    where, err = [], []
    addr = 0 if kind == "tcp" else str(tmp_path / "live.sock")
    th = threading.Thread(target=lambda: _serve_catch(serve, Estimator(parse_rig(RIG)), addr, where.append, err))
    th.start()
    for _ in range(200):
        if where or err:
            break
        threading.Event().wait(0.05)
    assert where, err
    c = socket.create_connection(("127.0.0.1", where[0])) if kind == "tcp" else socket.socket(socket.AF_UNIX)
    if kind == "unix":
        c.connect(where[0])
    with c, c.makefile("r") as rd:
        c.sendall(("\n".join(stream) + "\n").encode())
        c.shutdown(socket.SHUT_WR)
        got = [json.loads(x) for x in rd]
    th.join(30)
    assert not th.is_alive() and not err
    assert [d["type"] for d in got] == [d["type"] for d in ref]
    assert got[0]["type"] == "error" or any(d["type"] == "error" and d["line"] == 101 for d in got)
    sol = [d for d in got if d["type"] == "solution"]
    sol_ref = [d for d in ref if d["type"] == "solution"]
    assert len(sol) >= 3 and np.allclose(sol[-1]["position"], sol_ref[-1]["position"], atol=1e-9)
    assert got[-1]["type"] == "rejections"
    if kind == "unix":
        assert not (tmp_path / "live.sock").exists()   # removed when the session ends


def _serve_catch(serve, est, addr, ready, err):
    try:
        serve(est, addr, ready=ready)
    except Exception as e:  # noqa: BLE001 - reported to the test thread
        err.append(repr(e))
