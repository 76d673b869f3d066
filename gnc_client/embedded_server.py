"""Start the sensor server as a child process and stop it, whatever happens.

``tigerstripe land`` and campaign workers use this when no ``--server`` is
given. The server is launched through the public command line
(``python -m tigerstripe.cli serve SCENE --base-port 0``), never imported, so
the GN&C side stays a pure socket client of it. The child binds loopback on
free ports and prints its ``ready`` line, which is parsed for the ports.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path


def free_port_block(count: int = 4, host: str = "127.0.0.1", attempts: int = 100) -> int:
    """A base port with ``count`` consecutive free ports (for ``serve --base-port`` and ``--server``).

    Another process may still take one before the server binds; callers that
    cannot retry should prefer ``--base-port 0`` and the ready line.
    """
    import socket

    for _ in range(attempts):
        with socket.socket() as s:
            s.bind((host, 0))
            base = s.getsockname()[1]
        if base + count - 1 > 65535:
            continue
        held = []
        try:
            for k in range(1, count):
                t = socket.socket()
                held.append(t)
                t.bind((host, base + k))
            return base
        except OSError:
            continue
        finally:
            for t in held:
                t.close()
    raise RuntimeError(f"no block of {count} consecutive free ports on {host}")


class ServerStartError(RuntimeError):
    """The child server died or did not become ready in time."""


@dataclass(frozen=True)
class ServerAddress:
    """Where each sensor socket listens."""

    endpoints: dict  # sensor name -> (host, port)

    @classmethod
    def parse_ready_line(cls, line: str) -> "ServerAddress":
        parts = line.strip().split()
        if not parts or parts[0] != "ready":
            raise ValueError(f"not a ready line: {line!r}")
        endpoints = {}
        for item in parts[1:]:
            name, _, hostport = item.partition("=")
            host, _, port = hostport.rpartition(":")
            if not name or not host or not port.isdigit():
                raise ValueError(f"bad endpoint {item!r} in ready line {line!r}")
            endpoints[name] = (host.strip("[]"), int(port))
        missing = {"camera", "thermal", "lidar", "truth"} - set(endpoints)
        if missing:
            raise ValueError(f"ready line lacks {sorted(missing)}: {line!r}")
        return cls(endpoints)

    @classmethod
    def from_base(cls, spec: str) -> "ServerAddress":
        """Parse ``HOST:BASEPORT`` (camera on base, thermal +1, lidar +2, truth +3)."""
        host, _, port = spec.rpartition(":")
        if not host or not port.isdigit() or not (0 < int(port) < 65533):
            raise ValueError(f"--server must be HOST:BASEPORT with a port in 1..65532, got {spec!r}")
        base = int(port)
        names = ("camera", "thermal", "lidar", "truth")
        return cls({n: (host, base + i) for i, n in enumerate(names)})


class EmbeddedServer:
    """Context manager owning one ``tigerstripe serve`` child process (subclasses: another command)."""

    def __init__(self, scene_path: str | Path, start_timeout_s: float = 300.0, log_path: str | Path | None = None,
                 seed: int | None = None, base_port: int = 0):
        self.scene_path = str(scene_path)
        self.seed = seed
        # 0: each socket on a free port (read from the ready line); else consecutive from base_port,
        # for a child that is handed HOST:BASEPORT (free_port_block)
        self.base_port = int(base_port)
        self.start_timeout_s = start_timeout_s
        self.log_path = Path(log_path) if log_path else None
        self.process: subprocess.Popen | None = None
        self.address: ServerAddress | None = None
        self._stderr_tail: deque[str] = deque(maxlen=50)
        self._log = None
        self._pumps: list[threading.Thread] = []

    def __enter__(self) -> "EmbeddedServer":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    what = "sensor server"

    def command(self) -> list[str]:
        cmd = [sys.executable, "-m", "tigerstripe.cli", "serve", self.scene_path, "--host", "127.0.0.1",
               "--base-port", str(self.base_port), "--exit-with-parent"]
        if self.seed is not None:
            cmd += ["--seed", str(int(self.seed))]
        return cmd

    def parse_ready(self, line: str):
        return ServerAddress.parse_ready_line(line)

    def start(self):
        cmd = self.command()
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.process = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                        start_new_session=True)
        log = self._log = open(self.log_path, "a", encoding="utf-8") if self.log_path else None

        def pump_stderr(stream, sink):
            for line in stream:
                self._stderr_tail.append(line.rstrip())
                if sink:
                    sink.write(line)
                    sink.flush()

        self._pumps = [threading.Thread(target=pump_stderr, args=(self.process.stderr, log), daemon=True)]
        ready: list[str] = []

        def read_ready(stream):
            for line in stream:
                if line.startswith("ready "):
                    ready.append(line)
                    break
            for _ in stream:  # keep draining so the child never blocks on a full pipe
                pass

        self._pumps.append(threading.Thread(target=read_ready, args=(self.process.stdout,), daemon=True))
        for pump in self._pumps:
            pump.start()
        deadline = time.monotonic() + self.start_timeout_s
        while not ready:
            if self.process.poll() is not None:
                self._release()
                raise ServerStartError(
                    f"{self.what} exited with code {self.process.returncode} before ready:\n" + "\n".join(self._stderr_tail))
            if time.monotonic() > deadline:
                self.stop()
                raise ServerStartError(f"{self.what} not ready after {self.start_timeout_s:.0f} s")
            time.sleep(0.05)
        self.address = self.parse_ready(ready[0])
        return self.address

    def stop(self, timeout_s: float = 10.0) -> None:
        proc = self.process
        if proc is None:
            return
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=timeout_s)
        self._release(timeout_s)

    def _release(self, timeout_s: float = 10.0) -> None:
        """Close what start() opened, once the child is gone: the pumps end at the pipes' EOF."""
        for pump in self._pumps:
            pump.join(timeout=timeout_s)
        self._pumps = []
        for stream in (self.process.stdout, self.process.stderr):
            if stream is not None:
                stream.close()
        if self._log is not None:
            self._log.close()
            self._log = None


class EmbeddedPlant(EmbeddedServer):
    """One ``tigerstripe plant`` child process on a running sensor server; ``start()`` returns
    ``(host, port)`` of its vehicle socket. ``extra_args``: more of its command-line options."""

    what = "plant"

    def __init__(self, scene_path: str | Path, server: ServerAddress, extra_args=(), **kwargs):
        super().__init__(scene_path, **kwargs)
        self.server = server
        self.extra_args = [str(a) for a in extra_args]

    def command(self) -> list[str]:
        host, port = self.server.endpoints["camera"]
        return [sys.executable, "-m", "tigerstripe.cli", "plant", self.scene_path, "--server", f"{host}:{port}",
                "--host", "127.0.0.1", "--port", "0", "--max-clients", "1", *self.extra_args]

    def parse_ready(self, line: str):
        parts = line.strip().split()
        name, _, hostport = parts[1].partition("=") if len(parts) == 2 else ("", "", "")
        host, _, port = hostport.rpartition(":")
        if name != "vehicle" or not host or not port.isdigit():
            raise ValueError(f"not a plant ready line: {line!r}")
        return host, int(port)
