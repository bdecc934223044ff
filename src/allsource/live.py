"""`allsource live`: the estimator driven by JSON lines, from stdin or a
local socket, so that any robot stack can use it without ROS.

The protocol (its version is PROTOCOL; docs/live.md states it in full): one
JSON object a line each way. In: a reading {"sensor", "t", "value",
optional "t_arrival", "cov"}, {"advance": t} or {"finish": true}. Out: a
"ready" line first, a "solution" line per periodic update (and with predict
a "prediction" line per IMU reading), a "refused" line for every reading the
estimator refused and an "error" line for every line that is not a message
of the protocol, each with its input line number; at the finish the last
solutions and the "rejections" counts. No input ends the session but the
finish (or, on stdin, the end of the input).

Over a socket (`serve`: a Unix socket path, or a TCP port on 127.0.0.1) one
client at a time is served; a second one is refused with an error line. A
client that goes away leaves the estimator as it was for the next one.
"""

from __future__ import annotations

import json
import select
import selectors
import socket
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
from scipy.spatial.transform import Rotation

from .measurement import Measurement
from .rig import Rig

PROTOCOL = 1
MAX_LINE_BYTES = 1 << 20   # a longer line is answered with an error and skipped
LIVE_HISTORY = 3600        # solutions and archived states a session keeps unless the rig's estimator.history says
SEND_TIMEOUT_S = 10.0      # a client that reads nothing for this long is dropped
READING_KEYS = {"sensor", "t", "value", "t_arrival", "cov"}


class BadLine(ValueError):
    """A line that is not a message of the protocol."""


@dataclass(frozen=True)
class LineReading(Measurement):
    """A reading with the input line it came on, for the answer to its refusal."""
    line: int = 0


def live_rig(rig: Rig) -> Rig:
    """The rig with the live session's bounded history, unless it sets one."""
    if rig.estimator.history is not None:
        return rig
    return rig.model_copy(update={"estimator": rig.estimator.model_copy(update={"history": LIVE_HISTORY})})


def _number(d: dict, key: str) -> float:
    x = d[key]
    if type(x) not in (int, float):   # bool is not a time
        raise BadLine(f'"{key}" must be a number, got {type(x).__name__}')
    try:
        return float(x)
    except OverflowError:
        raise BadLine(f'"{key}" is too large for a 64-bit float') from None


def _array(x, key: str) -> np.ndarray:
    try:
        return np.asarray(x, dtype=float)
    except OverflowError:
        raise BadLine(f'"{key}" holds a number too large for a 64-bit float') from None
    except (TypeError, ValueError) as e:
        raise BadLine(f'"{key}" must be numbers: {e}') from None


def parse(raw: bytes | str, n: int) -> dict:
    """One input line as a message: {"advance": t}, {"finish": True} or
    {"reading": LineReading}; BadLine says why it is none of them."""
    if isinstance(raw, bytes):
        try:
            raw = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise BadLine(f"not UTF-8 ({e.reason} at byte {e.start})") from None
    try:
        d = json.loads(raw)
    except RecursionError:
        raise BadLine("JSON nested too deep") from None
    except ValueError as e:
        raise BadLine(f"not JSON: {e}") from None
    if not isinstance(d, dict):
        raise BadLine(f"a line is one JSON object, got {type(d).__name__}")
    if "advance" in d or "finish" in d:
        if len(d) != 1:
            raise BadLine('"advance" and "finish" stand alone')
        if "finish" in d:
            if d["finish"] is not True:
                raise BadLine('"finish" must be true')
            return {"finish": True}
        return {"advance": _number(d, "advance")}
    missing = [k for k in ("sensor", "t", "value") if k not in d]
    if missing:
        raise BadLine(f"a reading needs {', '.join(missing)}")
    unknown = sorted(set(d) - READING_KEYS)
    if unknown:
        raise BadLine(f"unknown field {', '.join(map(repr, unknown))} "
                      f"(a reading has {', '.join(sorted(READING_KEYS))})")
    if not isinstance(d["sensor"], str):
        raise BadLine(f'"sensor" must be a string, got {type(d["sensor"]).__name__}')
    t = _number(d, "t")
    t_arrival = _number(d, "t_arrival") if "t_arrival" in d else t
    cov = None if d.get("cov") is None else _array(d["cov"], "cov").reshape(-1)
    return {"reading": LineReading(d["sensor"], t, t_arrival, _array(d["value"], "value"), cov, line=n)}


def _pose(kind: str, t: float, pose, vel, cov) -> dict:
    return {"type": kind, "t": t, "position": [float(x) for x in pose.translation()],
            "quaternion_xyzw": [float(x) for x in Rotation.from_matrix(pose.rotation().matrix()).as_quat()],
            "velocity": [float(x) for x in np.asarray(vel)], "position_cov": np.asarray(cov).round(12).tolist()}


def solution_line(s) -> dict:
    d = _pose("solution", s.t, s.pose, s.velocity, s.position_cov)
    d["t_update"] = s.t_update
    if s.covariance is not None:
        d["covariance"] = np.asarray(s.covariance).round(12).tolist()
    for k in ("health", "health_reason"):   # the integrity monitor's verdict, where there is one
        v = getattr(s, k, None)
        if v is not None:
            d[k] = v
    return d


class Session:
    """The estimator behind the protocol: a line in, its answers out. It
    outlives a client's connection, so the next client goes on from the same
    state."""

    def __init__(self, est, predict: bool = False, sinks=(),
                 errors: Callable[[str], None] = lambda s: sys.stderr.write(s + "\n")):
        self.est = est
        self.predict = predict
        self.sinks = sinks
        self.errors = errors
        self.finished = False
        self.imu_ids = {s.id for s in est.rig.sensors if s.type == "imu"}
        self._refused: list[dict] = []
        est.intake.ledger.listener = self._note

    def _note(self, m: Measurement, reason: str, detail: str) -> None:
        d = {"type": "refused", "line": getattr(m, "line", None),
             "sensor": m.sensor_id if isinstance(m.sensor_id, str) else None, "reason": reason}
        if detail:
            d["detail"] = detail
        self._refused.append(d)

    def ready(self) -> dict:
        est = self.est
        return {"type": "ready", "protocol": PROTOCOL, "sensors": {s.id: s.type for s in est.rig.sensors},
                "active": sorted(est.active), "output_rate_hz": est.cfg.output_rate_hz, "clock": est.clock,
                "history": est.cfg.history}

    def _error(self, n: int | None, msg: str) -> dict:
        self.errors(f"line {n}: skipped: {msg}" if n is not None else f"error: {msg}")
        return {"type": "error", "line": n, "message": msg}

    def line(self, raw: bytes | str | None, n: int) -> list[dict]:
        """The answers to input line n (None: a line too long to read)."""
        if raw is None:
            return [self._error(n, f"line longer than {MAX_LINE_BYTES} bytes")]
        if not raw.strip():
            return []
        if self.finished:
            return [self._error(n, "the session is finished")]
        try:
            msg = parse(raw, n)
        except BadLine as e:
            return [self._error(n, str(e))]
        return self.take(msg, n)

    def take(self, msg: dict, n: int | None = None) -> list[dict]:
        """The answers to one parsed message ({"reading": Measurement},
        {"advance": t} or {"finish": True}; n: its line, if it came on one),
        for a caller that makes readings itself (a ROS node)."""
        if "finish" in msg:
            return self.finish()
        try:
            if "advance" in msg:
                sols = self.est.advance(msg["advance"])
            else:
                sols = self.est.process(msg["reading"])
        except ValueError as e:   # an advance() the estimator refuses
            return self._take_refused() + [self._error(n, str(e))]
        except Exception as e:  # noqa: BLE001 - a defect must not end a live session
            self.errors(traceback.format_exc())
            return self._take_refused() + [self._error(n, f"internal error: {type(e).__name__}: {e}")]
        out = self._take_refused() + self._solutions(sols)
        if self.predict and "reading" in msg and msg["reading"].sensor_id in self.imu_ids:
            try:
                pr = self.est.predict(msg["reading"].t_valid)
            except (RuntimeError, ValueError):
                pass   # nothing solved yet, or a reading before the latest solved state
            else:
                out.append(_pose("prediction", pr.t, pr.pose, pr.velocity, pr.position_cov))
        return out

    def finish(self) -> list[dict]:
        """The last solutions and the counts of everything refused."""
        self.finished = True
        out = self._solutions(self.est.finish())
        out = self._take_refused() + out
        counts = {f"{k[0]}: {k[1]}": v for k, v in self.est.rejections.items()}
        return out + [{"type": "rejections", "counts": counts}]

    def _take_refused(self) -> list[dict]:
        out, self._refused = self._refused, []
        return out

    def _solutions(self, sols) -> list[dict]:
        for s in sols:
            for sk in self.sinks:
                sk.solution(s)
        return [solution_line(s) for s in sols]


def run_lines(est, lines: Iterable[bytes | str | None], write: Callable[[dict], None], predict: bool = False,
              errors: Callable[[str], None] = lambda s: sys.stderr.write(s + "\n"), sinks=()) -> None:
    """One session over the lines of a stream (None: a line too long to read):
    the ready line, the answers to each line, and the finish at a finish
    message or the end of the input."""
    session = Session(est, predict, sinks, errors)
    write(session.ready())
    for n, raw in enumerate(lines, start=1):
        for d in session.line(raw, n):
            write(d)
        if session.finished:
            return
    for d in session.finish():
        write(d)


class LineSplitter:
    """Bytes as they come, cut into lines; a line longer than MAX_LINE_BYTES
    comes out as None (its bytes are dropped up to its end)."""

    def __init__(self):
        self._buf = bytearray()
        self._skipping = False

    def feed(self, data: bytes) -> list[bytes | None]:
        out: list[bytes | None] = []
        self._buf += data
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                if len(self._buf) > MAX_LINE_BYTES:
                    if not self._skipping:
                        out.append(None)
                    self._skipping = True
                    self._buf.clear()
                return out
            line = bytes(self._buf[:i])
            del self._buf[:i + 1]
            if self._skipping:
                self._skipping = False
            elif len(line) > MAX_LINE_BYTES:
                out.append(None)
            else:
                out.append(line)

    def rest(self) -> list[bytes]:
        """A last line without its newline, at the end of the input."""
        line, self._buf = bytes(self._buf), bytearray()
        return [line] if line and not self._skipping else []


def read_lines(stream) -> Iterable[bytes | None]:
    """The lines of a binary stream (stdin's buffer), as each arrives."""
    split = LineSplitter()
    read = getattr(stream, "read1", stream.read)
    while True:
        data = read(65536)
        if not data:
            break
        yield from split.feed(data)
    yield from split.rest()


def _listen(address: str | int) -> tuple[socket.socket, object]:
    if isinstance(address, int):
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", address))
        return srv, srv.getsockname()[1]
    path = Path(address)
    if path.exists():
        if not path.is_socket():
            raise ValueError(f"{path} exists and is not a socket")
        path.unlink()   # a stale socket of an earlier run
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(path))
    return srv, str(path)


def _send(conn: socket.socket, answers: list[dict]) -> None:
    if answers:
        conn.sendall("".join(json.dumps(d) + "\n" for d in answers).encode())


class _Client:
    def __init__(self, conn: socket.socket):
        conn.settimeout(SEND_TIMEOUT_S)   # recv only runs when the selector says there are bytes
        self.conn = conn
        self.split = LineSplitter()
        self.n = 0

    def lines(self, data: bytes):
        for raw in self.split.feed(data):
            self.n += 1
            yield raw, self.n


def serve(est, address: str | int, predict: bool = False, ready: Callable[[object], None] | None = None,
          sinks=(), errors: Callable[[str], None] = lambda s: sys.stderr.write(s + "\n")) -> None:
    """Serve the session on a Unix socket (a path) or a TCP port on 127.0.0.1
    (an int; 0 picks a free one), one client at a time, until a client sends
    {"finish": true}. `ready(address)` is called once listening."""
    srv, where = _listen(address)
    session = Session(est, predict, sinks, errors)
    sel = selectors.DefaultSelector()
    client: _Client | None = None

    def drop(why: str) -> None:
        nonlocal client
        errors(f"client {why}; the estimator keeps its state for the next one")
        sel.unregister(client.conn)
        client.conn.close()
        client = None

    try:
        srv.listen(4)
        sel.register(srv, selectors.EVENT_READ)
        if ready is not None:
            ready(where)
        while not session.finished:
            for key, _ in sel.select():
                if key.fileobj is srv:
                    conn, _ = srv.accept()
                    if client is not None and not _alive(client.conn):
                        drop("disconnected")   # before this one could be told: it reconnects
                    if client is not None:
                        _refuse(conn, errors)
                        continue
                    client = _Client(conn)
                    sel.register(conn, selectors.EVENT_READ)
                    try:
                        _send(conn, [session.ready()])
                    except OSError:
                        drop("went away")
                    continue
                if client is None or key.fileobj is not client.conn:
                    continue
                try:
                    data = client.conn.recv(65536)
                except OSError:
                    data = b""
                if not data:
                    drop("disconnected")
                    continue
                try:
                    for raw, n in client.lines(data):
                        _send(client.conn, session.line(raw, n))
                        if session.finished:
                            break
                except OSError:   # the client went away mid-answer; what it sent is taken
                    drop("went away")
    finally:
        if client is not None:
            client.conn.close()
        sel.close()
        srv.close()
        if not isinstance(address, int):
            Path(address).unlink(missing_ok=True)


def _alive(conn: socket.socket) -> bool:
    """False when the peer closed or reset the connection (bytes it sent are still to be read)."""
    try:
        if not select.select([conn], [], [], 0)[0]:
            return True   # nothing to read: not closed
        return conn.recv(1, socket.MSG_PEEK) != b""
    except OSError:
        return False


def _refuse(conn: socket.socket, errors: Callable[[str], None]) -> None:
    msg = "another client is connected: one client at a time"
    errors(f"refused a client: {msg}")
    try:
        conn.settimeout(1.0)
        _send(conn, [{"type": "error", "line": None, "message": msg}])
    except OSError:
        pass
    finally:
        conn.close()


__all__ = ["PROTOCOL", "BadLine", "LineReading", "Session", "live_rig", "parse", "read_lines", "run_lines",
           "serve", "solution_line"]
