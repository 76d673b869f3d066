"""run.mcap read back with the mcap reader: the channels and their Foxglove schemas, message
counts against trajectory.csv and events.jsonl, simulation timestamps in time order; the live
server on loopback. (The report's link to the file: tests/gnc_client/test_report.py.)"""
from __future__ import annotations

import csv
import json
import warnings

import pytest
from mcap.reader import make_reader

from gnc_client.run.wiring import run_landing
from scenes.schema import SCENES_DIR

SCHEMAS = {
    "/camera/image": "foxglove.RawImage", "/camera/calibration": "foxglove.CameraCalibration",
    "/thermal/image": "foxglove.RawImage", "/thermal/calibration": "foxglove.CameraCalibration",
    "/lidar/points": "foxglove.PointCloud", "/tf": "foxglove.FrameTransforms",
    "/guidance/plan": "foxglove.SceneUpdate", "/trajectory/flown": "foxglove.SceneUpdate",
    "/hda/safety": "foxglove.Grid", "/events": "foxglove.Log",
}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("mcap_run")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        summary = run_landing(SCENES_DIR / "test_small.toml", out_dir=out, progress=False, report=False)
    assert summary["landed"] is True
    return out


def read_mcap(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.id: c.topic for c in summary.channels.values()}
        schemas = {c.topic: (summary.schemas[c.schema_id].name if c.schema_id else None, c.message_encoding)
                   for c in summary.channels.values()}
        times: dict[str, list[int]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            times.setdefault(channel.topic, []).append(message.log_time)
    return schemas, times


def test_run_mcap_has_the_foxglove_channels_in_sync_with_the_run_directory(run_dir):
    mcap = run_dir / "run.mcap"
    assert mcap.stat().st_size > 10_000
    schemas, times = read_mcap(mcap)
    for topic, name in SCHEMAS.items():
        assert schemas[topic] == (name, "protobuf"), topic
    assert schemas["/navigation/sigma"][1] == "json"
    rows = list(csv.DictReader(open(run_dir / "trajectory.csv", encoding="utf-8")))
    events = [json.loads(line) for line in open(run_dir / "events.jsonl", encoding="utf-8")]
    # one transform set and one navigation record per trajectory row, one log per event
    assert len(times["/tf"]) == len(times["/navigation/sigma"]) == len(rows)
    assert len(times["/events"]) == len(events)
    assert len(times["/hda/safety"]) == len(list((run_dir / "hazard").glob("hda_*.npz")))
    assert len(times["/guidance/plan"]) == sum(1 for e in events if e["kind"] == "plan" and e["status"] in
                                               ("optimal", "min_error"))
    assert len(times["/camera/image"]) == len(times["/camera/calibration"]) > 50
    assert len(times["/lidar/points"]) > 10
    # the clock is the simulation's: every message between the gate (t = 0, the pre-loop frames)
    # and the last trajectory row, in order
    t1 = float(rows[-1]["t_s"])
    for topic, stamps in times.items():
        assert stamps == sorted(stamps), topic
        assert 0 <= stamps[0] and stamps[-1] <= int(round(t1 * 1e9)) + 1, topic
    assert times["/tf"][0] == round(float(rows[0]["t_s"]) * 1e9)
    assert [e["t_s"] for e in events] == pytest.approx([s / 1e9 for s in times["/events"]], abs=1e-9)


def test_the_live_server_speaks_foxglove_websocket_on_loopback():
    import base64
    import os
    import socket

    from gnc_client.report.foxglove_log import FoxgloveLog

    log = FoxgloveLog(None, live_port=0)
    try:
        assert log.live_port and log.live_port > 0
        key = base64.b64encode(os.urandom(16)).decode()
        with socket.create_connection(("127.0.0.1", log.live_port), timeout=10) as s:
            s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{log.live_port}\r\nUpgrade: websocket\r\n"
                       f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                       "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n").encode())
            head = s.recv(4096).decode(errors="replace")
        assert head.startswith("HTTP/1.1 101") and "foxglove.sdk.v1" in head, head
        log.event({"t_s": 1.0, "kind": "phase", "phase": "approach"})    # logging live needs no file
    finally:
        log.close()
