"""docs/quickstart.md works as written: every command of its bash blocks runs,
in order, in an empty folder, with the files of its `yaml file=...` blocks
written where they appear; then the results are checked against the truth.
Nothing comes from the checkout: the commands are the installed package's (CI
installs it as the README says, `pip install .` from the clone), the example's
files come from `allsource example`, the bags from the data folder by name.
The ROS bag part (one test per bag) needs the real data folder's rosbags/."""

import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from allsource.cli import app
from allsource.evaluation.align import ate
from allsource.evaluation.metrics import Reference, error_stats
from allsource.trajectory_io import read_solutions, read_tum

ROOT = Path(__file__).parent.parent
DOC = ROOT / "docs" / "quickstart.md"
BLOCK = re.compile(r"```(\w+)([^\n]*)\n(.*?)```", re.S)


def _steps(text: str):
    """(kind, arg, body) of each block: ('run', command) or ('file', path, content)."""
    for lang, info, body in BLOCK.findall(text):
        if lang == "bash":
            for line in body.splitlines():
                cmd = line.split("#")[0].strip()
                if cmd and not cmd.startswith("python3 -m pip"):
                    yield "run", cmd, None
        elif "file=" in info:
            yield "file", info.split("file=")[1].strip(), body


def _run_part(text: str, cwd: Path, keep=lambda arg: True) -> list[str]:
    outputs = []
    for kind, arg, body in _steps(text):
        if not keep(arg):
            continue
        if kind == "file":
            (cwd / arg).write_text(body)
            continue
        words = shlex.split(arg)
        if words[0] == "allsource":
            r = CliRunner().invoke(app, words[1:])
            assert r.exit_code == 0, f"{arg}\n{r.output}"
            outputs.append(r.output)
        else:
            raise AssertionError(f"docs/quickstart.md runs a command the test does not know: {arg}")
    return outputs


def _parts():
    text = DOC.read_text()
    own, bag = text.split("## 4.")
    return own, bag


@pytest.fixture(scope="module")
def own_robot(tmp_path_factory):
    d = tmp_path_factory.mktemp("quickstart")
    assert list(d.iterdir()) == []
    import os
    old = os.getcwd()
    os.chdir(d)
    try:
        _run_part(_parts()[0], d)
    finally:
        os.chdir(old)
    return d


def test_the_quickstart_uses_nothing_of_the_checkout():
    """Every command is `allsource ...` (no examples/ path), and the install is the README's."""
    steps = list(_steps(DOC.read_text()))
    assert all(arg.startswith("allsource ") for kind, arg, _ in steps if kind == "run")
    assert "python3 -m pip install ." in DOC.read_text() and "pip install allsource" not in DOC.read_text()
    assert "python3 -m pip install ." in (ROOT / "README.md").read_text()


@pytest.mark.slow
def test_quickstart_own_robot_from_the_template_to_the_report(own_robot):
    d = own_robot / "mine"
    t, p, R, C = read_solutions(d / "run" / "solutions.txt")
    tt, pt, Rt = read_tum(d / "truth.tum")
    st = error_stats(t, p, Reference(tt, pt, Rt), R, C)
    # 2 m GNSS sigma, IMU and wheel speed: below the fixes' own error, and honest
    assert len(t) >= 119 and st.rms_m < 1.5 and min(st.coverage_3sigma) >= 0.95, st
    assert (d / "plots" / "trajectory.png").exists() and (d / "run" / "report.html").stat().st_size > 3e6
    # the docs' figures: online 1.36 m, smoothed 0.76 m (to the printed digit)
    ts, ps, _ = read_tum(d / "run" / "estimate.tum")
    assert f"{st.rms_m:.2f}" == "1.36" and f"{error_stats(ts, ps, Reference(tt, pt, Rt)).rms_m:.2f}" == "0.76"


@pytest.mark.slow
def test_geodetic_log_equals_the_enu_log(own_robot, tmp_path):
    """The same readings with the fixes as ENU metres and the rig's GPS in its
    default (enu) frame: the same trajectory to 1e-6 m. The logger's script that
    `allsource example` wrote runs on its own."""
    r = subprocess.run([sys.executable, str(own_robot / "mine" / "quickstart_log.py"), "--out", str(tmp_path),
                        "--enu"], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rig = yaml.safe_load((own_robot / "mine" / "rig.yaml").read_text())
    gps = next(s for s in rig["sensors"] if s["id"] == "gps")
    assert gps.pop("params") == {"frame": "geodetic"}
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(rig))
    res = CliRunner().invoke(app, ["run", str(tmp_path / "rig.yaml"), str(tmp_path / "log.csv"),
                                   "--out", str(tmp_path / "run")])
    assert res.exit_code == 0, res.output
    _, pg, _ = read_tum(own_robot / "mine" / "run" / "estimate.tum")
    _, pe, _ = read_tum(tmp_path / "run" / "estimate.tum")
    assert pg.shape == pe.shape and np.abs(pg - pe).max() < 1e-6


def _ros1_step(arg: str) -> bool:
    """A step of the ROS 1 walk-through (evo's example bag) rather than the TurtleBot's."""
    return any(w in arg for w in ("ROS_example", "bag1", "map1"))


def _bag_part(shared_data, tmp_path, monkeypatch, name, keep):
    """In an empty folder: the bag named bare is read from the data folder's rosbags/."""
    monkeypatch.chdir(tmp_path)
    assert not (tmp_path / name).exists()
    _run_part(_parts()[1], tmp_path, keep)


def test_a_bag_not_found_says_where_the_example_bags_are(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("ALLSOURCE_DATA", str(tmp_path / "data"))
    r = CliRunner().invoke(app, ["bag", "info", "nav2_turtlebot.mcap"])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and "bag not found: nav2_turtlebot.mcap" in text, r.output
    assert f"the example bags are looked for in the data folder's rosbags/, {tmp_path / 'data' / 'rosbags'}" in text
    assert "set ALLSOURCE_DATA" in text


@pytest.mark.slow
@pytest.mark.needs_data("rosbags/nav2_turtlebot.mcap")
def test_quickstart_ros2_bag(shared_data, tmp_path, monkeypatch):
    _bag_part(shared_data, tmp_path, monkeypatch, "nav2_turtlebot.mcap", lambda arg: not _ros1_step(arg))
    # TurtleBot: the online solution against amcl, interpolated at each update
    t, p, R, C = read_solutions(tmp_path / "bag" / "run" / "solutions.txt")
    tt, pt, Rt = read_tum(tmp_path / "bag" / "truth.tum")
    st = error_stats(t, p, Reference(tt, pt, Rt), R, C)
    assert st.rms_m <= 0.3 and st.rot_rms_deg < 5.0, st


@pytest.mark.slow
@pytest.mark.needs_data("rosbags/ROS_example.bag")
def test_quickstart_ros1_bag_of_two_slam_estimates(shared_data, tmp_path, monkeypatch):
    _bag_part(shared_data, tmp_path, monkeypatch, "ROS_example.bag", _ros1_step)
    # evo's example bag: two SLAM estimates fused; aligned ATE no worse than the
    # worse input and within 5 % of the better (each estimate read from the bag here)
    from allsource.ros.bags import read_poses
    bag = shared_data / "rosbags" / "ROS_example.bag"
    tg, pg, _ = read_poses(bag, "groundtruth")
    inputs = [ate(*read_poses(bag, top)[:2], tg, pg, "se3", 0.1)[0].rms_m for top in ("ORB-SLAM", "S-PTAM")]
    te, pe, _ = read_tum(tmp_path / "bag1" / "run" / "estimate.tum")
    fused = ate(te, pe, tg, pg, "se3", 0.1)[0].rms_m
    assert fused <= max(inputs) and fused <= 1.05 * min(inputs), (fused, inputs)
