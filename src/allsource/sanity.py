"""Checks of a recorded stream against its rig before a run: the mistakes that
otherwise run to the end with exit 0 and a wrong trajectory.

Each finding names the likely mistake: a wrong time base (Unix or millisecond
times), a sensor whose measured rate is not its `rate_hz`, an IMU in g, in
deg/s or in z-down axes, GPS fixes given as latitude/longitude instead of ENU
metres. Errors mean the run would be wrong; warnings that it may be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .measurement import Measurement
from .rig import Rig

WINDOW_S = 10.0   # the stretch at the start of the log that is looked at


@dataclass(frozen=True)
class Finding:
    level: str        # "error" or "warning"
    sensor: str       # sensor id, or "" for the whole log
    message: str

    def __str__(self) -> str:
        return f"{self.level}: {self.sensor + ': ' if self.sensor else ''}{self.message}"


def check_stream(rig: Rig, measurements: list[Measurement]) -> list[Finding]:
    """Findings on the first WINDOW_S seconds of the log (in arrival order)."""
    if not measurements:
        return []
    out: list[Finding] = []
    t0 = min(m.t_valid for m in measurements[:1000])
    dt0 = t0 - rig.initial.t
    if t0 > 1e8 and abs(dt0) > rig.estimator.max_clock_jump_s:   # Unix times against a rig that starts at 0
        out.append(Finding("error", "", f"the first reading is at t={t0:.6g} s: Unix times? Times are seconds "
                           f"on the rig's clock (initial.t = {rig.initial.t:g} s)"))
        return out
    if abs(dt0) > rig.estimator.max_clock_jump_s:
        out.append(Finding("error", "", f"the first reading is {dt0:.6g} s from the rig's initial.t "
                           f"({rig.initial.t:g} s): set initial.t to the log's start"))
    by: dict[str, list[Measurement]] = {}
    for m in measurements:
        if m.t_valid > t0 + WINDOW_S * 1000:   # generous: a millisecond clock spans 1000x more
            break
        by.setdefault(m.sensor_id, []).append(m)
    cfgs = {s.id: s for s in rig.sensors}
    unknown = [sid for sid in by if sid not in cfgs]
    if len(unknown) == 1:
        out.append(Finding("warning", str(unknown[0]), "not a sensor of the rig: its readings will be rejected"))
    elif unknown:   # one finding, however many junk ids there are
        out.append(Finding("warning", "", f"{len(unknown)} sensor ids not in the rig "
                           f"({', '.join(map(str, unknown[:5]))}{', ...' if len(unknown) > 5 else ''}): "
                           "their readings will be rejected"))
    for sid, ms in by.items():
        cfg = cfgs.get(sid)
        if cfg is None:
            continue
        out += _rate(sid, cfg.rate_hz, [m.t_valid for m in ms])
        check = _BY_TYPE.get(cfg.type)
        if check is not None:
            first = [m for m in ms if m.t_valid <= ms[0].t_valid + WINDOW_S]
            out += check(rig, cfg, first)
    return out


def _rate(sid: str, rate_hz: float, ts) -> list[Finding]:
    ts = np.sort(np.asarray(ts, float))
    if ts.size < 5:
        return []
    dt = float(np.median(np.diff(ts)))
    if dt <= 0:
        return []
    measured = 1.0 / dt
    ratio = rate_hz / measured
    if 300 < ratio < 3000:
        return [Finding("error", sid, f"readings {dt:.4g} s apart where rate_hz {rate_hz:g} says "
                        f"{1 / rate_hz:.4g} s: timestamps in milliseconds?")]
    if 3e5 < ratio < 3e6:
        return [Finding("error", sid, f"readings {dt:.4g} s apart where rate_hz {rate_hz:g} says "
                        f"{1 / rate_hz:.4g} s: timestamps in microseconds?")]
    if ratio > 3 or ratio < 1 / 3:
        return [Finding("warning", sid, f"measured rate {measured:.3g} Hz, rate_hz says {rate_hz:g}")]
    return []


def _imu(rig: Rig, cfg, ms) -> list[Finding]:
    v = np.array([m.value for m in ms if np.size(m.value) == 6], float)
    ts = np.array([m.t_valid for m in ms if np.size(m.value) == 6], float)
    if len(v) < 10:
        return []
    first = v[ts <= ts[0] + 1.0]
    f = first[:, :3].mean(axis=0)
    g = float(cfg.noise.get("gravity", 9.81))
    R_bs = cfg.extrinsic.pose3().rotation().matrix()
    R_nb = Rotation.from_euler("xyz", rig.initial.rpy_deg, degrees=True).as_matrix()
    f_nav = R_nb @ R_bs @ f
    out = []
    norm = float(np.linalg.norm(f))
    if abs(norm - 1.0) < 0.3:
        out.append(Finding("error", cfg.id, f"mean specific force {norm:.3g} over the first second: "
                           "accelerometer in g? It must be m/s^2"))
    elif abs(norm - g) > 0.3 * g:
        out.append(Finding("warning", cfg.id, f"mean specific force {norm:.3g} m/s^2 over the first second, "
                           f"not about g = {g:g}"))
    elif f_nav[2] < -0.7 * g:
        out.append(Finding("error", cfg.id, f"gravity reads {f_nav[2]:.3g} m/s^2 on the up axis: IMU axes z down "
                           "(FRD/NED)? The body frame is x forward, y left, z up: give the IMU's rotation "
                           "as its extrinsic"))
    elif f_nav[2] < 0.7 * g:
        out.append(Finding("warning", cfg.id, f"gravity reads {f_nav[2]:.3g} m/s^2 on the up axis, not about "
                           f"{g:g}: a wrong extrinsic rotation or initial roll/pitch?"))
    # at rest the gyro shows its noise: in deg/s it is 57 times what the rig says
    still = first[np.linalg.norm(first[:, :3] - f, axis=1) < 0.5] if len(first) else first
    nd = float(cfg.noise.get("gyro_noise_density", 1e-4))
    if len(still) > 20 and nd > 0:
        expect = nd * math.sqrt(cfg.rate_hz)
        got = float(np.std(still[:, 3:], axis=0).mean())
        if 20 < got / expect < 200:
            out.append(Finding("warning", cfg.id, f"gyro noise at rest {got:.3g} rad/s, {got / expect:.0f} times "
                               f"what gyro_noise_density says: gyro in deg/s?"))
    w = float(np.abs(v[:, 3:]).max())
    if w > 20.0:
        out.append(Finding("warning", cfg.id, f"angular rate up to {w:.3g} rad/s in the first seconds: gyro in "
                           "deg/s?"))
    return out


def _gps(rig: Rig, cfg, ms) -> list[Finding]:
    if rig.origin is None or not ms or (cfg.params or {}).get("frame") == "geodetic":
        return []
    v = np.array([m.value for m in ms if np.size(m.value) == 3], float)
    if not len(v):
        return []
    o = rig.origin
    near = (np.abs(v[:, 0] - o.lat_deg) < 1.0) & (np.abs(v[:, 1] - o.lon_deg) < 1.0)
    if near.all():
        return [Finding("error", cfg.id, f"fixes like ({v[0, 0]:.5g}, {v[0, 1]:.5g}, {v[0, 2]:.4g}) next to the "
                        f"rig origin's latitude/longitude ({o.lat_deg:g}, {o.lon_deg:g}): geodetic values given "
                        "as ENU metres? Set the sensor's params: {frame: geodetic}")]
    return []


_BY_TYPE = {"imu": _imu, "gps": _gps}
