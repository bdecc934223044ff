"""The live protocol (docs/live.md): the answers to every kind of bad line, on
stdin and over a socket, through the real `allsource live` process; a
session outlives a dropped client; a second client is refused."""

import json
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow   # each test drives the live process or a full session
from hypothesis import HealthCheck, given, settings, strategies as st

from allsource.estimator import Estimator
from allsource.live import LIVE_HISTORY, MAX_LINE_BYTES, PROTOCOL, BadLine, live_rig, parse, run_lines, serve
from allsource.rig import dump_rig, parse_rig
from benchmarks.contract import RIG, good_stream

BIG = "9" * 400
ALLSOURCE = [sys.executable, "-m", "allsource.cli"]


def _clean(t_end=3.0) -> list[bytes]:
    return [json.dumps({"sensor": m.sensor_id, "t": m.t_valid, "value": m.value.tolist()}).encode()
            for m in good_stream(t_end=t_end)]


def _reference(lines) -> list[dict]:
    out = []
    run_lines(Estimator(live_rig(parse_rig(RIG))), lines, out.append, errors=lambda s: None)
    return out


def _junk(t: float) -> dict[str, bytes]:
    """Twenty kinds of bad line; t is the time of the good reading before it."""
    r = lambda **kw: json.dumps({"sensor": "gps", "t": t, "value": [0.0, 0.0, 0.0], **kw}).encode()  # noqa: E731
    return {
        "not_json": b"{not json",
        "array": b"[1, 2]",
        "empty_object": b"{}",
        "huge_advance": f'{{"advance": {BIG}}}'.encode(),
        "huge_t": f'{{"sensor": "gps", "t": {BIG}, "value": [0, 0, 0]}}'.encode(),
        "huge_value": f'{{"sensor": "gps", "t": {t}, "value": [{BIG}, 0, 0]}}'.encode(),
        "huge_cov": f'{{"sensor": "gps", "t": {t}, "value": [0, 0, 0], "cov": [{BIG}]}}'.encode(),
        "deep": b"[" * 100_000 + b"]" * 100_000,
        "list_id": r(sensor=["imu"]),
        "object_id": r(sensor={"imu": 1}),
        "not_utf8": b'{"sensor": "gps\xff\xfe", "t": 1}',
        "unknown_sensor": r(sensor="lidar"),
        "nan_value": f'{{"sensor": "gps", "t": {t}, "value": [NaN, 0, 0]}}'.encode(),
        "wrong_size": r(value=[0.0, 0.0]),
        "string_time": r(t="soon"),
        "typo_field": r(t_arival=t),
        "bad_cov": r(cov=[-1, 0, 0, 0, -1, 0, 0, 0, -1]),
        "wrong_clock": r(t_arrival=1.7e9),
        "too_old": r(t=t - 50.0),
        "too_long": b'{"sensor": "gps", "pad": "' + b"x" * (MAX_LINE_BYTES + 10) + b'"}',
    }


def _with_junk(clean: list[bytes], places=(0.02, 0.5, 0.98)) -> tuple[list[bytes], set[int]]:
    """Each kind of junk at each place (a share of the stream); the line numbers of the junk."""
    out, bad = list(clean), []
    for share in places:
        i = max(1, int(share * len(clean)))
        t = json.loads(clean[i - 1])["t"]
        bad += [(i, j) for j in _junk(t).values()]
    for i, j in sorted(bad, key=lambda x: -x[0]):
        out.insert(i, j)
    junk_lines = {n for n, line in enumerate(out, start=1) if line not in set(clean)}
    return out, junk_lines


def _answers(out: list[dict]) -> list[int]:
    return sorted(d["line"] for d in out if d["type"] in ("error", "refused"))


def _solutions(out: list[dict]) -> np.ndarray:
    return np.array([d["position"] + d["velocity"] + [d["t"], d["t_update"]] for d in out if d["type"] == "solution"])


@pytest.fixture(scope="module")
def rig_file(tmp_path_factory):
    return dump_rig(parse_rig(RIG), tmp_path_factory.mktemp("live") / "rig.yaml")


def _env():
    # a strict locale: stdin is read as bytes, so a bad byte is one bad line
    return {**os.environ, "LC_ALL": "C", "PYTHONUTF8": "0"}


def _stdin_run(rig_file, lines: list[bytes], *args) -> tuple[subprocess.CompletedProcess, list[dict]]:
    p = subprocess.run(ALLSOURCE + ["live", str(rig_file), *args], input=b"\n".join(lines) + b"\n",
                       capture_output=True, env=_env(), timeout=300)
    return p, [json.loads(x) for x in p.stdout.splitlines()]


# ---------------------------------------------------------------------------- the parser


@pytest.mark.parametrize("line, why", [
    (f'{{"advance": {BIG}}}', "too large"),
    (f'{{"sensor": "gps", "t": 1, "value": [0, 0, {BIG}]}}', "too large"),
    ('{"sensor": "gps", "t": true, "value": [0, 0, 0]}', "must be a number"),
    ('{"sensor": "gps", "t": 1, "value": "abc"}', "must be numbers"),
    ('{"sensor": "gps", "t": 1}', "needs value"),
    ('{"advance": 1, "sensor": "gps"}', "stand alone"),
    ('{"finish": 1}', "must be true"),
    ("[" * 100_000, "nested too deep"),
])
def test_a_line_that_is_no_message_is_refused_with_its_reason(line, why):
    with pytest.raises(BadLine, match=why):
        parse(line, 1)


def test_a_reading_carries_its_line_number():
    m = parse(b'{"sensor": "gps", "t": 1, "t_arrival": 1.5, "value": [1, 2, 3], "cov": [[1, 0, 0], [0, 1, 0], '
              b'[0, 0, 1]]}', 7)["reading"]
    assert (m.line, m.sensor_id, m.t_valid, m.t_arrival) == (7, "gps", 1.0, 1.5)
    assert m.value.tolist() == [1, 2, 3] and m.covariance.shape == (9,)


def test_every_refused_reading_is_answered_with_its_line_even_when_refused_later():
    """A reading held ahead of the clock is refused when two later ones contradict
    it: the answer still names its own line."""
    clean = _clean()
    lines = list(clean)
    t = json.loads(lines[99])["t"]
    lines.insert(100, json.dumps({"sensor": "gps", "t": t + 5.0, "value": [0, 0, 0]}).encode())   # line 101
    t2 = json.loads(lines[149])["t"]
    lines.insert(150, json.dumps({"sensor": "lidar", "t": t2, "value": [0, 0, 0]}).encode())      # line 151
    out = _reference(lines)
    refused = [d for d in out if d["type"] == "refused"]
    assert [(d["line"], d["sensor"]) for d in refused] == [(101, "gps"), (151, "lidar")]
    assert "ahead" in refused[0]["reason"] and refused[1]["reason"] == "unknown sensor"
    np.testing.assert_allclose(_solutions(out), _solutions(_reference(clean)), atol=1e-9)


def test_the_session_starts_with_a_ready_line_and_ends_with_the_counts():
    out = _reference(_clean(2.0))
    assert out[0] == {"type": "ready", "protocol": PROTOCOL, "sensors": {"imu": "imu", "gps": "gps",
                                                                         "baro": "barometer"},
                      "active": ["baro", "gps", "imu"], "output_rate_hz": 1.0, "clock": 0.0,
                      "history": LIVE_HISTORY}
    assert out[-1] == {"type": "rejections", "counts": {}}
    assert len(_solutions(out)) == 2   # the updates at 1 s and 2 s


def test_a_finish_message_ends_the_session():
    lines = _clean(2.0)
    out = _reference(lines[:150] + [b'{"finish": true}'] + lines[150:])
    assert out == _reference(lines[:150])   # nothing after the finish is read


# ---------------------------------------------------------------------------- the real process


def test_the_process_survives_each_reproducer_and_answers_it(rig_file):
    """The issue's reproducers, through `allsource live --predict` under a strict
    locale: exit 0, one error line each, every reading after them taken."""
    clean = _clean()
    bad = [f'{{"advance": {BIG}}}'.encode(),
           f'{{"sensor": "imu", "t": {BIG}, "value": [0, 0, 9.81, 0, 0, 0]}}'.encode(),
           b'{"sensor": "gps", "t": 1.0, "value": [' + BIG.encode() + b', 0, 0]}',
           b'{"sensor": "gps", "t": 1.0, "value": [0, 0, 0], "cov": [' + BIG.encode() + b']}',
           b"[" * 100_000 + b"]" * 100_000, b'{"sensor": ["imu"], "t": 1.0, "value": [0, 0, 9.81, 0, 0, 0]}',
           b'{"sensor": {"a": 1}, "t": 1.0, "value": [0, 0, 9.81, 0, 0, 0]}', b'{"sensor": "\xff", "t": 1}']
    lines = clean[:100] + bad + clean[100:]
    p, out = _stdin_run(rig_file, lines, "--predict")
    assert p.returncode == 0, p.stderr.decode()[-2000:]
    assert _answers(out) == list(range(101, 101 + len(bad)))
    assert all(d["type"] == "error" for d in out if d.get("line") in range(101, 109))
    assert b"Traceback" not in p.stderr and b"line 105: skipped: JSON nested too deep" in p.stderr
    ref = _reference(clean)
    np.testing.assert_allclose(_solutions(out), _solutions(ref), atol=1e-9)
    assert out[-1] == {"type": "rejections", "counts": {}}


def _start_server(rig_file, *args):
    p = subprocess.Popen(ALLSOURCE + ["live", str(rig_file), *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=_env())
    line = p.stderr.readline().decode()
    assert line.startswith("listening on "), line + p.stderr.read().decode()
    err = []
    threading.Thread(target=lambda: err.extend(p.stderr), daemon=True).start()
    return p, int(line.split()[-1]), err


class _Reader:
    """The answers of one connection, read as they come."""

    def __init__(self, conn):
        self.rd = conn.makefile("rb")
        self.got: list[dict] = []

    def until(self, pred) -> list[dict]:
        for raw in self.rd:
            self.got.append(json.loads(raw))
            if pred(self.got[-1]):
                break
        return self.got


def _send_while_reading(conn, data: bytes) -> threading.Thread:
    """Send from a thread: the server answers while it reads, so a client that
    only sends would fill both buffers."""
    th = threading.Thread(target=conn.sendall, args=(data,), daemon=True)
    th.start()
    return th


def _tcp_session(port, lines, drop_after: int):
    """Sends the lines over TCP: drops the connection (a reset) after line
    drop_after once its answer came, reconnects and sends the rest, then the
    finish; a second client tries to connect meanwhile. The answers, renumbered
    to the line numbers of the whole stream."""
    first = socket.create_connection(("127.0.0.1", port))
    r1 = _Reader(first)
    assert r1.until(lambda d: True)[0]["type"] == "ready"
    second = socket.create_connection(("127.0.0.1", port))
    refusal = [json.loads(x) for x in second.makefile("rb")]
    second.close()
    sending = _send_while_reading(first, b"\n".join(lines[:drop_after]) + b"\n")
    r1.until(lambda d: d.get("line") == drop_after)
    sending.join()
    first.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    r1.rd.close()   # (the socket closes once its file does)
    first.close()   # a reset, not a finish
    again = socket.create_connection(("127.0.0.1", port))
    r2 = _Reader(again)
    ready = r2.until(lambda d: True)[0]
    sending = _send_while_reading(again, b"\n".join(lines[drop_after:]) + b'\n{"finish": true}\n')
    r2.until(lambda d: d["type"] == "rejections")
    sending.join()
    again.close()
    got = r1.got + [dict(d, line=d["line"] + drop_after) if d.get("line") else d for d in r2.got[1:]]
    return got, refusal, ready


@pytest.mark.slow
def test_twenty_kinds_of_junk_at_three_places_on_stdin_and_over_tcp(rig_file):
    """The issue's check: 20 kinds of bad line, each at 3 places in a valid stream,
    on stdin and over TCP with a dropped connection and a reconnect: no process
    death, one answer for each bad line, the clean feed's solutions."""
    clean = _clean(6.0)
    lines, junk_lines = _with_junk(clean)
    assert len(junk_lines) == 60
    ref = _reference(clean)
    assert _answers(ref) == []

    p, out = _stdin_run(rig_file, lines)
    assert p.returncode == 0, p.stderr.decode()[-2000:]
    assert _answers(out) == sorted(junk_lines)
    np.testing.assert_allclose(_solutions(out), _solutions(ref), atol=1e-9)

    srv, port, err = _start_server(rig_file, "--tcp", "0")
    try:
        drop_after = max(n for n in junk_lines if n < len(lines) // 2)   # a bad line halfway
        got, refusal, ready = _tcp_session(port, lines, drop_after)
        assert srv.wait(60) == 0
    finally:
        srv.kill()
    assert refusal == [{"type": "error", "line": None, "message": "another client is connected: one client at a time"}]
    assert ready["type"] == "ready" and ready["clock"] > 1.0   # the state the first client left
    assert _answers(got) == sorted(junk_lines)
    np.testing.assert_allclose(_solutions(got), _solutions(ref), atol=1e-9)
    assert got[-1]["type"] == "rejections"
    text = b"".join(err).decode()
    assert "refused a client" in text and "keeps its state" in text and "Traceback" not in text
    assert srv.stdout.read() == b""   # the errors go to stderr, the answers to the client


# a line that can be no message of the protocol, or a reading the estimator must refuse
_text = st.text(st.characters(blacklist_characters="\n\r"), min_size=1).filter(lambda s: s.strip())
_letters = st.text(st.characters(whitelist_categories=("Lu", "Ll")), max_size=5)   # at most NaN or inf as a number
_json_value = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
                           lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=3), c, max_size=3),
                           max_leaves=8)
_bad_field = st.one_of(st.none(), st.booleans(), st.lists(_letters, min_size=1, max_size=4),
                       st.dictionaries(_letters, st.integers(), max_size=2))


def _reading(**kw) -> bytes:
    return json.dumps({"sensor": "gps", "t": 1.0, "value": [0, 0, 0], **kw}).encode()


_junk_line = st.one_of(
    _text.map(str.encode),
    st.binary(min_size=1).filter(lambda b: b"\n" not in b).map(lambda b: b"\xff" + b),
    _json_value.filter(lambda v: not isinstance(v, dict)).map(lambda v: json.dumps(v).encode()),
    st.tuples(st.sampled_from(["t", "t_arrival", "value"]), _bad_field).map(lambda kv: _reading(**{kv[0]: kv[1]})),
    st.tuples(st.text(min_size=1).filter(lambda k: k not in ("sensor", "t", "value", "t_arrival", "cov")),
              _json_value).map(lambda kv: _reading(**{kv[0]: kv[1]})),
    st.text().filter(lambda s: s not in ("imu", "gps", "baro")).map(lambda s: _reading(sensor=s)),
)


@pytest.mark.slow
@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(junk=st.lists(st.tuples(st.floats(0, 1), _junk_line), min_size=1, max_size=25))
def test_random_junk_lines_through_the_process_leave_the_clean_solutions(rig_file, junk):
    clean = _clean()
    lines = list(clean)
    for share, j in sorted(junk, key=lambda x: -x[0]):
        lines.insert(int(share * len(clean)), j)
    junk_lines = [n for n, line in enumerate(lines, start=1) if line not in set(clean)]
    p, out = _stdin_run(rig_file, lines)
    assert p.returncode == 0, p.stderr.decode()[-2000:]
    assert _answers(out) == junk_lines
    np.testing.assert_allclose(_solutions(out), _solutions(_reference(clean)), atol=1e-9)


# ---------------------------------------------------------------------------- sockets in-process


def _serve_thread(est, addr):
    where, err = [], []

    def go():
        try:
            serve(est, addr, ready=where.append, errors=lambda s: None)
        except Exception as e:  # noqa: BLE001 - reported to the test thread
            err.append(repr(e))
    th = threading.Thread(target=go, daemon=True)
    th.start()
    for _ in range(200):
        if where or err:
            break
        threading.Event().wait(0.05)
    assert where, err
    return th, where[0], err


@pytest.mark.parametrize("kind", ["unix", "tcp"])
def test_a_session_over_a_socket_equals_the_stdin_one(tmp_path, kind):
    """The same lines over a Unix socket or TCP on 127.0.0.1; a client that closes
    without a finish leaves the session to the next, which finishes it."""
    stream = _clean()
    stream.insert(100, b"[1, 2]")
    stream.insert(200, b"\xff\xfe")
    ref = _reference(stream)
    addr = 0 if kind == "tcp" else str(tmp_path / "live.sock")
    th, where, err = _serve_thread(Estimator(live_rig(parse_rig(RIG))), addr)

    def connect():
        if kind == "tcp":
            return socket.create_connection(("127.0.0.1", where))
        c = socket.socket(socket.AF_UNIX)
        c.connect(where)
        return c
    got = []
    for part, tail in ((stream[:250], b""), (stream[250:], b'{"finish": true}\n')):
        with connect() as c, c.makefile("rb") as rd:
            c.sendall(b"\n".join(part) + b"\n" + tail)
            c.shutdown(socket.SHUT_WR)
            got.append([json.loads(x) for x in rd])
    th.join(30)
    assert not th.is_alive() and not err
    assert got[0][0]["type"] == got[1][0]["type"] == "ready"
    assert [d["line"] for d in got[0] if d["type"] == "error"] == [101, 201]
    both = got[0] + got[1][1:]
    np.testing.assert_allclose(_solutions(both), _solutions(ref), atol=1e-9)
    assert both[-1] == ref[-1] and both[-1]["type"] == "rejections"
    if kind == "unix":
        assert not Path(where).exists()   # removed when the session ends


# ---------------------------------------------------------------------------- bounded history


def test_the_history_bound_keeps_the_newest_solutions_and_archived_states():
    """estimator.history bounds what a session keeps; a batch run keeps all."""
    lines = _clean(30.0)
    rig = parse_rig({**RIG, "estimator": {"history": 5, "lag_s": 5.0}})
    est = Estimator(rig)
    run_lines(est, lines, lambda d: None, errors=lambda s: None)
    assert len(est.solutions) == 5 and len(est.archive) == 5
    assert [s.t_update for s in est.solutions][-1] >= 30.0
    assert est.archive[-1][0] < est.trajectory()[5][0]   # the archive is followed by the window
    unbounded = Estimator(parse_rig({**RIG, "estimator": {"lag_s": 5.0}}))
    run_lines(unbounded, lines, lambda d: None, errors=lambda s: None)
    assert len(unbounded.solutions) == 30 and len(unbounded.archive) > 20
    # the newest are those of the unbounded run
    for a, b in zip(est.solutions, list(unbounded.solutions)[-5:]):
        np.testing.assert_allclose(a.pose.translation(), b.pose.translation(), atol=1e-9)
    assert live_rig(parse_rig(RIG)).estimator.history == LIVE_HISTORY
    assert live_rig(rig).estimator.history == 5
