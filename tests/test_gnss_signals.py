"""The RINEX front end's signal choice per system and RINEX version, the
--signals option, and the warning for a constellation that gives no range."""

import math

import numpy as np
import pytest
from conftest import cli_run_and_eval

from allsource.datasets.rinex import _system_counts
from allsource.gnss.ephemeris import Ephemerides, Kepler
from allsource.gnss.rinex import (Observations, RinexError, carrier_hz, choose_signals, header_signals,
                                  parse_signals)

DATA19 = "urbannav_tst2019"


def _header(tmp_path, version: str, lines: list[str]):
    body = [f"{version:>9}           OBSERVATION DATA    M: Mixed".ljust(60) + "RINEX VERSION / TYPE"]
    body += [ln.ljust(60) + "SYS / # / OBS TYPES" for ln in lines]
    body.append("".ljust(60) + "END OF HEADER")
    p = tmp_path / f"h{version}.obs"
    p.write_text("\n".join(body) + "\n")
    return p


def test_beidou_b1i_label_follows_the_rinex_version(tmp_path):
    """B1I is C1I in 3.02 and C2I from 3.03 on; both are 1561.098 MHz, while 3.04's C1P is B1C at 1575.42."""
    v, av = header_signals(_header(tmp_path, "3.02", ["G    4 C1C L1C D1C S1C",
                                                      "C    8 C1I L1I D1I S1I C7I L7I D7I S7I"]))
    assert v == 3.02 and av == {"G": ["1C"], "C": ["1I", "7I"]}
    assert choose_signals(v, av) == {"G": "1C", "C": "1I"}
    assert carrier_hz("C", "1I", v) == pytest.approx(1561.098e6)
    v, av = header_signals(_header(tmp_path, "3.03", ["C    4 C2I L2I D2I S2I"]))
    assert choose_signals(v, av) == {"C": "2I"}
    v, av = header_signals(_header(tmp_path, "3.04", ["C    8 C1P L1P D1P S1P C2I L2I D2I S2I"]))
    assert choose_signals(v, av) == {"C": "2I"}                       # B1I first: TGD1 is its group delay
    assert carrier_hz("C", "1P", v) == pytest.approx(1575.42e6) and carrier_hz("C", "2I", v) == pytest.approx(
        1561.098e6)
    # a long list continues on the next line; GLONASS FDMA by channel; 4.00 reads as 3.04
    v, av = header_signals(_header(tmp_path, "4.00", [
        "E   16 C1X L1X D1X S1X C5X L5X D5X S5X C7X L7X D7X S7X C8X", "       L8X D8X S8X",
        "R    8 C2P L2P D2P S2P C1P L1P D1P S1P"]))
    assert av["E"] == ["1X", "5X", "7X", "8X"] and choose_signals(v, av) == {"E": "1X", "R": "1P"}
    assert carrier_hz("R", "1C", v, channel=-7) == pytest.approx(1602e6 - 7 * 0.5625e6)
    assert carrier_hz("R", "2P", v, channel=1) == pytest.approx(1246e6 + 0.4375e6)


def test_requested_signals_are_checked(tmp_path):
    assert parse_signals("G:C1C, c:2i") == {"G": "1C", "C": "2I"} and parse_signals(None) == {}
    for bad in ("X:C1C", "G:L1C", "GC1C", "G:C1"):
        with pytest.raises(RinexError, match="SYSTEM:CODE"):
            parse_signals(bad)
    v, av = header_signals(_header(tmp_path, "3.03", ["G    4 C1C L1C D1C S1C",
                                                      "C    8 C2I L2I D2I S2I C7I L7I D7I S7I"]))
    assert choose_signals(v, av, {"C": "7I"}) == {"G": "1C", "C": "7I"}
    with pytest.raises(RinexError, match="BeiDou signal C1I is not in the file .it has C2I, C7I"):
        choose_signals(v, av, {"C": "1I"})
    (tmp_path / "r2.obs").write_text("     2.11           OBSERVATION DATA    G (GPS)".ljust(60)
                                     + "RINEX VERSION / TYPE\n")
    with pytest.raises(RinexError, match="RINEX 2.11 observations are not read"):
        header_signals(tmp_path / "r2.obs")


def _kepler(sv: str, toe: float) -> Kepler:
    return Kepler(sv, toe, toe, 0, 0, 0, math.sqrt(26_560e3), 0.0, 0.96, 1.0, 0.5, 0.3, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                  0, True)


def test_a_constellation_without_ranges_is_named_with_its_count():
    """GPS gives ranges; BeiDou has observations and messages, but every message is a day
    off; Galileo's only signal is one the front end does not choose; QZSS has no messages."""
    t = 2051 * 604800.0 + 46701.0 + np.arange(5)
    sv = ["G01", "C11", "J02"]
    code = np.full((5, 3), 2.2e7)
    obs = Observations(t, sv, code, code * np.nan, code * 0 + 40.0, None, 3.03, {"G": "1C", "C": "2I", "J": "1C"},
                       {"G": ["1C"], "C": ["2I"], "E": ["6C"], "J": ["1C"]})
    ephs = Ephemerides([_kepler("G01", 46800.0), _kepler("C11", 46700.0 + 86400.0), _kepler("E05", 46700.0)])
    note, dropped = _system_counts(obs, np.ones(5, bool), ephs, {"G": 5})
    assert set(dropped) == {"C", "E"}
    assert "5 code observations, 1 broadcast messages, none healthy and within its validity" in dropped["C"]
    assert "none of its signals (C6C)" in dropped["E"] and "--signals" in dropped["E"]
    assert "GPS 5 code observations, 1 broadcast messages -> 5 ranges" in note
    assert "QZSS 5 code observations, 0 broadcast messages -> 0 ranges" in note


@pytest.mark.slow
@pytest.mark.needs_data(f"{DATA19}/COM3_190428_124409.obs", f"{DATA19}/hksc1180.19n", f"{DATA19}/hksc1180.19b",
                        f"{DATA19}/groundTruth_TST.csv")
def test_urbannav_2019_from_the_command_line(shared_data, tmp_path):
    """`dataset rinex` with its defaults (GPS C1C + BeiDou C2I, Cauchy at 1 sigma on the
    pseudo-ranges and Doppler, the ground vehicle's vertical speed and up acceleration), then
    `run` and `eval`, as a user does. Measured: WLS floor 2D 20.4 m (screened; 23.2 m
    plain); online 2D 3.19 m, 3D 7.98 m, 3-sigma coverage 99 / 100 / 100 % (3.19 / 8.77 m
    with the screened ranges kept as readings; a clock per constellation, --clock-per-system,
    3.27 / 8.00 m) (--no-ground-vehicle: 3.54 / 10.47 m; GPS only, Gaussian, as the converter
    read it before: 26.5 / 50.8 m, 66 / 84 / 60 %)."""
    from typer.testing import CliRunner
    from allsource.cli import app
    d, o = shared_data / DATA19, tmp_path / "o"
    r = CliRunner().invoke(app, ["dataset", "rinex", str(d / "COM3_190428_124409.obs"), "--nav",
                                 str(d / "hksc1180.19n"), "--nav", str(d / "hksc1180.19b"), "--truth",
                                 str(d / "groundTruth_TST.csv"), "--out", str(o)])
    assert r.exit_code == 0, r.output
    assert "truth: UrbanNav 2019" in r.output and "systems BeiDou, GPS" in r.output and "BeiDou C2I" in r.output
    assert "warning" not in r.output
    assert "screened out by the fix's chi-square test (their Doppler kept): BeiDou 180 ranges, GPS 91" in r.output
    w = np.loadtxt(o / "wls.csv", delimiter=",")
    t, p = np.loadtxt(o / "truth.tum")[:, 0], np.loadtxt(o / "truth.tum")[:, 1:4]
    e = w[:, 1:3] - np.column_stack([np.interp(w[:, 0], t, p[:, i]) for i in range(2)])
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < 21.5                    # the WLS floor
    st = cli_run_and_eval(o)
    assert st["n"] >= 480 and st["horizontal_rms_m"] < 3.5 and st["rms_m"] < 8.5
    assert min(st["coverage_3sigma"]) >= 0.95
    r = CliRunner().invoke(app, ["dataset", "rinex", str(d / "COM3_190428_124409.obs"), "--nav",
                                 str(d / "hksc1180.19n"), "--signals", "C:C1I", "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and "C1I is not in the file (it has C2I)" in r.output


# observations of UrbanNav 2019: GPS seconds since 1980 of the first and last epoch (week 2051)
SPAN19 = (2051 * 604800.0 + 45873.997, 2051 * 604800.0 + 47633.001)


def _truth(tmp_path, name: str, rows, header: str | None = None, sep: str = ","):
    p = tmp_path / name
    lines = ([header] if header else []) + [sep.join(f"{v:.9f}" for v in r) for r in rows]
    p.write_text("\n".join(lines) + "\n")
    return p


def test_truth_layouts_are_detected_and_named(tmp_path):
    import pymap3d
    from allsource.datasets.gnss_truth import read_truth
    tow = 46701.0 + np.arange(4)
    lat, lon, h = 22.30115538 + 1e-5 * np.arange(4), 114.179 + np.zeros(4), 6.6 + np.zeros(4)
    lla = np.column_stack([lat, lon, h])
    cases = {
        "UrbanNav 2019": _truth(tmp_path, "u19.csv", np.column_stack([2051 + 0 * tow, tow, lla])),
        "UrbanNav 2020": _truth(tmp_path, "u20.csv", np.column_stack([tow, tow, lla])),
        "seconds of week, lat": _truth(tmp_path, "four.csv", np.column_stack([tow, lla])),
        "CSV with a header: gps_time_ms (ms), week": _truth(
            tmp_path, "hdr.csv", np.column_stack([tow * 1e3, 2051 + 0 * tow, lla]),
            "GPS_Time_ms,Week,Latitude,Longitude,Height"),
    }
    for want, path in cases.items():
        tr = read_truth(path, SPAN19)
        assert want in tr.layout, (want, tr.layout)
        np.testing.assert_allclose(tr.t, tow, atol=1e-9)
        np.testing.assert_allclose(tr.lla, lla, atol=1e-9)
    # TUM in ECEF with Unix times, and in a local frame with seconds since 1980
    ecef = np.column_stack(pymap3d.geodetic2ecef(lat, lon, h))
    unix = tow + 2051 * 604800.0 + 315964800.0 - 18
    tr = read_truth(_truth(tmp_path, "e.tum", np.column_stack([unix, ecef, np.zeros((4, 3)), np.ones(4)]), sep=" "),
                    SPAN19)
    assert tr.layout == "TUM, ECEF positions, times in Unix seconds (UTC)"
    np.testing.assert_allclose(tr.t, tow, atol=1e-6)
    np.testing.assert_allclose(tr.lla, lla, atol=1e-6)
    loc = np.column_stack([np.arange(4.0), np.zeros(4), np.zeros(4)])
    tr = read_truth(_truth(tmp_path, "l.tum", np.column_stack([tow + 2051 * 604800.0, loc]), sep=" "), SPAN19)
    assert "local frame" in tr.layout and "GPS seconds since 1980" in tr.layout and tr.lla is None
    np.testing.assert_allclose(tr.local, loc)


def test_truth_off_the_observations_names_the_likely_cause(tmp_path):
    from allsource.datasets.gnss_truth import TruthError, read_truth
    tow = 46701.0 + np.arange(20)
    lla = np.tile([22.3, 114.18, 6.6], (20, 1))
    cases = {
        "a week column taken as time": np.column_stack([2051 + 0 * tow, lla]),       # week, lat, lon, h
        "milliseconds taken as seconds": np.column_stack([tow * 1e3, lla]),
        "another day or drive": np.column_stack([tow + 40000, lla]),
    }
    for why, rows in cases.items():
        with pytest.raises(TruthError, match=why):
            read_truth(_truth(tmp_path, "t.csv", rows), SPAN19)
    wednesday = (SPAN19[0] + 3 * 86400, SPAN19[1] + 3 * 86400)
    with pytest.raises(TruthError, match="seconds of the day"):
        read_truth(_truth(tmp_path, "t.csv", np.column_stack([tow, lla])), wednesday)
    # a 30 s file, its times in UTC where GPS time is meant, just before the first epoch
    short = np.column_stack([45873.0 - 18 + np.arange(12.0), np.tile([22.3, 114.18, 6.6], (12, 1))])
    with pytest.raises(TruthError, match="UTC times: GPS time is UTC . 18 s"):
        read_truth(_truth(tmp_path, "utc.csv", short), SPAN19)
    with pytest.raises(TruthError, match="2 columns in no layout"):
        read_truth(_truth(tmp_path, "bad.csv", [[1, 2]]), SPAN19)
    with pytest.raises(TruthError, match="without a time, latitude"):
        read_truth(_truth(tmp_path, "h.csv", [[1, 2, 3]], "a,b,c"), SPAN19)


def test_robust_option_of_dataset_rinex():
    from allsource.datasets.cli import _robust_option
    assert _robust_option("cauchy:1.0") == {"kind": "cauchy", "threshold": 1.0}
    assert _robust_option("Huber") == {"kind": "huber", "threshold": 1.345} and _robust_option("none") is None
    for bad in ("median", "cauchy:x", "cauchy:-1"):
        with pytest.raises(ValueError, match="--robust"):
            _robust_option(bad)


def test_height_option_of_dataset_rinex():
    from allsource.datasets.cli import _height_option
    assert _height_option("7") == (7.0, 5.0) and _height_option("-3.5:2") == (-3.5, 2.0)
    assert _height_option(None) is None
    for bad in ("x", "7:0", "7:-1", "nan"):
        with pytest.raises(ValueError, match="--height"):
            _height_option(bad)


@pytest.mark.slow
@pytest.mark.needs_data(f"{DATA19}/COM3_190428_124409.obs", f"{DATA19}/hksc1180.19n", f"{DATA19}/hksc1180.19b",
                        f"{DATA19}/groundTruth_TST.csv")
def test_urbannav_2019_with_the_vehicle_height(shared_data, tmp_path):
    """--height 7:5 (the road's ellipsoidal height known to 5 m; the truth's runs 4.7-14.1 m)
    with the ground vehicle's defaults and every range a reading (`dataset rinex` keeps
    the screened ones with --height): measured online 2D 2.78 m, 3D 3.76 m (7.98 m
    without it), coverage 100 / 100 / 81 % (a clock per constellation: 2.96 / 3.89 m)."""
    from allsource.datasets.rinex import load_rinex
    from allsource.datasets.gnss_truth import read_truth
    from allsource.gnss.rinex import obs_time_span
    from allsource.gnss.solve import Settings
    from allsource.runner import run
    d = shared_data / DATA19
    obs = d / "COM3_190428_124409.obs"
    tr = read_truth(d / "groundTruth_TST.csv", obs_time_span(obs))
    ds = load_rinex(obs, [d / "hksc1180.19n", d / "hksc1180.19b"], np.column_stack([tr.t, tr.lla]),
                    (tr.t[0], tr.t[-1]), settings=Settings(drop_screened=False), height=(7.0, 5.0))
    pl = ds.rig.estimator.planar
    assert pl is not None and pl.z_m == pytest.approx(7.0 - ds.rig.origin.alt_m) and pl.z_sigma_m == 5.0
    t, p, _, C = run(ds.rig, ds.measurements).online()
    e = p - np.column_stack([np.interp(t, ds.truth.t, ds.truth.p[:, i]) for i in range(3)])
    cover = np.mean(np.abs(e) <= 3 * np.sqrt(np.einsum("nii->ni", C)), axis=0)
    assert np.sqrt(np.mean(np.sum(e[:, :2] ** 2, 1))) < 3.2 and np.sqrt(np.mean(np.sum(e ** 2, 1))) < 4.3
    assert min(cover[:2]) >= 0.95
