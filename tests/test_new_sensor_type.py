"""A new sensor type is one module: its plugin, simulator model and rig-template
entry, found through an `allsource.sensors` entry point of its own distribution
(a *.dist-info on the path, as `pip install` makes it). `allsource simulate`,
`run` and `bench` drive it, each in a fresh process, with no edit to allsource."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
import sys
import textwrap

import numpy as np
import pytest

MODULE = textwrap.dedent('''
    """Velocity in the navigation frame (a GNSS receiver's Doppler velocity).
    Value: [ve, vn, vu], m/s. GTSAM's PriorFactorVector on the state's velocity."""
    import gtsam
    import numpy as np
    from pydantic import Field

    from allsource.api import NoiseParams, SensorInfo, SensorPlugin
    from allsource.sim_api import emit, sample_times


    class VelocityNoise(NoiseParams):
        sigma_mps: float = Field(0.05, gt=0, description="velocity noise per axis, m/s")


    class NavVelocitySensor(SensorPlugin):
        type_name = "nav_velocity"
        info = SensorInfo("unary", "global", ("velocity",), 3)
        Noise = VelocityNoise
        value_size = 3
        template_rate_hz = 5.0

        def factors(self, m, ctx):
            s = ctx.state(m.t_valid)
            sigma = [self.noise.sigma_mps] * 3
            return [gtsam.PriorFactorVector(s.vel, np.asarray(m.value, float), self.noise_model(sigma, m))]

        @classmethod
        def simulate(cls, truth, cfg, sim, rig, rng):
            n = cls.validate_noise(cfg.noise)
            t = sample_times(truth, cfg, sim)
            return emit(cfg, sim, rng, t, [truth.at(ti)[2] + rng.normal(0, n.sigma_mps, 3) for ti in t])
''')

# the demo's car, IMU, barometer and compass, and no position fix: without the new
# sensor only the IMU carries the velocity
SCENARIO = textwrap.dedent('''
    name: velocity
    seed: 3
    route: {duration_s: 60, block_m: 180, cruise_mps: 11, stop_probability: 0.4}
    origin: {lat_deg: 40.3487, lon_deg: -74.6590, alt_m: 30.0}
    estimator: {output_rate_hz: 1.0, state_interval_s: 1.0}
    initial: {position_sigma_m: 0.5, rotation_sigma_deg: 0.1, velocity_sigma_mps: 0.05,
              accel_bias_sigma: 0.02, gyro_bias_sigma: 5.0e-5}
    sensors:
      - id: imu
        type: imu
        rate_hz: 100
        noise: {accel_noise_density: 0.005, gyro_noise_density: 1.0e-4, accel_bias_rw: 1.0e-4,
                gyro_bias_rw: 1.0e-6}
      - {id: baro, type: barometer, rate_hz: 5, noise: {sigma_m: 0.5, bias_prior_m: 5.0, bias_rw: 0.02}}
      - {id: compass, type: compass, rate_hz: 1, noise: {sigma_deg: 3.0}}
      - {id: vel, type: nav_velocity, rate_hz: 5, noise: {sigma_mps: 0.05}}
''')
WITHOUT = "imu,baro,compass"


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory):
    """A folder holding the module and the distribution metadata naming it."""
    root = tmp_path_factory.mktemp("plugin")
    (root / "nav_velocity_sensor.py").write_text(MODULE)
    dist = root / "nav_velocity_sensor-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: nav-velocity-sensor\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(
        "[allsource.sensors]\nnav_velocity = nav_velocity_sensor:NavVelocitySensor\n")
    (root / "velocity.yaml").write_text(SCENARIO)
    return root


CHECKOUT = Path(__file__).resolve().parents[1]   # `bench` runs the checkout's benchmarks/


def _allsource(plugin_path, *args) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(plugin_path), *filter(None, [env.get("PYTHONPATH")])])
    cwd = CHECKOUT if args[0] == "bench" else plugin_path   # its paths are absolute
    r = subprocess.run([sys.executable, "-m", "allsource.cli", *map(str, args)], env=env, cwd=cwd,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def _velocity_rms(run_dir, truth_tum) -> float:
    """RMS of the online velocity error (m/s) against the truth's velocity,
    by central differences of its 100 Hz positions."""
    truth = np.loadtxt(truth_tum, comments="#", ndmin=2)   # TUM: t x y z qx qy qz qw
    tt, pt = truth[:, 0], truth[:, 1:4]
    vt = np.gradient(pt, tt, axis=0)
    sols = np.genfromtxt(run_dir / "solutions.csv", delimiter=",", names=True)
    t, v = sols["t"], np.column_stack([sols[k] for k in ("vx", "vy", "vz")])
    err = v - np.column_stack([np.interp(t, tt, vt[:, i]) for i in range(3)])
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))


@pytest.mark.slow
def test_a_type_from_its_own_module_runs_through_simulate_run_and_bench(plugin_path):
    from allsource.measurement import read_log
    p = plugin_path
    tpl = _allsource(p, "rig", "template", "imu,nav_velocity").stdout
    assert "type: nav_velocity" in tpl and "rate_hz: 5.0" in tpl and "sigma_mps: 0.05" in tpl

    _allsource(p, "simulate", p / "velocity.yaml", "--out", p / "sim")
    _allsource(p, "simulate", p / "velocity.yaml", "--sensors", WITHOUT, "--out", p / "sim_without")
    vel = [m for m in read_log(p / "sim" / "measurements.parquet") if m.sensor_id == "vel"]
    assert len(vel) == 301 and all(m.value.shape == (3,) for m in vel)   # 60 s at 5 Hz
    # the simulator seeds each sensor by its id: the others' readings do not change
    others = [m for m in read_log(p / "sim" / "measurements.parquet") if m.sensor_id != "vel"]
    alone = read_log(p / "sim_without" / "measurements.parquet")
    assert len(others) == len(alone) and all(np.array_equal(a.value, b.value) for a, b in zip(others, alone))

    _allsource(p, "run", p / "sim" / "rig.yaml", p / "sim" / "measurements.parquet", "--out", p / "run")
    _allsource(p, "run", p / "sim_without" / "rig.yaml", p / "sim_without" / "measurements.parquet",
               "--out", p / "run_without")
    rec = json.loads((p / "run" / "run.json").read_text())
    assert rec["per_sensor"]["vel"] == {"received": 301, "rejected": {}}
    with_v = _velocity_rms(p / "run", p / "sim" / "truth.tum")
    without_v = _velocity_rms(p / "run_without", p / "sim_without" / "truth.tum")
    # measured: 0.025 m/s with it, 1.11 m/s without
    assert with_v < 0.05 and with_v < 0.1 * without_v, (with_v, without_v)

    _allsource(p, "bench", "--scenario", p / "velocity.yaml", "--duration", 30, "--smoother", "fixed",
               "--no-delayed", "--out", p / "bench.json")
    _allsource(p, "bench", "--scenario", p / "velocity.yaml", "--duration", 30, "--smoother", "fixed",
               "--sensors", WITHOUT, "--no-delayed", "--out", p / "bench_without.json")
    bench = json.loads((p / "bench.json").read_text())
    without = json.loads((p / "bench_without.json").read_text())
    assert "vel" in bench["sensors"] and "vel" not in without["sensors"]
    run, run_without = bench["runs"]["fixed_lag"], without["runs"]["fixed_lag"]
    assert run["rejections"] == 0 and run["failed_updates"] == 0
    # the position it integrates: measured 0.47 m online RMS with it, 4.50 m without
    assert run["online_rms_m"] < 0.3 * run_without["online_rms_m"], (run["online_rms_m"], run_without["online_rms_m"])
