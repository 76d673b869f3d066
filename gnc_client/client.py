"""Blocking client for the tigerstripe sensor daemon: a thin adapter over protocol/.

Imports protocol/ only (never sensor_server): the GN&C side meets the server
only through the wire protocol.

    cams = connect_all("127.0.0.1", parse_ready_line(line), client_name="gnc")
    frame = cams["camera"].capture(1, 0.0, [0, 0, 500], [1, 0, 0, 0])
    frame.image            # numpy (H, W) uint8, read-only
    prior = cams["camera"].prior_map(2, [0, 0], 2048.0, 4.0, 120.0, 30.0)   # orbital map the lander carries
    prior.image, prior.dem_m   # (H, W) float32 radiance and heights, row 0 at the south edge
    z = cams["truth"].heights(np.array([[0.0, 0.0]]))

Errors: RemoteError(code, message) when the server answers with an error
(recoverable ones leave the connection usable), ProtocolError when the stream
breaks or the server closes (codes: those of SPEC.md plus the client-local
"closed"), TimeoutError when no reply comes within timeout_s (the connection is
closed then, since a late reply would be taken for the next one).
"""
from __future__ import annotations

import re
import socket
import time
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from protocol import errors as E
from protocol.connection import NEED_DATA, Connection, ConnectionClosed, Role
from protocol.errors import ProtocolError, RemoteError
from protocol.messages import (
    FRAME_DTYPES,
    PROTOCOL_VERSION,
    Capture,
    ErrorReply,
    Frame as FrameMessage,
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

__all__ = [
    "Frame",
    "HazardPatch",
    "PriorMap",
    "SensorClient",
    "TruthClient",
    "connect_all",
    "parse_ready_line",
    "RemoteError",
    "ProtocolError",
    "CLOSED",
    "CLIENT_MAX_FRAME_BYTES",
]

#: Client-local ProtocolError code: the server closed the connection.
CLOSED = "closed"
#: Replies can be large (a 4096 x 4096 float32 image is 64 MiB), so the client accepts more than the server.
CLIENT_MAX_FRAME_BYTES = 1024 * 1024 * 1024
_RECV_CHUNK = 1024 * 1024


@dataclass(frozen=True)
class Frame:
    """A frame reply with its arrays decoded (read-only views on the received bytes).

    image: camera/thermal (H, W) or (H, W, C) of the frame's dtype, row 0 at the top.
    points_m: lidar (count, 3) float32, sensor frame. ranges_m: flash Lidar (H, W) float32, NaN = no return.
    unit: thermal data unit (physical = scale * data + offset, when given).
    fields: every sensor-specific field as received.
    """

    id: int
    t_s: float
    frame_index: int
    sensor: str
    image: np.ndarray | None = None
    points_m: np.ndarray | None = None
    ranges_m: np.ndarray | None = None
    unit: str | None = None
    fields: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_message(cls, msg: FrameMessage) -> "Frame":
        f = msg.fields
        image = points = ranges = None
        if msg.sensor in ("camera", "thermal"):
            c = f.get("channels", 1)
            shape = (f["height"], f["width"]) if c == 1 else (f["height"], f["width"], c)
            image = bin_to_array(f["data"], FRAME_DTYPES[f["dtype"]], shape)
        elif msg.sensor == "lidar":
            points = bin_to_array(f["points_m"], "<f4", (f["count"], 3))
            if "ranges_m" in f:
                ranges = bin_to_array(f["ranges_m"], "<f4", (f["height"], f["width"]))
        return cls(id=msg.id, t_s=msg.t_s, frame_index=int(msg.frame_index), sensor=msg.sensor, image=image,
                   points_m=points, ranges_m=ranges, unit=f.get("unit"), fields=dict(f))


@dataclass(frozen=True)
class HazardPatch:
    """Ground-truth hazard patch. Cell (i, j) is centred at origin_m + ((j + .5), (i + .5)) * cell_m."""

    id: int
    origin_m: tuple[float, float]
    cell_m: float
    mask: np.ndarray  # (H, W) uint8, 1 = hazard
    slope_rad: np.ndarray  # (H, W) float32
    extras: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PriorMap:
    """Orbital reconnaissance products (SPEC.md 5.14), arrays read-only views on the received bytes.

    Cell (row i, column j) is centred at scene (origin_m[0] + (j + .5) spacing_m,
    origin_m[1] + (i + .5) spacing_m): row 0 is the SOUTH edge (flip rows to show it
    north up). image: nadir radiance, W m^-2 sr^-1 (extras["image_unit"]), lit by
    sun_direction_scene (unit, toward the sun), not the scene's sun. dem_m: heights
    (scene z) with an error of standard deviation dem_sigma_m.
    """

    id: int
    origin_m: tuple[float, float]
    spacing_m: float
    image: np.ndarray        # (H, W) float32
    dem_m: np.ndarray        # (H, W) float32
    dem_sigma_m: float
    sun_direction_scene: tuple[float, float, float]
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def x_m(self) -> np.ndarray:
        """Scene x of the column centres."""
        return self.origin_m[0] + (np.arange(self.image.shape[1]) + 0.5) * self.spacing_m

    @property
    def y_m(self) -> np.ndarray:
        """Scene y of the row centres (increasing: south to north)."""
        return self.origin_m[1] + (np.arange(self.image.shape[0]) + 0.5) * self.spacing_m

    @classmethod
    def from_message(cls, msg: PriorMapReply) -> "PriorMap":
        return cls(id=msg.id, origin_m=msg.origin_m, spacing_m=msg.spacing_m, image=msg.image_array(),
                   dem_m=msg.dem_array(), dem_sigma_m=msg.dem_sigma_m, sun_direction_scene=msg.sun_direction_scene,
                   extras=dict(msg.extras))


class _Client:
    """One blocking connection to one sensor socket, hello done."""

    #: which op tables the connection reads (None: the sensor sockets'; "vehicle": SPEC.md 10)
    _socket_kind: str | None = None

    def __init__(self, sock: socket.socket, conn: Connection, hello: HelloReply, timeout_s: float, where: str):
        self._sock = sock
        self._conn = conn
        self.hello = hello
        self.timeout_s = timeout_s
        self.where = where
        self._closed = False

    @classmethod
    def connect(cls, host: str, port: int, client_name: str, token: str | None = None, timeout_s: float = 10.0,
                max_frame_bytes: int = CLIENT_MAX_FRAME_BYTES, run_seed: int | None = None):
        """Open a TCP connection, say hello, return the client. hello result: .sensor, .model, .hello.

        run_seed: sent in the hello; the server then keys this connection's sensor and
        orbital-product noise by (scene seed, run_seed, request id), so runs sharing one
        daemon draw independent noise (SPEC.md 9). None: keyed by the request id alone.
        """
        if not (isinstance(timeout_s, (int, float)) and timeout_s > 0):
            raise ValueError(f"timeout_s must be > 0, got {timeout_s!r}")
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise ValueError(f"port must be an int in [1, 65535], got {port!r}")
        where = f"{host}:{port}"
        sock = socket.create_connection((host, port), timeout=timeout_s)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn = Connection(Role.CLIENT, sensor=cls._socket_kind, max_frame_bytes=max_frame_bytes)
        self = cls(sock, conn, None, float(timeout_s), where)  # type: ignore[arg-type]
        try:
            reply = self.request(Hello(protocol=PROTOCOL_VERSION, client=client_name, token=token, run_seed=run_seed))
            if not isinstance(reply, HelloReply):
                raise ProtocolError(E.BAD_STATE, f"{where} answered hello with {reply.op}")
            self.hello = reply
            self._check_sensor(reply.sensor)
        except BaseException:
            self.close()
            raise
        return self

    def _check_sensor(self, sensor: str) -> None:
        pass

    # -- hello results
    @property
    def sensor(self) -> str:
        return self.hello.sensor

    @property
    def model(self) -> dict[str, Any]:
        return self.hello.model

    @property
    def server(self) -> str:
        return self.hello.server

    # -- low level
    def send(self, msg: Message) -> None:
        """Send one request without waiting (pipelining); read the replies with receive(), in order."""
        if self._closed:
            raise ProtocolError(CLOSED, f"connection to {self.where} is closed")
        try:
            self._sock.sendall(self._conn.send(msg))
        except socket.timeout:
            self.close()
            raise TimeoutError(f"{self.where}: could not send {msg.op} within {self.timeout_s} s") from None
        except OSError as exc:
            self.close()
            raise ProtocolError(CLOSED, f"{self.where}: send failed: {exc}") from None

    def receive(self, timeout_s: float | None = None) -> Message:
        """The next reply (an ErrorReply is returned, not raised)."""
        if self._closed:
            raise ProtocolError(CLOSED, f"connection to {self.where} is closed")
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                ev = self._conn.next_event()
                if ev is not NEED_DATA:
                    break
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise socket.timeout
                self._sock.settimeout(remaining)
                self._conn.receive_data(self._sock.recv(_RECV_CHUNK))
        except socket.timeout:
            self.close()
            raise TimeoutError(f"{self.where}: no reply within {timeout_s} s; connection closed") from None
        except ProtocolError:
            self.close()
            raise
        except OSError as exc:
            self.close()
            raise ProtocolError(CLOSED, f"{self.where}: connection lost: {exc}") from None
        if isinstance(ev, ConnectionClosed):
            self.close()
            raise ProtocolError(CLOSED, f"{self.where} closed the connection")
        return ev

    def request(self, msg: Message) -> Message:
        """Send msg and return its reply; an error reply raises RemoteError."""
        self.send(msg)
        reply = self.receive()
        if isinstance(reply, ErrorReply):
            if reply.code in E.FATAL_CODES:
                self.close()
            raise RemoteError(reply.code, reply.message, reply.id)
        rid = getattr(msg, "id", None)
        if rid is not None and reply.id != rid:
            self.close()
            raise ProtocolError(E.BAD_STATE, f"{self.where} answered request {rid} with id {reply.id}")
        return reply

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self._sock.close()
            except OSError:
                pass

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class SensorClient(_Client):
    """Client of a camera, thermal or lidar socket."""

    def _check_sensor(self, sensor: str) -> None:
        if sensor not in ("camera", "thermal", "lidar"):
            raise ValueError(f"{self.where} serves {sensor!r}, not a capture sensor; use TruthClient")

    def capture(self, id: int, t_s: float, position_m: Any, attitude_wxyz: Any, velocity_m_per_s: Any = None,
                angular_rate_rad_per_s: Any = None) -> Frame:
        """Pose of the sensor in the scene frame (attitude: sensor -> scene, OpenCV optical frame).

        Optional motion over the frame (a scanning Lidar fires each beam from the pose of its
        own time): the sensor's scene-frame velocity and its angular rate in the sensor frame.
        """
        reply = self.request(Capture(id=id, t_s=t_s, position_m=position_m, attitude_wxyz=attitude_wxyz,
                                     velocity_m_per_s=velocity_m_per_s,
                                     angular_rate_rad_per_s=angular_rate_rad_per_s))
        if not isinstance(reply, FrameMessage):
            self.close()
            raise ProtocolError(E.BAD_STATE, f"{self.where} answered capture with {reply.op}")
        return Frame.from_message(reply)

    def prior_map(self, id: int, centre_m: Any, extent_m: float, spacing_m: float, sun_azimuth_deg: float,
                  sun_elevation_deg: float, timeout_s: float | None = None) -> PriorMap:
        """The orbital ortho-image and DEM of the square of side extent_m around scene (x, y) centre_m.

        Camera socket only (others answer unknown_op). N = floor(extent_m / spacing_m + 0.5)
        cells a side, at most 4096; the hello model's "prior_map" map gives the server's
        limits (min_spacing_m, map_bounds_m). A square off the map raises RemoteError
        pose_invalid; the connection stays usable. timeout_s: for this reply (large maps
        take seconds to compute), default the client's.
        """
        msg = PriorMapRequest(id=id, centre_m=centre_m, extent_m=extent_m, spacing_m=spacing_m,
                              sun_azimuth_deg=sun_azimuth_deg, sun_elevation_deg=sun_elevation_deg)
        if timeout_s is None:
            reply = self.request(msg)
        elif not (isinstance(timeout_s, (int, float)) and not isinstance(timeout_s, bool) and timeout_s > 0):
            raise ValueError(f"prior_map: timeout_s must be > 0 or None, got {timeout_s!r}")
        else:
            saved, self.timeout_s = self.timeout_s, float(timeout_s)
            try:
                reply = self.request(msg)
            finally:
                self.timeout_s = saved
        if not isinstance(reply, PriorMapReply):
            self.close()
            raise ProtocolError(E.BAD_STATE, f"{self.where} answered prior_map with {reply.op}")
        if (reply.width, reply.height) != (msg.cells, msg.cells):
            self.close()
            raise ProtocolError(E.BAD_FIELD, f"{self.where}: prior_map reply is {reply.width} x {reply.height} cells, "
                                f"requested {msg.cells} x {msg.cells}")
        return PriorMap.from_message(reply)


class TruthClient(_Client):
    """Client of the truth socket (scoring only). Request ids are counted from 1 unless given."""

    _next_id = 1

    def _check_sensor(self, sensor: str) -> None:
        if sensor != "truth":
            raise ValueError(f"{self.where} serves {sensor!r}, not truth; use SensorClient")

    def _id(self, id: int | None) -> int:
        if id is None:
            id = self._next_id
            self._next_id = id + 1
        return id

    def heights(self, xy_m: Any, id: int | None = None) -> np.ndarray:
        """Terrain height z_m (float32, shape (N,), NaN off the map) at scene xy_m (N, 2)."""
        xy = np.asarray(xy_m, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2:
            raise ValueError(f"heights: xy_m must have shape (N, 2), got {xy.shape}")
        reply = self.request(HeightsRequest(id=self._id(id), xy_m=array_to_bin(xy, "<f4")))
        if not isinstance(reply, HeightsReply) or len(reply.z_m) != 4 * xy.shape[0]:
            self.close()
            raise ProtocolError(E.BAD_FIELD, f"{self.where}: heights reply does not hold {xy.shape[0]} float32")
        return reply.z_array()

    def scene(self, id: int | None = None) -> dict[str, Any]:
        """Scene metadata: target_m, plume_sources_m, extent_m, sun_direction_scene, levels, lander_footprint, ..."""
        reply = self.request(SceneRequest(id=self._id(id)))
        if not isinstance(reply, SceneReply):
            self.close()
            raise ProtocolError(E.BAD_STATE, f"{self.where} answered scene with {reply.op}")
        out = {k: v for k, v in reply.to_pairs() if k not in ("op", "id")}
        return out

    def hazard_patch(self, centre_m: Any, size_m: float, cell_m: float | None = None,
                     id: int | None = None) -> HazardPatch:
        reply = self.request(HazardPatchRequest(id=self._id(id), centre_m=centre_m, size_m=size_m, cell_m=cell_m))
        if not isinstance(reply, HazardPatchReply):
            self.close()
            raise ProtocolError(E.BAD_STATE, f"{self.where} answered hazard_patch with {reply.op}")
        shape = (reply.height, reply.width)
        return HazardPatch(id=reply.id, origin_m=reply.origin_m, cell_m=reply.cell_m,
                           mask=bin_to_array(reply.mask, "<u1", shape),
                           slope_rad=bin_to_array(reply.slope_rad, "<f4", shape), extras=dict(reply.extras))


_READY_ITEM = re.compile(r"^(camera|thermal|lidar|truth)=(\[[^\]]+\]|[^:\s\[\]]+):(\d{1,5})$")


def parse_ready_line(line: str) -> dict[str, tuple[str, int]]:
    """`ready camera=HOST:PORT thermal=HOST:PORT ...` -> {sensor: (host, port)}. Raises ValueError."""
    if not isinstance(line, str):
        raise ValueError(f"ready line must be a string, got {type(line).__name__}")
    words = line.strip().split()
    if not words or words[0] != "ready" or len(words) < 2:
        raise ValueError(f"not a ready line (expected 'ready camera=HOST:PORT ...'): {line.strip()[:200]!r}")
    out: dict[str, tuple[str, int]] = {}
    for w in words[1:]:
        m = _READY_ITEM.match(w)
        if not m:
            raise ValueError(f"ready line item {w!r} is not SENSOR=HOST:PORT with SENSOR camera|thermal|lidar|truth")
        sensor, host, port = m.group(1), m.group(2).strip("[]"), int(m.group(3))
        if sensor in out:
            raise ValueError(f"ready line names {sensor} twice: {line.strip()!r}")
        if not 1 <= port <= 65535:
            raise ValueError(f"ready line item {w!r}: port {port} out of range")
        out[sensor] = (host, port)
    return out


def connect_all(host: str | None, ports: Mapping[str, int | tuple[str, int]], client_name: str = "tigerstripe-gnc",
                token: str | None = None, timeout_s: float = 10.0, run_seed: int | None = None) -> dict[str, _Client]:
    """Connect to every sensor in ports ({sensor: port} or parse_ready_line's {sensor: (host, port)}).

    Returns {sensor: SensorClient | TruthClient}. host is used for bare ports. run_seed: sent in
    every hello (see _Client.connect). On failure the connections already open are closed again.
    """
    clients: dict[str, _Client] = {}
    try:
        for sensor, where in ports.items():
            h, p = (where if isinstance(where, tuple) else (host, where))
            if h is None:
                raise ValueError(f"connect_all: no host for {sensor} (give host or (host, port) pairs)")
            kind = TruthClient if sensor == "truth" else SensorClient
            clients[sensor] = kind.connect(h, p, client_name, token=token, timeout_s=timeout_s, run_seed=run_seed)
            if clients[sensor].sensor != sensor:
                raise ValueError(f"connect_all: {h}:{p} serves {clients[sensor].sensor}, expected {sensor}")
    except BaseException:
        for c in clients.values():
            c.close()
        raise
    return clients
