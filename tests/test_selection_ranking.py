"""Heuristic ranking: the paper's Scenario-1 order from static properties plus
dynamic quality, GNSS high only with its signal, rig overrides."""

import numpy as np
import pytest

from allsource.measurement import Measurement
from allsource.rig import Rig, RigError, SensorConfig
from allsource.selection.config import SelectionConfig
from allsource.selection.ranking import rank_sensors, score_sensors
from allsource.api import SensorInfo, SensorPlugin
from allsource.sensors.imu import ImuSensor
from allsource.registry import SensorRegistry


class _Cam(SensorPlugin):
    type_name = "stub_camera"
    info = SensorInfo("binary", "differential", ("relative_pose",), 5)

    @classmethod
    def selection_quality(cls, config, ms, window_s):
        # mean track length (value[0], frames) over a 20-frame reference
        return None if not ms else float(np.mean([m.value[0] for m in ms])) / 20.0


class _Lidar(SensorPlugin):
    type_name = "stub_lidar2d"
    info = SensorInfo("binary", "differential", ("x", "y", "yaw"), 3)


class _Compass(SensorPlugin):
    type_name = "stub_compass"
    info = SensorInfo("unary", "global", ("yaw",), 1)


class _Mag(SensorPlugin):
    type_name = "stub_magnetometer"
    info = SensorInfo("unary", "global", ("position",), 3)


class _MapMag(_Mag):
    type_name = "stub_map_magnetometer"

    @classmethod
    def selection_quality(cls, config, ms, window_s):
        return None if not ms else 1.0 / (ms[0].value.size // 3)   # one of K peaks is true


class _Gps(SensorPlugin):
    type_name = "stub_gps"
    info = SensorInfo("unary", "global", ("position",), 3)


def _registry():
    reg = SensorRegistry(discover=False)
    for c in (_Cam, _Lidar, _Compass, _Mag, _MapMag, _Gps):
        reg.register(c)
    reg.register(ImuSensor)
    return reg


def _readings(sid, rate, window, present=1.0, value=(0.0,)):
    n = int(rate * window)
    keep = np.arange(n) < present * n
    return [Measurement(sid, i / rate, i / rate, np.array(value, float)) for i in range(n) if keep[i]]


def _paper_rig(extra=()):
    spec = [("imu", "imu", 100), ("cam_front", "stub_camera", 4), ("cam_left", "stub_camera", 4),
            ("cam_right", "stub_camera", 4), ("lidar", "stub_lidar2d", 1), ("compass", "stub_compass", 1),
            ("mag", "stub_magnetometer", 10), *extra]
    return Rig(sensors=[SensorConfig(id=i, type=t, rate_hz=r) for i, t, r in spec])


def _paper_window(mag_present=0.3):
    W = 20.0
    return (_readings("imu", 100, W) + _readings("cam_front", 4, W, value=(30.0,))
            + _readings("cam_left", 4, W, value=(9.0,)) + _readings("cam_right", 4, W, value=(8.0,))
            + _readings("lidar", 1, W) + _readings("compass", 1, W)
            + _readings("mag", 10, W, present=mag_present))


def test_paper_scenario1_order():
    # paper V-A.1: IMU, Cam.F, Lidar2D, Cam.L, Cam.R, compass, magnetometer
    got = rank_sensors(_paper_rig(), _paper_window(), 20.0, registry=_registry())
    assert got == ["imu", "cam_front", "lidar", "cam_left", "cam_right", "compass", "mag"]
    sc = {r.id: r for r in score_sensors(_paper_rig(), _paper_window(), 20.0, registry=_registry())}
    # scores: front 5 x 1.0 (capped), lidar 3, left 5 x 0.45, right 5 x 0.4, compass 1, mag 3 x 0.3
    assert sc["cam_front"].score == pytest.approx(5.0)
    assert sc["cam_left"].score == pytest.approx(2.25)
    assert sc["mag"].signal == pytest.approx(0.3) and sc["mag"].score == pytest.approx(0.9)
    assert sc["imu"].tier == 0 and sc["mag"].tier == 2


def test_static_order_without_window():
    # no window: the magnetometer's signal is assumed present, so it counts as an
    # absolute position sensor; the rest by dof (cameras 5 > lidar 3 > compass 1)
    got = rank_sensors(_paper_rig(), registry=_registry())
    assert got[:2] == ["imu", "mag"] and set(got[2:5]) == {"cam_front", "cam_left", "cam_right"}
    assert got[5:] == ["lidar", "compass"]


def test_gnss_high_only_with_signal():
    rig = _paper_rig(extra=[("gps", "stub_gps", 1)])
    ms = _paper_window() + _readings("gps", 1, 20.0)
    assert rank_sensors(rig, ms, 20.0, registry=_registry())[:2] == ["imu", "gps"]
    ms = _paper_window() + _readings("gps", 1, 20.0, present=0.25)   # urban canyon: 5 of 20 fixes
    order = rank_sensors(rig, ms, 20.0, registry=_registry())
    assert order.index("gps") > order.index("lidar")


def test_ambiguous_absolute_sensor_with_signal_ranks_after_the_imu():
    # a map-matching magnetometer with 20 peaks a fix (quality 1/20) whose signal is
    # there: an absolute position sensor, so tier 1 right after the IMU, not last
    W = 20.0
    rig = _paper_rig()
    rig.sensors[-1] = SensorConfig(id="mag", type="stub_map_magnetometer", rate_hz=10)
    ms = [m for m in _paper_window() if m.sensor_id != "mag"] + _readings("mag", 10, W, value=np.zeros(60))
    sc = {r.id: r for r in score_sensors(rig, ms, W, registry=_registry())}
    assert sc["mag"].quality == pytest.approx(0.05) and sc["mag"].signal == pytest.approx(1.0)
    assert sc["mag"].tier == 1
    assert rank_sensors(rig, ms, W, registry=_registry()) == [
        "imu", "mag", "cam_front", "lidar", "cam_left", "cam_right", "compass"]


def test_rig_pin_overrides_heuristic():
    rig = _paper_rig()
    rig.selection["pins"] = {"mag": 2}   # the rig's selection block: magnetometer right after the IMU
    cfg = SelectionConfig.from_rig(rig)
    got = rank_sensors(rig, _paper_window(), 20.0, registry=_registry(), pins=cfg.pins)
    assert got[:3] == ["imu", "mag", "cam_front"]
    with pytest.raises(ValueError, match="pinned rank must be a positive integer"):
        rank_sensors(rig, _paper_window(), 20.0, registry=_registry(), pins={"mag": 0})
    with pytest.raises(ValueError, match="unknown sensors"):
        rank_sensors(rig, _paper_window(), 20.0, registry=_registry(), pins={"sonar": 1})
    rig.selection["max_nodes"] = "three"
    with pytest.raises(RigError, match="selection.max_nodes"):
        SelectionConfig.from_rig(rig)


def test_available_subset_and_unknown():
    got = rank_sensors(_paper_rig(), _paper_window(), 20.0, available=["compass", "imu", "lidar"],
                       registry=_registry())
    assert got == ["imu", "lidar", "compass"]
    with pytest.raises(ValueError, match="not in the rig"):
        rank_sensors(_paper_rig(), available=["imu", "sonar"], registry=_registry())
