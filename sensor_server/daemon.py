"""The sensor daemon: one TCP socket per sensor, speaking protocol/ (SPEC.md).

IO runs on one asyncio loop; each connection has its own coroutine and write
buffer, and waits for its own writes to drain, so a slow or dead client only
ever stalls itself. Compute runs on one worker thread per sensor (OpenGL
contexts belong to one thread); requests from all connections of a sensor queue
there in arrival order, and each connection has at most one request in flight,
so replies on a connection come back in request order. The camera worker also
answers prior_map (the orbital products, sensor_server/orbital.py) when its
backend has a prior_map method; it takes seconds, and captures on the camera
socket wait behind it.

Entry points:
    serve(scene_path_or_backends, host, base_port, token, max_frame_bytes)  blocking, prints the ready line
    start_in_thread(backends, ...) -> DaemonThread                            embedded/tests, context manager
    main_serve(argv) / cmd_serve(args) / add_serve_arguments(parser)          the `tigerstripe serve` subcommand
"""
from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import datetime as _dt
import ipaddress
import json
import os
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from protocol import errors as E
from protocol.connection import NEED_DATA, Connection, ConnectionClosed, Role
from protocol.errors import ProtocolError, RequestError
from protocol.framing import DEFAULT_MAX_FRAME_BYTES, MAX_FRAME_LIMIT
from protocol.messages import (
    PROTOCOL_VERSION,
    Capture,
    ErrorReply,
    Frame,
    HazardPatchReply,
    HazardPatchRequest,
    HeightsReply,
    HeightsRequest,
    Hello,
    HelloReply,
    PriorMapReply,
    PriorMapRequest,
    SceneReply,
    SceneRequest,
    array_to_bin,
)

from .backends import ALL_SENSORS, check_backends

__all__ = [
    "PORT_OFFSETS",
    "SERVER_NAME",
    "Daemon",
    "DaemonThread",
    "JsonLog",
    "serve",
    "start_in_thread",
    "main_serve",
    "cmd_serve",
    "add_serve_arguments",
    "format_ready_line",
    "is_loopback_host",
    "check_listen_args",
    "read_token_file",
]

#: Port of each sensor relative to base_port.
PORT_OFFSETS = {"camera": 0, "thermal": 1, "lidar": 2, "truth": 3}
SERVER_NAME = "tigerstripe-sensor-server/0.1"
DEFAULT_BASE_PORT = 47010
DEFAULT_SEND_TIMEOUT_S = 30.0
_READ_CHUNK = 256 * 1024
_BIN_DTYPES = (np.dtype("float32"), np.dtype("uint8"), np.dtype("uint16"))
_IMAGE_DTYPE_NAMES = {np.dtype("uint8"): "uint8", np.dtype("uint16"): "uint16", np.dtype("float32"): "float32"}


# ---------------------------------------------------------------- logging
class JsonLog:
    """One JSON object per line: ts, event, sensor, peer, detail. Thread-safe."""

    def __init__(self, stream: TextIO | None):
        self._stream = stream
        self._lock = threading.Lock()

    def __call__(self, event: str, sensor: str | None = None, peer: str | None = None, detail: Any = None) -> None:
        if self._stream is None:
            return
        ts = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")
        line = json.dumps({"ts": ts, "event": event, "sensor": sensor, "peer": peer, "detail": detail}, default=str)
        with self._lock:
            try:
                self._stream.write(line + "\n")
                self._stream.flush()
            except (OSError, ValueError):
                pass  # a closed log stream must not take the daemon down


# ---------------------------------------------------------------- conversions
def _plain(value: Any, where: str) -> Any:
    """Backend metadata -> plain msgpack data (arrays become nested lists)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {str(k): _plain(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    return value


def _wire_fields(fields: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Backend frame fields -> wire values: float32/uint8/uint16 arrays become little-endian bin."""
    out: dict[str, Any] = {}
    for key, value in fields.items():
        if isinstance(value, np.ndarray):
            if value.dtype.newbyteorder("=") not in _BIN_DTYPES:
                raise TypeError(f"{where}[{key!r}] is a {value.dtype} array; only float32, uint8 and uint16 arrays travel as bin")
            out[key] = array_to_bin(value, value.dtype.newbyteorder("<"))
        else:
            out[key] = _plain(value, f"{where}[{key!r}]")
    return out


def _frame_fields(sensor: str, raw: Mapping[str, Any]) -> dict[str, Any]:
    """Fill in the shape fields a backend may leave out (width, height, dtype, channels, count)."""
    if not isinstance(raw, Mapping):
        raise TypeError(f"{sensor} backend capture() returned {type(raw).__name__}, expected a dict of frame fields")
    f = dict(raw)
    if sensor in ("camera", "thermal"):
        data = f.get("data")
        if isinstance(data, np.ndarray):
            if data.ndim not in (2, 3):
                raise TypeError(f"{sensor} data must be (H, W) or (H, W, C), got shape {data.shape}")
            f.setdefault("height", int(data.shape[0]))
            f.setdefault("width", int(data.shape[1]))
            if data.ndim == 3 and data.shape[2] != 1:
                f.setdefault("channels", int(data.shape[2]))
            if data.dtype.newbyteorder("=") in _IMAGE_DTYPE_NAMES:
                f.setdefault("dtype", _IMAGE_DTYPE_NAMES[data.dtype.newbyteorder("=")])
    elif sensor == "lidar":
        pts = f.get("points_m")
        if isinstance(pts, np.ndarray):
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise TypeError(f"lidar points_m must be (N, 3), got shape {pts.shape}")
            f.setdefault("count", int(pts.shape[0]))
        ranges = f.get("ranges_m")
        if isinstance(ranges, np.ndarray):
            if ranges.ndim != 2:
                raise TypeError(f"lidar ranges_m must be (H, W), got shape {ranges.shape}")
            f.setdefault("height", int(ranges.shape[0]))
            f.setdefault("width", int(ranges.shape[1]))
    return _wire_fields(f, f"{sensor} frame")


# ---------------------------------------------------------------- per-sensor service
class _Service:
    """One sensor: its backend, its worker thread, its frame counter."""

    def __init__(self, sensor: str, backend: Any, log: JsonLog):
        self.sensor = sensor
        self.backend = backend
        self.log = log
        self.executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"ts-{sensor}")
        self.frame_index = 0  # touched only by the worker thread
        self.hello_reply: HelloReply | None = None

    def build_hello(self) -> HelloReply:
        try:
            model = _plain(self.backend.model(), f"{self.sensor}.model")
            return HelloReply(protocol=PROTOCOL_VERSION, sensor=self.sensor, server=SERVER_NAME, model=model)
        except RequestError as exc:
            raise ValueError(f"{self.sensor} backend model() is invalid: {exc.message}") from None

    def handle(self, conn: Connection, msg: Any) -> bytes:
        """Worker thread: compute the reply to msg and return its bytes."""
        reply = self._reply(msg)
        # The connection's coroutine is suspended awaiting this job, so using it here is race-free.
        return conn.send(reply)

    def _reply(self, msg: Any):
        b = self.backend
        rid = msg.id
        if isinstance(msg, Capture):
            motion = {name: np.array(v, dtype=np.float64) for name in ("velocity_m_per_s", "angular_rate_rad_per_s")
                      if (v := getattr(msg, name)) is not None}
            # Only a backend that models motion over its frame takes the fields (the scanning
            # Lidar); camera frames are instantaneous and ignore them (SPEC 5.3).
            if not getattr(b, "models_motion", False):
                motion = {}
            raw = b.capture(msg.t_s, np.array(msg.position_m, dtype=np.float64),
                            np.array(msg.attitude_wxyz, dtype=np.float64), rid, **motion)
            stage = "frame"
            try:
                fields = _frame_fields(self.sensor, raw)
                reply = Frame(id=rid, t_s=msg.t_s, frame_index=self.frame_index, sensor=self.sensor, fields=fields)
            except (RequestError, TypeError) as exc:
                raise _BackendOutputError(f"{self.sensor} backend returned an invalid {stage}: {exc}") from None
            self.frame_index += 1
            return reply
        if isinstance(msg, HeightsRequest):
            xy = msg.xy_array().astype(np.float64)
            z = np.asarray(b.heights(xy))
            if z.shape != (xy.shape[0],):
                raise _BackendOutputError(f"truth backend heights() returned shape {z.shape}, expected ({xy.shape[0]},)")
            return HeightsReply(id=rid, z_m=array_to_bin(z, "<f4"))
        if isinstance(msg, SceneRequest):
            md = _plain(b.scene_metadata(), "scene_metadata")
            known = ("target_m", "plume_sources_m", "extent_m", "sun_direction_scene", "levels", "lander_footprint")
            try:
                missing = [k for k in known if k not in md]
                if missing:
                    raise TypeError(f"missing keys {missing}")
                return SceneReply(id=rid, **{k: md[k] for k in known},
                                  extras={k: v for k, v in md.items() if k not in known and k not in ("op", "id")})
            except (RequestError, TypeError) as exc:
                raise _BackendOutputError(f"truth backend scene_metadata() is invalid: {exc}") from None
        if isinstance(msg, HazardPatchRequest):
            d = b.hazard_patch(np.array(msg.centre_m, dtype=np.float64), msg.size_m, msg.cell_m)
            try:
                d = dict(d)
                mask = np.asarray(d.pop("mask"))
                slope = np.asarray(d.pop("slope_rad"), dtype=np.float32)
                if mask.ndim != 2 or slope.shape != mask.shape:
                    raise TypeError(f"mask {mask.shape} and slope_rad {slope.shape} must be the same (H, W)")
                origin = d.pop("origin_m")
                cell = d.pop("cell_m")
                d.pop("width", None)
                d.pop("height", None)
                return HazardPatchReply(id=rid, origin_m=_plain(origin, "origin_m"), cell_m=_plain(cell, "cell_m"),
                                        width=mask.shape[1], height=mask.shape[0],
                                        mask=array_to_bin(mask, "<u1"), slope_rad=array_to_bin(slope, "<f4"),
                                        extras=_wire_fields(d, "hazard_patch"))
            except (RequestError, TypeError, KeyError) as exc:
                raise _BackendOutputError(f"truth backend hazard_patch() returned an invalid patch: {exc!r}") from None
        if isinstance(msg, PriorMapRequest):
            return self._prior_map(msg)
        raise RequestError(E.UNKNOWN_OP, f"op {msg.op!r} is not served by the {self.sensor} socket", rid)

    def _prior_map(self, msg: PriorMapRequest) -> PriorMapReply:
        fn = getattr(self.backend, "prior_map", None)
        if not callable(fn):
            raise RequestError(E.UNKNOWN_OP, f"op 'prior_map': this {self.sensor} backend "
                               f"({type(self.backend).__name__}) carries no orbital products", msg.id)
        d = fn(np.array(msg.centre_m, dtype=np.float64), msg.extent_m, msg.spacing_m,
               msg.sun_azimuth_deg, msg.sun_elevation_deg, msg.id)
        try:
            d = dict(d)
            image = np.asarray(d.pop("image"), dtype=np.float32)
            dem = np.asarray(d.pop("dem_m"), dtype=np.float32)
            if image.ndim != 2 or dem.shape != image.shape:
                raise TypeError(f"image {image.shape} and dem_m {dem.shape} must be the same (H, W)")
            origin, spacing = d.pop("origin_m"), d.pop("spacing_m")
            sigma, sun = d.pop("dem_sigma_m"), d.pop("sun_direction_scene")
            d.pop("width", None)
            d.pop("height", None)
            return PriorMapReply(id=msg.id, origin_m=_plain(origin, "origin_m"), spacing_m=_plain(spacing, "spacing_m"),
                                 width=image.shape[1], height=image.shape[0], image=array_to_bin(image, "<f4"),
                                 dem_m=array_to_bin(dem, "<f4"), dem_sigma_m=_plain(sigma, "dem_sigma_m"),
                                 sun_direction_scene=_plain(sun, "sun_direction_scene"),
                                 extras=_wire_fields(d, "prior_map"))
        except (RequestError, TypeError, KeyError) as exc:
            raise _BackendOutputError(f"{self.sensor} backend prior_map() returned invalid products: {exc!r}") from None

    def close_backend(self) -> None:
        close = getattr(self.backend, "close", None)
        if callable(close):
            close()


class _BackendOutputError(Exception):
    """The backend answered, but with something the protocol cannot carry."""


# ---------------------------------------------------------------- address checks
def resolve_host(host: str) -> str:
    """host name or literal -> the one IP address to bind (so every sensor gets the same one)."""
    if not isinstance(host, str) or not host:
        raise ValueError(f"host must be a non-empty address or name, got {host!r}")
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ValueError(f"host {host!r} does not resolve: {exc}") from None
    return infos[0][4][0]


def is_loopback_host(host: str) -> bool:
    """True when host resolves to a loopback address only."""
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except socket.gaierror:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0].split("%")[0]).is_loopback for i in infos)


def check_listen_args(host: str, base_port: int, token: str | None, max_frame_bytes: int,
                      send_timeout_s: float = DEFAULT_SEND_TIMEOUT_S) -> None:
    """Raise ValueError for arguments the daemon must refuse (before any backend is built)."""
    if token is not None and (not isinstance(token, str) or not token.strip()):
        raise ValueError("token must be a non-empty string or None")
    resolve_host(host)
    if token is None and not is_loopback_host(host):
        raise ValueError(f"host {host!r} is not a loopback address: binding it requires a token "
                         "(serve(..., token=...) or --token-file); refusing to start")
    if isinstance(base_port, bool) or not isinstance(base_port, int) or not (base_port == 0 or 1 <= base_port <= 65535 - 3):
        raise ValueError(f"base_port must be 0 (ephemeral ports) or an int in [1, 65532], got {base_port!r}")
    if isinstance(max_frame_bytes, bool) or not isinstance(max_frame_bytes, int) or not 64 <= max_frame_bytes <= MAX_FRAME_LIMIT:
        raise ValueError(f"max_frame_bytes must be an int in [64, {MAX_FRAME_LIMIT}], got {max_frame_bytes!r}")
    if isinstance(send_timeout_s, bool) or not isinstance(send_timeout_s, (int, float)) or not send_timeout_s > 0:
        raise ValueError(f"send_timeout_s must be > 0, got {send_timeout_s!r}")


def _fmt_addr(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def format_ready_line(addresses: Mapping[str, tuple[str, int]]) -> str:
    """`ready camera=HOST:PORT thermal=HOST:PORT lidar=HOST:PORT truth=HOST:PORT` (sensors in that order)."""
    parts = [f"{s}={_fmt_addr(*addresses[s])}" for s in ALL_SENSORS if s in addresses]
    return "ready " + " ".join(parts)


# ---------------------------------------------------------------- the daemon
class Daemon:
    """The socket layer. Construct (validates everything), then `await start()`, ..., `await close()`."""

    def __init__(self, backends: Mapping[str, Any], host: str = "127.0.0.1", base_port: int = DEFAULT_BASE_PORT,
                 token: str | None = None, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES, *,
                 log_stream: TextIO | None = None, send_timeout_s: float = DEFAULT_SEND_TIMEOUT_S):
        check_listen_args(host, base_port, token, max_frame_bytes, send_timeout_s)
        self.backends = check_backends(backends)
        self.host = resolve_host(host)
        self.base_port = base_port
        self.token = token
        self.max_frame_bytes = max_frame_bytes
        self.send_timeout_s = float(send_timeout_s)
        self.log = JsonLog(log_stream)
        self.addresses: dict[str, tuple[str, int]] = {}
        self._services = {s: _Service(s, b, self.log) for s, b in self.backends.items()}
        self._servers: list[asyncio.base_events.Server] = []
        self._tasks: set[asyncio.Task] = set()
        self._closed = False

    # -- lifecycle
    async def start(self) -> dict[str, tuple[str, int]]:
        loop = asyncio.get_running_loop()
        try:
            for sensor in ALL_SENSORS:
                svc = self._services.get(sensor)
                if svc is None:
                    continue
                svc.hello_reply = await loop.run_in_executor(svc.executor, svc.build_hello)
                port = 0 if self.base_port == 0 else self.base_port + PORT_OFFSETS[sensor]
                try:
                    server = await asyncio.start_server(
                        lambda r, w, s=sensor: self._on_connect(s, r, w), host=self.host, port=port,
                        reuse_address=True)
                except OSError as exc:
                    raise ValueError(f"cannot listen for {sensor} on {_fmt_addr(self.host, port)}: {exc.strerror or exc}") from None
                self._servers.append(server)
                sockname = server.sockets[0].getsockname()
                self.addresses[sensor] = (sockname[0], sockname[1])
                self.log("listening", sensor, None, _fmt_addr(*self.addresses[sensor]))
        except BaseException:
            await self.close()
            raise
        return dict(self.addresses)

    def ready_line(self) -> str:
        return format_ready_line(self.addresses)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for server in self._servers:
            server.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        for server in self._servers:
            await server.wait_closed()
        loop = asyncio.get_running_loop()
        for svc in self._services.values():
            try:
                await asyncio.wrap_future(svc.executor.submit(svc.close_backend))
            except Exception as exc:  # a failing close must not keep the others open
                self.log("backend_close_error", svc.sensor, None, repr(exc))
            await loop.run_in_executor(None, lambda ex=svc.executor: ex.shutdown(wait=True, cancel_futures=True))
        self.log("shutdown", None, None, None)

    async def run_forever(self, stop: asyncio.Event, ready_stream: TextIO | None = None) -> None:
        await self.start()
        try:
            if ready_stream is not None:
                ready_stream.write(self.ready_line() + "\n")
                ready_stream.flush()
            self.log("ready", None, None, self.ready_line())
            await stop.wait()
        finally:
            await self.close()

    # -- connections
    async def _on_connect(self, sensor: str, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:  # tracked so that close() can cancel live connections
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)
        try:
            await self._serve_connection(sensor, reader, writer)
        except asyncio.CancelledError:
            # Top-level task of one connection, cancelled by close(): ending quietly is the point.
            # (Re-raising makes asyncio's stream callback log a spurious traceback in 3.11.)
            pass

    async def _write(self, writer: asyncio.StreamWriter, data: bytes) -> None:
        writer.write(data)
        await asyncio.wait_for(writer.drain(), self.send_timeout_s)

    async def _serve_connection(self, sensor: str, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        svc = self._services[sensor]
        peer_info = writer.get_extra_info("peername")
        peer = _fmt_addr(peer_info[0], peer_info[1]) if peer_info else "?"
        conn = Connection(Role.SERVER, sensor=sensor, token=self.token, max_frame_bytes=self.max_frame_bytes)
        loop = asyncio.get_running_loop()
        log = self.log
        log("connect", sensor, peer, None)
        served = 0
        reason = "peer closed"
        try:
            while True:
                data = await reader.read(_READ_CHUNK)
                conn.receive_data(data)
                while True:
                    try:
                        ev = conn.next_event()
                    except RequestError as exc:
                        log("request_error", sensor, peer, {"code": exc.code, "id": exc.request_id, "message": exc.message})
                        await self._write(writer, conn.send(Connection.error_reply(exc)))
                        continue
                    except ProtocolError as exc:
                        log("protocol_error", sensor, peer, {"code": exc.code, "message": exc.message})
                        reason = f"protocol error {exc.code}"
                        try:
                            await self._write(writer, conn.send(Connection.error_reply(exc)))
                        except (OSError, asyncio.TimeoutError):
                            pass
                        return
                    if ev is NEED_DATA:
                        break
                    if isinstance(ev, ConnectionClosed):
                        return
                    if isinstance(ev, Hello):
                        log("hello", sensor, peer, {"client": ev.client})
                        await self._write(writer, conn.send(svc.hello_reply))
                        continue
                    try:
                        out = await loop.run_in_executor(svc.executor, svc.handle, conn, ev)
                        served += 1
                    except RequestError as exc:
                        exc.request_id = ev.id if exc.request_id is None else exc.request_id
                        log("request_error", sensor, peer, {"code": exc.code, "id": exc.request_id, "message": exc.message})
                        out = conn.send(Connection.error_reply(exc))
                    except Exception as exc:  # backend failure: report it, keep serving
                        log("internal_error", sensor, peer, {"id": ev.id, "error": repr(exc),
                                                             "traceback": traceback.format_exc(limit=6)})
                        out = conn.send(ErrorReply(id=ev.id, code=E.INTERNAL, message=f"{type(exc).__name__}: {exc}"))
                    await self._write(writer, out)
        except asyncio.TimeoutError:
            reason = f"send timeout ({self.send_timeout_s:g} s): peer does not read"
            log("send_timeout", sensor, peer, {"timeout_s": self.send_timeout_s})
        except (ConnectionError, OSError) as exc:
            reason = f"connection lost: {exc!r}"
        except asyncio.CancelledError:
            reason = "server shutdown"
            raise
        finally:
            transport = writer.transport
            if reason.startswith("send timeout"):
                transport.abort()  # its buffer will never drain
            else:
                transport.close()
            log("disconnect", sensor, peer, {"reason": reason, "requests": served, "buffered_bytes": conn.buffered_bytes})


# ---------------------------------------------------------------- running it
class DaemonThread:
    """A Daemon on its own event-loop thread (tests, an embedded server). Use as a context manager."""

    def __init__(self, backends: Mapping[str, Any], **daemon_kwargs: Any):
        self.daemon = Daemon(backends, **daemon_kwargs)  # validation errors surface here, in the caller
        self.addresses: dict[str, tuple[str, int]] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="ts-daemon-io", daemon=True)

    def _run(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            try:
                self.addresses = await self.daemon.start()
            except BaseException as exc:
                self._error = exc
                self._started.set()
                return
            self._started.set()
            try:
                await self._stop.wait()
            finally:
                await self.daemon.close()

        asyncio.run(main())

    def start(self, timeout_s: float = 30.0) -> "DaemonThread":
        self._thread.start()
        if not self._started.wait(timeout_s):
            raise TimeoutError(f"daemon did not start within {timeout_s} s")
        if self._error is not None:
            raise self._error
        return self

    @property
    def ports(self) -> dict[str, int]:
        return {s: a[1] for s, a in self.addresses.items()}

    def ready_line(self) -> str:
        return format_ready_line(self.addresses)

    def stop(self, timeout_s: float = 30.0) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout_s)

    def __enter__(self) -> "DaemonThread":
        if not self._thread.is_alive() and not self._started.is_set():
            self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def start_in_thread(backends: Mapping[str, Any], host: str = "127.0.0.1", base_port: int = 0,
                    token: str | None = None, max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES, **kw: Any) -> DaemonThread:
    """Start a daemon on a background thread (ephemeral ports by default); returns once all sockets listen."""
    return DaemonThread(backends, host=host, base_port=base_port, token=token,
                        max_frame_bytes=max_frame_bytes, **kw).start()


def _load_backends(scene_path: str | os.PathLike, seed: int | None = None) -> dict[str, Any]:
    path = Path(scene_path)
    # Lazy: the terrain and the renderers are heavy, and the socket tests do not need them.
    from scenes.schema import load_scene, replace_seed
    from sensor_server.app import build_backends

    scene = load_scene(path)
    if seed is not None:
        scene = replace_seed(scene, seed)
    return build_backends(scene)


def serve(scene_path_or_backends: str | os.PathLike | Mapping[str, Any], host: str = "127.0.0.1",
          base_port: int = DEFAULT_BASE_PORT, token: str | None = None,
          max_frame_bytes: int = DEFAULT_MAX_FRAME_BYTES, *, ready_stream: TextIO | None = None,
          log_stream: TextIO | None = None, send_timeout_s: float = DEFAULT_SEND_TIMEOUT_S,
          seed: int | None = None) -> None:
    """Run the daemon until SIGTERM/SIGINT. Prints the ready line on stdout once every socket listens.

    scene_path_or_backends: a scene TOML path (scenes.schema.load_scene, then
    sensor_server.app.build_backends(scene))
    or a {sensor: backend} mapping. Bad arguments raise ValueError before anything is bound.
    """
    ready_stream = sys.stdout if ready_stream is None else ready_stream
    log_stream = sys.stderr if log_stream is None else log_stream
    check_listen_args(host, base_port, token, max_frame_bytes, send_timeout_s)
    if isinstance(scene_path_or_backends, Mapping):
        backends = dict(scene_path_or_backends)
    else:
        backends = _load_backends(scene_path_or_backends, seed)
    daemon = Daemon(backends, host=host, base_port=base_port, token=token, max_frame_bytes=max_frame_bytes,
                    log_stream=log_stream, send_timeout_s=send_timeout_s)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, stop.set)
        await daemon.run_forever(stop, ready_stream)

    asyncio.run(main())


def add_serve_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The `serve` options, for tigerstripe/cli.py to reuse on its subparser."""
    parser.add_argument("scene", metavar="SCENE", help="scene TOML file")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default 127.0.0.1; a non-loopback address needs --token-file)")
    parser.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT,
                        help="camera port; thermal +1, lidar +2, truth +3; 0 = ephemeral ports (default 47010)")
    parser.add_argument("--token-file", default=None,
                        help="file holding the token every client must send in its hello")
    parser.add_argument("--max-frame-mib", type=float, default=DEFAULT_MAX_FRAME_BYTES / 2**20,
                        help="largest request frame accepted, MiB (default 64)")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="shut down cleanly when the process that started this one dies (embedded servers)")
    parser.add_argument("--seed", type=int, default=None,
                        help="override the scene's seed (terrain and sensor noise), e.g. per campaign run")
    return parser


def read_token_file(path: str | os.PathLike) -> str:
    try:
        token = Path(path).read_text(encoding="utf-8").strip()
    except OSError as exc:
        raise ValueError(f"--token-file {str(path)!r}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"--token-file {str(path)!r}: not UTF-8 text") from None
    if not token or any(c.isspace() for c in token):
        raise ValueError(f"--token-file {str(path)!r}: must hold one non-empty token without whitespace")
    return token


def _watch_parent(period_s: float = 1.0) -> None:
    """SIGTERM ourselves once our parent is gone (we get re-parented), so an embedded server
    never outlives a killed landing or campaign worker."""
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(period_s)
            if os.getppid() != parent:
                os.kill(os.getpid(), signal.SIGTERM)
                return

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def cmd_serve(args: argparse.Namespace) -> int:
    """Run `serve` from parsed arguments (see add_serve_arguments). Returns the exit status."""
    try:
        token = None if args.token_file is None else read_token_file(args.token_file)
        mib = args.max_frame_mib
        if not (mib > 0 and mib * 2**20 <= MAX_FRAME_LIMIT):
            raise ValueError(f"--max-frame-mib must be in (0, {MAX_FRAME_LIMIT / 2**20:.0f}], got {mib}")
        if args.seed is not None and args.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {args.seed}")
        if getattr(args, "exit_with_parent", False):
            _watch_parent()
        serve(args.scene, host=args.host, base_port=args.base_port, token=token,
              max_frame_bytes=max(64, int(mib * 2**20)), seed=args.seed)
    except ValueError as exc:
        print(f"tigerstripe serve: error: {exc}", file=sys.stderr, flush=True)
        return 2
    return 0


def main_serve(argv: list[str] | None = None) -> int:
    """`tigerstripe serve SCENE [--host H] [--base-port P] [--token-file F] [--max-frame-mib M]`."""
    parser = add_serve_arguments(argparse.ArgumentParser(prog="tigerstripe serve",
                                                         description="Run the sensor daemon for a scene."))
    return cmd_serve(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main_serve())
