"""`tigerstripe serve`: the daemon as a command (options, token file, start-up), and serve() behind it.

    serve(scene_path_or_backends, host, base_port, token, max_frame_bytes, limits=..., workers=...)
    start_in_thread(backends, ...) -> DaemonThread   a daemon on its own event-loop thread (tests, embedding)
    add_serve_arguments(parser) / cmd_serve(args) / main_serve(argv)
    read_token_file(path)      the token, refused when group or others may read the file
"""
from __future__ import annotations

import argparse
import asyncio
import functools
import os
import signal
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TextIO

from protocol.framing import DEFAULT_MAX_REQUEST_FRAME_BYTES, MAX_FRAME_LIMIT
from protocol.tokens import read_token_file

from .daemon import DEFAULT_BASE_PORT, Daemon
from .listen import check_listen_args, format_ready_line
from .limits import MIB, ServerLimits, tune_allocator

__all__ = ["DaemonThread", "start_in_thread", "serve", "add_serve_arguments", "cmd_serve", "main_serve", "read_token_file", "load_backends"]


class DaemonThread:
    """A Daemon on its own event-loop thread (tests, an embedded server). Use as a context manager."""

    def __init__(self, backends: Mapping[str, Any] | None, **daemon_kwargs: Any):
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


def start_in_thread(backends: Mapping[str, Any] | None, host: str = "127.0.0.1", base_port: int = 0,
                    token: str | None = None, max_frame_bytes: int = DEFAULT_MAX_REQUEST_FRAME_BYTES, **kw: Any) -> DaemonThread:
    """Start a daemon on a background thread (ephemeral ports by default); returns once all sockets listen."""
    return DaemonThread(backends, host=host, base_port=base_port, token=token,
                        max_frame_bytes=max_frame_bytes, **kw).start()


def load_backends(scene_path: str | os.PathLike, seed: int | None = None) -> dict[str, Any]:
    """The scene's four backends (picklable as functools.partial: worker processes call it too)."""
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
          max_frame_bytes: int = DEFAULT_MAX_REQUEST_FRAME_BYTES, *, ready_stream: TextIO | None = None,
          log_stream: TextIO | None = None, send_timeout_s: float | None = None,
          seed: int | None = None, limits: ServerLimits | None = None, workers: int = 1) -> None:
    """Run the daemon until SIGTERM/SIGINT. Prints the ready line on stdout once every socket listens.

    scene_path_or_backends: a scene TOML path (scenes.schema.load_scene, then
    sensor_server.app.build_backends(scene)), or a {sensor: backend} mapping (workers 1 only).
    workers >= 2: that many worker processes, each building the scene's backends.
    Bad arguments raise ValueError before anything is bound.
    """
    ready_stream = sys.stdout if ready_stream is None else ready_stream
    log_stream = sys.stderr if log_stream is None else log_stream
    limits = ServerLimits() if limits is None else limits
    tune_allocator()
    check_listen_args(host, base_port, token, max_frame_bytes,
                      limits.send_timeout_s if send_timeout_s is None else send_timeout_s)
    kw: dict[str, Any] = dict(host=host, base_port=base_port, token=token, max_frame_bytes=max_frame_bytes,
                              log_stream=log_stream, send_timeout_s=send_timeout_s, limits=limits, workers=workers)
    if isinstance(scene_path_or_backends, Mapping):
        daemon = Daemon(dict(scene_path_or_backends), **kw)
    else:
        factory = functools.partial(load_backends, str(scene_path_or_backends), seed)
        daemon = Daemon(None, backend_factory=factory, **kw)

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
    d = ServerLimits()
    parser.add_argument("scene", metavar="SCENE", help="scene TOML file")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default 127.0.0.1; a non-loopback address needs --token-file)")
    parser.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT,
                        help="camera port; thermal +1, lidar +2, truth +3; 0 = ephemeral ports (default 47010)")
    parser.add_argument("--token-file", default=None,
                        help="file holding the token every client must send in its hello (mode 0600 or stricter)")
    parser.add_argument("--max-frame-mib", type=float, default=DEFAULT_MAX_REQUEST_FRAME_BYTES / 2**20,
                        help="largest request frame accepted, MiB (default 4: the largest request, heights with 2^18 points, "
                             "is 2 MiB); raise it only for clients that send more (as nginx's client_max_body_size)")
    parser.add_argument("--workers", type=int, default=1,
                        help="worker processes computing replies, each with its own backends (default 1: "
                             "threads in the daemon's process); N serve N requests of one sensor at once")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="shut down cleanly when the process that started this one dies (embedded servers)")
    parser.add_argument("--seed", type=int, default=None,
                        help="override the scene's seed (terrain and sensor noise), e.g. per campaign run")
    g = parser.add_argument_group("limits (SPEC.md 8)")
    g.add_argument("--hello-timeout-s", type=float, default=d.hello_timeout_s,
                   help=f"close a connection without an accepted hello after this long (default {d.hello_timeout_s:g})")
    g.add_argument("--frame-timeout-s", type=float, default=d.frame_timeout_s,
                   help=f"a frame must be complete this long after its first byte (default {d.frame_timeout_s:g})")
    g.add_argument("--idle-timeout-s", type=float, default=d.idle_timeout_s,
                   help=f"close a connection with no request for this long (default {d.idle_timeout_s:g})")
    g.add_argument("--send-timeout-s", type=float, default=d.send_timeout_s,
                   help=f"drop a client that reads no reply for this long (default {d.send_timeout_s:g})")
    g.add_argument("--max-connections", type=int, default=d.max_connections,
                   help=f"open connections per socket (default {d.max_connections})")
    g.add_argument("--max-connections-per-peer", type=int, default=d.max_connections_per_peer,
                   help=f"open connections per socket and peer address (default {d.max_connections_per_peer})")
    g.add_argument("--max-pending-hello", type=int, default=d.max_pending_hello,
                   help=f"connections per socket still waiting for their hello (default {d.max_pending_hello})")
    g.add_argument("--request-budget-mib", type=float, default=d.request_budget_bytes / MIB,
                   help=f"all partly received large frames together, MiB (default {d.request_budget_bytes // MIB})")
    g.add_argument("--reply-budget-mib", type=float, default=d.reply_budget_bytes / MIB,
                   help=f"all replies being computed or written together, MiB (default {d.reply_budget_bytes // MIB})")
    return parser


def limits_from_args(args: argparse.Namespace) -> ServerLimits:
    """ServerLimits from parsed `serve` options (ValueError naming the option)."""
    d = ServerLimits()
    mib = {}
    for name in ("request_budget", "reply_budget"):
        v = getattr(args, f"{name}_mib", None)
        if v is None:
            mib[f"{name}_bytes"] = getattr(d, f"{name}_bytes")
            continue
        if not (v > 0 and v * MIB < 2**62):
            raise ValueError(f"--{name.replace('_', '-')}-mib must be > 0, got {v}")
        mib[f"{name}_bytes"] = int(v * MIB)
    kw = {name: getattr(args, name, getattr(d, name)) for name in (
        "hello_timeout_s", "frame_timeout_s", "idle_timeout_s", "send_timeout_s", "max_connections",
        "max_connections_per_peer", "max_pending_hello")}
    try:
        return ServerLimits(**kw, **mib)
    except ValueError as exc:
        name = str(exc).split(" ", 1)[0]
        raise ValueError(f"--{name.replace('_', '-')}: {exc}") from None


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
        workers = getattr(args, "workers", 1)
        if not 1 <= workers <= 64:
            raise ValueError(f"--workers must be in [1, 64], got {workers}")
        limits = limits_from_args(args)
        if getattr(args, "exit_with_parent", False):
            _watch_parent()
        serve(args.scene, host=args.host, base_port=args.base_port, token=token,
              max_frame_bytes=max(64, int(mib * 2**20)), seed=args.seed, limits=limits, workers=workers)
    except ValueError as exc:
        print(f"tigerstripe serve: error: {exc}", file=sys.stderr, flush=True)
        return 2
    return 0


def main_serve(argv: list[str] | None = None) -> int:
    """`tigerstripe serve SCENE [--host H] [--base-port P] [--token-file F] [--workers N] [limits ...]`."""
    parser = add_serve_arguments(argparse.ArgumentParser(prog="tigerstripe serve",
                                                         description="Run the sensor daemon for a scene."))
    return cmd_serve(parser.parse_args(argv))
