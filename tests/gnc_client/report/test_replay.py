"""``tigerstripe replay`` on loopback: a Foxglove WebSocket client sees the file's channels (topics,
encodings, schema names and bytes) and receives the file's messages, byte for byte, in log-time
order and paced by the speed factor; the command checks its arguments and stops cleanly on SIGTERM.

The run.mcap is written by the real writer (FoxgloveLog) from a short synthetic descent, so no
landing is flown here (the landing's own file is checked in test_foxglove_log.py)."""
from __future__ import annotations

import asyncio
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from gnc_client.report.foxglove_log import FoxgloveLog

ROOT = Path(__file__).resolve().parents[3]
N_TICKS = 40                  # 0.1 s apart: 3.9 s of simulation time
DT_S = 0.1
IO_TIMEOUT_S = 20.0           # any single wait on the server


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay_run")
    log = FoxgloveLog(out / "run.mcap")
    model = {"fx_px": 20.0, "fy_px": 20.0, "cx_px": 8.0, "cy_px": 6.0}
    T_body_sensor = {"camera": np.eye(4), "lidar": np.eye(4)}
    log.event({"t_s": 0.0, "kind": "phase", "phase": "gate"})
    log.plan(0.0, [[0.0, 0.0, 100.0], [5.0, 0.0, 50.0], [10.0, 0.0, 0.0]])
    for i in range(N_TICKS):
        t_s = DT_S * i
        z_m = 100.0 - 2.0 * i
        log.poses(t_s, [0.2 * i, 0.0, z_m], [1.0, 0.0, 0.0, 0.0], [0.2 * i + 0.1, 0.0, z_m], [1.0, 0.0, 0.0, 0.0],
                  T_body_sensor)
        log.navigation(t_s, {"sigma_x_m": 1.0 + 0.01 * i, "nees": 3.0})
        if i % 4 == 0:
            log.image("camera", t_s, np.full((12, 16), i, np.uint8), model)
            log.image("thermal", t_s, np.full((12, 16), 150.0 + i, np.float32), model)
            log.points(t_s, np.arange(30, dtype=float).reshape(10, 3) + i)
        if i == 20:
            log.hazard(t_s, np.linspace(0.0, 1.0, 64).reshape(8, 8), [-4.0, -4.0], 1.0)
            log.event({"t_s": t_s, "kind": "hda", "cycle": 1})
    log.close()
    return out


def read_file(path):
    """(channels {topic: (encoding, schema name, schema bytes)}, messages [(log_time, topic, data)] in log-time order)."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {}
        for c in summary.channels.values():
            s = summary.schemas.get(c.schema_id) if c.schema_id else None
            channels[c.topic] = (c.message_encoding, s.name if s else "", bytes(s.data) if s else b"")
        messages = [(m.log_time, c.topic, bytes(m.data)) for _, c, m in reader.iter_messages(log_time_order=True)]
    return channels, messages


def start_replay(*args):
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "tigerstripe.cli", "replay", *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = proc.stdout.readline()      # the banner, flushed once the server listens
    if "ws://127.0.0.1:" not in line:
        proc.kill()
        raise AssertionError(f"replay did not start: {line!r} {proc.stderr.read()!r}")
    port = int(line.split("ws://127.0.0.1:")[1].split()[0])
    return proc, port


async def foxglove_session(port, n_channels, until_closed=True, max_messages=None):
    """Connect with the Foxglove subprotocol, wait for ``n_channels`` advertised channels, subscribe
    to all of them and collect message data until the server closes (or ``max_messages``)."""
    from tornado.websocket import websocket_connect

    conn = await asyncio.wait_for(websocket_connect(f"ws://127.0.0.1:{port}/", subprotocols=["foxglove.sdk.v1"]),
                                  IO_TIMEOUT_S)
    advertised, server_info = {}, None
    while len(advertised) < n_channels:
        frame = await asyncio.wait_for(conn.read_message(), IO_TIMEOUT_S)
        assert frame is not None, "the server closed before it advertised its channels"
        if isinstance(frame, str):
            op = json.loads(frame)
            if op["op"] == "serverInfo":
                server_info = op
            elif op["op"] == "advertise":
                for ch in op["channels"]:
                    advertised[ch["id"]] = ch
    subscribed_at = time.monotonic()
    conn.write_message(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": 100 + i, "channelId": cid} for i, cid in enumerate(sorted(advertised))]}))
    sub_topic = {100 + i: advertised[cid]["topic"] for i, cid in enumerate(sorted(advertised))}
    received, times = [], []
    deadline = time.monotonic() + 60.0
    while max_messages is None or len(received) < max_messages:
        frame = await asyncio.wait_for(conn.read_message(), max(0.1, deadline - time.monotonic()))
        if frame is None:
            break
        if isinstance(frame, bytes) and frame[0] == 0x01:          # message data
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            received.append((log_time, sub_topic[sub_id], bytes(frame[13:])))
            times.append(time.monotonic())
        elif isinstance(frame, bytes) and frame[0] == 0x02:        # server time
            pass
    conn.close()
    return server_info, advertised, received, times, subscribed_at


def test_replay_serves_the_files_channels_and_messages_in_log_time_order_paced(run_dir):
    channels, messages = read_file(run_dir / "run.mcap")
    assert len(channels) == 11 and len(messages) > 120
    speed = 4.0
    proc, port = start_replay(run_dir, "--port", 0, "--speed", speed, "--wait", 30)
    try:
        info, advertised, received, times, subscribed_at = asyncio.run(foxglove_session(port, len(channels)))
        proc.wait(timeout=IO_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    out, err = proc.stdout.read(), proc.stderr.read()
    assert proc.returncode == 0, err
    # the advertised channels are the file's: topic, encoding, schema name, the schema itself
    assert {c["topic"]: (c["encoding"], c["schemaName"]) for c in advertised.values()} == \
        {t: (enc, name) for t, (enc, name, _) in channels.items()}
    for c in advertised.values():
        enc, name, data = channels[c["topic"]]
        if data:
            assert c["schemaEncoding"] == "protobuf"
            import base64
            assert base64.b64decode(c["schema"]) == data, c["topic"]
    assert "time" in info["capabilities"] and "playbackControl" in info["capabilities"], info
    # every message of the file, byte for byte, in log-time order, with the right count per topic
    assert [r[0] for r in received] == [m[0] for m in messages]
    assert sorted(received) == sorted(messages)
    per_topic = lambda ms, topic: [(t, d) for t, tp, d in ms if tp == topic]
    assert len(per_topic(received, "/tf")) == N_TICKS
    assert per_topic(received, "/tf") == per_topic(messages, "/tf")
    assert per_topic(received, "/camera/image") == per_topic(messages, "/camera/image")
    assert f"stopped after {len(messages)} messages (1 full passes)" in out
    # paced: the last message cannot leave before span / speed of wall time after the subscription
    span_s = (messages[-1][0] - messages[0][0]) * 1e-9
    assert times[-1] - subscribed_at >= 0.95 * span_s / speed


def test_replay_loops_until_sigterm_and_closes_cleanly(run_dir):
    channels, messages = read_file(run_dir / "run.mcap")
    proc, port = start_replay(run_dir, "--port", 0, "--speed", 0, "--loop")
    try:
        n = len(messages) + 20            # more than one pass: the file started over
        _, _, received, _, _ = asyncio.run(foxglove_session(port, len(channels), max_messages=n))
        assert len(received) == n
        assert received[len(messages)][0] == messages[0][0]      # the second pass starts at the first log time
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=IO_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, proc.stderr.read()
    assert "replay: stopped after" in proc.stdout.read()


def test_replay_without_a_client_gives_up_after_its_wait(run_dir):
    from gnc_client.report.replay import Replay

    replay = Replay(run_dir / "run.mcap", port=0, speed=1.0, wait_s=0.3)
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="no client subscribed"):
        replay.run()
    assert time.monotonic() - t0 < 5.0 and replay.sent == 0


@pytest.mark.parametrize("args, names", [
    (["--speed", "-1"], "--speed"), (["--speed", "nan"], "--speed"), (["--speed", "fast"], "--speed"),
    (["--speed", "1e6"], "--speed"), (["--port", "70000"], "--port"), (["--port", "x"], "--port"),
    (["--wait", "0"], "--wait"),
])
def test_replay_rejects_bad_arguments_naming_them(run_dir, capsys, args, names):
    from tigerstripe.cli import main

    with pytest.raises(SystemExit) as exc:
        main(["replay", str(run_dir), *args])
    assert exc.value.code != 0
    err = capsys.readouterr().err
    assert names in err and repr(args[1]) in err, err


def test_replay_rejects_a_run_dir_without_run_mcap(tmp_path, capsys):
    from tigerstripe.cli import main

    assert main(["replay", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "RUN_DIR" in err and str(tmp_path) in err and "run.mcap" in err, err
    assert main(["replay", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "run.mcap").write_bytes(b"not an mcap file")
    assert main(["replay", str(tmp_path)]) == 2
    assert "not a readable MCAP file" in capsys.readouterr().err


def test_the_apps_playback_controls_pause_seek_and_change_speed(run_dir):
    from types import SimpleNamespace

    from foxglove.websocket import PlaybackCommand, PlaybackStatus

    from gnc_client.report.replay import Replay

    replay = Replay(run_dir / "run.mcap", port=0, speed=1.0, wait_s=1.0)
    try:
        end_ns = replay.info.end_ns
        state = replay._control(SimpleNamespace(playback_command=PlaybackCommand.Pause, playback_speed=2.5,
                                                seek_time=end_ns + 10**9, request_id="r1"))
        assert state.status == PlaybackStatus.Paused and state.playback_speed == 2.5 and state.did_seek
        assert state.request_id == "r1" and replay._seek_ns == end_ns         # a seek is clamped to the file
        state = replay._control(SimpleNamespace(playback_command=PlaybackCommand.Play, playback_speed=float("nan"),
                                                seek_time=None, request_id="r2"))
        assert state.status == PlaybackStatus.Playing and state.playback_speed == 2.5 and not state.did_seek
        # with the seek pending, a pass starts at the end of the file: only the last tick's messages go out
        seek = replay._play_from(replay.info.start_ns)
        assert seek == end_ns and replay.sent == 0
        assert replay._play_from(seek) is None
        _, messages = read_file(run_dir / "run.mcap")
        assert replay.sent == sum(1 for m in messages if m[0] == end_ns) > 0
    finally:
        replay.close()
