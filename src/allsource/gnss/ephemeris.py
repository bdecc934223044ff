"""Satellite position, velocity and clock from broadcast navigation messages.

GPS, Galileo and BeiDou broadcast Keplerian elements with harmonic
corrections (IS-GPS-200 20.3.3.4.3; Galileo OS SIS ICD 5.1.1; BeiDou ICD
5.2.4, whose geostationary satellites need an extra -5 degree rotation);
GLONASS broadcasts a PZ-90 state vector every 30 minutes, integrated here
with the ICD's J2 force model (GLONASS ICD A.3.1.2, 4th-order Runge-Kutta).

Times are GPS time in seconds of the GPS week (`tow`) unless a name says
otherwise; each system's own time scale is handled inside (BeiDou time is
GPS time - 14 s; GLONASS messages are stamped in UTC).

The satellite clock offset includes the relativistic eccentricity term
and the group delay of the single-frequency signal the project reads (GPS
L1 C/A: TGD; Galileo E1 (I/NAV): BGD(E1, E5b); BeiDou B1I: TGD1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

C_LIGHT = 299_792_458.0
WEEK_S = 604_800.0
HALF_WEEK_S = 302_400.0
BDT_MINUS_GPST = -14.0     # BeiDou time = GPS time - 14 s
F_REL = -4.442807633e-10   # s / sqrt(m): relativistic clock term
# system -> (gravitational constant m^3/s^2, Earth rotation rad/s)
KEPLER_CONSTANTS = {"G": (3.986005e14, 7.2921151467e-5), "J": (3.986005e14, 7.2921151467e-5), "E": (3.986004418e14, 7.2921151467e-5),
                    "C": (3.986004418e14, 7.292115e-5)}
GLO_MU, GLO_J2, GLO_AE, GLO_OMEGA = 3.9860044e14, 1.0826257e-3, 6378136.0, 7.292115e-5
BDS_GEO = {1, 2, 3, 4, 5, 59, 60, 61, 62, 63}


def wrap_week(dt: float) -> float:
    """A time difference folded into [-half a week, half a week)."""
    return (dt + HALF_WEEK_S) % WEEK_S - HALF_WEEK_S


@dataclass(frozen=True)
class Kepler:
    """One Keplerian broadcast ephemeris (GPS, Galileo, BeiDou)."""
    sv: str
    toc: float        # clock reference, system time of week, s
    toe: float        # ephemeris reference, system time of week, s
    af0: float
    af1: float
    af2: float
    sqrt_a: float
    e: float
    i0: float
    omega0: float
    omega: float
    m0: float
    delta_n: float
    omega_dot: float
    idot: float
    cuc: float
    cus: float
    crc: float
    crs: float
    cic: float
    cis: float
    group_delay: float   # s, of the signal used
    healthy: bool

    @property
    def system(self) -> str:
        return self.sv[0]

    def _system_time(self, tow_gps: float) -> float:
        return tow_gps + BDT_MINUS_GPST if self.system == "C" else tow_gps

    def _anomaly(self, tk: float):
        mu, _ = KEPLER_CONSTANTS[self.system]
        a = self.sqrt_a ** 2
        n = math.sqrt(mu / a ** 3) + self.delta_n
        m = self.m0 + n * tk
        ecc = m
        for _ in range(30):   # Newton on Kepler's equation: converges in a few steps for e < 0.1
            d = (ecc - self.e * math.sin(ecc) - m) / (1 - self.e * math.cos(ecc))
            ecc -= d
            if abs(d) < 1e-14:
                break
        return a, ecc

    def clock(self, tow_gps: float) -> float:
        """Satellite clock offset (s) at GPS time of week tow_gps: polynomial,
        relativistic term, minus the group delay."""
        t = self._system_time(tow_gps)
        dt = wrap_week(t - self.toc)
        _, ecc = self._anomaly(wrap_week(t - self.toe))
        rel = F_REL * self.e * self.sqrt_a * math.sin(ecc)
        return self.af0 + self.af1 * dt + self.af2 * dt * dt + rel - self.group_delay

    def position(self, tow_gps: float) -> np.ndarray:
        """ECEF position (m) at GPS time of week tow_gps (the transmit time)."""
        _, we = KEPLER_CONSTANTS[self.system]
        tk = wrap_week(self._system_time(tow_gps) - self.toe)
        a, ecc = self._anomaly(tk)
        nu = math.atan2(math.sqrt(1 - self.e ** 2) * math.sin(ecc), math.cos(ecc) - self.e)
        phi = nu + self.omega
        s2, c2 = math.sin(2 * phi), math.cos(2 * phi)
        u = phi + self.cus * s2 + self.cuc * c2
        r = a * (1 - self.e * math.cos(ecc)) + self.crs * s2 + self.crc * c2
        inc = self.i0 + self.cis * s2 + self.cic * c2 + self.idot * tk
        xp, yp = r * math.cos(u), r * math.sin(u)
        geo = self.system == "C" and int(self.sv[1:]) in BDS_GEO
        if geo:   # inertial-like frame first, then the -5 degree tilt and the Earth's turn
            big = self.omega0 + self.omega_dot * tk - we * self.toe
        else:
            big = self.omega0 + (self.omega_dot - we) * tk - we * self.toe
        cb, sb, ci, si = math.cos(big), math.sin(big), math.cos(inc), math.sin(inc)
        p = np.array([xp * cb - yp * ci * sb, xp * sb + yp * ci * cb, yp * si])
        if geo:
            f = math.radians(-5.0)
            rx = np.array([[1, 0, 0], [0, math.cos(f), math.sin(f)], [0, -math.sin(f), math.cos(f)]])
            z = we * tk
            rz = np.array([[math.cos(z), math.sin(z), 0], [-math.sin(z), math.cos(z), 0], [0, 0, 1]])
            p = rz @ rx @ p
        return p

    def reference_tow(self) -> float:
        """toe in GPS time of week (to pick the nearest message)."""
        return self.toe - BDT_MINUS_GPST if self.system == "C" else self.toe


@dataclass(frozen=True)
class Glonass:
    """One GLONASS broadcast message: the PZ-90 state at tb, and the clock."""
    sv: str
    tb: float          # GPS time of week of the state, s
    pos: np.ndarray    # m
    vel: np.ndarray    # m/s
    acc: np.ndarray    # lunisolar acceleration, m/s^2
    clock_bias: float  # -tau_n, s
    freq_bias: float   # +gamma_n
    channel: int
    healthy: bool

    @property
    def system(self) -> str:
        return "R"

    def clock(self, tow_gps: float) -> float:
        return self.clock_bias + self.freq_bias * wrap_week(tow_gps - self.tb)

    def _deriv(self, s: np.ndarray) -> np.ndarray:
        p, v = s[:3], s[3:]
        r2 = float(p @ p)
        r = math.sqrt(r2)
        k = GLO_MU / r ** 3
        j = 1.5 * GLO_J2 * GLO_MU * GLO_AE ** 2 / r ** 5
        z2 = 5 * p[2] ** 2 / r2
        w2 = GLO_OMEGA ** 2
        a = np.array([-k * p[0] - j * p[0] * (1 - z2) + w2 * p[0] + 2 * GLO_OMEGA * v[1],
                      -k * p[1] - j * p[1] * (1 - z2) + w2 * p[1] - 2 * GLO_OMEGA * v[0],
                      -k * p[2] - j * p[2] * (3 - z2)]) + self.acc
        return np.r_[v, a]

    def state(self, tow_gps: float, step_s: float = 60.0) -> np.ndarray:
        """[position, velocity] (m, m/s, PZ-90 ~ WGS-84) at tow_gps."""
        s = np.r_[self.pos, self.vel].astype(float)
        dt = wrap_week(tow_gps - self.tb)
        n = max(1, int(math.ceil(abs(dt) / step_s)))
        h = dt / n
        for _ in range(n):
            k1 = self._deriv(s)
            k2 = self._deriv(s + 0.5 * h * k1)
            k3 = self._deriv(s + 0.5 * h * k2)
            k4 = self._deriv(s + h * k3)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return s

    def position(self, tow_gps: float) -> np.ndarray:
        return self.state(tow_gps)[:3]

    def reference_tow(self) -> float:
        return self.tb


def satellite_velocity(eph, tow_gps: float, h: float = 0.5) -> np.ndarray:
    """ECEF velocity by a central difference of the position (m/s)."""
    return (eph.position(tow_gps + h) - eph.position(tow_gps - h)) / (2 * h)


class Ephemerides:
    """Every message read, by satellite; `pick` takes the healthy one nearest
    in time (within max_age_s: 4 h for the Keplerian systems, whose fits
    hold 4 h, 30 min past tb for GLONASS, valid +-15 min)."""

    def __init__(self, messages):
        self.by_sv: dict[str, list] = {}
        for m in messages:
            self.by_sv.setdefault(m.sv, []).append(m)
        for v in self.by_sv.values():
            v.sort(key=lambda m: m.reference_tow())

    def pick(self, sv: str, tow_gps: float):
        cands = [m for m in self.by_sv.get(sv, []) if m.healthy]
        if not cands:
            return None
        best = min(cands, key=lambda m: abs(wrap_week(tow_gps - m.reference_tow())))
        limit = 1800.0 if best.system == "R" else 4 * 3600.0
        return best if abs(wrap_week(tow_gps - best.reference_tow())) <= limit else None


__all__ = ["C_LIGHT", "Ephemerides", "Glonass", "Kepler", "satellite_velocity", "wrap_week"]
