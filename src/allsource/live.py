"""`allsource live`: the estimator driven by JSON lines, from stdin or a
local socket, so that any robot stack can use it without ROS.

In, one object a line: a reading {"sensor": id, "t": t_valid, "value": [...],
optional "t_arrival", "cov"} or {"advance": t}. Out, one a line: each solution
{"type": "solution", "t", "t_update", "position", "quaternion_xyzw",
"velocity", "position_cov"} and, with predict, a {"type": "prediction", ...}
at each IMU reading's time. A malformed line gets {"type": "error", "line",
"message"} (and on stderr) and is skipped; the run goes on. The end of the
input finishes the run: the last solutions, then {"type": "rejections", ...}.

Over a socket (`serve`: a Unix socket path, or a TCP port on 127.0.0.1) one
client at a time sends readings and reads the answers on the same
connection; when it closes, the run finishes and the server returns.
"""

from __future__ import annotations

import json
import socket
import sys
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
from scipy.spatial.transform import Rotation

from .measurement import Measurement


def _solution(kind: str, t: float, pose, vel, cov, extra=None) -> dict:
    d = {"type": kind, "t": t, "position": [float(x) for x in pose.translation()],
         "quaternion_xyzw": [float(x) for x in Rotation.from_matrix(pose.rotation().matrix()).as_quat()],
         "velocity": [float(x) for x in np.asarray(vel)], "position_cov": np.asarray(cov).round(12).tolist()}
    d.update(extra or {})
    return d


def run_lines(est, lines: Iterable[str], write: Callable[[dict], None], predict: bool = False,
              errors: Callable[[str], None] = lambda s: sys.stderr.write(s + "\n"), sinks=()) -> None:
    """Feed the estimator line by line, writing what it produces (and giving
    each solution to the viewers in `sinks`, viz.py)."""
    imu_ids = {s.id for s in est.rig.sensors if s.type == "imu"}
    for n, line in enumerate(lines, start=1):
        line = line.strip()
        if not line:
            continue
        try:
            d = json.loads(line)
            if not isinstance(d, dict):
                raise ValueError("a line is one JSON object")
            if "advance" in d:
                sols = est.advance(float(d["advance"]))
            else:
                cov = d.get("cov")
                m = Measurement(d["sensor"], d["t"], d.get("t_arrival", d["t"]), np.asarray(d["value"], dtype=float),
                                None if cov is None else np.asarray(cov, dtype=float).reshape(-1))
                sols = est.process(m)
        except (ValueError, KeyError, TypeError) as e:
            msg = f"line {n}: skipped: {type(e).__name__}: {e}"
            errors(msg)
            write({"type": "error", "line": n, "message": msg})
            continue
        for s in sols:
            write(_solution("solution", s.t, s.pose, s.velocity, s.position_cov, {"t_update": s.t_update}))
            for sk in sinks:
                sk.solution(s)
        if predict and d.get("sensor") in imu_ids:
            try:
                pr = est.predict(float(d["t"]))
            except (RuntimeError, ValueError):
                continue
            write(_solution("prediction", pr.t, pr.pose, pr.velocity, pr.covariance[3:6, 3:6]))
    for s in est.finish():
        write(_solution("solution", s.t, s.pose, s.velocity, s.position_cov, {"t_update": s.t_update}))
        for sk in sinks:
            sk.solution(s)
    write({"type": "rejections", "counts": {f"{k[0]}: {k[1]}": v for k, v in est.rejections.items()}})


def serve(est, address: str | int, predict: bool = False, ready: Callable[[object], None] | None = None,
          sinks=()) -> None:
    """One client session on a Unix socket (a path) or a TCP port on 127.0.0.1
    (an int; 0 picks a free one). `ready(address)` is called once listening."""
    if isinstance(address, int):
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind(("127.0.0.1", address))
        where = srv.getsockname()[1]
    else:
        path = Path(address)
        if path.exists():
            if not path.is_socket():
                raise ValueError(f"{path} exists and is not a socket")
            path.unlink()   # a stale socket of an earlier run
        srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        srv.bind(str(path))
        where = str(path)
    try:
        srv.listen(1)
        if ready is not None:
            ready(where)
        conn, _ = srv.accept()
        with conn, conn.makefile("r", encoding="utf-8") as rd, conn.makefile("w", encoding="utf-8") as wr:
            def write(d):
                wr.write(json.dumps(d) + "\n")
                wr.flush()
            try:
                run_lines(est, rd, write, predict, sinks=sinks)
            except (BrokenPipeError, ConnectionResetError):
                pass   # the client went away: nothing left to answer
    finally:
        srv.close()
        if not isinstance(address, int):
            Path(address).unlink(missing_ok=True)


__all__ = ["run_lines", "serve"]
