"""Start-of-log checks: each usual unit, axis, clock or frame mistake is named
(before, each ran to the end with exit 0 and a wrong trajectory)."""

import numpy as np
import pytest

from allsource.measurement import Measurement as M
from allsource.rig import parse_rig
from allsource.sanity import check_stream

RIG = parse_rig({"origin": {"lat_deg": 40.3487, "lon_deg": -74.659, "alt_m": 30.0},
                 "sensors": [{"id": "imu", "type": "imu", "rate_hz": 100},
                             {"id": "gps", "type": "gps", "rate_hz": 1}]})


def _stream(t_end=12.0, imu=lambda t: [0.0, 0.0, 9.81, 0.0, 0.0, 0.0], gps=lambda t: [t, 0.0, 0.0],
            scale_t=1.0, t0=0.0, seed=0):
    rng = np.random.default_rng(seed)
    ms = []
    for k in range(1, int(t_end * 100) + 1):
        t = k / 100
        v = np.asarray(imu(t), float) + np.r_[rng.normal(0, 0.02, 3), rng.normal(0, 1e-3, 3)]
        ms.append(M.make("imu", t0 + t * scale_t, v))
        if k % 100 == 0:
            ms.append(M.make("gps", t0 + t * scale_t, gps(t)))
    return ms


def _errors(found):
    return [f for f in found if f.level == "error"]


def test_a_good_log_has_no_findings():
    assert check_stream(RIG, _stream()) == []


def test_the_simulated_demo_has_no_findings():
    from allsource.sim.scenario import load_scenario, simulate
    sc = load_scenario("demo")
    res = simulate(sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 20.0})}))
    assert check_stream(res.rig, res.measurements) == []


@pytest.mark.parametrize("kwargs,words", [
    ({"t0": 1.7e9}, "Unix times?"),
    ({"scale_t": 1000.0}, "milliseconds?"),
    ({"imu": lambda t: [0.0, 0.0, 1.0, 0, 0, 0]}, "accelerometer in g?"),
    ({"imu": lambda t: [0.0, 0.0, -9.81, 0, 0, 0]}, "z down"),
    ({"gps": lambda t: [40.3487 + 1e-5 * t, -74.659, 30.0]}, "geodetic values given as ENU"),
])
def test_a_mistake_is_an_error_that_names_it(kwargs, words):
    found = check_stream(RIG, _stream(**kwargs))
    assert any(words in f.message for f in _errors(found)), [str(f) for f in found]


def test_a_gyro_in_degrees_per_second_is_named():
    # noise 57x what the rig's gyro_noise_density says, at rest
    rng = np.random.default_rng(1)
    ms = [M.make("imu", k / 100, np.r_[0, 0, 9.81, rng.normal(0, 1e-3 * 57.3, 3)]) for k in range(1, 1200)]
    found = check_stream(RIG, ms)
    assert any("deg/s?" in f.message for f in found), [str(f) for f in found]


def test_a_rate_off_from_the_rig_is_a_warning():
    ms = [m for i, m in enumerate(_stream()) if m.sensor_id == "gps" or i % 4 == 0]   # IMU at 25 Hz
    found = check_stream(RIG, ms)
    assert [f.level for f in found if f.sensor == "imu"] == ["warning"]
    assert "measured rate" in found[0].message


@pytest.mark.slow
def test_the_cli_refuses_a_log_with_an_error_unless_told(tmp_path):
    from typer.testing import CliRunner
    from allsource.cli import app
    from allsource.measurement import write_log
    from allsource.rig import dump_rig
    rig = dump_rig(RIG, tmp_path / "rig.yaml")
    log = write_log(tmp_path / "ms.parquet", _stream(t_end=6.0, scale_t=1000.0))
    r = CliRunner().invoke(app, ["run", str(rig), str(log), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "milliseconds?" in r.output and "--no-checks" in r.output, r.output


def test_geodetic_fixes_are_converted_at_the_origin():
    """The same drive with its fixes as latitude/longitude/altitude (params.frame:
    geodetic) gives the ENU answer (pymap3d at rig.origin), and without an origin
    the first fix sets it."""
    import pymap3d
    from allsource.estimator import Estimator
    from allsource.sim.scenario import load_scenario, simulate
    sc = load_scenario("demo")
    sim = simulate(sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 30.0})}), ["imu", "gps"])
    o = sim.rig.origin

    def geo(m):
        if m.sensor_id != "gps":
            return m
        return M.make("gps", m.t_valid, pymap3d.enu2geodetic(*m.value, o.lat_deg, o.lon_deg, o.alt_m), m.t_arrival)

    ms = [geo(m) for m in sim.measurements]
    rig_geo = sim.rig.model_copy(update={"sensors": [s.model_copy(update={"params": {"frame": "geodetic"}})
                                                     if s.id == "gps" else s for s in sim.rig.sensors]})
    assert not _errors(check_stream(rig_geo, ms))
    assert any("geodetic values given as ENU" in f.message for f in _errors(check_stream(sim.rig, ms)))
    enu = Estimator(sim.rig)
    enu.run(sim.measurements)
    g = Estimator(rig_geo)
    g.run(ms)
    assert not g.rejections
    np.testing.assert_allclose(g.solutions[-1].pose.translation(), enu.solutions[-1].pose.translation(), atol=1e-6)
