"""Third-party sensor plugins are discovered through the allsource.sensors entry point."""

import sys
import textwrap

import pytest

from allsource.api import SensorInfo, SensorPlugin
from allsource.estimator import Estimator
from allsource.measurement import Measurement
from allsource.rig import parse_rig
from allsource.registry import SensorRegistry

PLUGIN = textwrap.dedent('''
    import gtsam
    from pydantic import Field
    from allsource.api import NoiseParams, SensorInfo, SensorPlugin

    class AltimeterNoise(NoiseParams):
        sigma_m: float = Field(0.3, gt=0)

    class LaserAltimeter(SensorPlugin):
        """Height above the origin's plane, straight from a GTSAM factor."""
        type_name = "laser_altimeter"
        info = SensorInfo("unary", "global", ("altitude",), 1)
        Noise = AltimeterNoise
        value_size = 1

        def factors(self, m, ctx):
            s = ctx.state(m.t_valid)
            big = 1e4
            return [gtsam.GPSFactor(s.pose, [0.0, 0.0, float(m.value[0])],
                                    self.noise_model([big, big, self.noise.sigma_m], m))]
''')


def test_entry_point_plugin_from_outside(tmp_path, monkeypatch):
    (tmp_path / "my_altimeter.py").write_text(PLUGIN)
    dist = tmp_path / "my_altimeter-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: my-altimeter\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[allsource.sensors]\nlaser_altimeter = my_altimeter:LaserAltimeter\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    reg = SensorRegistry()
    assert "laser_altimeter" in reg.names()
    cls = reg.get("laser_altimeter")
    assert cls.__module__ == "my_altimeter"

    # the rig validator checks it against the registry it is given
    rig = parse_rig({"sensors": [{"id": "alt", "type": "laser_altimeter", "rate_hz": 1,
                                  "noise": {"sigma_m": 0.2}}],
                     "initial": {"position_sigma_m": 5.0}}, registry=reg)
    est = Estimator(rig, registry=reg)
    for k in range(1, 6):
        est.process(Measurement.make("alt", float(k), [10.0]))
    est.finish()
    t, pose, _ = est.trajectory()[-1]
    assert abs(pose.translation()[2] - 10.0) < 0.5  # measured: the prior (z=0, 5 m) pulls it to ~9.99
    sys.modules.pop("my_altimeter", None)


def test_runtime_registration():
    from allsource.sensors.gps import GpsSensor
    reg = SensorRegistry(discover=False)

    class Gps2(GpsSensor):
        type_name = "gps2"

    reg.register(Gps2)
    assert reg.get("gps2") is Gps2
    with pytest.raises(TypeError, match="not a SensorPlugin"):
        reg.register(int)
    with pytest.raises(KeyError):
        reg.get("no_such_type")


from allsource.sensors.gps import GpsSensor  # noqa: E402


class RenamedGps(GpsSensor):
    """A type only a custom registry knows (module level: it must pickle to a worker)."""
    type_name = "renamed_gps"


@pytest.mark.slow
def test_a_custom_registry_reaches_the_selection_and_its_workers():
    from allsource.selection.budget import Budget
    from allsource.selection.config import SelectionConfig
    from allsource.selection.policy import LiveSelector
    from allsource.selection.select import select_sensors
    from allsource.sim.scenario import load_scenario, simulate
    sc = load_scenario("demo")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 25.0})})
    sim = simulate(sc, ["imu", "gps", "baro"])
    reg = SensorRegistry()   # the entry points' types, and one more
    reg.register(RenamedGps)
    rig = sim.rig.model_copy(update={"sensors": [s.model_copy(update={"type": "renamed_gps"}) if s.id == "gps"
                                                 else s for s in sim.rig.sensors]})
    cfg = SelectionConfig(budget=Budget(max_sensors=2), executor="process", workers=2, window_s=10.0)
    sel = select_sensors(rig, sim.measurements, cfg, registry=reg)
    assert sel.evals and all(e.error is None for e in sel.evals.values()), [e.error for e in sel.evals.values()]
    assert sel.chosen == ("imu", "gps")
    with pytest.raises(KeyError, match="renamed_gps"):   # without it the type is unknown
        select_sensors(rig, sim.measurements, cfg)
    # the live selector hands the estimator's registry to its background worker
    est = Estimator(rig, registry=reg)
    live = LiveSelector(est, cfg.model_copy(update={"executor": "serial"}), background=True)
    live.run(sim.measurements)
    assert live.reselections and live.reselections[0].chosen == ("imu", "gps")


def test_without_any_entry_point_the_error_says_to_install(monkeypatch):
    import allsource.registry as r
    monkeypatch.setattr(r, "entry_points", lambda group: [])
    with pytest.raises(RuntimeError, match=r"pip install -e \."):
        SensorRegistry()


class _Bare(SensorPlugin):
    """A type with factors only: no simulator model, rig-template entry or bag mapping."""
    type_name = "bare"
    info = SensorInfo("unary", "global", ("position",), 3)


def test_a_type_without_a_model_entry_or_mapping_is_a_clear_error(monkeypatch):
    import allsource.registry as r
    from allsource.rig_template import template
    from allsource.ros.bags import BagError, load_mapping
    from allsource.sim.scenario import Scenario, simulate
    reg = SensorRegistry()
    reg.register(_Bare)
    monkeypatch.setattr(r, "_DEFAULT", reg)
    sc = Scenario.model_validate({"name": "bare", "route": {"duration_s": 5.0},
                                  "sensors": [{"id": "b", "type": "bare", "rate_hz": 1}]})
    with pytest.raises(ValueError, match="sensor type 'bare' has no simulator model"):
        simulate(sc)
    with pytest.raises(ValueError, match="sensor type 'bare' has no rig-template entry"):
        template(["imu", "bare"])
    with pytest.raises(BagError, match="sensor type 'bare' cannot be read from a bag"):
        load_mapping({"topics": {"/x": {"sensor": "b", "type": "bare"}}})
    with pytest.raises(ValueError, match="sensor type 'bare' has no bag mapping"):
        reg.ros("bare")
    with pytest.raises(ValueError, match="unknown sensor type 'nope'"):
        reg.simulator("nope")
