"""The per-role state machine (SPEC.md 7), driven with bytes only."""
from __future__ import annotations

import pytest

from protocol import (
    NEED_DATA,
    Capture,
    Connection,
    ConnectionClosed,
    ErrorReply,
    Frame,
    HeightsRequest,
    Hello,
    HelloReply,
    LocalStateError,
    ProtocolError,
    RequestError,
    Role,
    SceneRequest,
    State,
    encode_frame,
)
from protocol import errors as E

MODEL = {"width": 2, "height": 1, "fx_px": 1.0, "fy_px": 1.0, "cx_px": 0.5, "cy_px": 0.0}
HELLO_REPLY = HelloReply(protocol=1, sensor="camera", server="s", model=MODEL)
CAP = Capture(id=1, t_s=0.0, position_m=(0, 0, 1), attitude_wxyz=(1, 0, 0, 0))


def wire(msg) -> bytes:
    return encode_frame(msg.to_pairs())


def wire_obj(d: dict) -> bytes:
    return encode_frame(list(d.items()))


def pump(conn: Connection, data: bytes):
    conn.receive_data(data)
    return conn.next_event()


def test_server_requires_hello_first_and_only_once():
    s = Connection(Role.SERVER, sensor="camera")
    with pytest.raises(ProtocolError) as e:
        pump(s, wire(CAP))
    # Before the hello only a hello is read: anything else breaks the stream (the server closes it).
    assert e.value.code == E.HELLO_REQUIRED and e.value.request_id == 1 and s.state is State.BROKEN
    for junk in ({"op": "scene", "id": 3}, {"op": "nope"}, {"id": 4}):
        s = Connection(Role.SERVER, sensor="camera")
        with pytest.raises(ProtocolError) as e:
            pump(s, wire_obj(junk))
        assert e.value.code == E.HELLO_REQUIRED and s.state is State.BROKEN
    s = Connection(Role.SERVER, sensor="camera")
    assert pump(s, wire(Hello(protocol=1, client="c"))) == Hello(protocol=1, client="c")
    assert s.state is State.READY
    with pytest.raises(LocalStateError):
        s.send(Frame(id=1, t_s=0.0, frame_index=0, sensor="camera",
                     fields={"width": 2, "height": 1, "dtype": "uint8", "data": b"\0\0"}))
    s.send(HELLO_REPLY)
    with pytest.raises(LocalStateError):
        s.send(HELLO_REPLY)
    with pytest.raises(RequestError) as e:
        pump(s, wire(Hello(protocol=1, client="c")))
    assert e.value.code == E.BAD_STATE
    assert pump(s, wire(CAP)) == CAP


def test_unsupported_version_leaves_the_server_waiting_for_hello():
    s = Connection(Role.SERVER)
    with pytest.raises(RequestError) as e:
        pump(s, wire(Hello(protocol=7, client="c")))
    assert e.value.code == E.UNSUPPORTED_VERSION and s.state is State.AWAIT_HELLO
    pump(s, wire(Hello(protocol=1, client="c")))
    assert s.state is State.READY


def test_token_mismatch_breaks_the_connection():
    s = Connection(Role.SERVER, token="abc")
    with pytest.raises(ProtocolError) as e:
        pump(s, wire(Hello(protocol=1, client="c", token="abd")))
    assert e.value.code == E.UNAUTHORIZED and s.state is State.BROKEN
    assert s.send(Connection.error_reply(e.value)).endswith(b"hello.token is missing or wrong")
    with pytest.raises(LocalStateError):
        s.next_event()
    s2 = Connection(Role.SERVER, token="abc")
    with pytest.raises(ProtocolError):
        pump(s2, wire(Hello(protocol=1, client="c")))
    s3 = Connection(Role.SERVER, token="abc")
    assert pump(s3, wire(Hello(protocol=1, client="c", token="abc"))).token == "abc"


def test_ops_are_restricted_per_socket():
    s = Connection(Role.SERVER, sensor="truth")
    pump(s, wire(Hello(protocol=1, client="c")))
    s.send(HelloReply(protocol=1, sensor="truth", server="s", model={}))
    with pytest.raises(RequestError) as e:
        pump(s, wire(CAP))
    assert e.value.code == E.UNKNOWN_OP and "truth socket" in e.value.message
    assert pump(s, wire(SceneRequest(id=3))) == SceneRequest(id=3)
    assert pump(s, wire(HeightsRequest(id=4, xy_m=b""))) == HeightsRequest(id=4, xy_m=b"")


def test_eof_between_frames_and_mid_frame():
    s = Connection(Role.SERVER)
    s.receive_data(b"")
    assert isinstance(s.next_event(), ConnectionClosed) and s.state is State.CLOSED
    s = Connection(Role.SERVER)
    data = wire(Hello(protocol=1, client="c"))
    s.receive_data(data[:-3])
    assert s.next_event() is NEED_DATA
    s.receive_data(b"")
    with pytest.raises(ProtocolError) as e:
        s.next_event()
    assert e.value.code == E.DECODE_ERROR and "mid-frame" in e.value.message and s.state is State.BROKEN


def test_many_frames_in_one_chunk():
    s = Connection(Role.SERVER, sensor="camera")
    caps = [Capture(id=i, t_s=i, position_m=(0, 0, 1), attitude_wxyz=(1, 0, 0, 0)) for i in range(50)]
    s.receive_data(wire(Hello(protocol=1, client="c")) + b"".join(wire(c) for c in caps))
    assert isinstance(s.next_event(), Hello)
    s.send(HELLO_REPLY)
    assert [s.next_event() for _ in caps] == caps and s.next_event() is NEED_DATA


def test_client_states():
    c = Connection(Role.CLIENT)
    with pytest.raises(LocalStateError):
        c.send(CAP)
    with pytest.raises(LocalStateError):
        c.send(HELLO_REPLY)
    c.send(Hello(protocol=1, client="c"))
    assert c.state is State.HELLO_SENT
    with pytest.raises(LocalStateError):
        c.send(CAP)  # wait for the hello reply
    ev = pump(c, wire(ErrorReply(id=None, code="unsupported_version", message="no")))
    assert isinstance(ev, ErrorReply) and c.state is State.IDLE
    c.send(Hello(protocol=1, client="c"))
    assert pump(c, wire(HELLO_REPLY)) == HELLO_REPLY and c.state is State.READY
    c.send(CAP)
    with pytest.raises(ProtocolError) as e:
        pump(c, wire(HELLO_REPLY))
    assert e.value.code == E.BAD_STATE and c.state is State.BROKEN


def test_client_refuses_replies_before_hello_and_invalid_replies():
    c = Connection(Role.CLIENT)
    c.send(Hello(protocol=1, client="c"))
    f = Frame(id=1, t_s=0.0, frame_index=0, sensor="camera", fields={"width": 2, "height": 1, "dtype": "uint8", "data": b"ab"})
    with pytest.raises(ProtocolError) as e:
        pump(c, wire(f))
    assert e.value.code == E.BAD_STATE
    c = Connection(Role.CLIENT)
    c.send(Hello(protocol=1, client="c"))
    with pytest.raises(ProtocolError) as e:
        pump(c, encode_frame([("op", "hello"), ("protocol", 2), ("sensor", "camera"), ("server", "s"), ("model", MODEL)]))
    assert e.value.code == E.UNSUPPORTED_VERSION
    c = Connection(Role.CLIENT)
    c.send(Hello(protocol=1, client="c"))
    pump(c, wire(HELLO_REPLY))
    with pytest.raises(ProtocolError) as e:
        pump(c, encode_frame([("op", "frame"), ("id", 1), ("t_s", 0.0), ("frame_index", 0), ("sensor", "camera"),
                              ("width", 2), ("height", 1), ("dtype", "uint8"), ("data", b"a")]))
    assert e.value.code == E.BAD_FIELD and "frame.data" in e.value.message


def test_frame_limit_on_the_client():
    c = Connection(Role.CLIENT, max_frame_bytes=100)
    c.send(Hello(protocol=1, client="c"))
    with pytest.raises(ProtocolError) as e:
        pump(c, wire(HelloReply(protocol=1, sensor="camera", server="s" * 200, model=MODEL)))
    assert e.value.code == E.FRAME_TOO_LARGE


@pytest.mark.parametrize("kw", [{"sensor": "sonar"}, {"token": ""}, {"max_frame_bytes": 0}])
def test_constructor_arguments_are_checked(kw):
    with pytest.raises(ValueError):
        Connection(Role.SERVER, **kw)


@pytest.mark.parametrize("version", [-1, 0, 2, 2**32, 2**40])
def test_any_other_integer_protocol_is_unsupported_version(version):
    s = Connection(Role.SERVER)
    with pytest.raises(RequestError) as e:
        pump(s, wire_obj({"op": "hello", "protocol": version, "client": "c"}))
    assert e.value.code == E.UNSUPPORTED_VERSION and f"protocol {version} " in e.value.message
    assert s.state is State.AWAIT_HELLO
    # a non-integer protocol is still a bad field
    with pytest.raises(RequestError) as e:
        pump(s, wire_obj({"op": "hello", "protocol": "1", "client": "c"}))
    assert e.value.code == E.BAD_FIELD


def test_frames_before_hello_are_capped_small_and_the_limit_rises_after_it():
    s = Connection(Role.SERVER, max_frame_bytes=1 << 20, hello_max_frame_bytes=1024)
    s.receive_data(b"\x00\x00\x08\x00")  # announces 2048 bytes
    with pytest.raises(ProtocolError) as e:
        s.next_event()
    assert e.value.code == E.FRAME_TOO_LARGE and "before hello" in e.value.message and s.state is State.BROKEN
    s = Connection(Role.SERVER, max_frame_bytes=1 << 20, hello_max_frame_bytes=1024)
    assert pump(s, wire(Hello(protocol=1, client="c", run_seed=2**63 - 1))).run_seed == 2**63 - 1
    assert s.run_seed == 2**63 - 1
    s.send(HELLO_REPLY)
    big = HeightsRequest(id=5, xy_m=bytes(8 * 4096))
    assert pump(s, wire(big)) == big
    assert s.frames_received == 2


def test_announced_frame_bytes_reads_the_header_only():
    s = Connection(Role.SERVER)
    frame = wire(Hello(protocol=1, client="c"))
    s.receive_data(frame[:3])
    assert s.announced_frame_bytes() is None
    s.receive_data(frame[3:6])
    assert s.announced_frame_bytes() == len(frame) - 4
    assert s.next_event() is NEED_DATA
    s.receive_data(frame[6:])
    assert isinstance(s.next_event(), Hello)
