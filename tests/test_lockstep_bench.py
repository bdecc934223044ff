"""`allsource bench --lockstep`: two rigs fed the same stream reading by reading."""

import pytest

from benchmarks.lockstep import run_lockstep


def test_both_rigs_take_every_reading_and_their_ratios_are_reported():
    """The demo's first 20 s, the rig against itself with Cholesky: the same updates and
    the same online positions (the two factorizations a rounding apart, measured 1.3e-11
    of the RMS), each rig's CPU counted apart."""
    rep = run_lockstep("demo", 20.0, None, ["imu", "gps"], {"factorization": "CHOLESKY"}, echo=lambda s: None)
    base, var = rep["runs"]["base"], rep["runs"]["variant"]
    assert base["updates"] == var["updates"] == 20
    assert base["online_rms_m"] == pytest.approx(var["online_rms_m"], rel=1e-8)
    assert rep["ratio"]["online_rms"] == pytest.approx(1.0, abs=1e-8)
    assert base["failed_updates"] == var["failed_updates"] == 0
    for r in (base, var):
        assert 0 < r["update_cpu_ms"]["p50"] <= r["update_cpu_ms"]["p99"] <= r["update_cpu_ms"]["max"]
        assert r["run_cpu_s"] > 0
    assert rep["ratio"]["run_cpu"] == pytest.approx(var["run_cpu_s"] / base["run_cpu_s"])
    assert rep["machine"]["anchor_before"]["update_cpu_p50_ms"] > 0


def test_a_setting_the_estimator_does_not_have_is_named():
    with pytest.raises(ValueError, match="factorisation"):
        run_lockstep("demo", 5.0, None, ["imu", "gps"], {"factorisation": "QR"}, echo=lambda s: None)
    with pytest.raises(ValueError, match="JSON object"):
        run_lockstep("demo", 5.0, None, ["imu", "gps"], {}, echo=lambda s: None)
