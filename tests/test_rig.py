import re

import pytest
import yaml

from allsource.rig import RigError, dump_rig, load_rig, parse_rig
from allsource.registry import default_registry

GOOD = {
    "name": "t",
    "sensors": [
        {"id": "imu", "type": "imu", "rate_hz": 100},
        {"id": "gps", "type": "gps", "rate_hz": 1, "latency_s": 0.2, "noise": {"sigma_h": 1.5},
         "robust": {"kind": "huber", "threshold": 1.345}, "extrinsic": {"translation": [0.1, 0, 1]},
         "cost": {"power_w": 2.0, "compute": 0.5}},
    ],
}


def test_good_rig_round_trip(tmp_path):
    rig = parse_rig(GOOD, registry=default_registry())
    assert rig.sensor("gps").noise == {"sigma_h": 1.5}
    assert rig.estimator.output_rate_hz == 1.0 and rig.estimator.state_interval_s == 1.0
    back = load_rig(dump_rig(rig, tmp_path / "rig.yaml"), default_registry())
    assert back == rig


@pytest.mark.parametrize("mutate, field, reason", [
    (lambda d: d["sensors"][0].update(rate_hz=-1), "sensors.0.rate_hz", "greater than 0"),
    (lambda d: d["sensors"][1].update(type="sonar"), "sensors.1.type", "unknown sensor type 'sonar'"),
    (lambda d: d["sensors"][1]["noise"].update(sigma=3), "sensors.1.noise.sigma", "unknown key 'sigma'"),
    (lambda d: d["sensors"][1]["noise"].update(sigma_h=-3), "sensors.1.noise.sigma_h", "greater than 0"),
    (lambda d: d["sensors"][1].update(id="imu"), "(top level)", "appears twice"),
    (lambda d: d["sensors"][1]["robust"].update(kind="l7"), "sensors.1.robust.kind", "Input should be"),
    (lambda d: d.update(estimator={"output_rate_hz": 0}), "estimator.output_rate_hz", "greater than 0"),
    (lambda d: d.update(colour="red"), "colour", "unknown key 'colour'"),
])
def test_invalid_rig_names_field_and_reason(mutate, field, reason):
    import copy
    d = copy.deepcopy(GOOD)
    mutate(d)
    with pytest.raises(RigError) as e:
        parse_rig(d, registry=default_registry())
    # a sensor's entry carries its id: sensors.1 (gps).noise.sigma
    plain = re.sub(r"(sensors\.\d+) \([^)]*\)", r"\1", str(e.value))
    assert field in plain and reason in str(e.value), str(e.value)


def test_malformed_yaml(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("sensors: [ {id: imu, type: imu\n")
    with pytest.raises(RigError, match="not YAML"):
        load_rig(p)
    p.write_text(yaml.safe_dump([1, 2]))
    with pytest.raises(RigError, match="mapping"):
        load_rig(p)
    with pytest.raises(RigError, match="not found"):
        load_rig(tmp_path / "nope.yaml")
