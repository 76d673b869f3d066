"""Error types of the tigerstripe wire protocol.

Two families, because they call for different reactions (SPEC.md section 6):

- ProtocolError: the byte stream itself is broken (framing, msgpack decoding,
  authentication, a peer that breaks the state machine). The connection is
  unusable afterwards: the server answers one error message and closes it.
- RequestError: one request is wrong (a bad field, a pose under the terrain, an
  unknown op). The server answers an error message and the connection stays
  usable.

Both are ValueError subclasses so that bad input found at the edge follows the
project rule. RemoteError is what a client raises when the server answers with
an error message; it is not a ValueError of ours but a report of the peer's.
"""
from __future__ import annotations

# Error codes (SPEC.md section 6). Strings, because they travel on the wire.
UNSUPPORTED_VERSION = "unsupported_version"
BAD_FIELD = "bad_field"
UNKNOWN_OP = "unknown_op"
HELLO_REQUIRED = "hello_required"
BAD_STATE = "bad_state"
UNAUTHORIZED = "unauthorized"
FRAME_TOO_LARGE = "frame_too_large"
DECODE_ERROR = "decode_error"
POSE_INVALID = "pose_invalid"
INTERNAL = "internal"
SENSOR_DISABLED = "sensor_disabled"  # capture on a sensor the scene disables (sensor_server/app.py)
TIMEOUT = "timeout"  # no hello, an unfinished frame or an idle connection past the server's time limit
BUSY = "busy"  # one request refused for now: the server's pending-reply budget is spent (retry later)
OVERLOADED = "overloaded"  # a connection refused: connection limits or the buffered-request budget

#: Codes after which the connection stays usable.
RECOVERABLE_CODES = frozenset(
    {UNSUPPORTED_VERSION, BAD_FIELD, UNKNOWN_OP, BAD_STATE, POSE_INVALID, INTERNAL, SENSOR_DISABLED, BUSY}
)
#: Codes after which the server closes the connection.
FATAL_CODES = frozenset({HELLO_REQUIRED, UNAUTHORIZED, FRAME_TOO_LARGE, DECODE_ERROR, TIMEOUT, OVERLOADED})
ALL_CODES = RECOVERABLE_CODES | FATAL_CODES


class ProtocolError(ValueError):
    """The stream is broken; the connection must be closed after reporting it."""

    def __init__(self, code: str, message: str, request_id: int | None = None):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.request_id = request_id


class RequestError(ValueError):
    """One request is invalid; the connection stays usable.

    Backends raise RequestError(POSE_INVALID, "...") for poses under the terrain
    or off the map. request_id is filled in by the daemon when it is not known
    where the error is raised.
    """

    def __init__(self, code: str, message: str, request_id: int | None = None):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.request_id = request_id


class LocalStateError(RuntimeError):
    """This side tried to send a message its connection state does not allow.

    A programming error in the caller, not bad input from the peer.
    """


class RemoteError(Exception):
    """The peer answered a request with an error message."""

    def __init__(self, code: str, message: str, request_id: int | None = None):
        super().__init__(f"{code}: {message}" + ("" if request_id is None else f" (request id {request_id})"))
        self.code = code
        self.message = message
        self.request_id = request_id

    @property
    def recoverable(self) -> bool:
        """True when the server keeps the connection open after this error."""
        return self.code not in FATAL_CODES
