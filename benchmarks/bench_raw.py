"""The overhead anchor: the demo's graph built by a minimal hand-written GTSAM
loop, with the same backend and the same per-update readout.

What the estimator adds around GTSAM (the input gate, the state graph, the
factor book, plugin dispatch) is its CPU over this loop's, both run in one
process. The loop is what a user would write for this one rig and nothing
else: in-order readings without latency, a state at every distinct time of
validity of a GPS, compass or odometer reading (1 Hz: no fillers are needed),
a CombinedImuFactor preintegrated from the raw samples (zero-order hold, at
the prior bias) once the samples reach the next state, GPSFactorArm, the
barometer's readings on the nearest state within half a second, once the
update's time is half a second past them, their height bridged by the
state's vertical velocity (a BarometricFactor on a bias block per state, the
blocks chained), the yaw and speed CustomFactors, `gtsam.IncrementalFixedLagSmoother` with the
estimator's lag and relinearization settings, and at every update the newest
pose, velocity and position covariance.
"""

from __future__ import annotations

import bisect
import math
import time

import gtsam
import numpy as np

from allsource.core.backend import isam2_params
from allsource.core.state_graph import relinearize_thresholds
from allsource.factors.heading import yaw_factor
from allsource.factors.speed import speed_factor
from allsource.sensors.imu import ImuNoiseParams, bias_variable, preintegration_params


def X(i):
    return gtsam.symbol("x", i)


def V(i):
    return gtsam.symbol("v", i)


def B(i):
    return gtsam.symbol("b", i)


def H(i):
    return gtsam.symbol("h", i)


def raw_demo_run(rig, measurements) -> dict:
    """Run the demo's readings (IMU, gps and any of baro, compass, odom; in
    arrival order, no latency) through the hand-written loop."""
    cfg = rig.estimator.resolved("fixed_lag")
    sc = {s.id: s for s in rig.sensors}
    imu_noise = ImuNoiseParams.model_validate(sc["imu"].noise)
    params = preintegration_params(imu_noise)
    bias0 = gtsam.imuBias.ConstantBias()
    # the rig's sensors among the demo's: IMU + GPS and any of the others
    n = {k: sc[k].noise for k in ("gps", "baro", "compass", "odom") if k in sc}
    gps_arm = np.asarray(sc["gps"].extrinsic.translation, float)
    gps_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([n["gps"]["sigma_h"]] * 2 + [n["gps"]["sigma_v"]]))
    baro_noise = "baro" in n and gtsam.noiseModel.Isotropic.Sigma(1, n["baro"]["sigma_m"])
    yaw_noise = "compass" in n and gtsam.noiseModel.Isotropic.Sigma(1, math.radians(n["compass"]["sigma_deg"]))
    speed_noise = "odom" in n and gtsam.noiseModel.Isotropic.Sigma(1, n["odom"]["sigma_mps"])
    conv = gtsam.BarometricFactor(0, 1, 101.325, gtsam.noiseModel.Unit.Create(1))
    alt0 = rig.origin.alt_m if rig.origin is not None else 0.0

    smoother = gtsam.IncrementalFixedLagSmoother(cfg.lag_s, isam2_params(
        cfg, relinearize_thresholds(cfg, (bias_variable(imu_noise),)), True))
    ini = rig.initial
    r = np.radians(ini.rpy_deg)
    pose0 = gtsam.Pose3(gtsam.Rot3.Ypr(r[2], r[1], r[0]), np.asarray(ini.position, float))
    graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
    graph.add(gtsam.PriorFactorPose3(X(0), pose0, gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[np.full(3, math.radians(ini.rotation_sigma_deg)), np.full(3, ini.position_sigma_m)])))
    graph.add(gtsam.PriorFactorVector(V(0), np.asarray(ini.velocity, float),
                                      gtsam.noiseModel.Isotropic.Sigma(3, ini.velocity_sigma_mps)))
    graph.add(gtsam.PriorFactorConstantBias(B(0), bias0, gtsam.noiseModel.Diagonal.Sigmas(
        np.r_[np.full(3, ini.accel_bias_sigma), np.full(3, ini.gyro_bias_sigma)])))
    values.insert(X(0), pose0)
    values.insert(V(0), np.asarray(ini.velocity, float))
    values.insert(B(0), bias0)
    stamps.update({X(0): ini.t, V(0): ini.t, B(0): ini.t})

    times = [ini.t]                     # state times, index = state number
    guess = {0: (pose0, np.asarray(ini.velocity, float), bias0)}
    readings: dict[int, list] = {}      # state -> its non-IMU readings, until its segment is built
    imu_t, imu_v = [], []
    built = 0                           # last state whose incoming segment exists
    last_baro = None                    # (time, key) of the newest barometer bias block
    baro_blocks: dict[int, int] = {}    # state -> its barometer bias block
    baro_wait: list = []                # barometer readings not attached yet
    n_h = 0
    cpu, sols = [], []
    next_tick = ini.t + 1.0 / cfg.output_rate_hz

    def integrate(ta, tb):
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias0)
        t = imu_t
        k = max(bisect.bisect_right(t, ta) - 1, 0)
        while k < len(t) and t[k] < tb:
            start, end = max(t[k], ta), (min(t[k + 1], tb) if k + 1 < len(t) else tb)
            if end - start > 1e-9:
                pim.integrateMeasurement(imu_v[k][:3], imu_v[k][3:], end - start)
            k += 1
        return pim

    def sensor_factors(i, m):
        if m.sensor_id == "gps":
            graph.add(gtsam.GPSFactorArm(X(i), m.value, gps_arm, gps_noise))
        elif m.sensor_id == "compass":
            graph.add(yaw_factor(X(i), float(m.value[0]), yaw_noise))
        elif m.sensor_id == "odom":
            graph.add(speed_factor(X(i), V(i), float(m.value[0]), speed_noise))

    def baro_factor(i, m, vz):
        nonlocal last_baro, n_h
        t = times[i]
        kb = baro_blocks.get(i)
        if kb is None:
            n_h += 1
            kb = baro_blocks[i] = H(n_h)
            values.insert(kb, 0.0)
            stamps[kb] = t
            if last_baro is None:
                graph.add(gtsam.PriorFactorDouble(kb, 0.0, gtsam.noiseModel.Isotropic.Sigma(
                    1, n["baro"]["bias_prior_m"])))
            else:
                graph.add(gtsam.BetweenFactorDouble(last_baro[1], kb, 0.0, gtsam.noiseModel.Isotropic.Sigma(
                    1, n["baro"]["bias_rw"] * math.sqrt(max(t - last_baro[0], 1e-6)))))
            last_baro = (t, kb)
        h = conv.heightOut(m.value[0] / 1000.0) - alt0 - vz * (m.t_valid - t)
        graph.add(gtsam.BarometricFactor(X(i), kb, conv.baroOut(h), baro_noise))

    def tick(T):
        nonlocal built, graph, values, stamps
        c0 = time.thread_time()
        while built + 1 < len(times) and imu_t and imu_t[-1] >= times[built + 1]:
            a, b = built, built + 1
            pim = integrate(times[a], times[b])
            graph.add(gtsam.CombinedImuFactor(X(a), V(a), X(b), V(b), B(a), B(b), pim))
            pose, vel, bias = guess[a]
            nav = pim.predict(gtsam.NavState(pose, vel), bias)
            guess[b] = (nav.pose(), np.asarray(nav.velocity()), bias)
            values.insert(X(b), guess[b][0])
            values.insert(V(b), guess[b][1])
            values.insert(B(b), bias)
            stamps.update({X(b): times[b], V(b): times[b], B(b): times[b]})
            for m in readings.pop(b, []):
                sensor_factors(b, m)
            built = b
        while baro_wait and baro_wait[0].t_valid + 0.5 <= T:
            m = baro_wait.pop(0)
            j = bisect.bisect_left(times, m.t_valid, hi=built + 1)
            i = min((k for k in (j - 1, j) if 0 <= k <= built), key=lambda k: abs(times[k] - m.t_valid))
            vel = guess[i][1] if i in guess else smoother.calculateEstimateVector(V(i))
            baro_factor(i, m, float(vel[2]))
        smoother.update(graph, values, stamps)
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
        isam = smoother.getISAM2()
        pose = isam.calculateEstimatePose3(X(built))
        vel = isam.calculateEstimateVector(V(built))
        guess[built] = (pose, vel, isam.calculateEstimateConstantBias(B(built)))
        for k in [k for k in guess if k < built]:
            del guess[k]
        R = pose.rotation().matrix()
        cov = R @ isam.marginalCovariance(X(built))[3:, 3:] @ R.T
        cpu.append(time.thread_time() - c0)
        sols.append((times[built], pose, vel, cov))

    c_start = time.thread_time()
    for m in measurements:
        while next_tick < m.t_arrival:
            tick(next_tick)
            next_tick += 1.0 / cfg.output_rate_hz
        if m.sensor_id == "imu":
            imu_t.append(m.t_valid)
            imu_v.append(np.asarray(m.value, float))
        elif m.sensor_id == "baro":
            baro_wait.append(m)
        else:
            if abs(m.t_valid - times[-1]) > cfg.state_merge_s:
                times.append(m.t_valid)
            readings.setdefault(len(times) - 1, []).append(m)
    return {"cpu": np.array(cpu), "cpu_s": time.thread_time() - c_start, "solutions": sols, "smoother": smoother}


def machine_anchor(states: int = 600, lag_s: float = 10.0) -> dict:
    """A fixed raw-GTSAM workload that says how fast this machine is right now
    (issue 16's anchor): IMU + GPS at 1 Hz on a straight drive, 100 Hz
    preintegration, IncrementalFixedLagSmoother with a 10 s lag, and at every
    update the newest pose and its covariance. Absolute figures of a run are
    read against its per-update CPU, taken in the same process."""
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    params.setAccelerometerCovariance(np.eye(3) * 1e-4)
    params.setGyroscopeCovariance(np.eye(3) * 1e-6)
    params.setIntegrationCovariance(np.eye(3) * 1e-8)
    params.setBiasAccCovariance(np.eye(3) * 1e-6)
    params.setBiasOmegaCovariance(np.eye(3) * 1e-8)
    bias0 = gtsam.imuBias.ConstantBias()
    isam = gtsam.ISAM2Params()
    isam.relinearizeSkip = 1
    smoother = gtsam.IncrementalFixedLagSmoother(lag_s, isam)
    speed, acc, omega = 10.0, np.array([0.0, 0.0, 9.81]), np.zeros(3)
    gps = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    rng = np.random.default_rng(0)
    graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    graph.add(gtsam.PriorFactorVector(V(0), np.array([speed, 0, 0]), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    graph.add(gtsam.PriorFactorConstantBias(B(0), bias0, gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
    values.insert(X(0), gtsam.Pose3())
    values.insert(V(0), np.array([speed, 0, 0]))
    values.insert(B(0), bias0)
    stamps.update({X(0): 0.0, V(0): 0.0, B(0): 0.0})
    cpu = []
    for i in range(1, states + 1):
        c0 = time.thread_time()
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias0)
        for _ in range(100):
            pim.integrateMeasurement(acc, omega, 0.01)
        graph.add(gtsam.CombinedImuFactor(X(i - 1), V(i - 1), X(i), V(i), B(i - 1), B(i), pim))
        graph.add(gtsam.GPSFactor(X(i), np.array([speed * i, 0, 0]) + rng.normal(0, 1, 3), gps))
        values.insert(X(i), gtsam.Pose3(gtsam.Rot3(), np.array([speed * i, 0, 0])))
        values.insert(V(i), np.array([speed, 0, 0]))
        values.insert(B(i), bias0)
        stamps.update({X(i): float(i), V(i): float(i), B(i): float(i)})
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for k, t in stamps.items():
            ts.insert((k, t))
        smoother.update(graph, values, ts)
        smoother.calculateEstimate().atPose3(X(i))
        smoother.getISAM2().marginalCovariance(X(i))
        cpu.append(time.thread_time() - c0)
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
    x = 1e3 * np.asarray(cpu[states // 10:])
    return {"states": states, "lag_s": lag_s, "update_cpu_p50_ms": float(np.median(x)),
            "update_cpu_p99_ms": float(np.percentile(x, 99))}
