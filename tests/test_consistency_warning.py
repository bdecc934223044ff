"""An overconfident estimate is named: `allsource eval` and the report warn
when the 3-sigma coverage or the NEES shows bounds too tight for the errors."""

from types import SimpleNamespace

import gtsam
import numpy as np
import pytest
from typer.testing import CliRunner

from allsource.cli import app
from allsource.evaluation.metrics import (COVERAGE_FLOOR, NEES_CEILING, ErrorStats, Reference,
                                          consistency_warnings, error_stats)
from allsource.trajectory_io import write_solutions, write_solutions_csv, write_tum

runner = CliRunner()
N = 2000


def _files(d, stated_sigma: float):
    """A straight drive whose positions err by N(0, 1 m) per axis, stated with
    `stated_sigma`: its solutions.txt, solutions.csv and truth.tum."""
    rng = np.random.default_rng(3)
    t = np.arange(N) * 0.1
    truth = np.column_stack([t, np.zeros(N), np.zeros(N)])
    est = truth + rng.normal(0, 1.0, (N, 3))
    sols = [SimpleNamespace(t=ti, t_update=ti, pose=gtsam.Pose3(gtsam.Rot3(), p), velocity=np.r_[1.0, 0, 0],
                            position_cov=np.eye(3) * stated_sigma ** 2, covariance=None, health="ok")
            for ti, p in zip(t, est)]
    d.mkdir(exist_ok=True)
    write_solutions(d / "solutions.txt", sols)
    write_solutions_csv(d / "solutions.csv", sols)
    write_tum(d / "truth.tum", t, truth, np.repeat(np.eye(3)[None], N, axis=0))
    return d


def test_thresholds():
    st = ErrorStats(100, 1, 1, 1, 1, coverage_3sigma=(0.999, 0.95, 0.99), nees_mean=5.9, nees_bounds=(2.5, 3.5))
    assert consistency_warnings(st) == []   # 95 % is above the floor of 94.7 %; NEES 5.9 below 6
    st.coverage_3sigma = (0.999, COVERAGE_FLOOR - 0.001, 0.99)
    st.nees_mean = NEES_CEILING + 0.1
    w = consistency_warnings(st)
    assert len(w) == 2 and "N 94.6 %" in w[0] and "E " not in w[0] and "NEES 6.10" in w[1]
    assert consistency_warnings(ErrorStats(10, 1, 1, 1, 1)) == []   # no covariance: nothing to say


def test_consistent_estimate_is_not_flagged(tmp_path):
    d = _files(tmp_path / "ok", 1.0)
    r = runner.invoke(app, ["eval", str(d / "solutions.txt"), str(d / "truth.tum")])
    assert r.exit_code == 0, r.output
    assert "overconfident" not in r.output


@pytest.mark.parametrize("sigma, low_cover, high_nees", [(0.5, True, True), (0.7, False, True)])
def test_eval_and_report_flag_an_overconfident_estimate(tmp_path, sigma, low_cover, high_nees):
    """Errors of 1 m stated as 0.5 m: 87 % coverage, NEES 12; as 0.7 m: 96 %
    coverage (above the floor), NEES 6.1 (just above the ceiling)."""
    d = _files(tmp_path / "over", sigma)
    t = np.arange(N) * 0.1
    from allsource.trajectory_io import read_solutions
    tt, p, R, C = read_solutions(d / "solutions.txt")
    st = error_stats(tt, p, Reference(t, np.column_stack([t, np.zeros(N), np.zeros(N)])), None, C)
    assert (min(st.coverage_3sigma) < COVERAGE_FLOOR) == low_cover
    assert (st.nees_mean > NEES_CEILING) == high_nees
    r = runner.invoke(app, ["eval", str(d / "solutions.txt"), str(d / "truth.tum")])
    assert r.exit_code == 0, r.output
    assert ("overconfident: 3-sigma coverage E" in r.output) == low_cover
    assert "overconfident: mean NEES" in r.output
    pytest.importorskip("plotly")
    from allsource.evaluation.html_report import build_report
    page = build_report(d, d / "truth.tum")
    assert page.count("overconfident") == low_cover + high_nees
    assert "consistency" in page
