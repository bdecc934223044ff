"""Signal corrections and weights for single-frequency code ranges.

- Klobuchar ionosphere (IS-GPS-200 20.3.3.5.2.5) from the GPS broadcast
  coefficients, scaled from L1 to the signal's frequency by 1/f^2;
- Saastamoinen troposphere with a standard atmosphere (as RTKLIB's default:
  1013.25 hPa at sea level, 15 C, 70 % humidity, lapse with height);
- the sigma of a code range from elevation and C/N0: sigma0 / sin(el) x
  10^((cn0_ref - cn0) / 20), a low or weak signal counting less (the usual
  urban weighting; Realini and Reguzzoni's C/N0 model in its simplest form).
"""

from __future__ import annotations

import math

import numpy as np

from .ephemeris import C_LIGHT

F_L1 = 1575.42e6


def klobuchar_m(coef, lat_rad: float, lon_rad: float, el_rad: float, az_rad: float, tow: float,
                freq_hz: float = F_L1) -> float:
    """Ionospheric delay (m) on a signal of freq_hz; coef = [a0..a3, b0..b3]."""
    if coef is None or len(coef) < 8 or not np.all(np.isfinite(coef)):
        return 0.0
    a, b = coef[:4], coef[4:8]
    e = el_rad / math.pi                         # semicircles
    psi = 0.0137 / (e + 0.11) - 0.022
    phi = min(max(lat_rad / math.pi + psi * math.cos(az_rad), -0.416), 0.416)
    lam = lon_rad / math.pi + psi * math.sin(az_rad) / math.cos(phi * math.pi)
    phim = phi + 0.064 * math.cos((lam - 1.617) * math.pi)
    t = (4.32e4 * lam + tow) % 86400.0
    f = 1.0 + 16.0 * (0.53 - e) ** 3
    amp = max(sum(a[n] * phim ** n for n in range(4)), 0.0)
    per = max(sum(b[n] * phim ** n for n in range(4)), 72000.0)
    x = 2 * math.pi * (t - 50400.0) / per
    delay = f * (5e-9 + (amp * (1 - x * x / 2 + x ** 4 / 24) if abs(x) < 1.57 else 0.0))
    return C_LIGHT * delay * (F_L1 / freq_hz) ** 2


def saastamoinen_m(lat_rad: float, h_m: float, el_rad: float, humidity: float = 0.7) -> float:
    """Tropospheric delay (m) for a receiver at height h_m (standard atmosphere)."""
    if el_rad <= 0:
        return 0.0
    h = min(max(h_m, 0.0), 1e4)
    p = 1013.25 * (1 - 2.2557e-5 * h) ** 5.2568
    temp = 15.0 - 6.5e-3 * h + 273.16
    e = 6.108 * humidity * math.exp((17.15 * temp - 4684.0) / (temp - 38.45))
    z = math.pi / 2 - el_rad
    dry = 0.0022768 * p / (1 - 0.00266 * math.cos(2 * lat_rad) - 0.00028 * h / 1e3) / math.cos(z)
    wet = 0.002277 * (1255.0 / temp + 0.05) * e / math.cos(z)
    return dry + wet


def code_sigma_m(el_rad: float, cn0: float, sigma0: float, cn0_ref: float = 45.0) -> float:
    s = sigma0 / max(math.sin(el_rad), 0.1)
    if math.isfinite(cn0):
        s *= 10 ** ((cn0_ref - min(cn0, cn0_ref + 10)) / 20)
    return s


__all__ = ["code_sigma_m", "klobuchar_m", "saastamoinen_m"]
