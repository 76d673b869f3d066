"""Bad input against a live daemon on loopback: each case gets the documented error, and only its own
connection is affected (SPEC.md 6). A healthy client runs beside every case."""
from __future__ import annotations

import socket
import struct
import time

import numpy as np
import pytest

from gnc_client.client import SensorClient
from protocol import errors as E
from protocol.framing import DEFAULT_MAX_REQUEST_FRAME_BYTES
from protocol.messages import HEIGHTS_MAX_POINTS
from sensor_server.daemon import start_in_thread
from test_daemon_fakes import DOWN_WXYZ, LockedIO, Raw, make_backends


@pytest.fixture(scope="module")
def server():
    log = LockedIO()
    with start_in_thread(make_backends(seed=5), log_stream=log) as d:
        d.log = log
        yield d


@pytest.fixture()
def healthy(server):
    c = SensorClient.connect("127.0.0.1", server.ports["camera"], "healthy")
    yield c
    # the healthy neighbour still gets correct frames after the bad client did its worst
    f = c.capture(777, 0.0, [0, 0, 10], DOWN_WXYZ)
    assert f.id == 777 and f.image.shape == (24, 32)
    c.close()


def fatal(r: Raw, code: str) -> None:
    reply = r.read()
    assert reply is not None and reply["op"] == "error" and reply["code"] == code, reply
    assert reply["id"] is None
    assert r.closed_by_peer()


def still_usable(r: Raw, rid: int = 99) -> None:
    r.send_obj(Raw.capture_obj(id=rid))
    reply = r.read()
    assert reply["op"] == "frame" and reply["id"] == rid, reply


@pytest.mark.parametrize("data", [
    b"\x00\x00\x00\x05hello",  # framed, but not msgpack
    b"\x00\x00\x00\x01\xc1",  # the never-used msgpack byte
    b"\x00\x00\x00\x00",  # empty payload
    b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",  # a browser: 'GET ' is a 1.2 GB length, refused at once
])
def test_garbage_bytes_close_only_that_connection(server, healthy, data):
    r = Raw(server.ports["camera"])
    r.hello()
    r.send_bytes(data)
    reply = r.read()
    assert reply["op"] == "error" and reply["code"] in (E.DECODE_ERROR, E.FRAME_TOO_LARGE)
    assert r.closed_by_peer()


def test_oversize_length_is_refused_without_reading_the_body(server, healthy):
    # the default request limit is 4 MiB (SPEC.md 8): a 5 MiB frame is refused at its header
    assert DEFAULT_MAX_REQUEST_FRAME_BYTES == 4 * 1024 * 1024
    r = Raw(server.ports["lidar"])
    r.hello()
    r.send_bytes(struct.pack(">I", 5 * 1024 * 1024))
    reply = r.read()
    assert reply["code"] == E.FRAME_TOO_LARGE and "over the limit of 4194304 bytes" in reply["message"], reply
    assert r.closed_by_peer()


def test_the_largest_heights_request_fits_the_default_frame_limit(server, healthy):
    """2^18 points (2 MiB of xy_m) are answered; one point more is bad_field, not frame_too_large."""
    r = Raw(server.ports["truth"])
    r.hello()
    xy = np.zeros((HEIGHTS_MAX_POINTS, 2), np.float32)
    r.send_obj({"op": "heights", "id": 1, "xy_m": xy.tobytes()})
    reply = r.read()
    assert reply["op"] == "heights" and len(reply["z_m"]) == 4 * HEIGHTS_MAX_POINTS, reply.get("code")
    r.send_obj({"op": "heights", "id": 2, "xy_m": bytes(8 * (HEIGHTS_MAX_POINTS + 1))})
    reply = r.read()
    assert reply["code"] == E.BAD_FIELD and "at most 262144 points" in reply["message"], reply


def test_before_hello_a_frame_over_64_kib_is_refused(server, healthy):
    r = Raw(server.ports["lidar"])
    r.send_bytes(struct.pack(">I", 64 * 1024 + 1))
    reply = r.read()
    assert reply["code"] == E.FRAME_TOO_LARGE and "65536 bytes before hello" in reply["message"]
    assert r.closed_by_peer()


def test_frame_at_a_small_limit():
    with start_in_thread(make_backends(), max_frame_bytes=256) as d:
        r = Raw(d.ports["truth"])
        r.hello()
        r.send_obj({"op": "heights", "id": 1, "xy_m": np.zeros((8, 2), np.float32).tobytes()})  # ~90 bytes
        assert r.read()["op"] == "heights"
        r.send_obj({"op": "heights", "id": 2, "xy_m": np.zeros((64, 2), np.float32).tobytes()})  # ~540 bytes
        fatal(r, E.FRAME_TOO_LARGE)


@pytest.mark.parametrize("obj", [[1, 2, 3], "capture", 42, None, b"\x01\x02"])
def test_non_map_message_is_a_decode_error(server, healthy, obj):
    r = Raw(server.ports["camera"])
    r.hello()
    r.send_obj(obj)
    fatal(r, E.DECODE_ERROR)


def test_truncated_frame_then_vanish(server, healthy):
    r = Raw(server.ports["camera"])
    r.hello()
    payload = b"\x85\xa2op\xa7capture"
    r.send_bytes(struct.pack(">I", 200) + payload)  # promises 200 bytes, sends 13
    r.sock.shutdown(socket.SHUT_WR)
    reply = r.read()
    assert reply["code"] == E.DECODE_ERROR and "mid-frame" in reply["message"]
    r.close()


def test_client_vanishing_mid_frame_is_logged(server, healthy):
    r = Raw(server.ports["thermal"])
    r.hello()
    port = r.sock.getsockname()[1]
    r.send_bytes(struct.pack(">I", 1000) + b"\x85\xa2op")
    r.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    r.close()  # RST: the client is gone
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        mine = [e for e in server.log.events() if e["peer"] == f"127.0.0.1:{port}" and e["event"] == "disconnect"]
        if mine:
            break
        time.sleep(0.02)
    assert mine, "no disconnect logged for the vanished client"
    assert mine[0]["sensor"] == "thermal"


@pytest.mark.parametrize("field, value, words", [
    ("id", "seven", "capture.id: must be an integer"),
    ("id", -1, "capture.id: must be in"),
    ("id", True, "capture.id: must be an integer"),
    ("t_s", "now", "capture.t_s: must be a number"),
    ("t_s", float("nan"), "capture.t_s: must be finite"),
    ("t_s", float("inf"), "capture.t_s: must be finite"),
    ("position_m", [0.0, 0.0], "capture.position_m: must be an array of 3"),
    ("position_m", [0.0, 0.0, float("-inf")], "capture.position_m[2]: must be finite"),
    ("position_m", [0.0, "x", 1.0], "capture.position_m[1]: must be a number"),
    ("position_m", {"x": 1}, "capture.position_m: must be an array"),
    ("attitude_wxyz", [1.0, 0.0, 0.0, 0.01], "unit quaternion"),
    ("attitude_wxyz", [0.0, 0.0, 0.0, 0.0], "unit quaternion"),
    ("attitude_wxyz", [1.0, 0.0, 0.0], "must be an array of 4"),
    ("attitude_wxyz", [float("nan"), 0.0, 0.0, 1.0], "must be finite"),
    ("attitude_wxyz", None, "must be an array of 4"),
    ("velocity_m_per_s", [0.0, 0.0], "capture.velocity_m_per_s: must be an array of 3"),
    ("velocity_m_per_s", [0.0, float("nan"), 0.0], "capture.velocity_m_per_s[1]: must be finite"),
    ("angular_rate_rad_per_s", "fast", "capture.angular_rate_rad_per_s: must be an array of 3"),
])
def test_bad_fields_keep_the_connection(server, healthy, field, value, words):
    r = Raw(server.ports["camera"])
    r.hello()
    msg = Raw.capture_obj(id=3)
    msg[field] = value
    r.send_obj(msg)
    reply = r.read()
    assert reply["op"] == "error" and reply["code"] == E.BAD_FIELD and words in reply["message"], reply
    assert reply["id"] == (3 if field != "id" else None)
    still_usable(r)
    r.close()


def test_missing_field_and_integer_valued_floats(server, healthy):
    r = Raw(server.ports["camera"])
    r.hello()
    msg = Raw.capture_obj(id=4)
    del msg["t_s"]
    r.send_obj(msg)
    reply = r.read()
    assert reply["code"] == E.BAD_FIELD and "capture.t_s: is required" in reply["message"] and reply["id"] == 4
    r.send_obj({"op": "capture", "id": 5, "t_s": 2, "position_m": [0, 0, 10], "attitude_wxyz": [0, 1, 0, 0]})
    reply = r.read()
    assert reply["op"] == "frame" and reply["t_s"] == 2.0 and isinstance(reply["t_s"], float)
    r.close()


def test_quaternion_tolerance_is_1e6(server):
    r = Raw(server.ports["camera"])
    r.hello()
    r.send_obj(Raw.capture_obj(id=1, attitude_wxyz=(1.0 + 0.9e-6, 0.0, 0.0, 0.0)))
    assert r.read()["op"] == "frame"
    r.send_obj(Raw.capture_obj(id=2, attitude_wxyz=(1.0 + 1.1e-6, 0.0, 0.0, 0.0)))
    assert r.read()["code"] == E.BAD_FIELD
    r.close()


def test_unknown_op_and_op_of_another_socket(server, healthy):
    r = Raw(server.ports["camera"])
    r.hello()
    r.send_obj({"op": "explode", "id": 8})
    reply = r.read()
    assert reply["code"] == E.UNKNOWN_OP and reply["id"] == 8 and "explode" in reply["message"]
    r.send_obj({"op": "heights", "id": 9, "xy_m": b"\0" * 8})
    reply = r.read()
    assert reply["code"] == E.UNKNOWN_OP and "camera socket" in reply["message"]
    r.send_obj({"id": 10})
    assert r.read()["code"] == E.BAD_FIELD
    r.send_obj({"op": 17, "id": 11})
    assert r.read()["code"] == E.BAD_FIELD
    still_usable(r)
    r.close()
    t = Raw(server.ports["truth"])
    t.hello()
    t.send_obj(Raw.capture_obj(id=12))
    assert t.read()["code"] == E.UNKNOWN_OP
    t.close()


def test_a_request_before_hello_closes_the_connection(server, healthy):
    r = Raw(server.ports["camera"])
    r.send_obj(Raw.capture_obj(id=1))
    reply = r.read()
    assert reply["code"] == E.HELLO_REQUIRED and reply["id"] == 1
    assert r.closed_by_peer()
    r.close()
    r = Raw(server.ports["camera"])
    assert r.hello()["op"] == "hello"
    r.send_obj({"op": "hello", "protocol": 1, "client": "again"})
    assert r.read()["code"] == E.BAD_STATE
    still_usable(r)
    r.close()


def test_unsupported_version_then_version_1(server):
    r = Raw(server.ports["lidar"])
    reply = r.hello(protocol=2)
    assert reply["code"] == E.UNSUPPORTED_VERSION and "protocol 1" in reply["message"]
    assert r.hello(protocol=1)["sensor"] == "lidar"
    r.close()


def test_bad_hello_fields(server):
    r = Raw(server.ports["camera"])
    r.send_obj({"op": "hello", "protocol": "1", "client": "x"})
    assert r.read()["code"] == E.BAD_FIELD
    r.send_obj({"op": "hello", "protocol": 1, "client": ""})
    assert r.read()["code"] == E.BAD_FIELD
    r.send_obj({"op": "hello", "protocol": 1})
    assert r.read()["code"] == E.BAD_FIELD
    assert r.hello()["op"] == "hello"
    r.close()


def test_bad_truth_requests(server):
    r = Raw(server.ports["truth"])
    r.hello()
    cases = [
        ({"op": "heights", "id": 1, "xy_m": b"\0" * 12}, "multiple of 8"),
        ({"op": "heights", "id": 2, "xy_m": [[0.0, 0.0]]}, "must be msgpack bin"),
        ({"op": "heights", "id": 3, "xy_m": np.array([[np.nan, 0.0]], np.float32).tobytes()}, "finite"),
        ({"op": "hazard_patch", "id": 4, "centre_m": [0.0, 0.0], "size_m": 0.0}, "size_m: must be > 0"),
        ({"op": "hazard_patch", "id": 5, "centre_m": [0.0, 0.0], "size_m": 1e6}, "cells"),  # the backend refuses
        ({"op": "hazard_patch", "id": 6, "centre_m": [0.0], "size_m": 1.0}, "centre_m: must be an array of 2"),
        ({"op": "scene", "id": "x"}, "scene.id"),
    ]
    for msg, words in cases:
        r.send_obj(msg)
        reply = r.read()
        assert reply["code"] == E.BAD_FIELD and words in reply["message"], (msg, reply)
    r.send_obj({"op": "heights", "id": 7, "xy_m": np.zeros((0, 2), np.float32).tobytes()})
    assert r.read() == {"op": "heights", "id": 7, "z_m": b""}
    r.close()


def test_backend_exception_is_an_internal_error_and_the_server_lives():
    class Broken:
        sensor = "camera"

        def __init__(self):
            self.n = 0

        def model(self):
            return {"width": 2, "height": 2, "fx_px": 1.0, "fy_px": 1.0, "cx_px": 0.5, "cy_px": 0.5}

        def capture(self, t_s, position_m, attitude_wxyz, request_id):
            if request_id == 1:
                raise ZeroDivisionError("boom")
            if request_id == 2:
                return {"data": np.zeros((2, 2), np.float64)}  # float64 does not travel
            if request_id == 3:
                return {"data": np.zeros((3, 2), np.uint8), "width": 2, "height": 2}
            return {"data": np.full((2, 2), 9, np.uint8)}

    log = LockedIO()
    with start_in_thread({"camera": Broken()}, log_stream=log) as d:
        r = Raw(d.ports["camera"])
        r.hello()
        for rid in (1, 2, 3):
            r.send_obj(Raw.capture_obj(id=rid))
            reply = r.read()
            assert reply["code"] == E.INTERNAL and reply["id"] == rid, reply
        r.send_obj(Raw.capture_obj(id=4))
        reply = r.read()
        assert reply["op"] == "frame" and reply["data"] == b"\x09" * 4 and reply["frame_index"] == 0
        r.close()
    internal = [e for e in log.events() if e["event"] == "internal_error"]
    assert len(internal) == 3 and "ZeroDivisionError" in internal[0]["detail"]["traceback"]


def test_slow_reader_does_not_stall_others():
    """A client pipelines 200 large frames and never reads; another client keeps getting frames in time."""
    log = LockedIO()
    with start_in_thread(make_backends(camera_size=(512, 512)), log_stream=log) as d:
        slow = Raw(d.ports["camera"])
        slow.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        slow.hello()
        for i in range(200):  # 200 x 256 KiB = 50 MiB: far more than the socket buffers hold
            slow.send_obj(Raw.capture_obj(id=i))
        time.sleep(0.3)  # let the server fill the slow client's buffers
        with SensorClient.connect("127.0.0.1", d.ports["camera"], "fast", timeout_s=5) as fast:
            worst = 0.0
            for i in range(30):
                t0 = time.perf_counter()
                f = fast.capture(10_000 + i, 0.0, [0, 0, 10], DOWN_WXYZ)
                worst = max(worst, time.perf_counter() - t0)
                assert f.image.shape == (512, 512)
        assert worst < 1.0, f"fast client waited {worst:.3f} s for one frame"
        peer = f"127.0.0.1:{slow.sock.getsockname()[1]}"
        assert not [e for e in log.events() if e["event"] == "disconnect" and e["peer"] == peer]
        slow.close()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            gone = [e for e in log.events() if e["event"] == "disconnect" and e["peer"] == peer]
            if gone:
                break
            time.sleep(0.02)
        # back-pressure: the server stopped computing for the client that did not read
        assert gone and gone[0]["detail"]["requests"] < 100, gone


def test_send_timeout_drops_a_client_that_never_reads():
    log = LockedIO()
    with start_in_thread(make_backends(camera_size=(512, 512)), log_stream=log, send_timeout_s=0.3) as d:
        slow = Raw(d.ports["camera"])
        slow.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        port = slow.sock.getsockname()[1]
        slow.hello()
        for i in range(100):
            slow.send_obj(Raw.capture_obj(id=i))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            ev = [e for e in log.events() if e["peer"] == f"127.0.0.1:{port}" and e["event"] == "send_timeout"]
            if ev:
                break
            time.sleep(0.05)
        assert ev, "the server never gave up on the client that does not read"
        with SensorClient.connect("127.0.0.1", d.ports["camera"], "after") as c:
            assert c.capture(1, 0, [0, 0, 10], DOWN_WXYZ).image.shape == (512, 512)
        slow.close()
