"""Per-epoch satellite records and the weighted least-squares fix.

For each observed satellite of an epoch: the transmit time (receive time
minus the code range over c, minus the satellite clock), the satellite's
ECEF position, velocity and clock there, its elevation and azimuth from the
receiver, the corrected range (code + c dt_sv - ionosphere - troposphere),
the range rate from the Doppler, and the range's sigma. The weighted
least-squares fix (position and one receiver clock per constellation) is the
floor every fused solution is compared with; its records also seed the
receiver position the corrections need.

The fix screens its ranges as receiver autonomous integrity monitoring does:
while the whitened residuals fail a chi-square test, the range with the largest
standardized residual leaves the fix (the converter leaves it out of the
readings too, `Settings.drop_screened`). The test takes the sigmas at half: the
elevation / C/N0 sigmas are relative weights, and a clean epoch's a-posteriori
variance factor is 0.22-0.27 on both UrbanNav drives, so at full sigma the test
almost never fires (1 epoch in 500). On UrbanNav 2019 the screened floor is
20.4 m 2D against 23.2 m, on 2020 3.17 m against 3.74 (benchmarks/results).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymap3d
from scipy.stats import chi2

from ..geodesy import sagnac_corrected
from .corrections import code_sigma_m, klobuchar_m, saastamoinen_m
from .ephemeris import C_LIGHT, Ephemerides, satellite_velocity
from .rinex import SYSTEMS, Observations


@dataclass
class SatRecord:
    sv: str
    rho_m: float            # corrected pseudorange
    sat_ecef: np.ndarray    # at transmit time, Earth-fixed frame of transmit time
    sat_vel: np.ndarray
    rate_mps: float         # pseudorange rate from the Doppler (NaN when none)
    el_rad: float
    az_rad: float
    cn0: float
    sigma_m: float
    iono_m: float
    trop_m: float

    @property
    def system(self) -> str:
        return self.sv[0]


@dataclass
class Settings:
    elevation_mask_deg: float = 15.0
    cn0_mask: float = 20.0
    sigma0_m: float = 3.0           # code sigma at zenith and cn0_ref
    cn0_ref: float = 45.0
    doppler_sigma_mps: float = 0.5
    systems: str = SYSTEMS
    screen_alpha: float = 0.01        # false-alarm rate of the fix's chi-square test (0: no screening)
    screen_sigma_ratio: float = 0.5   # the test's sigma over the weighting sigma
    drop_screened: bool = True        # the ranges the fix screens out are not readings (their Doppler is)


def epoch_records(obs: Observations, i: int, ephs: Ephemerides, iono_coef, rx_ecef, st: Settings,
                  apply_mask: bool = True) -> list[SatRecord]:
    tow = obs.tow(i)
    lat, lon, h = pymap3d.ecef2geodetic(*rx_ecef, deg=False) if np.linalg.norm(rx_ecef) > 1e6 else (0.0, 0.0, 0.0)
    out = []
    for j, sv in enumerate(obs.sv):
        code, cn0 = obs.code[i, j], obs.cn0[i, j]
        if sv[0] not in st.systems or sv[0] not in obs.signals or not math.isfinite(code) or code < 1e7 or code > 5e7:
            continue
        if apply_mask and math.isfinite(cn0) and cn0 < st.cn0_mask:
            continue
        eph = ephs.pick(sv, tow)
        if eph is None:
            continue
        t_tx = tow - code / C_LIGHT
        dts = eph.clock(t_tx)
        dts = eph.clock(t_tx - dts)
        t_tx -= dts
        sat = eph.position(t_tx)
        vel = satellite_velocity(eph, t_tx)
        if np.linalg.norm(rx_ecef) > 1e6:
            s_rx, _ = sagnac_corrected(sat, rx_ecef)
            az, el, _ = pymap3d.ecef2aer(*s_rx, lat, lon, h, deg=False)
        else:
            az, el = 0.0, math.pi / 2
        if apply_mask and el < math.radians(st.elevation_mask_deg):
            continue
        f = obs.carrier_hz(sv, eph.channel if sv[0] == "R" else 0)
        io = klobuchar_m(iono_coef, lat, lon, el, az, tow, f) if el > 0 else 0.0
        tr = saastamoinen_m(lat, h, el) if np.linalg.norm(rx_ecef) > 1e6 else 0.0
        dop = obs.doppler[i, j]
        rate = -C_LIGHT / f * dop if math.isfinite(dop) else math.nan
        out.append(SatRecord(sv, code + C_LIGHT * dts - io - tr, sat, vel, rate, float(el), float(az),
                             float(cn0), code_sigma_m(el, cn0, st.sigma0_m, st.cn0_ref), io, tr))
    return out


@dataclass
class Fix:
    ecef: np.ndarray
    cov: np.ndarray            # 3x3, ECEF
    clocks: dict[str, float]   # system -> c * clock offset, m
    n_sats: int
    residuals: np.ndarray      # m, in the order of the records
    leverage: np.ndarray       # the hat matrix's diagonal: a residual's variance is sigma^2 (1 - leverage)
    excluded: tuple[str, ...] = ()


def wls_fix(recs: list[SatRecord], x0=None, iterations: int = 10) -> Fix | None:
    """Weighted least squares on [position, one clock per system]; None with
    fewer satellites than unknowns."""
    systems = sorted({r.system for r in recs})
    n = 3 + len(systems)
    if len(recs) < n:
        return None
    x = np.zeros(n)
    x[:3] = np.zeros(3) if x0 is None else x0
    w = np.array([1 / r.sigma_m for r in recs])
    for _ in range(iterations):
        H = np.zeros((len(recs), n))
        res = np.zeros(len(recs))
        for k, r in enumerate(recs):
            sat, _ = sagnac_corrected(r.sat_ecef, x[:3]) if np.linalg.norm(x[:3]) > 1e6 else (r.sat_ecef, None)
            d = sat - x[:3]
            rng = np.linalg.norm(d)
            c = 3 + systems.index(r.system)
            res[k] = r.rho_m - (rng + x[c])
            H[k, :3] = -d / rng
            H[k, c] = 1.0
        dx, *_ = np.linalg.lstsq(H * w[:, None], res * w, rcond=None)
        x += dx
        if np.linalg.norm(dx[:3]) < 1e-4:
            break
    Hw = H * w[:, None]
    try:
        info_inv = np.linalg.inv(Hw.T @ Hw)
    except np.linalg.LinAlgError:
        return None
    leverage = np.einsum("ij,jk,ik->i", Hw, info_inv, Hw)
    return Fix(x[:3].copy(), info_inv[:3, :3], {s: float(x[3 + i]) for i, s in enumerate(systems)}, len(recs), res,
               leverage)


def screened_fix(recs: list[SatRecord], x0=None, alpha: float = 0.01, sigma_ratio: float = 0.5) -> Fix | None:
    """wls_fix, then while the residuals whitened by sigma_ratio x sigma fail the
    chi-square test at false-alarm rate alpha, the range with the largest
    standardized residual out, as long as the rest can still be solved (a test
    needs a range more than unknowns)."""
    fix, out = wls_fix(recs, x0), []
    while fix is not None and alpha > 0:
        n = 3 + len({r.system for r in recs})
        if len(recs) <= n:
            break
        z = fix.residuals / (sigma_ratio * np.array([r.sigma_m for r in recs]))
        if z @ z <= chi2.ppf(1 - alpha, len(recs) - n):
            break
        k = int(np.argmax(np.abs(z) / np.sqrt(np.clip(1 - fix.leverage, 1e-6, None))))
        rest = recs[:k] + recs[k + 1:]
        if len(rest) < 3 + len({r.system for r in rest}):
            break
        refit = wls_fix(rest, fix.ecef)
        if refit is None:
            break
        out.append(recs[k].sv)
        recs, fix = rest, refit
    if fix is not None:
        fix.excluded = tuple(out)
    return fix


def solve_epoch(obs: Observations, i: int, ephs, iono, st: Settings, x0=None):
    """The records of epoch i with corrections at the receiver, and its fix:
    a first unmasked, uncorrected pass finds the receiver when x0 is unknown."""
    if x0 is None or np.linalg.norm(x0) < 1e6:
        rough = wls_fix(epoch_records(obs, i, ephs, None, np.zeros(3), st, apply_mask=False))
        if rough is None:
            return [], None
        x0 = rough.ecef
    recs = epoch_records(obs, i, ephs, iono, x0, st)
    fix = screened_fix(recs, x0, st.screen_alpha, st.screen_sigma_ratio)
    if fix is not None and np.linalg.norm(fix.ecef - x0) > 100:   # corrections at the better place
        recs = epoch_records(obs, i, ephs, iono, fix.ecef, st)
        fix = screened_fix(recs, fix.ecef, st.screen_alpha, st.screen_sigma_ratio)
    return recs, fix


__all__ = ["Fix", "SatRecord", "Settings", "epoch_records", "screened_fix", "solve_epoch", "wls_fix"]
