"""The integrity monitor (core/integrity.py): a divergence is flagged within
10 s of the estimate going wrong, a good run never is, and the monitor only
observes."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from allsource.cli import app
from allsource.evaluation.metrics import Reference, position_errors
from allsource.rig import Integrity
from allsource.runner import run
from allsource.sim.scenario import load_scenario, simulate
from benchmarks.camera_subsets import went_wrong
from benchmarks.integrity import largest

BIAS_ON_S = 60.0


def _sim(name: str, duration_s: float, sensors=None, seed: int | None = None):
    sc = load_scenario(name)
    upd = {"route": sc.route.model_copy(update={"duration_s": duration_s})}
    if seed is not None:
        upd["seed"] = seed
    return simulate(sc.model_copy(update=upd), sensors)


def _gyro_bias(ms, dps: float, t_on: float):
    """The IMU's yaw rate off by `dps` from t_on on: a bias the rig does not know
    (its prior and random walk allow 5e-5 rad/s and 1e-6 rad/s/sqrt(s))."""
    b = math.radians(dps)
    return [dataclasses.replace(m, value=np.r_[m.value[:5], m.value[5] + b])
            if m.sensor_id == "imu" and m.t_valid >= t_on else m for m in ms]


def _without_integrity(rig):
    est = rig.estimator.model_copy(update={"integrity": Integrity(enabled=False)})
    return rig.model_copy(update={"estimator": est})


@pytest.fixture(scope="module")
def biased():
    """The demo without GPS (IMU, barometer, compass, odometer), 120 s, the gyro
    0.5 deg/s off from 60 s: the heading drifts away from the compass."""
    sim = _sim("demo", 120.0, ["imu", "baro", "compass", "odom"])
    return sim, _gyro_bias(sim.measurements, 0.5, BIAS_ON_S)


def _flag_and_truth(res, sim):
    t, p, _, C = res.online()
    wrong = went_wrong(t, position_errors(t, p, Reference.from_truth(sim.truth)), C)
    flagged = next((s.t for s in res.solutions if s.health != "ok"), None)
    return wrong, flagged


@pytest.mark.slow
def test_an_unknown_gyro_bias_is_flagged_within_10_s_of_going_wrong(biased):
    sim, ms = biased
    res = run(sim.rig, ms)
    wrong, flagged = _flag_and_truth(res, sim)
    # wrong: the first of 3 updates in a row with the error beyond 3 sigma of the reported covariance
    assert wrong is not None and wrong > BIAS_ON_S + 10   # measured 93 s
    assert flagged is not None and wrong - 5 <= flagged <= wrong + 10   # measured 96 s
    est = res.estimator
    assert est.health == "inconsistent" and "compass" in est.health_reason
    assert BIAS_ON_S < est.health_since <= flagged
    # flagged for the rest of the run, never before
    assert all((s.health == "ok") == (s.t < flagged) for s in res.solutions)
    first = next(s for s in res.solutions if s.health != "ok")
    assert first.health_reason == est.health_reason and first.health_since == est.health_since


@pytest.mark.slow
def test_the_monitor_only_observes(biased):
    """Flagged or not, the estimate is the same; disabled, nothing is flagged."""
    sim, ms = biased
    on, off = run(sim.rig, ms), run(_without_integrity(sim.rig), ms)
    assert on.estimator.health == "inconsistent" and off.estimator.health == "ok"
    assert all(s.health == "ok" and s.integrity is None for s in off.solutions)
    np.testing.assert_array_equal(on.online()[1], off.online()[1])
    np.testing.assert_array_equal(on.online()[3], off.online()[3])


@pytest.mark.slow
def test_the_unbiased_run_is_not_flagged():
    sim = _sim("demo", 120.0, ["imu", "baro", "compass", "odom"])
    res = run(sim.rig, sim.measurements)
    assert res.estimator.health == "ok"
    assert all(s.health == "ok" and s.health_since is None for s in res.solutions)


@pytest.mark.slow
def test_no_false_alarm_on_the_demo():
    sim = simulate(load_scenario("demo"))
    res = run(sim.rig, sim.measurements)
    assert res.estimator.health == "ok"
    # measured over the 400 s: residual 5.0 / 25, innovation 10.5 / 25, jump 2.2 / 100
    assert max(largest(res.solutions, res.estimator.cfg.integrity).values()) < 0.6


@pytest.mark.slow
def test_no_false_alarm_on_scenario1():
    sim = _sim("scenario1", 120.0, seed=21)
    res = run(sim.rig, sim.measurements)
    assert res.estimator.health == "ok"
    assert max(largest(res.solutions, res.estimator.cfg.integrity).values()) < 0.6


@pytest.mark.slow
def test_the_silent_camera_divergence_is_flagged():
    """Scenario 1, seed 21, IMU + front camera + compass, fixed lag. With the
    window frozen (`refresh_frozen: false`) it leaves the truth by kilometres with
    no failed update: the flag must come within 10 s of the estimate going wrong
    (measured: wrong at 9 s, flagged at 14 s, 3.7 km RMS). With the default for a
    camera rig, the refreshed window, the run holds (measured 5.59 m RMS; it leaves
    3 sigma for a while from 9 s, unflagged: docs/cameras.md, "Known limitations")."""
    sim = _sim("scenario1", 120.0, ["imu", "cam_front", "compass"], seed=21)
    frozen = sim.rig.model_copy(update={"estimator": sim.rig.estimator.model_copy(update={"refresh_frozen": False})})
    res = run(frozen, sim.measurements)
    wrong, flagged = _flag_and_truth(res, sim)
    assert wrong is not None and flagged is not None and flagged <= wrong + 10, (wrong, flagged)
    res = run(sim.rig, sim.measurements)
    t, p, _, _ = res.online()
    err = np.linalg.norm(position_errors(t, p, Reference.from_truth(sim.truth)), axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 8.0


def test_settings_are_checked():
    with pytest.raises(ValidationError):
        Integrity(updates=0)
    with pytest.raises(ValidationError):
        Integrity(residual_chi2_dof=-1)
    with pytest.raises(ValidationError):
        Integrity(bound=3)   # an unknown key


@pytest.mark.slow
def test_run_says_so_exits_3_and_the_report_shows_the_banner(tmp_path, biased):
    sim, ms = biased
    dataclasses.replace(sim, measurements=ms).write(tmp_path / "sim")
    cli = CliRunner()
    args = ["run", str(tmp_path / "sim" / "rig.yaml"), str(tmp_path / "sim" / "measurements.parquet")]
    r = cli.invoke(app, args + ["--out", str(tmp_path / "run")])
    assert r.exit_code == 3, r.output
    assert "inconsistent from t=" in r.output
    rec = json.loads((tmp_path / "run" / "run.json").read_text())
    assert rec["health"]["status"] == "inconsistent" and rec["health"]["since"] > BIAS_ON_S
    assert rec["updates"]["health"][0] == "ok" and rec["updates"]["health"][-1] == "inconsistent"
    lines = (tmp_path / "run" / "solutions.csv").read_text().splitlines()
    assert lines[0].endswith(",health") and lines[1].endswith(",ok") and lines[-1].endswith(",inconsistent")
    r = cli.invoke(app, ["report", str(tmp_path / "run"), "--truth", str(tmp_path / "sim" / "truth.tum")])
    assert r.exit_code == 0, r.output
    page = (tmp_path / "run" / "report.html").read_text()
    assert 'data-health="inconsistent"' in page and f"from t = {rec['health']['since']:.1f} s" in page
    r = cli.invoke(app, args + ["--out", str(tmp_path / "run2"), "--allow-inconsistent"])
    assert r.exit_code == 0, r.output
    assert "inconsistent from t=" in r.output
