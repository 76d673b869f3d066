"""Framing and canonical encoding: length prefix, limits, decoding failures, byte-for-byte determinism."""
from __future__ import annotations

import struct

import msgpack
import pytest

from protocol import DECODE_ERROR, FRAME_TOO_LARGE, U64, FrameDecoder, ProtocolError, decode_payload, encode_frame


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
