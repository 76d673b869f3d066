"""Bytes <-> frames: the length prefix and the canonical msgpack map (SPEC.md sections 3-4).

Pure functions and one small buffer class; no sockets, threads or clocks.

A frame is a 4-byte unsigned big-endian length N followed by N bytes that hold
exactly one msgpack map with string keys. The encoder here is canonical: the
same message always gives the same bytes (the determinism guarantee of the
server rests on it), so it never leaves a choice to msgpack:

- top-level keys in the order the caller gives (messages.py fixes that order),
  nested maps with their keys sorted;
- ints in the shortest msgpack form, except values wrapped in U64, which are
  always 0xcf + 8 bytes (frame_index: a reply's length must not depend on a
  counter);
- floats always as float64 (0xcb), strings as str, bytes as bin.
"""
from __future__ import annotations

import codecs
import struct
from collections.abc import Iterable, Mapping
from typing import Any

import msgpack
import numpy as np

from .errors import DECODE_ERROR, FRAME_TOO_LARGE, ProtocolError

#: A receiver's default limit on one frame from its peer (a client reading replies: a large
#: prior map or hazard patch is tens of MiB).
DEFAULT_MAX_FRAME_BYTES = 64 * 1024 * 1024
#: A server's default limit on one request frame (SPEC.md 8): the largest request is heights
#: with 2^18 points (2 MiB of xy_m); every other request is a few hundred bytes.
DEFAULT_MAX_REQUEST_FRAME_BYTES = 4 * 1024 * 1024
HEADER = struct.Struct(">I")
MAX_FRAME_LIMIT = 2**32 - 1  # what a 4-byte length can say


class U64(int):
    """An int that is always encoded as msgpack uint64 (0xcf + 8 bytes)."""

    def __new__(cls, value: int):
        if not 0 <= int(value) < 2**64:
            raise ValueError(f"U64 value must be in [0, 2**64), got {value!r}")
        return super().__new__(cls, value)


def _canonical(value: Any) -> Any:
    """Sort nested map keys so insertion order never leaks into the bytes."""
    if isinstance(value, Mapping):
        return {k: _canonical(value[k]) for k in sorted(value)}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    return value


def _bin_header(n: int) -> bytes:
    if n < 2**8:
        return b"\xc4" + bytes((n,))
    if n < 2**16:
        return b"\xc5" + struct.pack(">H", n)
    return b"\xc6" + struct.pack(">I", n)


def _map_header(n: int) -> bytes:
    if n < 16:
        return bytes((0x80 | n,))
    if n < 2**16:
        return b"\xde" + struct.pack(">H", n)
    return b"\xdf" + struct.pack(">I", n)


_packer = msgpack.Packer(use_bin_type=True, use_single_float=False, autoreset=True, strict_types=False)


def encode_map_parts(pairs: Iterable[tuple[str, Any]]) -> list[bytes]:
    """The canonical msgpack map of (key, value) pairs, as a list of byte chunks.

    Large bin values are passed through without a copy, so joining the chunks
    (or handing them to writelines) is the only copy of a frame's pixels.
    """
    pairs = list(pairs)
    parts: list[bytes] = [_map_header(len(pairs))]
    for key, value in pairs:
        if not isinstance(key, str):
            raise TypeError(f"map key must be str, got {type(key).__name__}: {key!r}")
        parts.append(_packer.pack(key))
        if isinstance(value, U64):
            parts.append(b"\xcf" + struct.pack(">Q", int(value)))
        elif isinstance(value, (bytes, bytearray, memoryview)):
            view = memoryview(value).cast("B")
            parts.append(_bin_header(view.nbytes))
            parts.append(view)
        elif isinstance(value, float):
            parts.append(b"\xcb" + struct.pack(">d", value))
        else:
            parts.append(_packer.pack(_canonical(value)))
    return parts


def encode_frame_parts(pairs: Iterable[tuple[str, Any]], max_frame_bytes: int = MAX_FRAME_LIMIT) -> list[bytes]:
    """Length prefix + canonical map, as chunks. Refuses payloads over max_frame_bytes."""
    parts = encode_map_parts(pairs)
    n = sum(memoryview(p).nbytes for p in parts)
    if n > max_frame_bytes:
        raise ProtocolError(FRAME_TOO_LARGE, f"encoded message is {n} bytes, over the limit of {max_frame_bytes} bytes")
    return [HEADER.pack(n), *parts]


def encode_frame(pairs: Iterable[tuple[str, Any]], max_frame_bytes: int = MAX_FRAME_LIMIT) -> bytes:
    """Length prefix + canonical map, as one bytes object."""
    return b"".join(encode_frame_parts(pairs, max_frame_bytes))


def _pairs_hook(pairs: list[tuple[Any, Any]]) -> dict:
    out: dict = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate map key {k!r}")
        out[k] = v
    return out


#: Most items in one msgpack array or map of a request: requests carry bulk data as bin, so a
#: long array can only make the decoder allocate ~8x the frame in Python objects.
MAX_REQUEST_CONTAINER_LEN = 65536


#: A payload this large is decoded entry by entry (decode_payload's lazy path).
LAZY_DECODE_BYTES = 1024 * 1024
#: In the lazy path, a bin value this large is handed over as a view of the payload, not copied.
VIEW_BIN_BYTES = 64 * 1024
#: The lazy path feeds msgpack this many bytes at a time: each call holds the GIL for at most
#: the decoding of one such piece.
_LAZY_STEP = 256 * 1024


def _decode_error(payload, why: str) -> ProtocolError:
    return ProtocolError(DECODE_ERROR, f"payload of {len(payload)} bytes is not one msgpack value: {why}")


def decode_payload(payload, max_container_len: int | None = None, lazy: bool = False) -> dict[str, Any]:
    """One frame's payload (bytes-like) -> dict. Anything but exactly one string-keyed map is a ProtocolError.

    max_container_len: refuse (decode_error) arrays and maps with more items (None: the payload's length).
    lazy: decode a payload of LAZY_DECODE_BYTES or more entry by entry (_decode_lazily), so that
    no single step holds the GIL for long and large bin values are views of the payload, not
    copies (a server's decode thread; the result is the same dict, bins as read-only memoryviews).
    """
    limits = {} if max_container_len is None else {"max_array_len": max_container_len,
                                                    "max_map_len": max_container_len}
    if lazy and len(payload) >= LAZY_DECODE_BYTES:
        obj = _decode_lazily(memoryview(payload).cast("B"), limits)
    else:
        try:
            obj = msgpack.unpackb(
                payload,
                raw=False,
                strict_map_key=True,
                use_list=True,
                object_pairs_hook=_pairs_hook,
                **limits,
            )
        except Exception as exc:  # msgpack raises several unrelated types (ExtraData, ValueError, ...)
            raise _decode_error(payload, str(exc)) from None
    if not isinstance(obj, dict):
        raise ProtocolError(DECODE_ERROR, f"payload must be a msgpack map, got {type(obj).__name__}")
    for key in obj:
        if not isinstance(key, str):
            raise ProtocolError(DECODE_ERROR, f"top-level map keys must be str, got {type(key).__name__} {key!r}")
    return obj


_MAP_HEADER = {0xDE: (2, ">H"), 0xDF: (4, ">I")}
_BIN_HEADER = {0xC4: (1, ">B"), 0xC5: (2, ">H"), 0xC6: (4, ">I")}
_STR_HEADER = {0xD9: (1, ">B"), 0xDA: (2, ">H"), 0xDB: (4, ">I")}


def _sized(mv: memoryview, pos: int, table: dict) -> tuple[int, int] | None:
    """(length, start of the data) of the bin/str/map header at pos when its type is in table, else None."""
    b = mv[pos]
    if b not in table:
        return None
    size, fmt = table[b]
    if pos + 1 + size > len(mv):
        raise _decode_error(mv, "truncated header")
    return struct.unpack_from(fmt, mv, pos + 1)[0], pos + 1 + size


def _decode_lazily(mv: memoryview, limits: dict) -> Any:
    """A large payload that should be one map, decoded one key and one value at a time.

    Large bin values become read-only views of the payload (no copy); large str values are
    checked as UTF-8 a piece at a time; every other key and value goes through msgpack in
    _LAZY_STEP pieces (an Unpacker resumes where the last piece ended). The rules are those of
    the one-call path: the same limits, str keys, no repeated key, nothing after the map.
    """
    n_total = len(mv)
    if n_total == 0:
        raise _decode_error(mv, "empty")
    b = mv[0]
    if 0x80 <= b <= 0x8F:
        n_items, pos = b & 0x0F, 1
    else:
        hdr = _sized(mv, 0, _MAP_HEADER)
        if hdr is None:
            raise ProtocolError(DECODE_ERROR, f"payload must be a msgpack map, got type byte 0x{b:02x}")
        n_items, pos = hdr
    if n_items > limits.get("max_map_len", n_total):
        raise _decode_error(mv, f"{n_items} exceeds max_map_len({limits['max_map_len']})")
    out: dict[str, Any] = {}
    for _ in range(n_items):
        if pos >= n_total:
            raise _decode_error(mv, "truncated map")
        key, pos = _one_value(mv, pos, limits)
        if not isinstance(key, str):
            raise ProtocolError(DECODE_ERROR, f"top-level map keys must be str, got {type(key).__name__} {key!r}")
        if key in out:
            raise _decode_error(mv, f"duplicate map key {key!r}")
        if pos >= n_total:
            raise _decode_error(mv, "truncated map")
        out[key], pos = _one_value(mv, pos, limits)
    if pos != n_total:
        raise _decode_error(mv, f"{n_total - pos} bytes after the map")
    return out


def _one_value(mv: memoryview, pos: int, limits: dict) -> tuple[Any, int]:
    """The msgpack value at pos and the position after it."""
    n_total = len(mv)
    hdr = _sized(mv, pos, _BIN_HEADER)
    if hdr is not None:
        n, start = hdr
        if start + n > n_total:
            raise _decode_error(mv, "truncated bin")
        if n >= VIEW_BIN_BYTES:
            return mv[start:start + n].toreadonly(), start + n
        return bytes(mv[start:start + n]), start + n
    hdr = _sized(mv, pos, _STR_HEADER)
    if hdr is not None and hdr[0] >= VIEW_BIN_BYTES:
        n, start = hdr
        if start + n > n_total:
            raise _decode_error(mv, "truncated str")
        dec = codecs.getincrementaldecoder("utf-8")("strict")
        parts = []
        try:
            for i in range(start, start + n, _LAZY_STEP):
                parts.append(dec.decode(mv[i:min(i + _LAZY_STEP, start + n)]))
            parts.append(dec.decode(b"", final=True))
        except UnicodeDecodeError as exc:
            raise _decode_error(mv, f"str is not UTF-8: {exc.reason}") from None
        return "".join(parts), start + n
    unpacker = msgpack.Unpacker(raw=False, strict_map_key=True, use_list=True, object_pairs_hook=_pairs_hook,
                                max_buffer_size=n_total, **limits)
    at = pos
    while True:
        try:
            value = unpacker.unpack()
            break
        except msgpack.OutOfData:
            if at >= n_total:
                raise _decode_error(mv, "truncated value") from None
            unpacker.feed(mv[at:at + _LAZY_STEP])
            at += _LAZY_STEP
        except Exception as exc:
            raise _decode_error(mv, str(exc)) from None
    return value, pos + unpacker.tell()


class FrameDecoder:
    """Accumulates bytes and cuts them into frame payloads.

    feed() takes any number of bytes (one at a time is fine); next_payload()
    returns a complete payload or None. A header announcing more than
    max_frame_bytes raises ProtocolError(frame_too_large) at once, without
    waiting for the body.

    A frame over LARGE_FRAME_BYTES is received into a buffer of its announced
    size, so its bytes are copied once as they arrive (a growing buffer would be
    copied again at every reallocation) and handed over without a further copy
    (as a memoryview). That buffer is left uninitialised: zeroing tens of MiB at
    once would hold the GIL for tens of ms; its pages are touched chunk by chunk
    as the bytes arrive.
    """

    LARGE_FRAME_BYTES = 1024 * 1024

    def __init__(self, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES):
        if isinstance(max_frame_bytes, bool) or not isinstance(max_frame_bytes, int) or not 1 <= max_frame_bytes <= MAX_FRAME_LIMIT:
            raise ValueError(f"max_frame_bytes must be an int in [1, {MAX_FRAME_LIMIT}], got {max_frame_bytes!r}")
        self.max_frame_bytes = max_frame_bytes
        #: Said after the limit in a frame_too_large message (e.g. "before hello").
        self.limit_note = ""
        self._buf = bytearray()
        self._need: int | None = None  # payload length of the frame being read
        self._big: memoryview | None = None  # the payload of a large frame, filled up to _fill
        self._fill = 0
        self.frames = 0  # payloads returned so far

    def announced(self) -> int | None:
        """Payload length the frame being received announces, once its 4 header bytes are in (else None).

        Raises ProtocolError(frame_too_large) for a header over the limit, as next_payload() does.
        """
        if self._need is None:
            if len(self._buf) < HEADER.size:
                return None
            (n,) = HEADER.unpack_from(self._buf, 0)
            if n > self.max_frame_bytes:
                note = f" {self.limit_note}" if self.limit_note else ""
                raise ProtocolError(FRAME_TOO_LARGE, f"frame announces {n} bytes, over the limit of "
                                    f"{self.max_frame_bytes} bytes{note}")
            self._need = n
            if n > self.LARGE_FRAME_BYTES:
                self._big = memoryview(np.empty(n, np.uint8)).cast("B")
                rest = self._buf[HEADER.size:]
                self._buf = bytearray()
                self._fill = 0
                self._feed_big(rest)
        return self._need

    def _feed_big(self, data) -> None:
        take = min(len(data), self._need - self._fill)
        if take:
            self._big[self._fill:self._fill + take] = memoryview(data)[:take]
            self._fill += take
        if take < len(data):
            self._buf += memoryview(data)[take:]  # the start of the next frame

    def feed(self, data: bytes) -> None:
        if self._big is not None:
            self._feed_big(data)
        else:
            self._buf += data

    @property
    def buffered(self) -> int:
        """Bytes received but not yet returned as a payload."""
        if self._big is not None:
            return HEADER.size + self._fill + len(self._buf)
        return len(self._buf)

    def next_payload(self) -> bytes | memoryview | None:
        if self.announced() is None:
            return None
        if self._big is not None:
            if self._fill < self._need:
                return None
            payload, self._big, self._fill = self._big, None, 0
        else:
            end = HEADER.size + self._need
            if len(self._buf) < end:
                return None
            payload = bytes(memoryview(self._buf)[HEADER.size:end])
            # Deleting from the front of a bytearray is amortised O(1) in CPython.
            del self._buf[:end]
        self._need = None
        self.frames += 1
        return payload

    def describe_partial(self) -> str:
        """Human-readable account of a partly received frame (for EOF errors)."""
        if self._need is None:
            return f"{len(self._buf)} of 4 header bytes"
        if self._big is not None:
            return f"{self._fill} of {self._need} payload bytes"
        return f"{len(self._buf) - HEADER.size} of {self._need} payload bytes"
