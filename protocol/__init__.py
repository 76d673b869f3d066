"""tigerstripe wire protocol: sans-IO core (no sockets, threads or clocks).

SPEC.md beside this file is the normative description. Typical server use:

    conn = Connection(Role.SERVER, sensor="camera")
    conn.receive_data(chunk)
    ev = conn.next_event()            # a message, NEED_DATA or ConnectionClosed
    out = conn.send(HelloReply(...))  # bytes to write
"""
from .connection import NEED_DATA, Connection, ConnectionClosed, Role, State
from .errors import (
    ALL_CODES,
    BAD_FIELD,
    BAD_STATE,
    BUSY,
    DECODE_ERROR,
    FATAL_CODES,
    FRAME_TOO_LARGE,
    HELLO_REQUIRED,
    INTERNAL,
    OVERLOADED,
    POSE_INVALID,
    RECOVERABLE_CODES,
    SENSOR_DISABLED,
    TIMEOUT,
    UNAUTHORIZED,
    UNKNOWN_OP,
    UNSUPPORTED_VERSION,
    LocalStateError,
    ProtocolError,
    RemoteError,
    RequestError,
)
from .framing import DEFAULT_MAX_FRAME_BYTES, U64, FrameDecoder, decode_payload, encode_frame, encode_frame_parts
from .messages import (
    FRAME_DTYPES,
    PINHOLE_KEYS,
    HAZARD_PATCH_MAX_CELLS,
    HAZARD_PATCH_MAX_SIZE_M,
    HEIGHTS_MAX_POINTS,
    PRIOR_MAP_MAX_CELLS,
    PROTOCOL_VERSION,
    QUATERNION_NORM_TOL,
    RUN_SEED_MAX,
    REPLIES,
    REQUESTS,
    SENSOR_OPS,
    SENSORS,
    Capture,
    ErrorReply,
    Frame,
    HazardPatchReply,
    HazardPatchRequest,
    HeightsReply,
    HeightsRequest,
    Hello,
    HelloReply,
    Message,
    PriorMapReply,
    PriorMapRequest,
    SceneReply,
    SceneRequest,
    array_to_bin,
    bin_to_array,
)

__all__ = [name for name in dir() if not name.startswith("_")]
