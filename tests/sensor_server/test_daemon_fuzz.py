"""Hypothesis fuzzing of a live daemon: >= 2,000 random frames over many connections, then a correct answer.

Each example opens one connection (usually says hello first), sends a few random frames,
half-closes, and reads every reply. Invariants: every reply is a well-formed protocol message;
each well-framed request gets exactly one reply until a fatal error, after which the server
closes; error codes are the documented ones; the server never dies.
"""
from __future__ import annotations

import math
import socket
import struct

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gnc_client.client import SensorClient, TruthClient
from protocol import errors as E
from protocol.framing import decode_payload
from protocol.messages import REPLIES
from sensor_server.daemon import start_in_thread
from test_daemon_fakes import DOWN_WXYZ, Raw, make_backends

FRAMES_PER_CONNECTION = 7
EXAMPLES = 440  # ~ 440 x (7 + tail) answered frames, most on greeted connections; counted, must reach 2,000

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12), st.binary(max_size=24),
)
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                      st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                      max_leaves=12)
coords = st.floats(-1200, 1200, allow_nan=False)
field_names = st.sampled_from(["op", "id", "t_s", "position_m", "attitude_wxyz", "xy_m", "centre_m", "size_m",
                               "cell_m", "protocol", "client", "token", "frame_index"])
ops = st.sampled_from(["capture", "hello", "heights", "scene", "hazard_patch", "frame", "error", "", "CAPTURE"])


@st.composite
def valid_capture(draw) -> dict:
    q = np.array([draw(st.floats(-1, 1)) for _ in range(4)]) + np.array([1e-3, 0, 0, 0])
    q = (q / np.linalg.norm(q)).tolist()
    return {"op": "capture", "id": draw(st.integers(0, 2**63 - 1)), "t_s": draw(st.floats(-1e6, 1e6)),
            "position_m": [draw(coords), draw(coords), draw(st.floats(-300, 300))], "attitude_wxyz": q}


@st.composite
def mutated(draw) -> dict:
    msg = draw(valid_capture())
    for _ in range(draw(st.integers(1, 3))):
        key = draw(field_names)
        if draw(st.booleans()) and key in msg:
            del msg[key]
        else:
            msg[key] = draw(values)
    if draw(st.integers(0, 4)) == 0:
        msg["op"] = draw(ops)
    return msg


def packed(obj) -> bytes:
    payload = msgpack.packb(obj, use_bin_type=True)
    return struct.pack(">I", len(payload)) + payload


# The body of each connection: frames the server must answer and survive (one reply each).
recoverable = st.one_of(
    valid_capture().map(packed),
    mutated().map(packed),
    st.dictionaries(st.one_of(field_names, st.text(max_size=6)), values, max_size=6).map(packed),
)
# The tail: at most one frame that may break the stream (the server then answers and closes).
tail = st.one_of(
    st.none(),
    values.map(packed),  # usually not a map
    st.binary(max_size=40).map(lambda b: struct.pack(">I", len(b)) + b),  # framed garbage
    st.binary(min_size=1, max_size=12),  # unframed garbage, may announce any length
)


def read_replies(sock: socket.socket) -> list[bytes]:
    buf = bytearray()
    while True:
        try:
            chunk = sock.recv(1 << 16)
        except ConnectionResetError:
            break
        if not chunk:
            break
        buf += chunk
    out, i = [], 0
    while i + 4 <= len(buf):
        (n,) = struct.unpack_from(">I", buf, i)
        assert i + 4 + n <= len(buf), "server sent a truncated frame"
        out.append(bytes(buf[i + 4:i + 4 + n]))
        i += 4 + n
    assert i == len(buf), "server sent trailing bytes"
    return out


def test_fuzz_2000_frames_then_server_still_correct():
    backends = make_backends(seed=9)
    stats = {"frames": 0, "connections": 0, "fatal": 0, "frames_ok": 0}
    with start_in_thread(backends, max_frame_bytes=4096) as d:
        port = d.ports["camera"]

        @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
        @given(hello=st.integers(0, 9), body=st.lists(recoverable, min_size=FRAMES_PER_CONNECTION,
                                                        max_size=FRAMES_PER_CONNECTION), last=tail)
        def one_connection(hello, body, last):
            r = Raw(port, timeout_s=10)
            greet = hello > 1
            frames = ([packed({"op": "hello", "protocol": 1, "client": "fuzz"})] if greet else []) + body
            for f in frames:
                r.send_bytes(f)
            try:
                if last is not None:
                    r.send_bytes(last)
                r.sock.shutdown(socket.SHUT_WR)
            except OSError:  # EPIPE, ECONNRESET, ENOTCONN: the server already closed after the tail
                pass
            replies = read_replies(r.sock)
            r.close()
            stats["connections"] += 1
            if not greet:
                # before a hello only a hello is read: a malformed hello gets its (recoverable) error
                # and the server waits for another; the first frame of any other op ends the connection
                codes = [decode_payload(p)["code"] for p in replies]
                assert codes, "no answer before the hello"
                *before, final = codes
                malformed_hello = (E.BAD_FIELD, E.UNSUPPORTED_VERSION)
                assert all(c in malformed_hello for c in before), codes
                assert final in (E.HELLO_REQUIRED, E.DECODE_ERROR, E.FRAME_TOO_LARGE) + malformed_hello, codes
                stats["fatal"] += final in E.FATAL_CODES
                return
            # one reply per frame of the body, none of them fatal; then at least one for a tail
            assert len(replies) >= len(frames) + (last is not None)
            fatal_seen = False
            for k, payload in enumerate(replies):
                d_ = decode_payload(payload)
                msg = REPLIES[d_["op"]].from_wire(d_)  # a well-formed reply of a known kind
                assert not fatal_seen, "the server kept talking after a fatal error"
                if d_["op"] == "error":
                    assert d_["code"] in E.ALL_CODES
                    fatal_seen = d_["code"] in E.FATAL_CODES
                    assert not (fatal_seen and k < len(frames)), f"fatal error {d_} for a recoverable frame"
                    stats["fatal"] += fatal_seen
                elif d_["op"] == "frame":
                    stats["frames_ok"] += 1
                    assert msg.fields["width"] == 32
            stats["frames"] += len(replies) - int(greet)  # random frames the server parsed and answered
            if greet:
                assert msgpack.unpackb(replies[0])["op"] == "hello"

        one_connection()
        assert stats["frames"] >= 2000, stats
        # the fuzzing reached the renderer too, and found both recoverable and fatal cases
        assert stats["frames_ok"] > 50 and stats["fatal"] > 20, stats
        # after it all, the server still answers correctly
        with SensorClient.connect("127.0.0.1", port, "after-fuzz") as cam:
            f = cam.capture(123, 0.5, [3, 4, 20], DOWN_WXYZ)
        want = backends["camera"].capture(0.5, np.array([3, 4, 20.0]), np.array(DOWN_WXYZ), 123)["data"]
        np.testing.assert_array_equal(f.image, want)
        with TruthClient.connect("127.0.0.1", d.ports["truth"], "after-fuzz") as tr:
            assert tr.heights([[1.0, 2.0]])[0] == -100.0
    print(stats)
