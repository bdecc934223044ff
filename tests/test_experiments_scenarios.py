"""The paper's scenario files: sensors, rates, schedule (SCENARIOS.md), rigs
that validate, and the report helpers on a small selection."""

import numpy as np
import pytest

from benchmarks.experiments.report import draw_tree, format_regret, format_tree, tree_rows
from benchmarks.experiments.scenario1 import build_scenario1, wall_on_cores
from benchmarks.experiments.scenario2 import build_scenario2, schedule_changes
from allsource.selection.config import SelectionConfig
from allsource.selection.select import select_sensors
from allsource.registry import default_registry
from allsource.sim.scenario import load_scenario, make_rig, simulate


def test_scenario1_file():
    sc = build_scenario1()
    assert sc.route.duration_s == 420 and not sc.schedule
    rates = {s.id: (s.type, s.rate_hz) for s in sc.sensors}
    assert rates == {"imu": ("imu", 100), "cam_front": ("camera", 4), "cam_left": ("camera", 4),
                     "cam_right": ("camera", 4), "lidar2d": ("lidar2d", 1), "compass": ("compass", 1),
                     "mag": ("magnetometer", 10)}
    make_rig(sc, sc.initial, default_registry())      # every sensor type is registered and its noise validates


def test_scenario2_file_and_schedule():
    sc = build_scenario2()
    assert sc.route.duration_s == 426 and len(sc.sensors) == 11
    assert len({s.type for s in sc.sensors}) == 9
    make_rig(sc, sc.initial, default_registry())
    ch = schedule_changes(sc)
    assert ch == [(60.0, "online", "ranging"), (110.0, "offline", "delta_range"), (120.0, "online", "cam_b"),
                  (250.0, "offline", "ranging"), (250.0, "online", "cam_c"), (300.0, "offline", "mag")]
    ids = [s.id for s in sc.sensors]
    n = [sum(any(a <= t < b for a, b in sc.schedule[s]) for s in ids) for t in np.arange(0, 426, 1.0)]
    assert max(n) == 9 and n[0] == 8 and n[60] == 9 and n[110] == 8 and n[120] == 9 and n[300] == 8
    short = build_scenario2(100.0)   # a shortened run clips the schedule
    assert schedule_changes(short) == [(60.0, "online", "ranging")]


@pytest.mark.slow
def test_wall_on_cores_shares_two_cores_among_the_workers():
    # three equal candidates, three workers: each runs at 2/3 of a core
    assert wall_on_cores([1.0, 1.0, 1.0], 3) == pytest.approx(1.5)
    # 3, 2 and 1 s: all at 2/3 until the 1 s one ends (1.5 s), then 1 and 2 s left at full speed
    assert wall_on_cores([1.0, 3.0, 2.0], 3) == pytest.approx(3.5)
    # two workers, longest first: 3 s on one, 2 + 1 s on the other
    assert wall_on_cores([1.0, 3.0, 2.0], 2) == pytest.approx(3.0)
    assert wall_on_cores([1.0, 3.0, 2.0], 1) == pytest.approx(6.0)
    assert wall_on_cores([0.5], 3) == pytest.approx(0.5)
    assert wall_on_cores([], 3) == 0.0


def test_report_on_small_tree(tmp_path):
    sc = load_scenario("demo")
    sc.route.duration_s = 25.0
    res = simulate(sc)
    sel = select_sensors(res.rig, res.measurements, SelectionConfig(executor="serial"), evaluate_all=True)
    rows = tree_rows(sel)
    assert len(rows) == 11 and sum(r["max_index"] for r in rows) == 5   # one mark per level
    text = format_tree(rows)
    assert "{imu, gps}" in text and text.count("*") == 6                # 5 marks + the legend
    png = draw_tree(rows, tmp_path / "t.png")
    assert png.stat().st_size > 10_000
    reg = format_regret([{"k": 2, "chosen": ["imu", "gps"], "chosen_rms": 1.0, "best": ["imu", "gps"],
                          "best_rms": 1.0, "regret": 1.0}])
    assert "1.000" in reg
