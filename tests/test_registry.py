"""Third-party sensor plugins are discovered through the allsource.sensors entry point."""

import sys
import textwrap

import pytest

from allsource.estimator import Estimator
from allsource.measurement import Measurement
from allsource.rig import parse_rig
from allsource.sensors.registry import SensorRegistry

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

    # the default registry used by the rig validator must see it too
    import allsource.sensors.registry as r
    monkeypatch.setattr(r, "_DEFAULT", reg)
    rig = parse_rig({"sensors": [{"id": "alt", "type": "laser_altimeter", "rate_hz": 1,
                                  "noise": {"sigma_m": 0.2}}],
                     "initial": {"position_sigma_m": 5.0}})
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


def test_a_custom_registry_reaches_the_selection_and_its_workers():
    from allsource.selection.budget import Budget
    from allsource.selection.config import SelectionConfig
    from allsource.selection.policy import LiveSelector
    from allsource.selection.select import select_sensors
    from allsource.sim.scenario import load_scenario, simulate
    sc = load_scenario("demo")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": 25.0})})
    sim = simulate(sc, ["imu", "gps", "baro"])
    reg = SensorRegistry(discover=False)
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
