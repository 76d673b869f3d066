"""Per-role connection state machine, in the manner of h11 (SPEC.md section 7).

A Connection never touches a socket. Feed it the bytes you received with
receive_data() (b"" means the peer closed), pull events with next_event(), and
turn messages into bytes with send(); writing those bytes is your business.

Server side, next_event() raises
- RequestError for a bad request: answer it with error_reply(exc) and go on;
- ProtocolError for a broken stream: answer it with error_reply(exc), then close.
Client side, every malformed or out-of-order reply is a ProtocolError; error
replies from the server arrive as ErrorReply events.

States:
    client: IDLE --send(Hello)--> HELLO_SENT --HelloReply--> READY
                                  HELLO_SENT --ErrorReply--> IDLE
    server: AWAIT_HELLO --good Hello--> READY (the next message sent must be the HelloReply)
            AWAIT_HELLO --any other op, or a frame over hello_max_frame_bytes--> BROKEN
    both:   any --peer EOF--> CLOSED;  any --ProtocolError--> BROKEN
"""
from __future__ import annotations

import enum
import hmac
from dataclasses import dataclass
from typing import Union

from . import errors as E
from .errors import LocalStateError, ProtocolError, RequestError
from .framing import (
    DEFAULT_MAX_FRAME_BYTES,
    MAX_REQUEST_CONTAINER_LEN,
    FrameDecoder,
    decode_payload,
    encode_frame,
    encode_frame_parts,
)
from .messages import (
    PROTOCOL_VERSION,
    REPLIES,
    REQUESTS,
    SENSOR_OPS,
    ErrorReply,
    Hello,
    HelloReply,
    Message,
    peek_id,
)
from .vehicle import VEHICLE_REPLIES, VEHICLE_REQUESTS, VEHICLE_SOCKET

#: Largest frame a server accepts before the hello (a hello is a few hundred bytes).
HELLO_MAX_FRAME_BYTES = 64 * 1024


class Role(str, enum.Enum):
    CLIENT = "client"
    SERVER = "server"


class State(str, enum.Enum):
    IDLE = "idle"
    HELLO_SENT = "hello_sent"
    AWAIT_HELLO = "await_hello"
    READY = "ready"
    CLOSED = "closed"
    BROKEN = "broken"


class _NeedData:
    __slots__ = ()

    def __repr__(self) -> str:
        return "NEED_DATA"


#: next_event() result: no complete frame buffered yet.
NEED_DATA = _NeedData()


@dataclass(frozen=True)
class ConnectionClosed:
    """next_event() result: the peer closed the stream cleanly (between frames)."""


Event = Union[Message, _NeedData, ConnectionClosed]


class Connection:
    """One end of one connection.

    role: Role.CLIENT or Role.SERVER.
    sensor: server side, the sensor this socket serves (restricts the ops it
        accepts, SPEC.md 5.12: prior_map only on the camera socket); None
        accepts every request op.
    token: server side, the token every hello must carry (None: no token).
    max_frame_bytes: largest payload accepted from the peer.
    hello_max_frame_bytes: server side, the largest payload accepted before the
        hello is accepted (so an unauthenticated peer cannot make it buffer much).
    """

    def __init__(self, role: Role, *, sensor: str | None = None, token: str | None = None,
                 max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES, hello_max_frame_bytes: int = HELLO_MAX_FRAME_BYTES):
        self.role = Role(role)
        if sensor is not None and sensor not in SENSOR_OPS and sensor != VEHICLE_SOCKET:
            raise ValueError(f"sensor must be one of {', '.join(SENSOR_OPS)}, {VEHICLE_SOCKET} or None, got {sensor!r}")
        # The vehicle socket speaks its own ops (SPEC.md 10) over the same hello and errors.
        if sensor == VEHICLE_SOCKET:
            self._requests = {"hello": Hello, **VEHICLE_REQUESTS}
            self._replies = {"hello": HelloReply, "error": ErrorReply, **VEHICLE_REPLIES}
            self._served = frozenset(self._requests)
        else:
            self._requests, self._replies = REQUESTS, REPLIES
            self._served = SENSOR_OPS[sensor] if sensor else frozenset(REQUESTS)
        if token is not None and (not isinstance(token, str) or not token):
            raise ValueError("token must be a non-empty string or None")
        self.sensor = sensor
        self._token = token
        self._decoder = FrameDecoder(max_frame_bytes)
        self._max_frame_bytes = max_frame_bytes
        if self.role is Role.SERVER and hello_max_frame_bytes < max_frame_bytes:
            self._decoder.max_frame_bytes = hello_max_frame_bytes
            self._decoder.limit_note = "before hello"
        self._eof = False
        self._hello_reply_due = False
        #: Server side: the run_seed of the accepted hello (None when it carried none).
        self.run_seed: int | None = None
        self.state = State.IDLE if self.role is Role.CLIENT else State.AWAIT_HELLO

    @property
    def buffered_bytes(self) -> int:
        """Bytes received but not yet returned as an event (a partial frame)."""
        return self._decoder.buffered

    @property
    def frames_received(self) -> int:
        """Complete frames cut from the stream so far."""
        return self._decoder.frames

    def announced_frame_bytes(self) -> int | None:
        """Payload length announced by the frame being received (None before its 4 header bytes).

        Raises ProtocolError(frame_too_large) at once for a header over the limit.
        """
        try:
            return self._decoder.announced()
        except ProtocolError:
            self.state = State.BROKEN
            raise

    # ------------------------------------------------------------ receiving
    def receive_data(self, data: bytes) -> None:
        """Bytes from the peer; b"" when the peer closed its side."""
        if self._eof:
            if data:
                raise LocalStateError("receive_data after EOF")
            return
        if data:
            self._decoder.feed(data)
        else:
            self._eof = True

    def next_event(self) -> Event:
        if self.state is State.BROKEN:
            raise LocalStateError("connection is broken by an earlier protocol error; close it")
        if self.state is State.CLOSED:
            return ConnectionClosed()
        try:
            payload = self._decoder.next_payload()
        except ProtocolError:
            self.state = State.BROKEN
            raise
        if payload is None:
            if not self._eof:
                return NEED_DATA
            if self._decoder.buffered:
                self.state = State.BROKEN
                raise ProtocolError(E.DECODE_ERROR, f"peer closed the connection mid-frame ({self._decoder.describe_partial()})")
            self.state = State.CLOSED
            return ConnectionClosed()
        try:
            # A server bounds the arrays and maps of requests and decodes a large one a piece at a
            # time, its large bins as views (a decode thread must not hold the GIL for long);
            # a client takes any reply.
            server = self.role is Role.SERVER
            d = decode_payload(payload, MAX_REQUEST_CONTAINER_LEN if server else None, lazy=server)
        except ProtocolError:
            self.state = State.BROKEN
            raise
        if self.role is Role.SERVER:
            return self._server_event(d)
        return self._client_event(d)

    def _server_event(self, d: dict) -> Message:
        rid = peek_id(d)
        op = d.get("op")
        if self.state is State.AWAIT_HELLO and op != "hello":
            # Before the hello only a hello is read; anything else ends the connection (SPEC.md 6).
            self.state = State.BROKEN
            shown = op[:64] if isinstance(op, str) else op
            raise ProtocolError(E.HELLO_REQUIRED, f"op {shown!r} before hello: the first request must be hello", rid)
        if not isinstance(op, str):
            raise RequestError(E.BAD_FIELD, f"op: required string field, got {op!r}", rid)
        served = self._served
        if op not in self._requests or op not in served:
            where = f"the {self.sensor} socket" if self.sensor else "this server"
            raise RequestError(E.UNKNOWN_OP, f"op {op[:64]!r} is not served by {where} (serves: {', '.join(sorted(served))})", rid)
        if self.state is State.READY and op == "hello":
            raise RequestError(E.BAD_STATE, "hello was already accepted on this connection", rid)
        if op == "hello":
            version = d.get("protocol")
            if isinstance(version, int) and not isinstance(version, bool) and version != PROTOCOL_VERSION:
                raise RequestError(E.UNSUPPORTED_VERSION,
                                   f"protocol {version} is not supported; this server speaks protocol {PROTOCOL_VERSION}")
        msg = self._requests[op].from_wire(d)
        if isinstance(msg, Hello):
            if msg.protocol != PROTOCOL_VERSION:
                raise RequestError(E.UNSUPPORTED_VERSION,
                                   f"protocol {msg.protocol} is not supported; this server speaks protocol {PROTOCOL_VERSION}")
            if self._token is not None and (
                msg.token is None or not hmac.compare_digest(msg.token.encode(), self._token.encode())
            ):
                self.state = State.BROKEN
                raise ProtocolError(E.UNAUTHORIZED, "hello.token is missing or wrong")
            self.state = State.READY
            self.run_seed = msg.run_seed
            self._decoder.max_frame_bytes = self._max_frame_bytes
            self._decoder.limit_note = ""
            self._hello_reply_due = True
        return msg

    def _client_event(self, d: dict) -> Message:
        rid = peek_id(d)
        op = d.get("op")
        try:
            if not isinstance(op, str) or op not in self._replies:
                raise ProtocolError(E.UNKNOWN_OP, f"server sent unknown op {op!r}", rid)
            try:
                msg = self._replies[op].from_wire(d)
            except RequestError as exc:
                raise ProtocolError(exc.code, f"server sent an invalid {op}: {exc.message}", rid) from None
            if isinstance(msg, ErrorReply):
                if self.state is State.HELLO_SENT:
                    self.state = State.IDLE
                return msg
            if isinstance(msg, HelloReply):
                if self.state is not State.HELLO_SENT:
                    raise ProtocolError(E.BAD_STATE, f"server sent hello in state {self.state.value}")
                if msg.protocol != PROTOCOL_VERSION:
                    raise ProtocolError(E.UNSUPPORTED_VERSION, f"server answered protocol {msg.protocol}, expected {PROTOCOL_VERSION}")
                self.state = State.READY
                return msg
            if self.state is not State.READY:
                raise ProtocolError(E.BAD_STATE, f"server sent {op} in state {self.state.value}, before its hello")
            return msg
        except ProtocolError:
            self.state = State.BROKEN
            raise

    # ------------------------------------------------------------ sending
    def _check_send(self, msg: Message) -> None:
        if not isinstance(msg, Message):
            raise TypeError(f"send() takes a protocol message, got {type(msg).__name__}")
        if self.role is Role.CLIENT:
            if type(msg) not in self._requests.values():
                raise LocalStateError(f"a client cannot send {type(msg).__name__}")
            if self.state is State.IDLE:
                if not isinstance(msg, Hello):
                    raise LocalStateError(f"send hello before {msg.op}")
                self.state = State.HELLO_SENT
            elif self.state is State.READY:
                if isinstance(msg, Hello):
                    raise LocalStateError("hello was already accepted on this connection")
            else:
                raise LocalStateError(f"cannot send {msg.op} in state {self.state.value}")
            return
        if type(msg) not in self._replies.values():
            raise LocalStateError(f"a server cannot send {type(msg).__name__}")
        if isinstance(msg, ErrorReply):
            return  # allowed in any state, also to report the error that broke the stream
        if self.state is not State.READY:
            raise LocalStateError(f"cannot send {msg.op} in state {self.state.value}")
        if self._hello_reply_due != isinstance(msg, HelloReply):
            raise LocalStateError("the hello reply must be sent once, right after the hello is accepted")
        self._hello_reply_due = False

    def send(self, msg: Message) -> bytes:
        """The framed bytes of msg, after checking that the state allows sending it."""
        self._check_send(msg)
        return encode_frame(msg.to_pairs())

    def send_parts(self, msg: Message) -> list[bytes]:
        """Like send(), as chunks that share the message's bin buffers (no copy of big arrays)."""
        self._check_send(msg)
        return encode_frame_parts(msg.to_pairs())

    @staticmethod
    def error_reply(exc: RequestError | ProtocolError) -> ErrorReply:
        """The error message that reports exc to the peer."""
        return ErrorReply(id=exc.request_id, code=exc.code, message=exc.message)
