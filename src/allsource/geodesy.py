"""Geodesy: the rig's ENU navigation frame against ECEF, and GNSS geometry.

The frame changes are pymap3d's at the rig Origin. Satellite positions come in
ECEF at transmit time; the receiver measures in ECEF at receive time. During
the ~70 ms of flight the Earth turns by w_E * tau, so the satellite position
must be rotated about z by that angle before it is compared with the receiver
(the Sagnac or Earth-rotation correction, up to ~30 m on the range). Sources
(dataset converters, ROS bags) build the pseudo-range and delta-range values
documented in sensors/pseudorange.py with these helpers.
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d

OMEGA_E = 7.2921151467e-5  # rad/s, WGS-84
C_LIGHT = 299_792_458.0


def _rz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


def sagnac_corrected(sat_ecef, rx_ecef, sat_vel_ecef=None):
    """Satellite position (and velocity) in the ECEF frame of the receive time.

    rx_ecef is an approximate receiver position (metres of error change the
    result by micrometres). Velocities are rotated the same way; the
    Earth-rate term of the velocity itself is left to the source."""
    sat = np.asarray(sat_ecef, float)
    tau = np.linalg.norm(sat - np.asarray(rx_ecef, float)) / C_LIGHT
    R = _rz(OMEGA_E * tau)
    return (R @ sat, None) if sat_vel_ecef is None else (R @ sat, R @ np.asarray(sat_vel_ecef, float))


def ecef_to_nav(p_ecef, origin) -> np.ndarray:
    """ECEF point -> the rig's ENU navigation frame (origin: rig Origin)."""
    return np.array(pymap3d.ecef2enu(*np.asarray(p_ecef, float), origin.lat_deg, origin.lon_deg, origin.alt_m))


def ecef_vec_to_nav(v_ecef, origin) -> np.ndarray:
    return np.array(pymap3d.ecef2enuv(*np.asarray(v_ecef, float), origin.lat_deg, origin.lon_deg))


def enu_from_ecef_rotation(lat_deg: float, lon_deg: float) -> np.ndarray:
    """The rotation R with v_enu = R @ v_ecef at that latitude and longitude."""
    la, lo = math.radians(lat_deg), math.radians(lon_deg)
    return np.array([[-math.sin(lo), math.cos(lo), 0.0],
                     [-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)],
                     [math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)]])


def pseudorange_value(rho_m: float, sat_ecef, rx_ecef, origin) -> np.ndarray:
    """The `pseudorange` value [rho, sat_e, sat_n, sat_u], Sagnac-corrected."""
    sat, _ = sagnac_corrected(sat_ecef, rx_ecef)
    return np.r_[float(rho_m), ecef_to_nav(sat, origin)]


def delta_range_value(rate_mps: float, sat_ecef, sat_vel_ecef, rx_ecef, origin, omega_body=None) -> np.ndarray:
    """The `delta_range` value [rate, sat(3), sat_vel(3) (, omega(3))], Sagnac-corrected."""
    sat, vel = sagnac_corrected(sat_ecef, rx_ecef, sat_vel_ecef)
    v = np.r_[float(rate_mps), ecef_to_nav(sat, origin), ecef_vec_to_nav(vel, origin)]
    return v if omega_body is None else np.r_[v, np.asarray(omega_body, float)]
