"""Raw GNSS from RINEX (observations + broadcast navigation, optional truth)
into a measurement log and a rig.

Each satellite's corrected code range becomes a `pseudorange` reading of
the sensor `pr_<system>`, its Doppler a `delta_range` reading of
`dr_<system>`. The receiver has one clock, [bias, drift], the blocks of
the reference constellation's sensor (GPS when present); every other
constellation's pseudo-range sensor names it (`params.clock`) and carries
its inter-system bias as a scalar random walk, and every Doppler sensor
observes the one drift. Each
reading carries its own variance (elevation and C/N0 weighting,
gnss/corrections.py). The per-epoch weighted least-squares fix is kept as
the floor (`wls` in Dataset.extra, written as wls.csv); the ranges its
chi-square test screens out are left out of the readings (counted in a note
and extra["screened"]; `Settings.drop_screened`): on UrbanNav 2019 the online
3D RMS goes from 8.81 to 8.00 m with them out, on 2020 from 3.23 to 3.00 m.

Times are GPS seconds of the week (the receiver's epochs). The clock priors
fit real receivers: a consumer receiver's clock runs free by milliseconds
(UrbanNav's u-blox: 3.8 ms, drifting 199 m/s), so the bias prior is 1e7 m
and the drift prior 1000 m/s (the factors are linear in the clock, so a
wide prior costs nothing). Its frequency wanders as a TCXO's does (h_-2 about
2e-20: 0.2 m/s/sqrt(s)); the simulator's default, 0.01, held UrbanNav's clock
so stiffly that its misfit went into the height: 98 m 3D RMS against 6.3 m.

The UrbanNav TST 2020 set (`urbannav_tst2`): a static u-blox receiver in
Tsim Sha Tsui, its surveyed point as truth over GPS seconds 270149-270305.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pymap3d

from ..geodesy import delta_range_value, ecef_to_nav, enu_from_ecef_rotation, pseudorange_value
from ..gnss.rinex import GPS_EPOCH, SYSTEM_NAMES, obs_time_span, read_nav, read_obs
from ..gnss.solve import Settings, solve_epoch
from ..measurement import Measurement
from ..rig import Origin, parse_rig
from .base import Dataset, GroundTruth
from .paths import shared_data_dir

# Cauchy at 1 sigma on the pseudo-ranges and Doppler: on UrbanNav TST 2019 (a drive) and 2020
# (static) it beats Gaussian, the adaptive mixture and Cauchy at 1.345 sigma on both;
# below 1 sigma the 2019 drive gains a little more and the static 2020 height loses
# (benchmarks/results: the grid of both drives)
DEFAULT_ROBUST = {"kind": "cauchy", "threshold": 1.0}
VEHICLE_TILT_SIGMA_DEG = 5.0     # the vehicle-height plane's roll / pitch: a road's slope, not a level floor
# A ground vehicle without a known road height: the vertical speed held near zero (0.3 m/s:
# a 3 % grade at 10 m/s; UrbanNav 2019's truth: RMS 0.16 m/s, 99 % under 0.54 m/s) and the up
# axis's white acceleration well below the horizontal 2 m/s^2/sqrt(Hz) (the 2019 truth's
# vertical acceleration is a quarter of each horizontal axis's, 0.11 against 0.47 m/s^2 RMS).
# On the 2019 drive the pair beats either alone and looser values; the static 2020
# receiver gains too (benchmarks/results: the grid of both drives)
GROUND_VEHICLE = {"vertical_speed_sigma_mps": 0.3, "cv_up_accel_sigma": 0.3}


def load_rinex(obs_path, nav_paths, truth_lla=None, t_range=None, settings: Settings | None = None,
               doppler: bool = True, name: str = "rinex", obs=None, mixture: dict | bool | None = None,
               signals: dict | None = None, truth_local: tuple | None = None,
               robust: dict | None = DEFAULT_ROBUST, height: tuple[float, float] | None = None,
               vehicle: dict | None = GROUND_VEHICLE, shared_clock: bool = True) -> Dataset:
    """`truth_lla`: (N, 4) [gps tow, lat, lon, height] rows, or None;
    `truth_local`: (t, (N, 3)) positions in a frame of their own instead (the
    estimate is aligned to them);
    `t_range`: (first, last) GPS tow to keep; `obs`: already read observations;
    `mixture`: the pseudo-ranges' `params.mixture` (True: the default adaptive one);
    `signals`: {system: code} instead of the default choice (gnss/rinex.py);
    `robust`: the rig's robust loss on the pseudo-ranges and Doppler (None:
    Gaussian; with `mixture` the pseudo-ranges take the mixture instead);
    `height`: (ellipsoidal height m, sigma m) a ground vehicle's antenna stays
    near: the rig's `estimator.planar` (off by default: the converter cannot
    know the road's height, and the header's approximate position can be tens
    of metres off, UrbanNav 2019's by 35 m);
    `vehicle`: the estimator settings of a ground vehicle whose road height is
    not known (None: none, for a drone or a receiver carried by hand);
    `shared_clock`: one receiver clock and an inter-system bias per other
    constellation (False: a clock per constellation, each with its own drift).
    A system with observations and navigation data that gives no range is
    named in a warning note (and in extra["dropped"]) with its count."""
    st = settings or Settings()
    if obs is None:
        obs = read_obs(obs_path, st.systems, signals,
                       tlim=None if t_range is None else _gps_window(obs_path, t_range))
    ephs, iono = read_nav(nav_paths)
    iono_coef = iono.get("GPS")
    tows = np.array([obs.tow(i) for i in range(len(obs.t))])
    keep = np.ones(len(tows), bool) if t_range is None else \
        (tows >= t_range[0] - 0.5) & (tows <= t_range[1] + 0.5)
    if not keep.any():
        raise ValueError(f"no epoch of {obs_path} in GPS seconds {t_range}")
    if truth_lla is not None:
        origin = Origin(lat_deg=float(truth_lla[0, 1]), lon_deg=float(truth_lla[0, 2]), alt_m=float(truth_lla[0, 3]))
    elif obs.approx_ecef is not None:
        lat, lon, h = pymap3d.ecef2geodetic(*obs.approx_ecef)
        origin = Origin(lat_deg=float(lat), lon_deg=float(lon), alt_m=float(h))
    else:
        origin = None
    ms, wls_t, wls_p, wls_c, systems, screened = [], [], [], [], set(), Counter()
    x = obs.approx_ecef
    for i in np.flatnonzero(keep):
        recs, fix = solve_epoch(obs, i, ephs, iono_coef, st, x)
        if fix is None:
            continue
        x = fix.ecef
        if origin is None:
            lat, lon, h = pymap3d.ecef2geodetic(*x)
            origin = Origin(lat_deg=float(lat), lon_deg=float(lon), alt_m=float(h))
        t = float(tows[i])
        wls_t.append(t)
        wls_p.append(ecef_to_nav(x, origin))
        R = enu_from_ecef_rotation(origin.lat_deg, origin.lon_deg)
        wls_c.append(R @ fix.cov @ R.T)
        for r in recs:
            systems.add(r.system)
            if st.drop_screened and r.sv in fix.excluded:
                screened[r.system] += 1
            else:
                ms.append(Measurement.make(f"pr_{r.system}", t, pseudorange_value(r.rho_m, r.sat_ecef, x, origin),
                                           covariance=[r.sigma_m ** 2]))
            if doppler and np.isfinite(r.rate_mps):
                ms.append(Measurement.make(f"dr_{r.system}", t,
                                           delta_range_value(r.rate_mps, r.sat_ecef, r.sat_vel, x, origin),
                                           covariance=[st.doppler_sigma_mps ** 2]))
    if not wls_t:
        raise ValueError(f"{obs_path}: no epoch had enough satellites for a fix")
    wls_t, wls_p, wls_c = np.array(wls_t), np.array(wls_p), np.array(wls_c)
    rate = 1.0 / max(float(np.median(np.diff(wls_t))), 1e-3) if len(wls_t) > 1 else 1.0
    clock = {"clock_bias_prior_m": 1e7, "clock_drift_prior_mps": 1000.0, "clock_drift_rw": 0.2}
    sensors = []
    ref = "G" if "G" in systems else min(systems)
    for s in sorted(systems, key=lambda k: k != ref):   # the receiver clock's sensor first
        own = s == ref or not shared_clock
        params = {} if own else {"clock": f"pr_{ref}"}
        if mixture:
            params["mixture"] = {} if mixture is True else mixture
        sensors.append({"id": f"pr_{s}", "type": "pseudorange", "rate_hz": rate,
                        "noise": {"sigma_m": st.sigma0_m, **(clock if own else {})},
                        "robust": None if mixture else robust, "params": params})
        if doppler:
            sensors.append({"id": f"dr_{s}", "type": "delta_range", "rate_hz": rate,
                            "noise": {"sigma_mps": st.doppler_sigma_mps, **clock}, "robust": robust,
                            "params": {"clock": f"pr_{ref if shared_clock else s}"}})
    sig0 = float(np.sqrt(np.max(np.linalg.eigvalsh(wls_c[0]))))
    rig = parse_rig({
        "name": name, "origin": origin.model_dump(),
        "estimator": {"output_rate_hz": min(rate, 1.0), "state_interval_s": 1.0 / rate, "max_delay_s": 30.0,
                      **(vehicle or {}),
                      **({} if height is None else {"planar": {
                          "z_m": height[0] - origin.alt_m, "z_sigma_m": height[1],
                          "tilt_sigma_deg": VEHICLE_TILT_SIGMA_DEG}})},
        "initial": {"t": float(wls_t[0]), "position": [float(v) for v in wls_p[0]],
                    "position_sigma_m": max(3 * sig0, 10.0), "rotation_sigma_deg": 5.0, "yaw_sigma_deg": 180.0,
                    "velocity_sigma_mps": 2.0},
        "sensors": sensors}, name)
    if truth_lla is not None:
        tt = truth_lla[:, 0]
        pt = np.array([ecef_to_nav(pymap3d.geodetic2ecef(*row[1:4]), origin) for row in truth_lla])
    elif truth_local is not None:
        tt, pt = truth_local
    else:
        tt, pt = wls_t, np.full_like(wls_p, np.nan)
    truth = GroundTruth(tt, pt, None, frame="antenna position in the rig's ENU frame (no orientation)"
                        if truth_local is None else "antenna position in the truth file's own frame",
                        same_frame=truth_local is None)
    used = ", ".join(SYSTEM_NAMES.get(s, s) for s in sorted(systems))
    seen = {sv[0] for j, sv in enumerate(obs.sv) if np.isfinite(obs.code[:, j]).any()}
    sig = ", ".join(f"{SYSTEM_NAMES.get(k, k)} C{v}" for k, v in sorted(obs.signals.items()) if k in seen)
    counts, dropped = _system_counts(obs, keep, ephs, Counter(m.sensor_id[3:] for m in ms
                                                              if m.sensor_id.startswith("pr_")))
    notes = [f"{len(wls_t)} epochs, systems {used}", f"signals {sig} (RINEX {obs.version:g})", counts,
             "wls: the per-epoch weighted least-squares fix"]
    if screened:
        notes.append("screened out by the fix's chi-square test (their Doppler kept): " + ", ".join(
            f"{SYSTEM_NAMES.get(k, k)} {n} ranges" for k, n in sorted(screened.items())))
    notes += [f"warning: {SYSTEM_NAMES.get(k, k)} gives no range: {why}" for k, why in dropped.items()]
    return Dataset(name, rig, ms, truth, notes=notes,
                   extra={"wls": (wls_t, wls_p), "wls_cov": wls_c, "dropped": dropped, "screened": dict(screened)})


def _system_counts(obs, keep, ephs, ranges: Counter) -> tuple[str, dict[str, str]]:
    """The note 'GPS 5120 code observations -> 2421 ranges, ...' and, for each
    system with observations and broadcast messages but no range, why."""
    tow = np.array([obs.tow(i) for i in np.flatnonzero(keep)])
    parts, dropped = [], {}
    for k in sorted(obs.in_file):
        cols = [j for j, sv in enumerate(obs.sv) if sv[0] == k]
        n_obs = int(np.isfinite(obs.code[np.ix_(keep, cols)]).sum()) if cols else 0
        n_nav = sum(len(v) for sv, v in ephs.by_sv.items() if sv[0] == k)
        if not n_obs and not n_nav:
            continue
        parts.append(f"{SYSTEM_NAMES.get(k, k)} {n_obs} code observations, {n_nav} broadcast messages "
                     f"-> {ranges.get(k, 0)} ranges")
        if ranges.get(k, 0) or not n_nav or not obs.in_file[k]:
            continue
        if k not in obs.signals:
            dropped[k] = (f"none of its signals ({', '.join('C' + c for c in obs.in_file[k])}) is one the front "
                          "end reads; name one with --signals")
        elif not n_obs:
            dropped[k] = f"no C{obs.signals[k]} code observation in the epochs read"
        elif not any(ephs.pick(obs.sv[j], t) is not None for j in cols for t in tow[::max(len(tow) // 20, 1)]):
            dropped[k] = (f"{n_obs} code observations, {n_nav} broadcast messages, none healthy and within "
                          "its validity at the epochs (a navigation file of another day?)")
        else:
            dropped[k] = f"{n_obs} code observations, all below the elevation or C/N0 mask"
    return "; ".join(parts), dropped


def _gps_window(obs_path, t_range):
    """GPS seconds of week -> datetime64 bounds in the observation file's week
    (from its TIME OF FIRST OBS header line)."""
    first, _ = obs_time_span(obs_path)
    start = GPS_EPOCH + np.timedelta64(int(first // 604800) * 604800, "s")
    return (start + np.timedelta64(int(np.floor(t_range[0] - 1)), "s"),
            start + np.timedelta64(int(np.ceil(t_range[1] + 1)), "s"))


def load_urbannav_tst(folder: str | Path | None = None, doppler: bool = True, obs=None, mixture=None,
                      robust: dict | None = None, vehicle: dict | None = None) -> Dataset:
    """Gaussian (or the mixture) unless `robust` is given, and no vertical
    constraint unless `vehicle` is: the two solutions `allsource bench --gnss`
    compares."""
    folder = Path(folder) if folder is not None else shared_data_dir() / "urbannav_tst2"
    from .gnss_truth import read_truth
    from .paths import require
    obs_path = require(folder / "2020_06_03_TST_03.obs", "UrbanNav TST observations")
    navs = [require(folder / f"hksc155c.20{k}", "UrbanNav TST navigation") for k in "nglb"]
    tr = read_truth(require(folder / "groundTruth_TST.csv", "UrbanNav TST truth"), obs_time_span(obs_path))
    return load_rinex(obs_path, navs, np.column_stack([tr.t, tr.lla]), (float(tr.t[0]), float(tr.t[-1])),
                      doppler=doppler, name="urbannav_tst2", obs=obs, mixture=mixture, robust=robust,
                      vehicle=vehicle)


__all__ = ["load_rinex", "load_urbannav_tst"]
