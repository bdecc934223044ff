"""The examples in examples/ run as written."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest


def _load(name):
    path = Path(__file__).parent.parent / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_own_robot_example(tmp_path):
    path = Path(__file__).parent.parent / "examples" / "own_robot.py"
    spec = importlib.util.spec_from_file_location("own_robot", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    r = mod.main(tmp_path)
    assert r["solutions"] >= 30 and not r["rejections"]   # one a second, and the last at finish()
    assert np.linalg.norm(r["final_position_m"]) < 1.0       # standing at the origin, 1 m GPS noise
    assert (tmp_path / "online.tum").exists() and (tmp_path / "solutions.csv").exists()


@pytest.mark.slow
def test_plug_and_play_example():
    """GPS unplugged from 80 to 160 s, the odometer plugged in at 120 s: the error
    grows without the fixes and comes back with them; every reading of an
    unplugged sensor is counted, none fused (measured 1.56 / 16.7 / 1.19 m)."""
    r = _load("plug_and_play").main()
    ph = list(r["phases"].values())
    assert ph[0] < 2.5 and ph[2] < 2.5 and ph[1] > 3 * max(ph[0], ph[2]), r["phases"]
    assert r["rejections"] == {("odom", "sensor not active"): 120, ("gps", "sensor not active"): 80}
    assert r["predictions"] >= 900          # 4 Hz over 240 s, from the first solution on


@pytest.mark.slow
@pytest.mark.needs_data("rosbags/nav2_turtlebot.mcap")
def test_ros_bag_example(shared_data, tmp_path):
    """The library walk-through gives the CLI's figure on the TurtleBot bag
    (online 0.22 m, smoothed 0.13 m against amcl)."""
    r = _load("ros_bag").main(shared_data / "rosbags" / "nav2_turtlebot.mcap", "/amcl_pose", tmp_path)
    assert set(r["sensors"]) == {"amcl_pose", "odom"} and not r["rejections"]
    assert r["online_rms_m"] <= 0.3 and r["smoothed_rms_m"] <= 0.2, r
    assert (tmp_path / "estimate.tum").exists() and (tmp_path / "map.yaml").exists()
