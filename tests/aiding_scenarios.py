"""Short programmatic scenarios for the aiding-sensor tests: the demo's IMU,
route style and initial prior, plus whatever sensors a test asks for."""

from __future__ import annotations

import numpy as np

from allsource.estimator import Estimator
from allsource.evaluation.metrics import Reference
from allsource.sim.scenario import Scenario, load_scenario, simulate


def scenario(sensors: list[dict], duration_s: float = 90.0, seed: int = 11) -> Scenario:
    demo = load_scenario("demo")
    imu = demo.sensors[0].model_dump()
    route = demo.route.model_copy(update={"duration_s": duration_s})
    return Scenario.model_validate({
        "name": "aiding-test", "seed": seed, "route": route.model_dump(),
        "origin": demo.origin.model_dump(), "estimator": demo.estimator.model_dump(),
        "initial": demo.initial.model_dump(), "sensors": [imu, *sensors]})


def run(sc, ids: list[str], measurements=None):
    """Estimate with the sensors `ids` of a Scenario (simulated here) or of a
    SimResult (simulated once by the caller); returns (estimator, errors)
    where errors holds the online solutions' position error (N,3), rotation
    error as a navigation-frame rotation vector (N,3) and velocity error (N,3)."""
    res = sc if hasattr(sc, "measurements") else simulate(sc)
    keep = set(ids)
    ms = [m for m in (res.measurements if measurements is None else measurements) if m.sensor_id in keep]
    est = Estimator(res.rig.with_sensors(ids))
    sols = [s for s in est.run(ms) if s is not None]
    ref = Reference.from_truth(res.truth)
    t = np.array([s.t for s in sols])
    p = np.array([s.pose.translation() for s in sols])
    v = np.array([s.velocity for s in sols])
    Rt = ref.rotation(t)
    from scipy.spatial.transform import Rotation
    dR = np.einsum("nij,nkj->nik", np.array([s.pose.rotation().matrix() for s in sols]), Rt)  # R_est R_true^T
    rv = Rotation.from_matrix(dR).as_rotvec()
    vt = np.array([res.truth.at(ti)[2] for ti in t])
    return est, {"t": t, "pos": p - ref.position(t), "rot": rv, "vel": v - vt, "res": res}


def rms(x) -> float:
    x = np.asarray(x)
    return float(np.sqrt(np.mean(np.sum(x ** 2, axis=1) if x.ndim == 2 else x ** 2)))


def roll_pitch_errors(errs) -> np.ndarray:
    """Tilt error: the horizontal components of the nav-frame rotation error (rad)."""
    return errs["rot"][:, :2]
