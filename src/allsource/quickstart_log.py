"""A stand-in for your own robot's logger (docs/quickstart.md): writes a CSV
measurement log of an IMU (100 Hz), a GNSS receiver giving latitude /
longitude / altitude (1 Hz) and a wheel-speed odometer (1 Hz),
and the ground truth as TUM, from a simulated 120 s drive.

`allsource example quickstart --out mine` writes its log and truth into mine/
and a copy of this script beside them, to read and rerun:

    python3 mine/quickstart_log.py --out mine [--enu]

--enu writes the fixes as east/north/up metres at the origin instead (the
same readings, for comparison). Replace this script with your own data:
times in seconds on one clock, the value layouts of docs/sensors.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pymap3d

from allsource.trajectory_io import write_tum
from allsource.measurement import Measurement, write_log
from allsource.sim.scenario import load_scenario, simulate

# where the drive starts (the demo's city grid): the robot starts there, facing east
ORIGIN = (40.3487, -74.659, 30.0)


def make(out: Path, enu: bool = False, seconds: float = 120.0) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    sc = load_scenario("demo")
    sc = sc.model_copy(update={"route": sc.route.model_copy(update={"duration_s": seconds}), "seed": 7})
    sim = simulate(sc, ["imu", "gps", "odom"])
    o = sim.rig.origin
    if (o.lat_deg, o.lon_deg, o.alt_m) != ORIGIN:
        raise SystemExit(f"the demo's origin is now {o}: update ORIGIN here and in docs/quickstart.md")
    rows = []
    for m in sim.measurements:
        sid, value = {"odom": "odometer"}.get(m.sensor_id, m.sensor_id), list(m.value)
        if sid == "gps" and not enu:
            value = list(pymap3d.enu2geodetic(*value, *ORIGIN))
        rows.append(Measurement.make(sid, m.t_valid, value, m.t_arrival))
    write_log(out / "log.csv", rows)
    write_tum(out / "truth.tum", sim.truth.t, sim.truth.p, sim.truth.R)
    return {"readings": len(rows), "t0": float(sim.truth.t[0])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("mine"))
    ap.add_argument("--enu", action="store_true", help="fixes as ENU metres instead of latitude/longitude")
    a = ap.parse_args()
    info = make(a.out, a.enu)
    print(f"wrote {a.out}/log.csv ({info['readings']} readings) and {a.out}/truth.tum; the robot starts "
          f"at t={info['t0']:g} s at the origin {ORIGIN} (lat, lon, alt), facing east")


if __name__ == "__main__":
    main()
