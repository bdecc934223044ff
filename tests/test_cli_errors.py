"""Wrong files and arguments on the command line: one clear error line naming
the file and the problem, a non-zero exit, no traceback, no hang."""

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from allsource.cli import app
from allsource.measurement import Measurement, write_log

runner = CliRunner()

RIG = """origin: {lat_deg: 48.0, lon_deg: 11.0, alt_m: 500.0}
sensors:
  - {id: imu, type: imu, rate_hz: 100}
  - {id: gps, type: gps, rate_hz: 1}
"""


def _stream(t_end=5.0, gps_value=(0.0, 0.0, 0.0)):
    ms = []
    for k in range(1, int(t_end * 100) + 1):
        t = k / 100
        ms.append(Measurement.make("imu", t, [0, 0, 9.81, 0, 0, 0]))
        if k % 100 == 0:
            ms.append(Measurement.make("gps", t, list(gps_value)))
    return ms


@pytest.fixture
def files(tmp_path):
    rig = tmp_path / "rig.yaml"
    rig.write_text(RIG)
    log = write_log(tmp_path / "log.parquet", _stream())
    return tmp_path, rig, log


def _fails(args, *words, code=2, one_line=True):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == code, r.output
    assert "Traceback" not in r.output and r.exception is None or isinstance(r.exception, SystemExit)
    text = " ".join(r.output.split())
    for w in words:
        assert w in text, r.output
    if code == 2 and one_line:   # (a rig's errors are one line per field)
        assert len(r.output.strip().splitlines()) == 1, r.output
    return r


def _csv(path, body):
    path.write_text("# allsource measurement log v1\nsensor_id,t_valid,t_arrival,value,covariance\n" + body)
    return path


def test_log_version_that_is_not_a_number(files):
    tmp, rig, _ = files
    t = pa.table({"sensor_id": ["gps"], "t_valid": [1.0], "t_arrival": [1.0], "value": [[0.0, 0.0, 0.0]]})
    t = t.replace_schema_metadata({b"allsource_log_version": b"one"})
    pq.write_table(t, tmp / "v.parquet")
    _fails(["run", rig, tmp / "v.parquet", "--out", tmp / "o"], "v.parquet", "log version 'one'")


@pytest.mark.parametrize("body,words", [
    ('gps,1.0,1.0,"0 0 0\n' + "gps,2.0,2.0,0 0 0\n" * 3, ["runs over several lines", "unclosed quote"]),
    ('gps,1.0,1.0,"0 0 0\n' + "gps,2.0,2.0,0 0 0\n" * 20000, ["malformed CSV", "unclosed quote"]),
    ("gps,1.0\n", ["line 3", "2 fields"]),
    ("# a comment\n\ngps,1.0,1.0,zero\n", ["line 5", "could not convert"]),
])
def test_malformed_csv_logs(files, body, words):
    tmp, rig, _ = files
    _fails(["run", rig, _csv(tmp / "bad.csv", body), "--out", tmp / "o"], "bad.csv", *words)


def test_csv_with_a_non_utf8_byte(files):
    tmp, rig, _ = files
    p = tmp / "bin.csv"
    p.write_bytes(b"sensor_id,t_valid,t_arrival,value\ngps,1,1,0 0 \xff\n")
    _fails(["run", rig, p, "--out", tmp / "o"], "bin.csv", "not UTF-8")


def test_a_folder_or_a_text_file_given_as_the_log(files):
    tmp, rig, _ = files
    (tmp / "empty").mkdir()
    _fails(["run", rig, tmp / "empty", "--out", tmp / "o"], "a folder, not a measurement log")
    (tmp / "notes.txt").write_text("hello\n")
    _fails(["run", rig, tmp / "notes.txt", "--out", tmp / "o"], "notes.txt", "not a Parquet", ".parquet or .csv")


def test_rig_and_log_in_the_wrong_order(files):
    tmp, rig, log = files
    _fails(["run", log, rig, "--out", tmp / "o"], "wrong order")


def test_out_at_a_file_fails_before_the_run(files):
    tmp, rig, log = files
    f = tmp / "taken"
    f.write_text("x")
    _fails(["run", rig, log, "--out", f], "is a file, not a folder")
    _fails(["run", rig, log, "--out", f / "sub"], "is a file, not a folder")
    _fails(["simulate", "demo", "--duration", "5", "--out", f], "is a file, not a folder")


@pytest.mark.parametrize("d", ["-5", "nan", "1e9"])
def test_simulate_refuses_a_duration_out_of_range(tmp_path, d):
    _fails(["simulate", "demo", "--duration", d, "--out", tmp_path / "s"], "--duration")


@pytest.mark.parametrize("setting", ["output_rate_hz: 1.0e6", "state_interval_s: 1.0e-6"])
def test_rig_settings_that_would_run_for_minutes_are_refused(files, setting):
    tmp, _, log = files
    rig = tmp / "fast.yaml"
    rig.write_text(RIG + f"estimator: {{{setting}}}\n")
    _fails(["run", rig, log, "--out", tmp / "o"], setting.split(":")[0], one_line=False)


def test_an_empty_log_is_an_error(files):
    tmp, rig, _ = files
    _fails(["run", rig, _csv(tmp / "empty.csv", ""), "--out", tmp / "o"], "no readings")


def test_a_sensor_that_loses_most_readings_fails_the_run_with_a_table(files):
    # GPS values given as lat/lon/alt instead of ENU metres would be refused one by one
    tmp, rig, _ = files
    log = write_log(tmp / "ecef.parquet", _stream(gps_value=(4.5e6, 0.6e6, 4.4e6)))
    r = _fails(["run", rig, log, "--out", tmp / "o"], "readings per sensor", "gps", "beyond max_distance_m",
               "lost more than 50%", code=1)
    assert "imu" in r.output
    r = runner.invoke(app, ["run", str(rig), str(log), "--out", str(tmp / "o2"), "--max-rejected", "1.0"])
    assert r.exit_code == 0, r.output


def test_a_clean_run_still_exits_zero(files):
    tmp, rig, log = files
    r = runner.invoke(app, ["run", str(rig), str(log), "--out", str(tmp / "o")])
    assert r.exit_code == 0, r.output
    assert np.loadtxt(tmp / "o" / "estimate.tum").shape[1] == 8


def test_errors_go_to_stderr_and_results_to_stdout(files):
    tmp, rig, log = files
    r = runner.invoke(app, ["run", str(rig), str(tmp / "missing.parquet"), "--out", str(tmp / "out")])
    assert r.exit_code == 2 and "error:" in r.stderr and not r.stdout.strip()
    r = runner.invoke(app, ["run", str(rig), str(log), "--out", str(tmp / "out")])
    assert r.exit_code == 0 and "wrote" in r.stdout and not r.stderr.strip()


def test_run_says_which_files_of_a_previous_run_it_overwrites(files):
    tmp, rig, log = files
    out = tmp / "out"
    assert runner.invoke(app, ["run", str(rig), str(log), "--out", str(out)]).exit_code == 0
    r = runner.invoke(app, ["run", str(rig), str(log), "--out", str(out)])
    assert r.exit_code == 0
    assert "held a previous run: overwriting estimate.tum" in " ".join(r.stderr.split()) and "run.json" in r.stderr
