"""A new user's first steps: the version, rig errors that say what was meant and
where, and evaluation of an estimate in another frame."""

import math

import numpy as np
import pytest
from typer.testing import CliRunner

from allsource.cli import app
from allsource.evaluation.align import ate, posyaw
from allsource.trajectory_io import write_tum
from allsource.rig import RigError, parse_rig
from allsource.registry import default_registry

runner = CliRunner()


def test_version():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and r.output.startswith("allsource ") and "gtsam 4.3" in r.output


@pytest.mark.parametrize("rig,where,meant", [
    ({"sensors": [{"id": "g", "type": "gps", "rate_hz": 1, "nosie": {}}]}, "sensors.0 (g).nosie", "'noise'"),
    ({"estimator": {"lag": 5}, "sensors": []}, "estimator.lag", "'lag_s'"),
    ({"sensors": [{"id": "g", "type": "gsp", "rate_hz": 1}]}, "sensors.0 (g).type", "'gps'"),
    ({"sensors": [{"id": "imu0", "type": "imu", "rate_hz": 100, "noise": {"accel_noise_dens": 1e-3}}]},
     "sensors.0 (imu0).noise.accel_noise_dens", "'accel_noise_density'"),
    ({"initial": {"pos_sigma": 1.0}}, "initial.pos_sigma", "'position_sigma_m'"),
])
def test_an_unknown_key_names_the_sensor_and_the_key_meant(rig, where, meant):
    with pytest.raises(RigError) as e:
        parse_rig(rig, registry=default_registry())
    assert f"{where}:" in str(e.value) and f"did you mean {meant}?" in str(e.value), str(e.value)


def _yawed(p, yaw, shift):
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return p @ R.T + shift


def test_posyaw_recovers_a_yaw_and_a_shift():
    rng = np.random.default_rng(0)
    p = np.cumsum(rng.normal(0, 1, (200, 3)), axis=0)
    q = _yawed(p, 0.7, np.array([5.0, -3.0, 2.0]))
    al = posyaw(p, q)
    np.testing.assert_allclose(al.apply(p), q, atol=1e-9)
    # with a roll in it, posyaw leaves the residual SE(3) removes
    t = np.arange(200.0)
    r_yaw, _, _ = ate(t, p, t, q, "posyaw")
    assert r_yaw.rms_m < 1e-9


@pytest.mark.slow
def test_eval_aligns_an_estimate_in_another_frame(tmp_path):
    t = np.arange(0.0, 100.0)
    truth = np.c_[10 * np.cos(t / 10), 10 * np.sin(t / 10), 0.1 * t]
    est = _yawed(truth, math.radians(95), np.array([100.0, 50.0, 0.0]))
    I = np.tile(np.eye(3), (len(t), 1, 1))
    write_tum(tmp_path / "truth.tum", t, truth, I)
    write_tum(tmp_path / "est.tum", t, est, I)
    r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "truth.tum")])
    assert r.exit_code == 0, r.output
    assert "different frames? Try --align se3" in " ".join(r.output.split())
    for kind in ("se3", "posyaw"):
        r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "truth.tum"), "--align", kind])
        assert r.exit_code == 0, r.output
        assert "ATE" in r.output and "RMS 0.000 m" in r.output, r.output
    r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "truth.tum"), "--align", "yaw"])
    assert r.exit_code == 2 and "--align must be" in r.output


def _uncommented_keys(text: str) -> list[str]:
    """The key lines of a YAML text with no comment on them or on the line above."""
    lines = text.splitlines()
    bare = []
    for i, line in enumerate(lines):
        body = line.split(" #")[0]
        if line.lstrip().startswith("#") or ":" not in body:
            continue
        if " # " not in line and not (i and lines[i - 1].lstrip().startswith("# ")):
            bare.append(line)
    return bare


def test_rig_template_is_a_valid_rig_with_every_key_explained(tmp_path):
    import yaml
    from allsource.rig import load_rig
    out = tmp_path / "newdir" / "deeper" / "rig.yaml"      # folders made as needed
    r = runner.invoke(app, ["rig", "template", "imu,gps,odometer,gps", "--out", str(out)])
    assert r.exit_code == 0, r.output
    text = out.read_text()
    rig = load_rig(out, default_registry())
    assert [s.id for s in rig.sensors] == ["imu", "gps1", "odometer", "gps2"]
    from allsource.sensors.imu import ImuNoiseParams
    assert rig.sensor("imu").noise["gyro_noise_density"] == ImuNoiseParams().gyro_noise_density
    data = yaml.safe_load(text)
    assert set(data["estimator"]) == set(type(rig.estimator).model_fields)
    # block style: one key a line, only vectors in brackets, no mapping in braces
    assert "{" not in "".join(x.split("#")[0] for x in text.splitlines())
    assert "  - id: imu  # the name the log's sensor_id column uses" in text
    assert "lag_s: 10.0" in text and "# fixed-lag window, s" in text
    assert _uncommented_keys(text) == []
    # the GNSS receivers show the frame option, geodetic named in its comment
    gps = [s for s in data["sensors"] if s["type"] == "gps"]
    assert [s["params"] for s in gps] == [{"frame": "enu"}] * 2
    frame_line = text.splitlines().index("      frame: enu")
    assert "geodetic" in text.splitlines()[frame_line - 2] + text.splitlines()[frame_line - 1]
    assert "params: {frame: geodetic}" in text
    r = runner.invoke(app, ["rig", "template", "imu,sonar"])
    assert r.exit_code == 2 and "unknown sensor type(s) sonar" in r.output


def test_rig_template_explains_every_key_of_every_type():
    from allsource.rig_template import template
    types = default_registry().names()
    text = template(types)
    assert _uncommented_keys(text) == []
    from allsource.rig_template import UNDOCUMENTED
    assert UNDOCUMENTED not in text     # every built-in field has a description (the schema's too)
    import yaml
    assert [s["type"] for s in yaml.safe_load(text)["sensors"]] == types


def test_rig_schema_describes_the_rig():
    import json
    r = runner.invoke(app, ["rig", "schema"])
    assert r.exit_code == 0
    s = json.loads(r.output)
    assert s["title"] == "allsource rig" and {"sensors", "estimator", "initial", "origin"} <= set(s["properties"])
    est = s["$defs"]["EstimatorConfig"]["properties"]
    assert est["lag_s"]["default"] == 10.0 and "description" in est["lag_s"]


@pytest.mark.slow
def test_eval_takes_position_only_truth_and_reports_horizontal_vertical_and_per_axis_nees(tmp_path):
    r = runner.invoke(app, ["simulate", "demo", "--out", str(tmp_path / "sim"), "--duration", "30",
                            "--sensors", "imu,gps"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["run", str(tmp_path / "sim" / "rig.yaml"), str(tmp_path / "sim" / "measurements.parquet"),
                            "--out", str(tmp_path / "run")])
    assert r.exit_code == 0, r.output
    d = np.loadtxt(tmp_path / "sim" / "truth.tum", comments="#", ndmin=2)
    np.savetxt(tmp_path / "pos.txt", d[:, :4])              # t x y z only
    r = runner.invoke(app, ["eval", str(tmp_path / "run" / "solutions.txt"), str(tmp_path / "pos.txt")])
    assert r.exit_code == 0, r.output
    assert "horiz. m" in r.output and "vert. m" in r.output and "NEES E/N/U" in r.output
    assert "rot RMS" not in r.output                          # no orientation in the truth
    from allsource.evaluation.metrics import Reference, error_stats
    from allsource.trajectory_io import read_solutions
    t, p, R, C = read_solutions(tmp_path / "run" / "solutions.txt")
    st = error_stats(t, p, Reference(d[:, 0], d[:, 1:4]), R, C)
    assert st.rot_rms_deg is None
    assert st.horizontal_rms_m ** 2 + st.vertical_rms_m ** 2 == pytest.approx(st.rms_m ** 2)
    assert sum(st.nees_axes) == pytest.approx(st.nees_mean, rel=0.5)   # the diagonal part of the NEES


def test_eval_takes_its_default_alignment_from_truth_json(tmp_path):
    """dataset convert and the simulator record whether the truth shares the
    rig's frame (truth.json); eval aligns by default only when it does not."""
    import json
    from allsource.trajectory_io import write_truth_meta, write_tum
    from scipy.spatial.transform import Rotation
    t = np.arange(0, 60.0, 0.5)
    p = np.column_stack([10 * np.cos(t / 10), 10 * np.sin(t / 10), 0.1 * t])
    R = np.tile(np.eye(3), (len(t), 1, 1))
    write_tum(tmp_path / "truth.tum", t, p, R)
    Ry = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    write_tum(tmp_path / "est.tum", t, p @ Ry.T + [5.0, -3.0, 1.0], R)
    args = ["eval", str(tmp_path / "est.tum"), str(tmp_path / "truth.tum"), "--json", str(tmp_path / "e.json")]
    r = runner.invoke(app, args)
    assert r.exit_code == 0 and json.loads((tmp_path / "e.json").read_text())["ate"]["align"] == "none"
    write_truth_meta(tmp_path / "truth.tum", "a mocap frame", False)
    r = runner.invoke(app, args)
    ate = json.loads((tmp_path / "e.json").read_text())["ate"]
    assert r.exit_code == 0 and ate["align"] == "se3" and ate["rms_m"] < 1e-6 and "--align se3" in r.output
    r = runner.invoke(app, args + ["--align", "none"])     # asked for: obeyed
    assert json.loads((tmp_path / "e.json").read_text())["ate"]["align"] == "none"


def test_eval_prints_one_headline_and_labels_the_other_figures(tmp_path):
    """Truth at 1 Hz, estimate at 10 Hz: the headline is the error at every estimate
    time (truth interpolated); evo's pair-wise ATE, over the 1 in 10 times with a truth
    pose within --max-diff, is labelled as such, and no note refers to a table not printed."""
    from allsource.evaluation.metrics import Reference, error_stats
    tt = np.arange(0.0, 60.0)
    truth = np.c_[10 * np.cos(tt / 10), 10 * np.sin(tt / 10), 0.1 * tt]
    t = np.arange(0.0, 59.05, 0.1)
    rng = np.random.default_rng(3)
    ref = Reference(tt, truth)
    est = ref.position(t) + rng.normal(0, 0.3, (len(t), 3))
    write_tum(tmp_path / "truth.tum", tt, truth, np.tile(np.eye(3), (len(tt), 1, 1)))
    write_tum(tmp_path / "est.tum", t, est, np.tile(np.eye(3), (len(t), 1, 1)))
    r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "truth.tum")])
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    st = error_stats(t, est, ref)
    assert text.count("position error RMS") == 1 and f"position error RMS {st.rms_m:.3f} m" in text
    assert f"interpolated at each of the {len(t)} estimate times" in text
    assert "for comparison, the ATE as evo_ape computes it" in text and "over the 60 estimate times" in text
    assert "only 60 of 591 estimate times" in text and "table above" not in text
    # another frame: no table, the aligned ATE is the headline
    r = runner.invoke(app, ["eval", str(tmp_path / "est.tum"), str(tmp_path / "truth.tum"), "--align", "se3"])
    text = " ".join(r.output.split())
    assert r.exit_code == 0 and "RMS m" not in text and "position error RMS" not in text, r.output
    assert text.count("ATE RMS") == 1 and "after the se3 alignment" in text
