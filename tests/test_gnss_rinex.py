"""Raw GNSS from RINEX: broadcast ephemerides, corrections, the weighted
least-squares floor, the converter and the fused solution on UrbanNav TST
(static u-blox receiver in a Hong Kong urban canyon, surveyed truth)."""

import math

import gtsam
import numpy as np
import pytest

from allsource.factors.gnss import mixture_pseudorange_error
from allsource.gnss.corrections import klobuchar_m, saastamoinen_m
from allsource.gnss.ephemeris import KEPLER_CONSTANTS, Kepler
from allsource.gnss.rinex import RinexError, read_nav, read_obs
from allsource.noise.scalar_mixture import ScalarMixture, parse_mixture
from conftest import cli_run_and_eval, numerical_jacobians

DATA = "urbannav_tst2"
NAVS = [f"hksc155c.20{k}" for k in "nglb"]


@pytest.mark.parametrize("cauchy", [None, np.array([False, True])])
def test_mixture_pseudorange_jacobians_match_numerical_ones(cauchy):
    mix = ScalarMixture(np.array([0.8, 0.2]), np.array([0.0, 2.0]), np.array([1.0, 5.0]), cauchy=cauchy)
    pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.3, -0.1, 0.2), np.array([1.0, -2.0, 0.5]))
    clock = np.array([120.0, 3.0])
    sat = np.array([120.0, -90.0, 210.0])   # near: central differences of a 2e7 m range lose 7 digits
    arm = np.array([0.2, 0.1, 0.3])
    rho = float(np.linalg.norm(sat - pose.transformFrom(arm))) + 120.0 + 7.0   # 7 m long: NLOS-like
    g = mix.row_weights(7.0 / 3.0)[0]   # the E-step (and a Cauchy row's IRLS weight), held fixed
    J = [None, None]
    mixture_pseudorange_error(pose, clock, sat, rho, arm, 3.0, mix, J, g)
    num = numerical_jacobians(lambda p, c: mixture_pseudorange_error(p, c, sat, rho, arm, 3.0, mix, None, g),
                              [pose, clock])
    np.testing.assert_allclose(J[0], num[0], atol=1e-6)
    np.testing.assert_allclose(J[1], num[1], atol=1e-6)


def test_a_unit_mixture_in_a_cauchy_tail_is_the_cauchy_loss():
    """tail_cauchy: the stacked rows in GTSAM's Cauchy. One component N(0, 1) in units of the
    reading's sigma, wrapped at 1, is the plain pseudo-range factor with Cauchy at 1 sigma."""
    from allsource.factors.gnss import mixture_pseudorange_factor, pseudorange_factor
    from allsource.noise.robust import apply_robust
    from allsource.rig import RobustLoss
    mix = parse_mixture({"mixture": {"components": [(1.0, 0.0, 1.0)], "tail_cauchy": 1.0}}).mixture
    sat, arm = np.array([1.2e7, -3e6, 2.1e7]), np.zeros(3)
    pose = gtsam.Pose3(gtsam.Rot3(), np.array([10.0, -4.0, 2.0]))
    plain = pseudorange_factor(0, 1, 0.0, sat, arm, apply_robust(gtsam.noiseModel.Isotropic.Sigma(1, 3.0),
                                                                      RobustLoss(kind="cauchy", threshold=1.0)))
    mixed = mixture_pseudorange_factor(0, 1, 0.0, sat, arm, 3.0, mix)
    r = float(np.linalg.norm(sat - pose.translation()))
    for off in (0.5, 4.0, 60.0):                            # metres long: 1/6 to 20 sigmas
        v = gtsam.Values()
        v.insert(0, pose)
        v.insert(1, np.array([-r - off, 0.0]))
        assert mixed.error(v) == pytest.approx(plain.error(v), rel=1e-9)
        assert mixed.error(v) == pytest.approx(0.5 * np.log1p((off / 3.0) ** 2), rel=1e-6)


def test_mixture_settings_are_checked():
    assert parse_mixture({}) is None and parse_mixture({"mixture": False}) is None
    m = parse_mixture({"mixture": True}, {"min_sigma": 1.0})
    assert m.cfg.min_sigma == 1.0 and m.mixture.k == 2
    with pytest.raises(ValueError, match="params.mixture"):
        parse_mixture({"mixture": {"kind": "median"}})
    with pytest.raises(ValueError, match="params.mixture"):
        parse_mixture({"mixture": {"components": [(0.5, 0.0, -1.0)]}})
    m = parse_mixture({"mixture": {"nlos_family": "cauchy", "tail_cauchy": 1.0}}).mixture
    assert list(m.cauchy) == [False, True] and m.tail == 1.0
    with pytest.raises(ValueError, match="nlos_family"):
        parse_mixture({"mixture": {"nlos_family": "student"}})
    with pytest.raises(ValueError, match="tail_cauchy"):
        parse_mixture({"mixture": {"tail_cauchy": 0.0}})


def test_kepler_orbit_closes_after_one_period():
    """A circular orbit without corrections: radius A, and after one period the
    same inertial point, i.e. the ECEF point turned by the Earth's rotation."""
    mu, we = KEPLER_CONSTANTS["G"]
    a = 26_560e3
    k = Kepler("G01", 0.0, 0.0, 0, 0, 0, math.sqrt(a), 0.0, 0.96, 1.0, 0.5, 0.3, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, True)
    T = 2 * math.pi * math.sqrt(a ** 3 / mu)
    p0, p1 = k.position(0.0), k.position(T)
    assert np.linalg.norm(p0) == pytest.approx(a, rel=1e-12)
    c, s = math.cos(-we * T), math.sin(-we * T)
    np.testing.assert_allclose(p1, [c * p0[0] - s * p0[1], s * p0[0] + c * p0[1], p0[2]], atol=1e-3)
    assert k.clock(100.0) == 0.0


def test_atmosphere_corrections_have_their_known_size():
    # Saastamoinen: about 2.4 m at zenith at sea level, 1/sin(el) lower down
    z = saastamoinen_m(math.radians(22.3), 0.0, math.pi / 2)
    assert 2.3 < z < 2.6
    assert saastamoinen_m(math.radians(22.3), 0.0, math.radians(15)) == pytest.approx(z / math.sin(math.radians(15)),
                                                                                       rel=1e-9)
    # Klobuchar: 5 ns (1.5 m) at night at zenith, more by day; 1/f^2 to another frequency
    coef = np.array([6.5193e-09, 2.2352e-08, -5.9605e-08, -1.1921e-07, 8.6016e+04, 9.8304e+04, -6.5536e+04,
                     -5.2429e+05])
    lat, lon = math.radians(22.3), math.radians(114.18)
    night = klobuchar_m(coef, lat, lon, math.pi / 2, 0.0, (2 * 3600 - 7.6 * 3600) % 86400)
    day = klobuchar_m(coef, lat, lon, math.pi / 2, 0.0, (14 * 3600 - 7.6 * 3600) % 86400)
    assert night == pytest.approx(299_792_458.0 * 5e-9 * (1 + 16 * 0.03 ** 3), rel=1e-9) and day > 2 * night
    assert klobuchar_m(coef, lat, lon, 0.5, 1.0, 3e4, 1561.098e6) == pytest.approx(
        klobuchar_m(coef, lat, lon, 0.5, 1.0, 3e4) * (1575.42 / 1561.098) ** 2, rel=1e-12)
    assert klobuchar_m(None, lat, lon, 0.5, 1.0, 3e4) == 0.0


def test_bad_rinex_files_are_named(tmp_path):
    (tmp_path / "x.obs").write_text("not a rinex file\n")
    with pytest.raises(RinexError, match="x.obs"):
        read_obs(tmp_path / "x.obs")
    with pytest.raises(RinexError, match="no such"):
        read_obs(tmp_path / "none.obs")
    (tmp_path / "x.20n").write_text("     3.02           N: GNSS NAV DATA    G: GPS              RINEX VERSION / TYPE\n")
    with pytest.raises(RinexError, match="END OF HEADER"):
        read_nav([tmp_path / "x.20n"])


@pytest.mark.needs_data(*[f"{DATA}/{n}" for n in NAVS])
def test_consecutive_broadcast_messages_agree(shared_data):
    """Each system's message propagated to the next message's reference time
    lands where that one says: Keplerian fits within metres over up to 2 h,
    GLONASS integrated over 30 min within 5 m; clocks within 1 m."""
    eph, iono = read_nav([shared_data / DATA / n for n in NAVS])
    assert set(iono) >= {"GPS"} and len(iono["GPS"]) == 8
    for sys, lim in (("G", 2.0), ("E", 1.0), ("C", 5.0), ("R", 5.0)):
        dp, dc = [], []
        for sv, ms in eph.by_sv.items():
            ms = [m for m in ms if m.healthy and sv[0] == sys]
            for a, b in zip(ms, ms[1:]):
                t, gap = b.reference_tow(), b.reference_tow() - a.reference_tow()
                if 1 < gap <= (1800 if sys == "R" else 7200):
                    dp.append(np.linalg.norm(a.position(t) - b.position(t)))
                    dc.append(abs(a.clock(t) - b.clock(t)) * 299_792_458.0)
        assert len(dp) >= 5, sys
        assert np.median(dp) < lim and np.median(dc) < 1.0, (sys, np.median(dp), np.median(dc))


@pytest.mark.slow
@pytest.mark.needs_data(f"{DATA}/2020_06_03_TST_03.obs", f"{DATA}/groundTruth_TST.csv")
def test_dataset_rinex_command(shared_data, tmp_path, monkeypatch):
    from typer.testing import CliRunner
    from allsource.cli import app
    from allsource.trajectory_io import read_tum
    from allsource.rig import load_rig
    d = shared_data / DATA
    navs = [a for n in NAVS for a in ("--nav", str(d / n))]
    r = CliRunner().invoke(app, ["dataset", "rinex", str(d / "2020_06_03_TST_03.obs"), *navs, "--truth",
                                 str(d / "groundTruth_TST.csv"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    rig = load_rig(tmp_path / "o" / "rig.yaml")
    pr = {s.id: s for s in rig.sensors if s.type == "pseudorange"}
    # one receiver clock, GPS's, with priors that fit a free-running one (UrbanNav's: 3.8 ms,
    # 199 m/s); every other constellation on it with its inter-system bias, every Doppler on its drift
    clock = pr.pop("pr_G")
    assert clock.noise["clock_bias_prior_m"] >= 1e7 and clock.noise["clock_drift_prior_mps"] >= 1000
    assert set(pr) == {"pr_C", "pr_E", "pr_R"} and all(s.params["clock"] == "pr_G" for s in pr.values())
    assert all(s.params["clock"] == "pr_G" for s in rig.sensors if s.type == "delta_range")
    # the static receiver with the default rig: measured online 2D 2.61 m, 3D 3.16 m, coverage
    # 100 % (2.69 / 3.44 m with --keep-screened; a clock per constellation 2.57 / 3.00 m);
    # GLONASS 33 ranges screened out
    o = tmp_path / "o"
    st = cli_run_and_eval(o)
    assert st["horizontal_rms_m"] < 2.8 and st["rms_m"] < 3.4 and min(st["coverage_3sigma"]) >= 0.95
    assert "GLONASS 33 ranges" in r.output
    # a ground vehicle by default; --no-ground-vehicle passes no vehicle settings to the
    # converter (which then writes none: load_urbannav_tst's rigs); --keep-screened, or
    # --height, keeps the screened ranges as readings
    assert (rig.estimator.vertical_speed_sigma_mps, rig.estimator.cv_up_accel_sigma) == (0.3, 0.3)
    import allsource.datasets.rinex as rinex_module
    asked = {}

    def stop(*a, **k):
        asked.update(k, settings=a[4])
        raise ValueError("stopped here")
    monkeypatch.setattr(rinex_module, "load_rinex", stop)
    r = CliRunner().invoke(app, ["dataset", "rinex", str(d / "2020_06_03_TST_03.obs"), *navs, "--no-ground-vehicle",
                                 "--keep-screened", "--out", str(tmp_path / "n")])
    assert r.exit_code == 2 and "stopped here" in r.output and asked["vehicle"] is None
    assert asked["settings"].drop_screened is False
    r = CliRunner().invoke(app, ["dataset", "rinex", str(d / "2020_06_03_TST_03.obs"), *navs, "--height", "7",
                                 "--out", str(tmp_path / "n")])
    assert r.exit_code == 2 and asked["settings"].drop_screened is False     # kept with --height
    monkeypatch.undo()
    t, p, R = read_tum(tmp_path / "o" / "truth.tum")
    assert R is None and len(t) == 157 and np.abs(p).max() < 1e-6     # the surveyed point is the origin
    w = np.loadtxt(tmp_path / "o" / "wls.csv", delimiter=",")
    assert w.shape == (157, 4) and np.sqrt(np.mean(np.sum(w[:, 1:3] ** 2, axis=1))) < 5.0
    (tmp_path / "bad.csv").write_text("1,2\n")
    r = CliRunner().invoke(app, ["dataset", "rinex", str(d / "2020_06_03_TST_03.obs"), *navs, "--truth",
                                 str(tmp_path / "bad.csv"), "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and "2 columns in no layout" in r.output


@pytest.mark.slow
@pytest.mark.needs_data(f"{DATA}/2020_06_03_TST_03.obs", f"{DATA}/groundTruth_TST.csv")
def test_heavy_tailed_mixture_against_cauchy_on_urbannav_2020(shared_data, tmp_path):
    """The converter's rig, its pseudo-range Cauchy at 1 sigma replaced by the mixture with
    Cauchy NLOS components wrapped in Cauchy at 1: measured online 2.598 / 3.102 m against
    Cauchy's 2.607 / 3.162 m, coverage 100 % (UrbanNav 2019: 3.190 / 7.988 against 3.192 / 7.977)."""
    import shutil
    import yaml
    from typer.testing import CliRunner
    from allsource.cli import app
    d = shared_data / DATA
    navs = [a for n in NAVS for a in ("--nav", str(d / n))]
    o, m = tmp_path / "o", tmp_path / "m"
    r = CliRunner().invoke(app, ["dataset", "rinex", str(d / "2020_06_03_TST_03.obs"), *navs, "--truth",
                                 str(d / "groundTruth_TST.csv"), "--out", str(o)])
    assert r.exit_code == 0, r.output
    shutil.copytree(o, m)
    rig = yaml.safe_load((o / "rig.yaml").read_text())
    for s in rig["sensors"]:
        if s["type"] == "pseudorange":
            s["robust"] = None
            s["params"] = {**(s.get("params") or {}), "mixture": {"nlos_family": "cauchy", "tail_cauchy": 1.0}}
    (m / "rig.yaml").write_text(yaml.safe_dump(rig, sort_keys=False))
    cauchy, mixed = cli_run_and_eval(o), cli_run_and_eval(m)
    assert mixed["horizontal_rms_m"] <= cauchy["horizontal_rms_m"] + 0.002, (mixed, cauchy)
    assert mixed["rms_m"] < cauchy["rms_m"] - 0.02, (mixed, cauchy)
    assert mixed["rms_m"] < 3.2 and min(mixed["coverage_3sigma"]) >= 0.95


@pytest.mark.slow
@pytest.mark.needs_data(f"{DATA}/2020_06_03_TST_03.obs")
def test_bench_gnss_writes_the_three_solutions(shared_data, tmp_path):
    """`allsource bench --gnss` against the surveyed point: the per-epoch WLS fix (the
    floor, screened), the graph with pseudo-ranges (those the fix screens out left out)
    and Doppler, Gaussian, and with the adaptive mixture, on one receiver clock with an
    inter-system bias per other constellation. Measured: 2D RMS 3.17 / 3.15 / 3.09 m, 3D
    6.17 / 5.23 / 4.91 m; 3-sigma coverage 100 % (a clock per constellation: 3.17 / 3.08 m
    2D, 4.41 / 4.27 m 3D)."""
    import json
    from typer.testing import CliRunner
    from allsource.cli import app
    r = CliRunner().invoke(app, ["bench", "--gnss", "--out", str(tmp_path / "g.json")])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "g.json").read_text())
    assert set(rep) == {"wls", "gaussian", "mixture"} and all(rep[k]["epochs"] >= 150 for k in rep)
    w, g, m = rep["wls"], rep["gaussian"], rep["mixture"]
    assert w["2d"]["rms_m"] < 3.4                                      # the WLS floor itself (3.74 m unscreened)
    assert g["2d"]["rms_m"] < 1.05 * w["2d"]["rms_m"] and g["3d"]["rms_m"] < 0.9 * w["3d"]["rms_m"]
    assert m["2d"]["rms_m"] < 0.99 * g["2d"]["rms_m"] and m["3d"]["rms_m"] < 0.99 * g["3d"]["rms_m"]
    assert min(g["cover_3sigma_enu"][:2]) >= 0.9 and min(m["cover_3sigma_enu"][:2]) >= 0.9   # and stays honest
    assert not g["rejections"] and not m["rejections"]


GEOMETRY = [(0, 70), (45, 30), (100, 50), (160, 20), (200, 60), (250, 35), (300, 25), (340, 45)]


def _ranges_to(rx, clocks, errors=None):
    """Pseudo-ranges of eight satellites (GPS and Galileo in turn, Earth rotation during
    the signal's flight included) to the receiver at ECEF rx, plus errors (m)."""
    from allsource.gnss.solve import SatRecord
    from allsource.geodesy import sagnac_corrected
    up = rx / np.linalg.norm(rx)
    east = np.cross([0.0, 0.0, 1.0], up)
    east /= np.linalg.norm(east)
    north = np.cross(up, east)
    recs = []
    for k, (az, el) in enumerate(GEOMETRY):
        a, e = np.radians(az), np.radians(el)
        los = np.cos(e) * (np.sin(a) * east + np.cos(a) * north) + np.sin(e) * up
        sat = rx + 2.2e7 * los
        system = "GE"[k % 2]
        rho = np.linalg.norm(sagnac_corrected(sat, rx)[0] - rx) + clocks[system]
        rho += 0.0 if errors is None else errors[k]
        recs.append(SatRecord(f"{system}{k + 1:02d}", rho, sat, np.zeros(3), np.nan, e, a, 45.0, 3.0, 0.0, 0.0))
    return recs


def test_wls_fix_recovers_the_receiver_and_one_clock_per_system():
    """Exact pseudo-ranges to a receiver in Hong Kong, with a different receiver clock
    per system: the weighted least squares from the Earth's centre finds them."""
    import pymap3d
    from allsource.gnss.solve import wls_fix
    rx = np.array(pymap3d.geodetic2ecef(22.30, 114.17, 20.0))
    clocks = {"G": 1234.5, "E": -321.0}
    recs = _ranges_to(rx, clocks)
    fix = wls_fix(recs)
    assert fix is not None and fix.n_sats == 8
    np.testing.assert_allclose(fix.ecef, rx, atol=1e-3)
    assert fix.clocks == pytest.approx(clocks, abs=1e-3)
    assert np.all(np.linalg.eigvalsh(fix.cov) > 0) and np.abs(fix.residuals).max() < 1e-3
    assert wls_fix(recs[:4]) is None          # five unknowns (position and two clocks), four ranges


def test_screened_fix_drops_a_long_range_and_keeps_clean_ones():
    """Eight ranges with 1 m noise (seed 3), one of them NLOS-like, 40 m long: the plain
    fix is pulled 28 m, the screened one drops that range and is the fix of the other
    seven; without the long range the test does not fire."""
    import pymap3d
    from allsource.gnss.solve import screened_fix, wls_fix
    rx = np.array(pymap3d.geodetic2ecef(22.30, 114.17, 20.0))
    noise = np.random.default_rng(3).normal(0.0, 1.0, len(GEOMETRY))
    long = noise.copy()
    long[3] += 40.0
    recs = _ranges_to(rx, {"G": 1234.5, "E": -321.0}, long)
    plain, screened = wls_fix(recs), screened_fix(recs)
    assert np.linalg.norm(plain.ecef - rx) > 20.0
    assert screened.excluded == ("E04",) and screened.n_sats == 7
    np.testing.assert_allclose(screened.ecef, wls_fix(recs[:3] + recs[4:]).ecef, atol=1e-6)
    clean = screened_fix(_ranges_to(rx, {"G": 1234.5, "E": -321.0}, noise))
    assert clean.excluded == () and clean.n_sats == 8
    assert screened_fix(recs, alpha=0.0).excluded == ()       # alpha 0: no screening
    np.testing.assert_allclose(screened_fix(recs, alpha=0.0).ecef, plain.ecef, atol=1e-9)
