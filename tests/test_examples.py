"""The examples in examples/ run as written."""

import importlib.util
from pathlib import Path

import numpy as np


def test_own_robot_example(tmp_path):
    path = Path(__file__).parent.parent / "examples" / "own_robot.py"
    spec = importlib.util.spec_from_file_location("own_robot", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    r = mod.main(tmp_path)
    assert r["solutions"] >= 30 and not r["rejections"]   # one a second, and the last at finish()
    assert np.linalg.norm(r["final_position_m"]) < 1.0       # standing at the origin, 1 m GPS noise
    assert (tmp_path / "online.tum").exists() and (tmp_path / "solutions.csv").exists()
