"""Plug and play while the estimator runs: sensors unplugged, plugged back in and
added for the first time, with a prediction at IMU rate between the 1 Hz updates.

    python examples/plug_and_play.py

The demo's car (IMU, GPS, barometer, compass, odometer) drives for 240 s; its GPS
is unplugged from 80 to 160 s and the odometer comes in only at 120 s (declared
`enabled: false` in the rig, so the states made before it needed nothing from it).
Readings of a sensor that is not plugged in are counted as rejected, never fused.
"""

from __future__ import annotations

import numpy as np

from allsource.estimator import Estimator
from allsource.evaluation.metrics import Reference
from allsource.sim.scenario import load_scenario, simulate


def main(duration_s: float = 240.0) -> dict:
    sc = load_scenario("demo")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": duration_s})})
    sim = simulate(sc)
    rig = sim.rig.model_copy(update={"sensors": [s.model_copy(update={"enabled": s.id != "odom"})
                                                 for s in sim.rig.sensors]})
    est = Estimator(rig)
    gps = next(s for s in rig.sensors if s.id == "gps")
    events = {80.0: ("unplug", "gps"), 120.0: ("plug in", "odom"), 160.0: ("plug in", "gps")}
    predictions = []
    for m in sim.measurements:   # in arrival order, as a live robot would deliver them
        for t in [t for t in events if t <= m.t_arrival]:
            what, sid = events.pop(t)
            if what == "unplug":
                est.remove_sensor(sid)
            else:
                est.add_sensor(gps if sid == "gps" else next(s for s in rig.sensors if s.id == sid))
            print(f"{t:6.1f} s  {what} {sid}")
        est.process(m)
        if m.sensor_id == "imu" and est.solutions and int(m.t_valid * 100) % 25 == 0:
            predictions.append((m.t_valid, est.predict(m.t_valid)))   # 4 Hz here; any rate works
    est.finish()
    ref = Reference.from_truth(sim.truth)
    sols = [s for s in est.solutions if s is not None]
    t = np.array([s.t for s in sols])
    err = np.linalg.norm(np.array([s.pose.translation() for s in sols]) - ref.position(t), axis=1)

    def rms(lo, hi):
        sel = (t >= lo) & (t < hi)
        return float(np.sqrt(np.mean(err[sel] ** 2)))
    phases = {"with GPS (10-80 s)": rms(10, 80), "GPS unplugged (100-160 s)": rms(100, 160),
              "GPS back (180-240 s)": rms(180, duration_s + 1)}
    for k, v in phases.items():
        print(f"online RMS {k}: {v:.2f} m")
    pt = np.array([p[0] for p in predictions])
    pe = np.linalg.norm(np.array([p[1].pose.translation() for p in predictions]) - ref.position(pt), axis=1)
    print(f"{len(predictions)} predictions between updates, RMS {np.sqrt(np.mean(pe ** 2)):.2f} m")
    print("rejected:", dict(est.rejections))
    return {"phases": phases, "predictions": len(predictions),
            "prediction_rms_m": float(np.sqrt(np.mean(pe ** 2))), "rejections": dict(est.rejections)}


if __name__ == "__main__":
    main()
