"""Live views: a Foxglove MCAP file and WebSocket server (the foxglove
extra), read back here with the mcap reader; Rerun when installed."""

import json
import socket

import numpy as np
import pytest
from typer.testing import CliRunner

from allsource.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("viz")
    r = runner.invoke(app, ["simulate", "demo", "--duration", "30", "--out", str(d / "sim")])
    assert r.exit_code == 0, r.output
    return d


@pytest.mark.slow
def test_run_writes_a_foxglove_mcap(sim, tmp_path):
    pytest.importorskip("foxglove", reason="foxglove-sdk is not installed (pip install 'allsource[foxglove]')")
    reader = pytest.importorskip("mcap.reader", reason="the mcap reader is not installed (pip install mcap)")
    r = runner.invoke(app, ["run", str(sim / "sim" / "rig.yaml"), str(sim / "sim" / "measurements.parquet"),
                            "--out", str(tmp_path / "run"), "--mcap", str(tmp_path / "run.mcap")])
    assert r.exit_code == 0, r.output
    rec = json.loads((tmp_path / "run" / "run.json").read_text())
    topics, updates, times = {}, [], []
    with open(tmp_path / "run.mcap", "rb") as f:
        for schema, channel, msg in reader.make_reader(f).iter_messages():
            topics.setdefault(channel.topic, (schema.name if schema else None, 0))
            topics[channel.topic] = (topics[channel.topic][0], topics[channel.topic][1] + 1)
            if channel.topic == "/allsource/update":
                updates.append(json.loads(msg.data))
                times.append(msg.log_time)
    n = len(rec["updates"]["t"])
    assert topics == {"/allsource/pose": ("foxglove.PoseInFrame", n), "/allsource/path": ("foxglove.PosesInFrame", n),
                      "/allsource/fix": ("foxglove.LocationFix", n),
                      "/allsource/update": (topics["/allsource/update"][0], n)}
    # each update's figures are the run's own, at the solution's time
    np.testing.assert_allclose([u["cpu_ms"] for u in updates], rec["updates"]["cpu_ms"], rtol=1e-12)
    np.testing.assert_allclose(np.array(times) * 1e-9, rec["updates"]["t"], atol=1e-9)


def test_foxglove_server_accepts_a_connection(sim):
    pytest.importorskip("foxglove", reason="foxglove-sdk is not installed (pip install 'allsource[foxglove]')")
    from allsource.rig import load_rig
    from allsource.viz import FoxgloveSink
    sink = FoxgloveSink(load_rig(sim / "sim" / "rig.yaml"), port=0)
    try:
        assert sink.port and sink.port > 0
        with socket.create_connection(("127.0.0.1", sink.port), timeout=5) as c:
            key = "dGhlIHNhbXBsZSBub25jZQ=="
            c.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                       f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                       "Sec-WebSocket-Protocol: foxglove.sdk.v1, foxglove.websocket.v1\r\n\r\n").encode())
            head = c.recv(4096).decode(errors="replace")
        assert head.startswith("HTTP/1.1 101") and "foxglove." in head, head
    finally:
        sink.close()


def test_missing_extras_are_named(sim, tmp_path, monkeypatch):
    import builtins
    real = builtins.__import__

    def no_viewers(name, *a, **k):
        if name.split(".")[0] in ("foxglove", "rerun"):
            raise ImportError(name)
        return real(name, *a, **k)
    monkeypatch.setattr(builtins, "__import__", no_viewers)
    for opt, word in (("--mcap", "foxglove"), ("--rerun", "rerun")):
        r = runner.invoke(app, ["run", str(sim / "sim" / "rig.yaml"), str(sim / "sim" / "measurements.parquet"),
                                "--out", str(tmp_path / "o"), opt, str(tmp_path / "x")])
        assert r.exit_code == 2 and f"allsource[{word}]" in r.output, r.output


@pytest.mark.slow
def test_run_writes_a_rerun_recording(sim, tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install 'allsource[rerun]')")
    r = runner.invoke(app, ["run", str(sim / "sim" / "rig.yaml"), str(sim / "sim" / "measurements.parquet"),
                            "--out", str(tmp_path / "run"), "--rerun", str(tmp_path / "run.rrd")])
    assert r.exit_code == 0, r.output
    data = (tmp_path / "run.rrd").read_bytes()
    # a Rerun file (magic RRF2) holding the logged entities
    assert data[:4] == b"RRF2" and len(data) > 10_000
    assert all(name.encode() in data for name in ("enu/pose", "enu/path", "update/cpu_ms"))
