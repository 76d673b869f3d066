"""Framing and canonical encoding: length prefix, limits, decoding failures, byte-for-byte determinism."""
from __future__ import annotations

import struct

import msgpack
import pytest

from protocol import DECODE_ERROR, FRAME_TOO_LARGE, U64, FrameDecoder, ProtocolError, decode_payload, encode_frame
from protocol.framing import LAZY_DECODE_BYTES, VIEW_BIN_BYTES


def frame(payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + payload


def test_oversize_header_is_refused_before_the_body_arrives():
    dec = FrameDecoder(max_frame_bytes=1000)
    dec.feed(struct.pack(">I", 1001)[:3])
    assert dec.next_payload() is None
    dec.feed(struct.pack(">I", 1001)[3:])
    with pytest.raises(ProtocolError) as e:
        dec.next_payload()
    assert e.value.code == FRAME_TOO_LARGE and "1001" in e.value.message


def test_frame_at_the_limit_is_accepted():
    payload = msgpack.packb({"op": "x", "pad": b"\0" * 980})
    dec = FrameDecoder(max_frame_bytes=len(payload))
    dec.feed(frame(payload))
    assert dec.next_payload() == payload


def test_large_frame_in_chunks_then_next_frame():
    big = msgpack.packb({"op": "x", "data": bytes(range(256)) * 32768})  # 8 MiB
    dec = FrameDecoder()
    data = frame(big) + frame(msgpack.packb({"op": "y"}))
    for i in range(0, len(data), 65536):
        dec.feed(data[i:i + 65536])
    assert dec.next_payload() == big
    assert decode_payload(dec.next_payload()) == {"op": "y"}
    assert dec.next_payload() is None and dec.buffered == 0


@pytest.mark.parametrize("payload, why", [
    (b"", "empty"),
    (msgpack.packb([1, 2, 3]), "map"),
    (msgpack.packb("op"), "map"),
    (msgpack.packb({"op": "x"}) + b"\x01", "one msgpack value"),
    (b"\x82\xa2op\xa1x", "one msgpack value"),  # map announces 2 pairs, holds 1
    (b"\x81\x01\xa1x", "str"),  # int key
    (b"\x81\xc4\x02opx\xa1x", "str"),  # bin key
    (b"\x82\xa2op\xa1x\xa2op\xa1y", "duplicate"),
    (b"\x81\xa2op\xa2\xff\xfe", "msgpack"),  # invalid UTF-8
    (b"\xc1", "msgpack"),  # never-used byte
    (b"\x91" * 5000 + b"\x00", "msgpack"),  # nesting beyond the decoder's stack
])
def test_undecodable_payloads_are_decode_errors(payload, why):
    with pytest.raises(ProtocolError) as e:
        decode_payload(payload)
    assert e.value.code == DECODE_ERROR


def test_canonical_encoding_is_independent_of_insertion_order():
    a = encode_frame([("op", "hello"), ("model", {"b": 1, "a": {"y": 2.0, "x": [1, {"q": 1, "p": 2}]}})])
    b = encode_frame([("op", "hello"), ("model", {"a": {"x": [1, {"p": 2, "q": 1}], "y": 2.0}, "b": 1})])
    assert a == b


def test_floats_are_always_float64_and_u64_always_nine_bytes():
    one = encode_frame([("t_s", 0.5)])
    assert one[4:] == b"\x81\xa3t_s\xcb" + struct.pack(">d", 0.5)
    for n in (0, 1, 2**40):
        enc = encode_frame([("frame_index", U64(n))])
        assert len(enc) == 4 + 1 + 12 + 9 and enc[-9] == 0xCF
    with pytest.raises(ValueError):
        U64(-1)


def test_bins_are_written_with_the_shortest_header():
    for n, head in ((5, b"\xc4\x05"), (300, b"\xc5\x01\x2c"), (70000, b"\xc6\x00\x01\x11\x70")):
        enc = encode_frame([("d", b"\x07" * n)])
        assert enc[4:7] == b"\x81\xa1d" and enc[7:7 + len(head)] == head
        assert msgpack.unpackb(enc[4:])["d"] == b"\x07" * n


def test_encoder_refuses_frames_over_its_limit():
    with pytest.raises(ProtocolError) as e:
        encode_frame([("d", b"\0" * 100)], max_frame_bytes=50)
    assert e.value.code == FRAME_TOO_LARGE


@pytest.mark.parametrize("bad", [0, -1, 2**32, 1.5, True])
def test_decoder_limit_is_validated(bad):
    with pytest.raises(ValueError):
        FrameDecoder(bad)


def test_request_arrays_and_maps_are_bounded_when_asked():
    import msgpack
    from protocol.framing import MAX_REQUEST_CONTAINER_LEN, decode_payload

    long = msgpack.packb({"op": "capture", "junk": [0] * (MAX_REQUEST_CONTAINER_LEN + 1)})
    assert len(decode_payload(long)["junk"]) == MAX_REQUEST_CONTAINER_LEN + 1  # replies: no bound
    with pytest.raises(ProtocolError) as e:
        decode_payload(long, MAX_REQUEST_CONTAINER_LEN)
    assert e.value.code == "decode_error"
    assert decode_payload(msgpack.packb({"a": [0] * 10}), MAX_REQUEST_CONTAINER_LEN) == {"a": [0] * 10}


@pytest.mark.parametrize("step", [997, 65536, 3 * 1024 * 1024])
def test_a_large_frame_is_cut_the_same_in_any_chunking(step):
    from protocol.framing import HEADER

    big = bytes(range(256)) * (5 * 4096 + 3)  # ~5 MiB, over LARGE_FRAME_BYTES
    small = b"\x81\xa1a\x01"
    stream = HEADER.pack(len(big)) + big + HEADER.pack(len(small)) + small + HEADER.pack(len(big)) + big
    d = FrameDecoder(8 * 1024 * 1024)
    got = []
    for i in range(0, len(stream), step):
        d.feed(stream[i:i + step])
        while (p := d.next_payload()) is not None:
            got.append(bytes(p))
        if 0 < d.buffered < 4 + len(big) and d.announced() == len(big):
            assert "payload bytes" in d.describe_partial()
    assert got == [big, small, big] and d.buffered == 0 and d.frames == 3


# ---------------------------------------------------------------- the lazy path of large payloads
def _big_map(n_entries: int, entries: bytes, pad: int = LAZY_DECODE_BYTES) -> bytes:
    """A map of n_entries + 1 whose first entry is a pad bin that makes the payload large."""
    return (b"\xde" + struct.pack(">H", n_entries + 1) + b"\xa3pad\xc6" + struct.pack(">I", pad) + bytes(pad)
            + entries)


def _entry(key: str, value) -> bytes:
    return msgpack.packb(key) + msgpack.packb(value, use_bin_type=True)


def _plain(d: dict) -> dict:
    return {k: bytes(v) if isinstance(v, memoryview) else v for k, v in d.items()}


_VALID = [
    _big_map(3, _entry("op", "capture") + _entry("id", 7) + _entry("position_m", [1.0, 2, -3.5])),
    _big_map(4, _entry("m", {"b": [1, None, True, {"z": 2.5}], "a": b"x"}) + _entry("s", "é" * 40000)
             + _entry("small", b"abc") + _entry("long", bytes(range(256)) * 1024)),
    _big_map(2, _entry("ext", msgpack.ExtType(3, b"ab")) + _entry("nested", [[0] * 1000] * 300)),
    _big_map(1, _entry("f32", 0.5), pad=3 * LAZY_DECODE_BYTES),
]
_INVALID = [
    _big_map(1, _entry("op", "x")) + b"\x01",               # bytes after the map
    _big_map(2, _entry("op", "x")),                          # announces more pairs than it holds
    _big_map(1, b"\x01\xa1x"),                               # int key
    _big_map(1, b"\xc4\x02op\xa1x"),                         # bin key
    _big_map(1, _entry("pad", 1)),                           # repeated key
    _big_map(1, b"\xa1s\xa2\xff\xfe"),                       # invalid UTF-8 in a short str
    _big_map(1, b"\xa1s\xdb" + struct.pack(">I", 70000) + b"a" * 69999 + b"\xff"),  # ... in a long one
    _big_map(1, b"\xa1v\xc1"),                               # never-used byte
    _big_map(1, b"\xa1v" + b"\x91" * 5000 + b"\x00"),        # nesting beyond the decoder's stack
    _big_map(1, _entry("a", [0] * 70000)),                   # array over the container limit
    _big_map(0, b"")[:-10],                                  # truncated bin
    b"\xc6" + struct.pack(">I", LAZY_DECODE_BYTES) + bytes(LAZY_DECODE_BYTES),  # a bin, not a map
]


@pytest.mark.parametrize("payload", _VALID)
def test_the_lazy_path_decodes_what_the_one_call_path_does(payload):
    want = decode_payload(payload, 65536)
    got = decode_payload(payload, 65536, lazy=True)
    assert _plain(got) == want and list(got) == list(want)
    # large bins are views of the payload (no copy), small ones bytes
    assert isinstance(got["pad"], memoryview) and got["pad"].obj is payload and got["pad"].readonly
    assert all(not isinstance(v, memoryview) or v.nbytes >= VIEW_BIN_BYTES for v in got.values())


@pytest.mark.parametrize("payload", _INVALID)
def test_the_lazy_path_refuses_what_the_one_call_path_refuses(payload):
    for lazy in (False, True):
        with pytest.raises(ProtocolError) as e:
            decode_payload(payload, 65536, lazy=lazy)
        assert e.value.code == DECODE_ERROR, (lazy, e.value.message)


def test_a_large_frame_is_received_into_one_buffer_and_decoded_from_it():
    payload = _VALID[1]
    dec = FrameDecoder()
    data = frame(payload)
    for i in range(0, len(data), 100_000):
        dec.feed(data[i:i + 100_000])
    got = dec.next_payload()
    assert isinstance(got, memoryview) and got == payload
    assert _plain(decode_payload(got, 65536, lazy=True)) == decode_payload(payload, 65536)
