"""The sensor daemon: one TCP socket per sensor, speaking protocol/ (SPEC.md).

IO runs on one asyncio loop; each connection has its own coroutine and write
buffer, and waits for its own writes to drain, so a slow or dead client only
ever stalls itself. Every wait has a limit (sensor_server/limits.py, SPEC.md 8):
the hello, an unfinished frame, an idle connection, a reply nobody reads; so has
every count (connections per socket, per peer, waiting for their hello) and
every byte held on behalf of clients (partly received frames, replies being
computed or written): beyond a limit the server answers an error and closes, or
refuses that one request (`busy`), and never waits for room.

Compute never runs on the IO loop. With workers = 1 it runs on one thread per
lane in this process: one per sensor (OpenGL contexts belong to one thread) and
one for prior_map, the camera's orbital products, which take seconds and so
never queue captures behind them. With workers = N >= 2 it runs in a pool of N
worker processes (sensor_server/pool.py), each with its own backends, so that N
requests of one sensor are computed at once. Large frames are decoded and
validated on a helper thread too. Each connection has at most one request in
flight, so replies on a connection come back in request order.

A hello may carry a run seed; the noise of that connection's requests is then
keyed by (scene seed, run seed, request id) (sensor_server.service.noise_key).

Entry points (the last three and start_in_thread live in serve_cli.py):
    serve(scene_path_or_backends, host, base_port, token, max_frame_bytes)  blocking, prints the ready line
    start_in_thread(backends, ...) -> DaemonThread                            embedded/tests, context manager
    main_serve(argv) / cmd_serve(args) / add_serve_arguments(parser)          the `tigerstripe serve` subcommand
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from typing import Any, TextIO

from protocol import errors as E
from protocol.connection import NEED_DATA, Connection, ConnectionClosed, Role
from protocol.errors import ProtocolError, RequestError
from protocol.framing import DEFAULT_MAX_REQUEST_FRAME_BYTES
from protocol.messages import ErrorReply, Frame, Hello, HelloReply

from .backends import ALL_SENSORS, check_backends
from .limits import ByteBudget, JsonLog, PeerTable, ServerLimits, trim_heap
from .listen import check_listen_args, fmt_addr, format_ready_line, is_loopback_host, resolve_host
from .pool import WorkerError, WorkerPool, lanes_of
from .service import SERVER_NAME, BackendOutputError, Service, estimate_reply_bytes, lane_of, noise_key, set_frame_index

__all__ = [
    "PORT_OFFSETS",
    "SERVER_NAME",
    "Daemon",
    "DaemonThread",
    "JsonLog",
    "ServerLimits",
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
DEFAULT_BASE_PORT = 47010
DEFAULT_SEND_TIMEOUT_S = ServerLimits.send_timeout_s
_READ_CHUNK = 256 * 1024
#: A frame this large (or larger) is decoded and validated on a helper thread, not on the IO loop.
_OFFLOAD_DECODE_BYTES = 256 * 1024
#: After a fatal error the server half-closes and reads what the peer still sends for this long,
#: so that its error message is not lost to a TCP reset.
_LINGER_S = 2.0
#: A request or reply this large makes the daemon hand its freed heap pages back soon after.
_TRIM_AFTER_BYTES = 4 * 1024 * 1024
#: At most one heap trim per this many seconds.
_TRIM_PERIOD_S = 1.0
#: Refused connections answered at once at most; past that a refused connection is just closed.
_MAX_REFUSING = 64
#: File descriptors kept for everything but client connections (logs, pipes, the scene's files).
_FD_RESERVE = 64


class _Timeout(Exception):
    """A connection ran past one of its time limits; the message says which."""


# ---------------------------------------------------------------- the daemon
class Daemon:
    """The socket layer. Construct (validates everything), then `await start()`, ..., `await close()`.

    backends: {sensor: backend} computed in this process (workers must be 1), or None with
    backend_factory: a picklable () -> {sensor: backend}, called in this process (workers = 1)
    or in each of `workers` worker processes. limits: ServerLimits (send_timeout_s, when
    given, overrides its send_timeout_s).
    """

    def __init__(self, backends: Mapping[str, Any] | None = None, host: str = "127.0.0.1",
                 base_port: int = DEFAULT_BASE_PORT, token: str | None = None,
                 max_frame_bytes: int = DEFAULT_MAX_REQUEST_FRAME_BYTES, *, log_stream: TextIO | None = None,
                 send_timeout_s: float | None = None, limits: ServerLimits | None = None, workers: int = 1,
                 backend_factory: Callable[[], Mapping[str, Any]] | None = None):
        limits = ServerLimits() if limits is None else limits
        if not isinstance(limits, ServerLimits):
            raise ValueError(f"limits must be a ServerLimits, got {type(limits).__name__}")
        if send_timeout_s is not None:
            check_listen_args(host, base_port, token, max_frame_bytes, send_timeout_s)
            limits = _replace(limits, send_timeout_s=float(send_timeout_s))
        check_listen_args(host, base_port, token, max_frame_bytes, limits.send_timeout_s)
        if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= 64:
            raise ValueError(f"workers must be an int in [1, 64], got {workers!r}")
        if (backends is None) == (backend_factory is None):
            raise ValueError("give either backends (a {sensor: backend} mapping) or backend_factory, not both or neither")
        if workers > 1 and backend_factory is None:
            raise ValueError(f"workers = {workers} needs a backend_factory (a scene): each worker process builds "
                             "its own backends")
        self.host = resolve_host(host)
        self.base_port = base_port
        self.token = token
        self.max_frame_bytes = max_frame_bytes
        self.limits = limits
        self.send_timeout_s = limits.send_timeout_s
        self.workers = workers
        self.log = JsonLog(log_stream)
        self.addresses: dict[str, tuple[str, int]] = {}
        self._pool: WorkerPool | None = None
        self._services: dict[str, Service] = {}
        if workers > 1:
            self._pool = WorkerPool(backend_factory, workers, self.log)
            self.backends: dict[str, Any] = {}
        else:
            self.backends = check_backends(backends if backends is not None else backend_factory())
            self._services = {s: Service(s, b) for s, b in self.backends.items()}
        self._lanes: dict[str, concurrent.futures.ThreadPoolExecutor] = {}
        self._decoder = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="ts-decode")
        self._encoder = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="ts-encode")
        self._frame_counters: dict[str, int] = {}
        self._counter_lock = threading.Lock()
        self.hello_replies: dict[str, HelloReply] = {}
        self.peers = PeerTable(limits)
        self.request_budget = ByteBudget("request", limits.request_budget_bytes)
        self.reply_budget = ByteBudget("reply", limits.reply_budget_bytes)
        self._servers: list[asyncio.base_events.Server] = []
        self._tasks: set[asyncio.Task] = set()
        self._refusing = 0  # refused connections still being answered
        self._trim_due = False  # a large request or reply was freed since the last heap trim
        self._trimmer: asyncio.Task | None = None
        self._closed = False

    # -- lifecycle
    async def start(self) -> dict[str, tuple[str, int]]:
        loop = asyncio.get_running_loop()
        loop.set_exception_handler(self._loop_exception)
        try:
            if self._pool is not None:
                self.hello_replies = await loop.run_in_executor(None, self._pool.start)
                self._pool.attach()
                sensors = [s for s in ALL_SENSORS if s in self.hello_replies]
            else:
                for lane in lanes_of(self.backends):
                    self._lanes[lane] = concurrent.futures.ThreadPoolExecutor(max_workers=1,
                                                                              thread_name_prefix=f"ts-{lane}")
                sensors = [s for s in ALL_SENSORS if s in self._services]
                for s in sensors:
                    self.hello_replies[s] = await loop.run_in_executor(self._lanes[s], self._services[s].build_hello)
            self._fit_file_limit(len(sensors))
            self._trimmer = asyncio.create_task(self._trim_loop())
            for sensor in sensors:
                self._frame_counters[sensor] = 0
                port = 0 if self.base_port == 0 else self.base_port + PORT_OFFSETS[sensor]
                try:
                    server = await asyncio.start_server(
                        lambda r, w, s=sensor: self._on_connect(s, r, w), host=self.host, port=port,
                        reuse_address=True, backlog=min(1024, 2 * self.limits.max_connections))
                except OSError as exc:
                    raise ValueError(f"cannot listen for {sensor} on {fmt_addr(self.host, port)}: {exc.strerror or exc}") from None
                self._servers.append(server)
                sockname = server.sockets[0].getsockname()
                self.addresses[sensor] = (sockname[0], sockname[1])
                self.log("listening", sensor, None, fmt_addr(*self.addresses[sensor]))
        except BaseException:
            await self.close()
            raise
        return dict(self.addresses)

    def _fit_file_limit(self, sockets: int) -> None:
        """Raise the soft descriptor limit to what the connection caps need; shrink the caps if it cannot go so high."""
        need = sockets * self.limits.max_connections + _FD_RESERVE
        try:
            import resource

            soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
            if soft != resource.RLIM_INFINITY and soft < need:
                new = need if hard == resource.RLIM_INFINITY else min(need, hard)
                resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
                soft = new
        except (ImportError, ValueError, OSError):
            return
        if soft != resource.RLIM_INFINITY and soft < need:
            per_socket = max(1, (soft - _FD_RESERVE) // max(1, sockets))
            self.log("limits", None, None, {"message": f"the descriptor limit {soft} cannot hold {sockets} sockets x "
                                            f"{self.limits.max_connections} connections; max_connections is now {per_socket}"})
            self.limits = _replace(self.limits, max_connections=per_socket,
                                   max_connections_per_peer=min(per_socket, self.limits.max_connections_per_peer),
                                   max_pending_hello=min(per_socket, self.limits.max_pending_hello))
            self.peers.limits = self.limits

    async def _trim_loop(self) -> None:
        """Give freed heap pages back after large requests, so that a burst leaves no lasting RSS."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(_TRIM_PERIOD_S)
            if self._trim_due:
                self._trim_due = False
                await loop.run_in_executor(self._decoder, trim_heap)

    def _loop_exception(self, loop: asyncio.AbstractEventLoop, context: dict) -> None:
        # asyncio reports accept() failures (EMFILE, ENFILE, ENOBUFS) here and retries after a pause;
        # a rate-limited line each, never a traceback per attempt.
        exc = context.get("exception")
        self.log("loop_error", None, None, {"message": context.get("message"), "error": repr(exc) if exc else None})

    def ready_line(self) -> str:
        return format_ready_line(self.addresses)

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._trimmer is not None:
            self._trimmer.cancel()
        for server in self._servers:
            server.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        for server in self._servers:
            await server.wait_closed()
        loop = asyncio.get_running_loop()
        if self._pool is not None:
            await loop.run_in_executor(None, self._pool.close)
        for sensor, svc in self._services.items():
            lane = self._lanes.get(sensor)
            if lane is None:
                continue
            try:
                await asyncio.wrap_future(lane.submit(svc.close_backend))
            except Exception as exc:  # a failing close must not keep the others open
                self.log("backend_close_error", sensor, None, repr(exc))
        for ex in [*self._lanes.values(), self._decoder, self._encoder]:
            await loop.run_in_executor(None, lambda ex=ex: ex.shutdown(wait=True, cancel_futures=True))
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
        peer_info = writer.get_extra_info("peername")
        host = str(peer_info[0]) if peer_info else "?"
        peer = fmt_addr(peer_info[0], peer_info[1]) if peer_info else "?"
        try:
            refusal = self.peers.admit(sensor, host)
            if refusal is not None:
                code, message = refusal
                self.log("refused", sensor, peer, {"code": code, "message": message})
                if self._refusing >= _MAX_REFUSING:
                    writer.transport.abort()  # a storm: no reply, no descriptor held
                    return
                err = ErrorReply(id=None, code=code, message=message)
                self._refusing += 1
                try:
                    if code == E.UNAUTHORIZED:  # a locked-out peer waits as a failed hello does
                        await asyncio.sleep(self.limits.auth_fail_delay_s)
                    await self._finish(reader, writer, _error_bytes(err), linger_s=0.5)
                finally:
                    self._refusing -= 1
                return
                await self._finish(reader, writer, _error_bytes(err), linger_s=0.5)
                return
            state = {"pending": True}
            try:
                await self._serve_connection(sensor, reader, writer, peer, host, state)
            finally:
                self.peers.leave(sensor, host, state["pending"])
        except asyncio.CancelledError:
            # Top-level task of one connection, cancelled by close(): ending quietly is the point.
            # (Re-raising makes asyncio's stream callback log a spurious traceback in 3.11.)
            writer.transport.abort()

    async def _write(self, writer: asyncio.StreamWriter, data: bytes) -> None:
        writer.write(data)
        await asyncio.wait_for(writer.drain(), self.send_timeout_s)

    async def _finish(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, data: bytes | None,
                      linger_s: float = _LINGER_S) -> None:
        """Write data (an error), half-close, and read whatever the peer still sends for linger_s, then close.

        Closing a socket with unread input sends a TCP reset, which can destroy the error in
        flight; so the server says FIN first and discards the rest of the peer's frame.
        """
        transport = writer.transport
        try:
            if data:
                writer.write(data)
                await asyncio.wait_for(writer.drain(), min(self.send_timeout_s, 5.0))
            if writer.can_write_eof():
                writer.write_eof()
            end = time.monotonic() + linger_s
            while (remaining := end - time.monotonic()) > 0:
                chunk = await asyncio.wait_for(reader.read(_READ_CHUNK), remaining)
                if not chunk:
                    break
        except (asyncio.TimeoutError, OSError, ConnectionError, RuntimeError):
            pass
        finally:
            transport.close()

    async def _serve_connection(self, sensor: str, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                                peer: str, host: str, state: dict) -> None:
        lim = self.limits
        conn = Connection(Role.SERVER, sensor=sensor, token=self.token, max_frame_bytes=self.max_frame_bytes)
        loop = asyncio.get_running_loop()
        log = self.log
        log("connect", sensor, peer, None)
        served = 0
        reason = "peer closed"
        opened = last_active = time.monotonic()
        frame_started: float | None = None
        held = 0            # request-budget bytes reserved for the frame being received
        held_frame = -1     # frames_received when that reservation was made
        final: bytes | None = None  # the error to send before closing
        abort = False
        try:
            while True:
                # -- every complete frame buffered, one at a time
                while True:
                    before = conn.frames_received
                    try:
                        if conn.buffered_bytes:
                            if frame_started is None:
                                frame_started = time.monotonic()
                            n = conn.announced_frame_bytes()
                            if n is not None and held_frame != before and n > lim.SMALL_FRAME_BYTES:
                                if not self.request_budget.reserve(n):
                                    raise ProtocolError(E.OVERLOADED, f"the server's buffered-request budget "
                                                        f"({self.request_budget.total} bytes) cannot hold a frame of "
                                                        f"{n} bytes now ({self.request_budget.used} in use); retry later")
                                held, held_frame = n, before
                        n = conn.announced_frame_bytes()
                        if n is not None and n >= _OFFLOAD_DECODE_BYTES and conn.buffered_bytes >= 4 + n:
                            # a whole large frame: cut, decode and validate it on a helper thread
                            ev = await loop.run_in_executor(self._decoder, conn.next_event)
                        else:
                            ev = conn.next_event()
                    except RequestError as exc:
                        log("request_error", sensor, peer, {"code": exc.code, "id": exc.request_id, "message": exc.message})
                        await self._write(writer, conn.send(Connection.error_reply(exc)))
                        ev = None
                    if conn.frames_received != before:  # a frame was cut from the stream
                        if held:
                            self.request_budget.release(held)
                            self._trim_due = self._trim_due or held >= _TRIM_AFTER_BYTES
                            held = 0
                        frame_started = time.monotonic() if conn.buffered_bytes else None
                    if ev is None:
                        continue
                    if ev is NEED_DATA:
                        break
                    if isinstance(ev, ConnectionClosed):
                        return
                    if isinstance(ev, Hello):
                        state["pending"] = False
                        self.peers.hello_done(sensor)
                        log("hello", sensor, peer, {"client": ev.client, "run_seed": ev.run_seed})
                        await self._write(writer, conn.send(self.hello_replies[sensor]))
                        last_active = time.monotonic()
                        continue
                    out = await self._answer(sensor, conn, ev, peer)
                    served += 1
                    try:
                        await self._write(writer, out[0])
                    finally:
                        self.reply_budget.release(out[1])
                        self._trim_due = self._trim_due or out[1] >= _TRIM_AFTER_BYTES
                    del out
                    last_active = time.monotonic()
                # -- wait for more bytes, as long as the connection's limits allow
                now = time.monotonic()
                if state["pending"]:
                    deadline = opened + lim.hello_timeout_s
                    why = f"no hello accepted within {lim.hello_timeout_s:g} s of connecting"
                else:
                    deadline = last_active + lim.idle_timeout_s
                    why = f"no request for {lim.idle_timeout_s:g} s (idle timeout)"
                if frame_started is not None and frame_started + lim.frame_timeout_s < deadline:
                    deadline = frame_started + lim.frame_timeout_s
                    why = f"frame not completed within {lim.frame_timeout_s:g} s of its first byte"
                if deadline <= now:
                    raise _Timeout(why)
                try:
                    data = await asyncio.wait_for(reader.read(_READ_CHUNK), deadline - now)
                except asyncio.TimeoutError:
                    raise _Timeout(why) from None
                conn.receive_data(data)
        except ProtocolError as exc:
            log("protocol_error", sensor, peer, {"code": exc.code, "message": exc.message})
            reason = f"protocol error {exc.code}"
            if exc.code == E.UNAUTHORIZED:
                self.peers.auth_failed(host)
                await asyncio.sleep(lim.auth_fail_delay_s)  # a wrong-token loop gets a few tries a second at most
            final = _error_bytes(Connection.error_reply(exc))
        except _Timeout as exc:
            partial = f" ({conn._decoder.describe_partial()})" if conn.buffered_bytes else ""
            message = f"{exc}{partial}; closing"
            log("timeout", sensor, peer, {"message": message})
            reason = f"timeout: {exc}"
            final = _error_bytes(ErrorReply(id=None, code=E.TIMEOUT, message=message))
        except asyncio.TimeoutError:
            reason = f"send timeout ({self.send_timeout_s:g} s): peer does not read"
            log("send_timeout", sensor, peer, {"timeout_s": self.send_timeout_s})
            abort = True  # its buffer will never drain
        except (ConnectionError, OSError) as exc:
            reason = f"connection lost: {exc!r}"
            abort = True
        except asyncio.CancelledError:
            reason = "server shutdown"
            abort = True
            raise
        finally:
            if held:
                self.request_budget.release(held)
                self._trim_due = True
            log("disconnect", sensor, peer, {"reason": reason, "requests": served, "buffered_bytes": conn.buffered_bytes})
            if abort:
                writer.transport.abort()
            elif final is not None or not writer.transport.is_closing():
                await self._finish(reader, writer, final, linger_s=_LINGER_S if final is not None else 0.0)

    async def _answer(self, sensor: str, conn: Connection, msg: Any, peer: str) -> tuple[bytes, int]:
        """The reply bytes to one request and the reply-budget bytes they hold (the caller releases them)."""
        log = self.log
        est = estimate_reply_bytes(msg, self.hello_replies[sensor].model)
        if not self.reply_budget.reserve(est):
            message = (f"{msg.op} refused for now: replies not yet sent hold {self.reply_budget.used} of the "
                       f"server's {self.reply_budget.total} reply bytes and this one may need {est}; retry later")
            log("busy", sensor, peer, {"id": msg.id, "message": message})
            return _error_bytes(ErrorReply(id=msg.id, code=E.BUSY, message=message)), 0
        held = est
        try:
            key = noise_key(conn.run_seed, msg.id)
            lane = lane_of(sensor, msg)
            loop = asyncio.get_running_loop()
            try:
                if self._pool is not None:
                    reply = await self._pool.call(lane, msg, key)
                    if isinstance(reply, Frame):
                        set_frame_index(reply, self._next_index(sensor))
                    out = await loop.run_in_executor(self._encoder, conn.send, reply)
                    del reply
                else:
                    out = await loop.run_in_executor(self._lanes[lane], self._compute_local, sensor, conn, msg, key)
            except RequestError as exc:
                exc.request_id = msg.id if exc.request_id is None else exc.request_id
                log("request_error", sensor, peer, {"code": exc.code, "id": exc.request_id, "message": exc.message})
                out = conn.send(Connection.error_reply(exc))
            except (WorkerError, BackendOutputError, Exception) as exc:  # backend failure: report it, keep serving
                trace = exc.trace if isinstance(exc, WorkerError) else traceback.format_exc(limit=6)
                text = str(exc) if isinstance(exc, WorkerError) else f"{type(exc).__name__}: {exc}"
                log("internal_error", sensor, peer, {"id": msg.id, "error": text, "traceback": trace})
                out = conn.send(ErrorReply(id=msg.id, code=E.INTERNAL, message=text))
            self.reply_budget.release(held)
            held = 0
            self.reply_budget.force(len(out))
            return out, len(out)
        finally:
            if held:
                self.reply_budget.release(held)

    def _next_index(self, sensor: str) -> int:
        with self._counter_lock:
            i = self._frame_counters.get(sensor, 0)
            self._frame_counters[sensor] = i + 1
            return i

    def _compute_local(self, sensor: str, conn: Connection, msg: Any, key: int) -> bytes:
        """Lane thread: compute the reply to msg and return its bytes."""
        reply = self._services[sensor].reply(msg, key, lambda: self._next_index(sensor))
        # The connection's coroutine is suspended awaiting this job, so using it here is race-free.
        return conn.send(reply)


def _error_bytes(err: ErrorReply) -> bytes:
    from protocol.framing import encode_frame

    return encode_frame(err.to_pairs())


def _replace(limits: ServerLimits, **changes: Any) -> ServerLimits:
    import dataclasses

    return dataclasses.replace(limits, **changes)


# The `serve` command and start_in_thread live in serve_cli.py (which imports this module);
# their names are the daemon's public interface too, resolved on first use.
_FROM_SERVE_CLI = frozenset({"DaemonThread", "start_in_thread", "serve", "add_serve_arguments", "cmd_serve",
                             "main_serve", "read_token_file"})


def __getattr__(name: str) -> Any:
    if name in _FROM_SERVE_CLI:
        from . import serve_cli

        return getattr(serve_cli, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if __name__ == "__main__":
    from sensor_server.serve_cli import main_serve as _main

    sys.exit(_main())
