"""Wrong units refused at the start: each likely unit mistake in a simulated
demo log makes `allsource run` exit 2 with the mistake named (before, each
ran with exit 0: the gyro in deg/s to 1,870 km RMS)."""

import math

import numpy as np
import pytest
from typer.testing import CliRunner

from allsource.cli import app
from allsource.measurement import Measurement, read_log, write_log
from allsource.sanity import check_stream

runner = CliRunner()


@pytest.fixture(scope="module")
def demo_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("units")
    r = runner.invoke(app, ["simulate", "demo", "--duration", "30", "--seed", "3", "--out", str(d)])
    assert r.exit_code == 0, r.output
    return d


CASES = {
    "gyro in deg/s": ("imu", lambda v: np.r_[v[:3], np.degrees(v[3:])], "gyro in deg/s?"),
    "IMU columns swapped": ("imu", lambda v: np.r_[v[3:], v[:3]], "columns swapped?"),
    "compass in degrees": ("compass", np.degrees, "compass in degrees?"),
    "GPS as NED": ("gps", lambda v: np.r_[v[1], v[0], -v[2]], "fixes as NED"),
    "odometer in km/h": ("odom", lambda v: v * 3.6, "odometer in km/h?"),
    "barometer in hPa": ("baro", lambda v: v / 100.0, "barometer in hPa?"),
}


def _changed(ms, sid, f):
    return [Measurement.make(m.sensor_id, m.t_valid, f(np.asarray(m.value, float)), m.t_arrival)
            if m.sensor_id == sid else m for m in ms]


def test_the_clean_log_passes(demo_log):
    from allsource.rig import load_rig
    from allsource.registry import default_registry
    rig = load_rig(demo_log / "rig.yaml", default_registry())
    assert check_stream(rig, read_log(demo_log / "measurements.parquet")) == []


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_a_unit_mistake_exits_2_with_it_named(demo_log, tmp_path, case):
    sid, f, words = CASES[case]
    ms = _changed(read_log(demo_log / "measurements.parquet"), sid, f)
    log = write_log(tmp_path / "ms.parquet", ms)
    r = runner.invoke(app, ["run", str(demo_log / "rig.yaml"), str(log), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2, r.output
    assert words in r.output and "--no-checks" in r.output, r.output
    assert not (tmp_path / "o").exists()


def test_gps_in_km_is_named_as_a_warning(demo_log):
    """Fixes in km scatter 1000 times less than their sigma; so does a smooth source fed as
    fixes (a SLAM estimate), so this one warns instead of refusing the run."""
    from allsource.rig import load_rig
    from allsource.registry import default_registry
    rig = load_rig(demo_log / "rig.yaml", default_registry())
    ms = _changed(read_log(demo_log / "measurements.parquet"), "gps", lambda v: v / 1000.0)
    found = check_stream(rig, ms)
    assert [f.level for f in found if "fixes in km?" in f.message] == ["warning"], found


@pytest.mark.slow
def test_no_checks_runs_it_anyway(demo_log, tmp_path):
    ms = _changed(read_log(demo_log / "measurements.parquet"), "baro", lambda v: v / 100.0)
    log = write_log(tmp_path / "ms.parquet", ms)
    r = runner.invoke(app, ["run", str(demo_log / "rig.yaml"), str(log), "--out", str(tmp_path / "o"),
                            "--no-checks", "--max-rejected", "1", "--allow-inconsistent"])
    # it runs; the integrity monitor sees the barometer's hPa against the estimate and says so
    assert r.exit_code == 0, r.output
    assert "inconsistent" in r.output, r.output
    assert (tmp_path / "o" / "solutions.csv").exists()
