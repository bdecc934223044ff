"""RINEX observation and navigation files into plain arrays: per epoch the
code pseudorange, Doppler and C/N0 of each satellite's single-frequency
signal (read with georinex), and the broadcast messages as ephemeris
objects. RINEX 3 navigation records are read here, field by field: georinex
1.16 returns NaN for every BeiDou record whose last line omits the two
spare fields (as the Hong Kong SatRef files do); RINEX 2 navigation files go
through georinex.

Signals: per system the first of `SIGNAL_PRIORITY` that the file's header
lists (the L1 / E1 / B1I signals first: the broadcast group delay and the
Klobuchar model are theirs). BeiDou B1I is `C2I` from RINEX 3.03 on and
`C1I` in 3.02 (where band 1 is B1; from 3.03 band 1 is B1C at 1575.42 MHz).
Another signal can be asked for per system (`signals`, e.g. {"C": "7I"}):
its carrier frequency scales the ionosphere and the Doppler; the broadcast
group delay stays that of the default signal.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .ephemeris import Ephemerides, Glonass, Kepler

GPS_EPOCH = np.datetime64("1980-01-06T00:00:00")
BDT_EPOCH = np.datetime64("2006-01-01T00:00:00")
# GPS - UTC leap seconds from each date on
LEAP_SECONDS = [(np.datetime64("2012-07-01"), 16), (np.datetime64("2015-07-01"), 17),
                (np.datetime64("2017-01-01"), 18)]
# per system, the codes (band + attribute) in order of preference
SIGNAL_PRIORITY = {
    "G": ["1C", "1X", "1L", "1S", "1W", "1P", "2L", "2X", "2S", "2W", "5Q", "5X", "5I"],
    "J": ["1C", "1X", "1L", "1S", "2L", "2X", "2S", "5Q", "5X", "5I"],
    "E": ["1C", "1X", "1B", "7Q", "7X", "7I", "5Q", "5X", "5I"],
    "R": ["1C", "1P", "2C", "2P"],
    "C": ["2I", "2X", "2Q", "7I", "7X", "7Q", "6I", "6X", "6Q", "1P", "1X", "1D"],
}
SIGNAL_PRIORITY_302 = {**SIGNAL_PRIORITY, "C": ["1I", "1X", "1Q", "2I", "2X", "2Q", "7I", "7X", "7Q", "6I",
                                                "6X", "6Q"]}
# carrier frequency (Hz) per system and band; GLONASS FDMA bands 1 and 2 by channel (glonass_frequency)
BANDS = {
    "G": {"1": 1575.42e6, "2": 1227.60e6, "5": 1176.45e6},
    "J": {"1": 1575.42e6, "2": 1227.60e6, "5": 1176.45e6, "6": 1278.75e6},
    "E": {"1": 1575.42e6, "5": 1176.45e6, "7": 1207.14e6, "8": 1191.795e6, "6": 1278.75e6},
    "C": {"1": 1575.42e6, "2": 1561.098e6, "5": 1176.45e6, "7": 1207.14e6, "8": 1191.795e6, "6": 1268.52e6},
    "R": {"3": 1202.025e6, "4": 1600.995e6, "6": 1248.06e6},
}
SYSTEMS = "GRECJ"


class RinexError(ValueError):
    """A RINEX file that cannot be used."""


def _load(path: Path, **kw):
    try:
        import georinex
    except ImportError:
        raise RinexError("reading RINEX observation files needs georinex: pip install 'allsource[gnss]'") from None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")    # georinex's xarray merge FutureWarnings
        try:
            return georinex.load(str(path), **kw)
        except Exception as e:  # noqa: BLE001 - georinex raises many kinds; name the file
            raise RinexError(f"{path}: cannot read as RINEX ({type(e).__name__}: {e})") from e


def gps_seconds(t: np.ndarray) -> np.ndarray:
    """datetime64 (GPS time) -> seconds since the GPS epoch."""
    return (np.asarray(t, "datetime64[ns]") - GPS_EPOCH).astype("timedelta64[ns]").astype(np.int64) * 1e-9


def leap_seconds(t) -> int:
    n = 0
    for day, k in LEAP_SECONDS:
        if np.datetime64(t) >= day:
            n = k
    return n


def glonass_frequency(channel: int, band: str = "1") -> float:
    return 1246e6 + channel * 0.4375e6 if band == "2" else 1602e6 + channel * 0.5625e6


def carrier_hz(system: str, code: str, version: float, channel: int = 0) -> float:
    """The carrier frequency of signal `code` (e.g. "2I") of a system in a RINEX `version` file."""
    band = code[0]
    if system == "R" and band in "12":
        return glonass_frequency(channel, band)
    if system == "C" and band == "1" and version < 3.03:
        return BANDS["C"]["2"]          # 3.02's band 1 is B1 (B1I)
    try:
        return BANDS[system][band]
    except KeyError:
        raise RinexError(f"no carrier frequency for {system} band {band}") from None


def header_signals(path: Path) -> tuple[float, dict[str, list[str]]]:
    """The RINEX version and, per system, the codes of its code observations
    (SYS / # / OBS TYPES, continuation lines included)."""
    version, types, sys = None, {}, None
    with open(path, errors="replace") as f:
        for ln in f:
            label = ln[60:].strip()
            if label == "RINEX VERSION / TYPE":
                try:
                    version = float(ln[:9])
                except ValueError:
                    raise RinexError(f"{path}: unreadable RINEX version {ln[:9].strip()!r}") from None
            elif label == "SYS / # / OBS TYPES":
                if ln[0] != " ":
                    sys = ln[0]
                types.setdefault(sys, []).extend(ln[7:58].split())
            elif label == "END OF HEADER":
                break
    if version is None:
        raise RinexError(f"{path}: no RINEX VERSION / TYPE line: not a RINEX file")
    if version < 3:
        raise RinexError(f"{path}: RINEX {version:g} observations are not read (RINEX 3.02 to 4 are); "
                         "convert the file (gfzrnx, RTKLIB convbin)")
    return version, {k: [t[1:] for t in v if t[0] == "C"] for k, v in types.items() if k}


def parse_signals(text: str | None) -> dict[str, str]:
    """'G:C1C,C:C2I' (or 'G:1C') -> {'G': '1C', 'C': '2I'}."""
    out = {}
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        sys, _, code = part.partition(":")
        code = code.strip().upper()
        code = code[1:] if len(code) == 3 and code[0] == "C" else code
        if sys.strip().upper() not in SYSTEMS or len(code) != 2 or not code[0].isdigit():
            raise RinexError(f"signal {part!r}: expected SYSTEM:CODE with a system of {SYSTEMS}, e.g. G:C1C,C:C2I")
        out[sys.strip().upper()] = code
    return out


def choose_signals(version: float, available: dict[str, list[str]], requested: dict | None = None) -> dict[str, str]:
    """Per system in the file, the requested code or the first of the priority
    list it has; a system with none of them is left out (load_rinex counts it)."""
    prio = SIGNAL_PRIORITY_302 if version < 3.03 else SIGNAL_PRIORITY
    out = {}
    for sys, codes in available.items():
        want = (requested or {}).get(sys)
        if want is not None:
            if want not in codes:
                raise RinexError(f"{SYSTEM_NAMES.get(sys, sys)} signal C{want} is not in the file (it has "
                                 f"{', '.join('C' + c for c in codes) or 'no code observation'})")
            out[sys] = want
        else:
            best = next((c for c in prio.get(sys, []) if c in codes), None)
            if best is not None:
                out[sys] = best
    return out


SYSTEM_NAMES = {"G": "GPS", "R": "GLONASS", "E": "Galileo", "C": "BeiDou", "J": "QZSS"}


@dataclass
class Observations:
    """Per epoch (GPS seconds since the GPS epoch) and satellite: code (m),
    Doppler (Hz), C/N0 (dB-Hz); NaN where not observed."""
    t: np.ndarray          # (N,)
    sv: list[str]          # (M,)
    code: np.ndarray       # (N, M)
    doppler: np.ndarray
    cn0: np.ndarray
    approx_ecef: np.ndarray | None   # the header's APPROX POSITION XYZ
    version: float
    signals: dict[str, str]          # system -> code read ("1C")
    in_file: dict[str, list[str]]    # system -> the code observations the header lists

    def carrier_hz(self, sv: str, channel: int = 0) -> float:
        return carrier_hz(sv[0], self.signals[sv[0]], self.version, channel)

    def tow(self, i: int) -> float:
        return float(self.t[i] - 604800 * (self.t[i] // 604800))


def read_obs(path: str | Path, systems: str = SYSTEMS, signals: dict | None = None, tlim=None) -> Observations:
    """`signals`: {system: code} to read instead of the default choice;
    `tlim`: (first, last) datetime64 GPS time to read (georinex skips the rest)."""
    path = Path(path)
    if not path.is_file():
        raise RinexError(f"{path}: no such observation file")
    version, available = header_signals(path)
    sig = {k: v for k, v in choose_signals(version, available, signals).items() if k in systems}
    if not sig:
        raise RinexError(f"{path}: no code observation of {', '.join(SYSTEM_NAMES.get(s, s) for s in systems)}")
    meas = sorted({f"{k}{c}" for c in sig.values() for k in "CDS"})
    kw = {} if tlim is None else {"tlim": tuple(np.datetime64(t, "us").astype(object) for t in tlim)}
    ds = _load(path, use=sorted(sig), meas=meas, **kw)
    if ds.sizes.get("time", 0) == 0:
        raise RinexError(f"{path}: no observation epoch" + ("" if tlim is None else f" in {tlim[0]} .. {tlim[1]}"))
    if ds.attrs.get("rinextype") != "obs":
        raise RinexError(f"{path}: not an observation file (RINEX type {ds.attrs.get('rinextype')!r})")
    if ds.attrs.get("time_system", "GPS") not in ("GPS", None, ""):
        raise RinexError(f"{path}: epochs in {ds.attrs['time_system']} time; only GPS time is read")
    sv = [str(s) for s in ds.sv.values]
    n, m = ds.sizes["time"], len(sv)
    out = {k: np.full((n, m), np.nan) for k in "CDS"}
    for j, s in enumerate(sv):
        code = sig.get(s[0])
        for k in "CDS":
            name = f"{k}{code}"
            if code is not None and name in ds:
                out[k][:, j] = ds[name].sel(sv=s).values
    pos = ds.attrs.get("position")
    approx = None if pos is None or not np.any(pos) else np.asarray(pos, float)
    return Observations(gps_seconds(ds.time.values), sv, out["C"], out["D"], out["S"], approx, version, sig,
                        {k: v for k, v in available.items() if k in systems})


def _epoch_seconds(fields: list[str]) -> float:
    y, mo, d, h, mi = (int(v) for v in fields[:5])
    t = np.datetime64(f"{y:04d}-{mo:02d}-{d:02d}T{h:02d}:{mi:02d}") + np.timedelta64(round(float(fields[5]) * 1e6),
                                                                                       "us")
    return float(gps_seconds(np.array([t]))[0])


def obs_time_span(path: str | Path) -> tuple[float, float | None]:
    """First and last epoch (GPS seconds since the GPS epoch) of an observation
    file: TIME OF FIRST OBS, and TIME OF LAST OBS or else the last epoch line."""
    first = last = None
    with open(path, errors="replace") as f:
        for ln in f:
            label = ln[60:].strip()
            try:
                if label == "TIME OF FIRST OBS":
                    first = _epoch_seconds(ln.split())
                elif label == "TIME OF LAST OBS":
                    last = _epoch_seconds(ln.split())
            except ValueError:
                raise RinexError(f"{path}: unreadable {label} line") from None
            if label == "END OF HEADER":
                break
        if first is None:
            raise RinexError(f"{path}: no TIME OF FIRST OBS in the header")
        if last is None:
            f.seek(max(f.seek(0, 2) - 65536, 0))
            tail = [ln for ln in f.read().splitlines() if ln.startswith("> ")]
            if tail:
                last = _epoch_seconds(tail[-1][2:].split())
    return first, last


def _tow(dt64, epoch) -> float:
    s = (np.datetime64(dt64, "ns") - epoch).astype("timedelta64[ns]").astype(np.int64) * 1e-9
    return float(s % 604800.0)


def _ok(x) -> bool:
    return x is not None and math.isfinite(float(x))


# RINEX 3 navigation record fields after the three clock terms, per system
_ORBIT = ["Crs", "DeltaN", "M0", "Cuc", "Eccentricity", "Cus", "sqrtA", "Toe", "Cic", "Omega0", "Cis", "Io",
          "Crc", "omega", "OmegaDot", "IDOT"]
NAV3_FIELDS = {
    "G": ["IODE", *_ORBIT, "CodesL2", "GPSWeek", "L2Pflag", "SVacc", "health", "TGD", "IODC", "TransTime",
          "FitIntvl"],
    "E": ["IODnav", *_ORBIT, "DataSrc", "GALWeek", "spare0", "SISA", "health", "BGDe5a", "BGDe5b", "TransTime"],
    "C": ["AODE", *_ORBIT, "spare0", "BDTWeek", "spare1", "SVacc", "SatH1", "TGD1", "TGD2", "TransTime", "AODC"],
    "R": ["X", "dX", "dX2", "health", "Y", "dY", "dY2", "FreqNum", "Z", "dZ", "dZ2", "AgeOpInfo"],
}
NAV3_FIELDS["J"] = NAV3_FIELDS["G"]
_CLOCK = {"R": ["SVclockBias", "SVrelFreqBias", "MessageFrameTime"]}
_ORBIT_LINES = {"G": 7, "J": 7, "E": 7, "C": 7, "R": 3, "S": 3, "I": 7}


def _num(field: str) -> float:
    f = field.strip().replace("D", "E").replace("d", "e")
    return float(f) if f else math.nan


def _nav3_records(path: Path):
    """(sv, epoch datetime64, {field: value}) of each record of a RINEX 3 navigation file."""
    lines = path.read_text(errors="replace").splitlines()
    try:
        i = next(k for k, ln in enumerate(lines) if "END OF HEADER" in ln) + 1
    except StopIteration:
        raise RinexError(f"{path}: no END OF HEADER") from None
    header = lines[:i]
    iono = {}
    for ln in header:
        if "IONOSPHERIC CORR" in ln:
            key = {"GPSA": "GPS", "GPSB": "GPS", "GAL ": "GAL", "BDSA": "BDS", "BDSB": "BDS"}.get(ln[:4])
            if key:
                iono.setdefault(key, []).extend(_num(ln[5 + 12 * j:5 + 12 * (j + 1)]) for j in range(4))
    out = []
    while i < len(lines):
        ln = lines[i]
        sys = ln[:1]
        if not ln.strip() or sys not in _ORBIT_LINES:
            i += 1
            continue
        n = _ORBIT_LINES[sys]
        try:
            y, mo, d, h, mi, sec = (int(ln[4:8]), int(ln[9:11]), int(ln[12:14]), int(ln[15:17]),
                                    int(ln[18:20]), int(float(ln[21:23])))
            epoch = np.datetime64(f"{y:04d}-{mo:02d}-{d:02d}T{h:02d}:{mi:02d}:{sec:02d}")
        except ValueError:
            raise RinexError(f"{path}:{i + 1}: not a navigation record: {ln.strip()[:40]!r}") from None
        vals = [_num(ln[23 + 19 * j:23 + 19 * (j + 1)]) for j in range(3)]
        for ln2 in lines[i + 1:i + 1 + n]:
            vals += [_num(ln2[4 + 19 * j:4 + 19 * (j + 1)]) for j in range(4)]
        names = _CLOCK.get(sys, ["SVclockBias", "SVclockDrift", "SVclockDriftRate"]) + NAV3_FIELDS.get(sys, [])
        row = dict(zip(names, vals))
        if sys == "R":   # the file's km, km/s, km/s^2 -> SI (as georinex gives them)
            for k in ("X", "Y", "Z", "dX", "dY", "dZ", "dX2", "dY2", "dZ2"):
                row[k] = row.get(k, math.nan) * 1e3
        out.append((f"{sys}{int(ln[1:3]):02d}", epoch, row))
        i += 1 + n
    return out, {k: np.asarray(v) for k, v in iono.items()}


def read_nav(paths) -> tuple[Ephemerides, dict]:
    """Broadcast messages of every file (GPS, GLONASS, Galileo, BeiDou, mixed)
    and the ionosphere parameters the headers carry ({'GPS': 8 Klobuchar
    coefficients, ...})."""
    msgs, iono = [], {}
    for p in map(Path, paths):
        if not p.is_file():
            raise RinexError(f"{p}: no such navigation file")
        head = p.read_text(errors="replace")[:80]
        if head[:9].strip().startswith("3"):
            recs, io = _nav3_records(p)
            iono.update(io)
            for sv, t, row in recs:
                m = _message(sv, t, row) if _ok(row.get("SVclockBias")) else None
                if m is not None:
                    msgs.append(m)
            continue
        ds = _load(p)
        if ds.attrs.get("rinextype") != "nav":
            raise RinexError(f"{p}: not a navigation file (RINEX type {ds.attrs.get('rinextype')!r})")
        for k, v in ds.attrs.items():
            if k.startswith("ionospheric_corr_"):
                iono[k.split("_")[-1]] = np.asarray(v, float)
        for s in map(str, ds.sv.values):
            sub = ds.sel(sv=s)
            for i, t in enumerate(sub.time.values):
                row = {k: float(sub[k].values[i]) for k in sub.data_vars
                       if np.issubdtype(sub[k].dtype, np.number)}
                if not _ok(row.get("SVclockBias")):
                    continue
                m = _message(s, t, row)
                if m is not None:
                    msgs.append(m)
    if not msgs:
        raise RinexError(f"no usable broadcast message in {', '.join(map(str, paths))}")
    return Ephemerides(msgs), iono


def _message(sv: str, t, r: dict):
    sys = sv[0]
    if sys == "R":
        if not all(_ok(r.get(k)) for k in ("X", "Y", "Z", "dX", "dY", "dZ")):
            return None
        tb = _tow(np.datetime64(t, "ns") + np.timedelta64(leap_seconds(t), "s"), GPS_EPOCH)
        return Glonass(sv, tb, np.array([r["X"], r["Y"], r["Z"]]), np.array([r["dX"], r["dY"], r["dZ"]]),
                       np.array([r.get("dX2", 0.0), r.get("dY2", 0.0), r.get("dZ2", 0.0)]),
                       r["SVclockBias"], r.get("SVrelFreqBias", 0.0), int(r.get("FreqNum", 0)),
                       r.get("health", 0.0) == 0)
    if sys not in ("G", "E", "C", "J"):
        return None
    need = ("sqrtA", "Eccentricity", "Io", "Omega0", "omega", "M0", "Toe")
    if not all(_ok(r.get(k)) for k in need):
        return None
    if sys == "E":
        src = int(r.get("DataSrc", 1))
        if not src & 1:          # F/NAV (E5a): the E1 user takes the I/NAV message
            return None
        gd, healthy = r.get("BGDe5b", 0.0), int(r.get("health", 0)) == 0
    elif sys == "C":
        gd, healthy = r.get("TGD1", 0.0), r.get("SatH1", 0.0) == 0
    else:
        gd, healthy = r.get("TGD", 0.0), r.get("health", 0.0) == 0
    toc = _tow(t, BDT_EPOCH if sys == "C" else GPS_EPOCH)
    return Kepler(sv, toc, r["Toe"], r["SVclockBias"], r.get("SVclockDrift", 0.0),
                  r.get("SVclockDriftRate", 0.0), r["sqrtA"], r["Eccentricity"], r["Io"], r["Omega0"],
                  r["omega"], r["M0"], r.get("DeltaN", 0.0), r.get("OmegaDot", 0.0), r.get("IDOT", 0.0),
                  r.get("Cuc", 0.0), r.get("Cus", 0.0), r.get("Crc", 0.0), r.get("Crs", 0.0),
                  r.get("Cic", 0.0), r.get("Cis", 0.0), gd if _ok(gd) else 0.0, healthy)


__all__ = ["Observations", "RinexError", "carrier_hz", "choose_signals", "gps_seconds", "header_signals",
           "obs_time_span", "parse_signals", "read_nav", "read_obs"]
