"""Truth files for raw GNSS drives, in the layouts they come in, detected and
named, their times brought to GPS seconds of the observation file's week.

Layouts (`read_truth`):
- UrbanNav 2019: `week, seconds of week, lat, lon, height`, no header;
- UrbanNav 2020: `seconds of week, seconds of week, lat, lon, height`;
- `seconds of week, lat, lon, height`, no header (a `.tum` file is TUM);
- TUM `t x y z qx qy qz qw` (or `t x y z`): ECEF positions are converted to
  latitude / longitude / height, any other frame is kept as a local one
  (the estimate is then aligned to it); `t` in GPS seconds of week, GPS
  seconds since 1980 or Unix seconds (UTC), whichever falls on the
  observations;
- a CSV with a header naming its columns: a time (`tow`, `gps_time`, `time`,
  ...; `_ms` or `(ms)` for milliseconds), optionally a `week`, and
  `lat*`, `lon*`, a height (`height`, `h`, `alt*`, `h-ell`, ...).

Truth that does not fall on the observations is an error naming the likely
cause: a week column taken as time, UTC against GPS time (the leap seconds),
milliseconds for seconds, seconds since 1980 or of the day for seconds of
the week.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pymap3d

from ..gnss.rinex import GPS_EPOCH, leap_seconds

WEEK_S = 604800.0
UNIX_MINUS_GPS_EPOCH_S = 315964800.0      # GPS epoch 1980-01-06 in Unix seconds


@dataclass
class GnssTruth:
    t: np.ndarray                 # GPS seconds of week
    lla: np.ndarray | None        # (N, 3) latitude, longitude (deg), height (m)
    local: np.ndarray | None      # (N, 3) positions in a frame of the file's own (TUM, not ECEF)
    layout: str                   # what was detected, for the user


class TruthError(ValueError):
    """A truth file that cannot be read, or does not fall on the observations."""


_NUM = re.compile(r"^[\s,;]*[-+0-9.eE]+([\s,;]+[-+0-9.eE]+)*[\s,;]*$")


def _columns(path: Path) -> tuple[list[str] | None, np.ndarray]:
    lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip() and not ln.startswith("#")]
    if not lines:
        raise TruthError(f"{path}: an empty truth file")
    header = None if _NUM.match(lines[0]) else [c.strip().lower() for c in re.split(r"[,;\t]", lines[0])]
    rows = lines[1:] if header else lines
    try:
        d = np.array([[float(v) for v in re.split(r"[\s,;]+", ln.strip().strip(",;"))] for ln in rows])
    except ValueError as e:
        raise TruthError(f"{path}: a row that is not numbers ({e})") from None
    if d.ndim != 2 or not len(d):
        raise TruthError(f"{path}: rows of different lengths, or none")
    return header, d


def _find(header: list[str], names, prefix: bool = False) -> int | None:
    for i, h in enumerate(header):
        base = re.sub(r"[\s_]*\(.*\)$", "", h).strip()
        if base in names or (prefix and any(base.startswith(n) for n in names)):
            return i
    return None


def _from_header(path: Path, header: list[str], d: np.ndarray):
    it = _find(header, ("tow", "sow", "gps_tow", "gpstow", "gps_time", "gpstime", "gps time", "time", "t",
                        "timestamp", "seconds", "time_ms", "tow_ms", "gps_time_ms"))
    iw = _find(header, ("week", "gps_week", "gpsweek", "gps week"))
    ila, ilo = _find(header, ("lat",), prefix=True), _find(header, ("lon",), prefix=True)
    ih = _find(header, ("height", "h", "alt", "altitude", "h-ell", "h_ell", "hae", "ellipsoidal height",
                        "height_m", "alt_m"))
    if None in (it, ila, ilo, ih):
        raise TruthError(f"{path}: a header ({', '.join(header)}) without a time, latitude, longitude and "
                         "height column")
    ms = "ms" in header[it].replace("(", " ").replace("_", " ").split()
    t = d[:, it] / 1e3 if ms else d[:, it]
    basis = "tow" if iw is not None else "auto"
    name = f"CSV with a header: {header[it]}{' (ms)' if ms and '(ms)' not in header[it] else ''}" + (
        f", {header[iw]}" if iw is not None else "") + f", {header[ila]}, {header[ilo]}, {header[ih]}"
    return t, d[:, [ila, ilo, ih]], basis, name


def _is_week(c: np.ndarray) -> bool:
    return bool(np.all(c == np.round(c)) and np.ptp(c) <= 1 and 500 <= c.min() <= 5000)


def _candidates(t: np.ndarray, basis: str, first_gps: float):
    """(name, times in GPS seconds of week) of each reading of the time column."""
    week0 = np.floor(first_gps / WEEK_S) * WEEK_S
    leap = leap_seconds(GPS_EPOCH + np.timedelta64(int(first_gps), "s"))
    if basis == "tow":
        return [("GPS seconds of week", t)]
    out = [("GPS seconds of week", t)] if t.max() <= WEEK_S else []
    out += [("GPS seconds since 1980", t - week0), ("Unix seconds (UTC)", t - UNIX_MINUS_GPS_EPOCH_S + leap - week0)]
    return out


def _overlap(t: np.ndarray, span: tuple[float, float]) -> float:
    return float(np.mean((t >= span[0] - 1.0) & (t <= span[1] + 1.0)))


def read_truth(path: str | Path, obs_span: tuple[float, float | None]) -> GnssTruth:
    """The truth file at `path` against the observations' first and last epoch
    (GPS seconds since 1980, as gnss.rinex.obs_time_span gives them)."""
    path = Path(path)
    if not path.is_file():
        raise TruthError(f"{path}: no such truth file")
    header, d = _columns(path)
    local = None
    if header is not None:
        t, lla, basis, name = _from_header(path, header, d)
    elif d.shape[1] == 5 and _is_week(d[:, 0]):
        t, lla, basis, name = d[:, 1], d[:, 2:5], "tow", "UrbanNav 2019: GPS week, seconds of week, lat, lon, height"
    elif d.shape[1] == 5 and np.allclose(d[:, 0], d[:, 1]):
        t, lla, basis, name = d[:, 0], d[:, 2:5], "tow", "UrbanNav 2020: seconds of week (twice), lat, lon, height"
    elif (d.shape[1] == 4 and path.suffix.lower() != ".tum" and d[:, 0].max() <= WEEK_S
          and np.all(np.abs(d[:, 1]) <= 90) and np.all(np.abs(d[:, 2]) <= 360)):
        t, lla, basis, name = d[:, 0], d[:, 1:4], "tow", "seconds of week, lat, lon, height"
    elif d.shape[1] in (4, 8):
        t, basis = d[:, 0], "auto"
        r = np.linalg.norm(d[:, 1:4], axis=1)
        if np.all((r > 6.2e6) & (r < 6.5e6)):
            lla = np.column_stack(pymap3d.ecef2geodetic(d[:, 1], d[:, 2], d[:, 3]))
            name = "TUM, ECEF positions"
        else:
            lla, local, name = None, d[:, 1:4], "TUM, positions in a local frame (the estimate is aligned to it)"
    else:
        raise TruthError(f"{path}: {d.shape[1]} columns in no layout read here (UrbanNav 2019/2020, "
                         "tow lat lon height, TUM, a CSV with a header; see datasets/gnss_truth.py)")
    first, last = obs_span
    span = (first % WEEK_S, (last if last is not None else first + 86400.0) - first + first % WEEK_S)
    fits = [(n, c) for n, c in _candidates(t, basis, first) if _overlap(c, span) >= 0.5]
    if not fits:
        raise TruthError(f"{path} ({name}): its times {t[0]:.3f} .. {t[-1]:.3f} do not fall on the observations "
                         f"(GPS seconds of week {span[0]:.3f} .. {span[1]:.3f}): {_cause(t, span, first)}")
    tname, tt = fits[0]
    if basis == "auto":
        name += f", times in {tname}"
    return GnssTruth(tt, lla, local, name)


def _cause(t: np.ndarray, span, first_gps: float) -> str:
    """The likely reason truth times miss the observations."""
    leap = leap_seconds(GPS_EPOCH + np.timedelta64(int(first_gps), "s"))
    if _is_week(t):
        return f"the time column holds a GPS week ({int(t[0])}): a week column taken as time"
    tests = [(t + leap, f"UTC times: GPS time is UTC + {leap} s"),
             (t - leap, f"GPS times where UTC was meant ({leap} s)"),
             (t / 1e3, "milliseconds taken as seconds"),
             (t % WEEK_S, "GPS seconds since 1980, not of the week"),
             (t + np.floor(span[0] / 86400) * 86400, "seconds of the day, not of the week"),
             ((t - UNIX_MINUS_GPS_EPOCH_S + leap) % WEEK_S, "Unix time (UTC), not GPS seconds of week")]
    for c, why in tests:
        if _overlap(c, span) >= 0.5:
            return f"likely {why}"
    return "another day or drive?"


__all__ = ["GnssTruth", "TruthError", "read_truth"]
