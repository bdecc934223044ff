"""The Measurement record and the measurement log (Parquet, or CSV for people).

Every source (simulator, dataset converter, ROS bag, live API) produces
Measurements; every tool reads them. The log schema is documented in
docs/measurement_log.md and versioned by LOG_VERSION.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

LOG_VERSION = 1
_VERSION_KEY = b"allsource_log_version"


@dataclass(frozen=True)
class Measurement:
    """One sensor reading.

    t_valid is the time the reading describes; t_arrival is when it reached
    the estimator (t_arrival >= t_valid). The layout of `value` is defined by
    the sensor type (see docs/sensors.md). `covariance`, when given, replaces
    the rig's noise for this reading: row-major len(value)**2 entries, or
    len(value) (a diagonal), or 1 (one variance for every component).
    """

    sensor_id: str
    t_valid: float
    t_arrival: float
    value: np.ndarray
    covariance: np.ndarray | None = field(default=None)

    @staticmethod
    def make(sensor_id: str, t_valid: float, value, t_arrival: float | None = None,
             covariance=None) -> "Measurement":
        v = np.atleast_1d(np.asarray(value, dtype=float))
        c = None if covariance is None else np.asarray(covariance, dtype=float).reshape(-1)
        return Measurement(str(sensor_id), float(t_valid),
                           float(t_valid if t_arrival is None else t_arrival), v, c)

    def covariance_matrix(self) -> np.ndarray | None:
        """The reading's covariance as an n x n matrix: given in full (n*n entries),
        as a diagonal (n entries) or as one variance for every component (1 entry)."""
        if self.covariance is None:
            return None
        n = len(self.value)
        c = np.asarray(self.covariance, float).reshape(-1)
        if c.size == n * n:
            return c.reshape(n, n)
        if c.size == n:
            return np.diag(c)
        if c.size == 1:
            return np.eye(n) * c[0]
        raise ValueError(f"covariance of {c.size} entries for a value of {n} (give {n * n}, {n} or 1)")


_SCHEMA = pa.schema([
    ("sensor_id", pa.string()),
    ("t_valid", pa.float64()),
    ("t_arrival", pa.float64()),
    ("value", pa.list_(pa.float64())),
    ("covariance", pa.list_(pa.float64())),
], metadata={_VERSION_KEY: str(LOG_VERSION).encode()})


class LogFormatError(ValueError):
    """The file is not a measurement log this version can read."""


def sort_by_arrival(measurements: Iterable[Measurement]) -> list[Measurement]:
    """Arrival order, ties broken by validity time then sensor id (stable)."""
    return sorted(measurements, key=lambda m: (m.t_arrival, m.t_valid, m.sensor_id))


def write_log(path: str | Path, measurements: Iterable[Measurement]) -> Path:
    """Write a log; the suffix picks the format (.parquet or .csv)."""
    path = Path(path)
    ms = list(measurements)
    if path.suffix == ".csv":
        _write_csv(path, ms)
        return path
    table = pa.table({
        "sensor_id": [m.sensor_id for m in ms],
        "t_valid": np.array([m.t_valid for m in ms], dtype=float),
        "t_arrival": np.array([m.t_arrival for m in ms], dtype=float),
        "value": [m.value.tolist() for m in ms],
        "covariance": [None if m.covariance is None else m.covariance.tolist() for m in ms],
    }, schema=_SCHEMA)
    pq.write_table(table, path)
    return path


def read_log(path: str | Path) -> list[Measurement]:
    """Read a Parquet or CSV log, in the order it was written."""
    return list(iter_log(path))


def iter_log(path: str | Path) -> Iterator[Measurement]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"measurement log not found: {path}")
    if path.is_dir():
        raise LogFormatError(f"{path}: a folder, not a measurement log (.parquet or .csv)")
    if path.suffix == ".csv":
        yield from _read_csv(path)
        return
    if path.suffix in (".yaml", ".yml"):
        raise LogFormatError(f"{path}: a YAML file, not a measurement log (RIG and LOG in the wrong order?)")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        hint = "" if path.suffix == ".parquet" else " (a log is .parquet or .csv)"
        raise LogFormatError(f"{path}: not a Parquet measurement log{hint}: {e}") from e
    meta = table.schema.metadata or {}
    raw = meta.get(_VERSION_KEY, b"0")
    try:
        version = int(raw)
    except ValueError:
        raise LogFormatError(f"{path}: log version {raw.decode(errors='replace')!r} is not a number") from None
    if version != LOG_VERSION:
        raise LogFormatError(f"{path}: log version {version}, this reader reads {LOG_VERSION}")
    missing = {"sensor_id", "t_valid", "t_arrival", "value"} - set(table.column_names)
    if missing:
        raise LogFormatError(f"{path}: missing columns {sorted(missing)}")
    for name in ("value", "covariance"):
        if name in table.column_names:
            typ = table.schema.field(name).type
            lists = pa.types.is_list(typ) or pa.types.is_large_list(typ) or pa.types.is_fixed_size_list(typ)
            if lists and pa.types.is_nested(typ.value_type):
                raise LogFormatError(f"{path}: column {name} is {typ}: each cell must be one flat list of "
                                     "numbers (write [x, y, z], not [[x, y, z]]; a covariance row-major)")
    cols = table.to_pydict()
    covs = cols.get("covariance", [None] * table.num_rows)
    for row, (sid, tv, ta, val, cov) in enumerate(zip(cols["sensor_id"], cols["t_valid"], cols["t_arrival"],
                                                      cols["value"], covs)):
        try:
            if sid is None or tv is None or ta is None or val is None:
                raise ValueError("empty sensor_id, t_valid, t_arrival or value")
            m = Measurement(str(sid), float(tv), float(ta), np.asarray(val, dtype=float),
                            None if cov is None else np.asarray(cov, dtype=float))
        except (TypeError, ValueError) as e:
            raise LogFormatError(f"{path}: row {row}: {e}") from None
        yield m


_CSV_HEADER = ["sensor_id", "t_valid", "t_arrival", "value", "covariance"]


def _write_csv(path: Path, ms: list[Measurement]) -> None:
    with open(path, "w", newline="") as f:
        f.write(f"# allsource measurement log v{LOG_VERSION}\n")
        w = csv.writer(f)
        w.writerow(_CSV_HEADER)
        for m in ms:
            w.writerow([m.sensor_id, repr(m.t_valid), repr(m.t_arrival),
                        " ".join(repr(float(x)) for x in m.value),
                        "" if m.covariance is None else " ".join(repr(float(x)) for x in m.covariance)])


def _read_csv(path: Path) -> Iterator[Measurement]:
    try:
        with open(path, newline="", encoding="utf-8") as f:
            yield from _csv_rows(path, f)
    except UnicodeDecodeError as e:
        raise LogFormatError(f"{path}: not UTF-8 text (byte {e.object[e.start:e.start + 1]!r} at offset "
                             f"{e.start}): a binary file given as a CSV log?") from None
    except csv.Error as e:   # an unclosed quote runs into the field size limit
        raise LogFormatError(f"{path}: malformed CSV ({e}): an unclosed quote?") from None


def _csv_rows(path: Path, f) -> Iterator[Measurement]:
    # comment lines are skipped, but the line numbers are the file's
    numbered = ((i, line) for i, line in enumerate(f, start=1) if not line.startswith("#"))
    current = [0]

    def lines():
        for i, line in numbered:
            current[0] = i
            yield line
    rows = csv.reader(lines())
    header = next(rows, None)
    if header is None or [h.strip() for h in header[:4]] != _CSV_HEADER[:4]:
        raise LogFormatError(f"{path}: CSV header must start with {','.join(_CSV_HEADER[:4])}")
    for row in rows:
        if not row:
            continue
        lineno = current[0]
        if any("\n" in x for x in row):
            raise LogFormatError(f"{path}: line {lineno}: a quoted field runs over several lines "
                                 "(an unclosed quote?)")
        if len(row) < 4:
            raise LogFormatError(f"{path}: line {lineno}: {len(row)} fields, expected at least 4 "
                                 f"({','.join(_CSV_HEADER[:4])})")
        try:
            cov = row[4].split() if len(row) > 4 and row[4].strip() else None
            yield Measurement(row[0].strip(), float(row[1]),
                              float(row[2]) if row[2].strip() else float(row[1]),
                              np.array([float(x) for x in row[3].split()]),
                              None if cov is None else np.array([float(x) for x in cov]))
        except ValueError as e:
            raise LogFormatError(f"{path}: line {lineno}: {e}") from None
