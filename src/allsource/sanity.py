"""Checks of a recorded stream against its rig before a run: the mistakes that
otherwise run to the end with exit 0 and a wrong trajectory.

Each finding names the likely mistake: a wrong time base (Unix or millisecond
times), a sensor whose measured rate is not its `rate_hz`, an IMU in g, in
deg/s, with its gyro and accelerometer columns swapped or in z-down axes, GPS
fixes given as latitude/longitude, in km or as NED instead of ENU metres, a
compass in degrees, an odometer in km/h, a barometer in hPa or kPa, and a sensor id
the rig lacks (with the id likely meant). Errors mean the run would be wrong;
warnings that it may be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .measurement import Measurement
from .rig import Rig

WINDOW_S = 10.0   # the stretch at the start of the log that is looked at
SPEED_WINDOW_S = 60.0   # an odometer's speed is compared with the GPS fixes' over this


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
    out += _unknown_ids(rig, measurements)
    for sid, ms in by.items():
        cfg = cfgs.get(sid)
        if cfg is None:
            continue
        out += _rate(sid, cfg.rate_hz, [m.t_valid for m in ms])
        check = _BY_TYPE.get(cfg.type)
        if check is not None:
            first = [m for m in ms if m.t_valid <= ms[0].t_valid + WINDOW_S]
            out += check(rig, cfg, first)
    out += _odometer_speed(rig, cfgs, by)
    return out


MAX_NAMED = 5   # unknown ids named one by one; more are junk, told in one finding


def _unknown_ids(rig: Rig, measurements: list[Measurement]) -> list[Finding]:
    """Sensor ids of the whole log that the rig lacks: each would lose every reading, so the
    run is refused; each named with the rig's likeliest id (a typo, a renamed sensor), and
    the rig's sensors that get no readings from this log."""
    counts: dict[str, int] = {}
    for m in measurements:
        counts[m.sensor_id] = counts.get(m.sensor_id, 0) + 1
    ids = [s.id for s in rig.sensors]
    unknown = [sid for sid in counts if sid not in ids]
    if not unknown:
        return []
    silent = [sid for sid in ids if sid not in counts]
    if len(unknown) > MAX_NAMED:   # one finding, however many junk ids there are
        return [Finding("error", "", f"{len(unknown)} sensor ids not in the rig "
                        f"({', '.join(map(str, unknown[:MAX_NAMED]))}, ...): their readings would all be "
                        "rejected")]
    out = []
    for sid in unknown:
        meant = _closest(str(sid), silent) or _closest(str(sid), ids)
        hint = f" (did you mean {meant!r}?)" if meant else ""
        out.append(Finding("error", str(sid), f"not a sensor of the rig{hint}: its {counts[sid]} readings "
                           f"would all be rejected (the rig's ids: {', '.join(ids) or 'none'})"))
    if silent:
        out.append(Finding("error", "", f"the rig's {', '.join(silent)} get{'s' if len(silent) == 1 else ''} "
                           "no readings from this log"))
    return out


def _closest(word: str, choices: list[str]) -> str | None:
    import difflib
    lower = {c.lower(): c for c in choices}
    hit = difflib.get_close_matches(word.lower(), list(lower), n=1, cutoff=0.6)
    return lower[hit[0]] if hit else None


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
    w_norm = float(np.linalg.norm(first[:, 3:].mean(axis=0)))
    if norm < 0.3 * g and abs(w_norm - g) < 0.3 * g:
        return [Finding("error", cfg.id, f"mean angular rate {w_norm:.3g} and specific force {norm:.3g} over the "
                        "first second: gyro and accelerometer columns swapped? The value is [ax, ay, az, "
                        "wx, wy, wz]: m/s^2, then rad/s")]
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
            out.append(Finding("error", cfg.id, f"gyro noise at rest {got:.3g} rad/s, {got / expect:.0f} times "
                               f"what gyro_noise_density says (180/pi = 57): gyro in deg/s? It must be rad/s"))
    w = float(np.abs(v[:, 3:]).max())
    if w > 20.0:
        out.append(Finding("error", cfg.id, f"angular rate up to {w:.3g} rad/s in the first seconds: gyro in "
                           "deg/s? It must be rad/s"))
    return out


def _gps(rig: Rig, cfg, ms) -> list[Finding]:
    if not ms or (cfg.params or {}).get("frame") == "geodetic":
        return []
    v = np.array([m.value for m in ms if np.size(m.value) == 3], float)
    if not len(v):
        return []
    o = rig.origin
    if o is not None and ((np.abs(v[:, 0] - o.lat_deg) < 1.0) & (np.abs(v[:, 1] - o.lon_deg) < 1.0)).all():
        return [Finding("error", cfg.id, f"fixes like ({v[0, 0]:.5g}, {v[0, 1]:.5g}, {v[0, 2]:.4g}) next to the "
                        f"rig origin's latitude/longitude ({o.lat_deg:g}, {o.lon_deg:g}): geodetic values given "
                        "as ENU metres? Set the sensor's params: {frame: geodetic}")]
    return _gps_km(cfg, v) + _gps_ned(rig, cfg, v)


def _gps_km(cfg, v: np.ndarray) -> list[Finding]:
    """Fixes in km scatter 1000 times less than their sigma says."""
    d = np.diff(v[:, :2], axis=0)
    d = d[np.any(d != 0, axis=1)]   # a receiver that repeats its fix at a stop
    sigma = float(cfg.noise.get("sigma_h", 2.0))
    if len(d) < 5 or sigma <= 0:
        return []
    jitter = float(np.median(np.linalg.norm(np.diff(d, axis=0), axis=1)))
    # a warning, not a refusal: a smooth source fed as fixes (a SLAM estimate with the GPS
    # type's sigma) scatters as little as fixes in km do
    if 0.0 < jitter < sigma / 300:   # 0: noise-free synthetic fixes, which say nothing of their unit
        return [Finding("warning", cfg.id, f"successive fixes differ by {jitter:.3g} (median of the second "
                        f"differences) where sigma_h is {sigma:g} m: fixes in km? They must be ENU metres")]
    return []


def _gps_ned(rig: Rig, cfg, v: np.ndarray) -> list[Finding]:
    """The first 10 m driven point along the initial yaw when read as ENU, not
    when read as NED (x north, y east): the axes swapped."""
    far = np.linalg.norm(v[:, :2] - v[0, :2], axis=1) > 10.0
    if not far.any():
        return []
    d = v[int(np.argmax(far)), :2] - v[0, :2]
    yaw = math.radians(rig.initial.rpy_deg[2])

    def off(dx, dy):
        return abs(math.remainder(math.atan2(dy, dx) - yaw, 2 * math.pi))

    if off(d[0], d[1]) > math.radians(60) and off(d[1], d[0]) < math.radians(30):
        return [Finding("error", cfg.id, f"the first {np.linalg.norm(d):.0f} m driven point "
                        f"{math.degrees(math.atan2(d[1], d[0])):.0f} deg from the initial yaw "
                        f"{rig.initial.rpy_deg[2]:g} deg, and along it with x and y swapped: fixes as NED "
                        "(north, east, down)? They must be ENU (east, north, up)")]
    return []


def _compass(rig: Rig, cfg, ms) -> list[Finding]:
    v = np.array([float(m.value[0]) for m in ms if np.size(m.value) == 1])
    if not len(v):
        return []
    if float(np.abs(v).max()) > 2 * math.pi + 0.5:
        return [Finding("error", cfg.id, f"yaw up to {float(np.abs(v).max()):.4g} in the first seconds: compass in "
                        "degrees? It must be radians")]
    # a small yaw in degrees is a number in range: against the rig's initial yaw it is not
    ini = rig.initial
    if ini.yaw_sigma_deg is not None and ini.yaw_sigma_deg > 10.0:
        return []
    yaw = math.radians(ini.rpy_deg[2]) + cfg.extrinsic.pose3().rotation().yaw()
    first = float(v[0])

    def off(x):
        return abs(math.remainder(x - yaw, 2 * math.pi))

    if off(first) > math.radians(30) and off(math.radians(first)) < math.radians(10):
        return [Finding("error", cfg.id, f"first yaw {first:.4g} where the rig's initial yaw is "
                        f"{math.degrees(yaw):.4g} deg ({yaw:.3g} rad): compass in degrees? It must be radians")]
    return []


def _barometer(rig: Rig, cfg, ms) -> list[Finding]:
    v = np.array([float(m.value[0]) for m in ms if np.size(m.value) == 1])
    if not len(v):
        return []
    p = float(np.median(v))
    for lo, hi, unit in ((300.0, 1100.0, "hPa"), (30.0, 110.0, "kPa")):
        if lo < p < hi:
            return [Finding("error", cfg.id, f"pressure {p:.5g} in the first seconds: barometer in {unit}? "
                            "It must be Pa (sea level: 101325)")]
    return []


def _odometer_speed(rig: Rig, cfgs: dict, by: dict) -> list[Finding]:
    """An odometer 3.6 times faster than the GPS fixes move: km/h."""
    gps = [sid for sid in by if sid in cfgs and cfgs[sid].type == "gps"
           and (cfgs[sid].params or {}).get("frame") != "geodetic"]
    if not gps:
        return []
    fixes = sorted((m.t_valid, np.asarray(m.value, float)[:3]) for m in by[gps[0]] if np.size(m.value) == 3)
    fixes = [f for f in fixes if f[0] <= fixes[0][0] + SPEED_WINDOW_S] if fixes else []
    if not fixes:
        return []
    # fixes 5 s apart: the path between them is long against the fixes' noise
    t = np.array([f[0] for f in fixes])
    keep = np.unique(np.searchsorted(t, t[0] + np.arange(0.0, SPEED_WINDOW_S, 5.0)))
    keep = keep[keep < len(t)]
    if len(keep) < 3:
        return []
    t = t[keep]
    p = np.array([fixes[i][1] for i in keep])
    span = float(t[-1] - t[0])
    gps_speed = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) / span
    out = []
    for sid, ms in by.items():
        cfg = cfgs.get(sid)
        if cfg is None or cfg.type != "odometer":
            continue
        speed = [abs(float(m.value[0])) for m in ms if np.size(m.value) == 1 and t[0] <= m.t_valid <= t[-1]]
        if len(speed) < 3 or gps_speed < 2.0:
            continue
        ratio = float(np.mean(speed)) / gps_speed
        if 3.0 < ratio < 4.3:
            out.append(Finding("error", sid, f"mean speed {np.mean(speed):.3g} where the GPS fixes move "
                               f"{gps_speed:.3g} m/s ({ratio:.2f} times): odometer in km/h? It must be m/s"))
    return out


_BY_TYPE = {"imu": _imu, "gps": _gps, "compass": _compass, "barometer": _barometer}
