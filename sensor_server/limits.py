"""The sensor daemon's limits: timeouts, connection caps, byte budgets, auth throttling, a rate-limited log.

Everything here runs on the daemon's event-loop thread (JsonLog is also safe
from worker threads). SPEC.md section 8 states each limit and what a client
sees when it is reached.

    ServerLimits(...)           the `serve` options, validated (ValueError naming the option)
    ByteBudget(name, total)     reserve/release bytes; a failed reserve is refused, never waited for
    PeerTable(limits)           connections per socket and per peer, pending hellos, failed-auth lockout
    JsonLog(stream)             one JSON object a line, each event rate-limited
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, fields
from typing import Any, TextIO

from protocol.errors import OVERLOADED, UNAUTHORIZED

__all__ = ["ServerLimits", "ByteBudget", "PeerTable", "JsonLog", "MIB", "tune_allocator", "trim_heap"]

MIB = 1024 * 1024


@dataclass(frozen=True)
class ServerLimits:
    """The daemon's time limits (s), connection caps and byte budgets, with their defaults.

    hello_timeout_s: a connection must have its hello accepted this long after it opened.
    frame_timeout_s: a frame must be complete this long after its first byte arrived.
    idle_timeout_s: a connection with no request for this long (after its hello) is closed;
        long, because a landing's truth socket may sit unused for its whole descent.
    send_timeout_s: a reply that cannot be written for this long drops the connection.
    max_connections: open connections per socket. max_connections_per_peer: per socket and
        peer address. max_pending_hello: connections per socket still waiting for their hello.
    request_budget_bytes: all partly received frames over SMALL_FRAME_BYTES together (each
        reserves what its header announces). reply_budget_bytes: all replies being computed
        or written together (each reserves its size, estimated before computing).
    auth_failures / auth_window_s: a peer with this many failed hellos within the window is
        refused at connect until the window has passed. auth_fail_delay_s: wait before each
        unauthorized answer.
    """

    hello_timeout_s: float = 5.0
    frame_timeout_s: float = 30.0
    idle_timeout_s: float = 3600.0
    send_timeout_s: float = 30.0
    max_connections: int = 256
    max_connections_per_peer: int = 64
    max_pending_hello: int = 32
    request_budget_bytes: int = 256 * MIB
    reply_budget_bytes: int = 512 * MIB
    auth_failures: int = 5
    auth_window_s: float = 10.0
    auth_fail_delay_s: float = 0.25

    #: Frames up to this size need no reservation: they are bounded by the connection caps.
    SMALL_FRAME_BYTES = 64 * 1024

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{f.name} must be a number, got {v!r}")
            if f.name.endswith("_s"):
                if f.name == "auth_fail_delay_s":
                    ok = math.isfinite(v) and 0 <= v <= 10
                    rule = "in [0, 10] s"
                else:
                    ok = math.isfinite(v) and v > 0
                    rule = "> 0 s and finite"
            else:
                ok = isinstance(v, int) and v >= 1
                rule = "an integer >= 1"
            if not ok:
                raise ValueError(f"{f.name} must be {rule}, got {v!r}")
        if self.max_connections_per_peer > self.max_connections:
            raise ValueError(f"max_connections_per_peer ({self.max_connections_per_peer}) must not exceed "
                             f"max_connections ({self.max_connections})")


class ByteBudget:
    """A count of bytes in use against a total; reserve() says no instead of waiting."""

    def __init__(self, name: str, total: int):
        self.name = name
        self.total = int(total)
        self.used = 0
        self.peak = 0

    def reserve(self, n: int) -> bool:
        if n < 0:
            raise ValueError(f"{self.name}: cannot reserve {n} bytes")
        if self.used + n > self.total:
            return False
        self.used += n
        self.peak = max(self.peak, self.used)
        return True

    def force(self, n: int) -> None:
        """Account for n more bytes even past the total (an estimate that turned out low)."""
        self.used += n
        self.peak = max(self.peak, self.used)

    def release(self, n: int) -> None:
        self.used = max(0, self.used - n)


class PeerTable:
    """Who is connected to which socket, and which peers failed to authenticate lately."""

    def __init__(self, limits: ServerLimits, clock=time.monotonic):
        self.limits = limits
        self._clock = clock
        self._open: dict[str, int] = {}                    # sensor -> open connections
        self._per_peer: dict[tuple[str, str], int] = {}    # (sensor, peer host) -> open connections
        self._pending: dict[str, int] = {}                 # sensor -> connections before their hello
        self._failures: dict[str, deque] = {}              # peer host -> monotonic times of failed hellos

    def admit(self, sensor: str, host: str) -> tuple[str, str] | None:
        """Count a new connection in, or return (error code, why) it is refused (then nothing is counted)."""
        lim = self.limits
        locked = self.locked_out_s(host)
        if locked > 0:
            return UNAUTHORIZED, (f"{lim.auth_failures} failed hellos from {host} within {lim.auth_window_s:g} s; "
                                  f"retry in {locked:.1f} s")
        if self._open.get(sensor, 0) >= lim.max_connections:
            return OVERLOADED, f"too many connections: the {sensor} socket holds its limit of {lim.max_connections}"
        if self._per_peer.get((sensor, host), 0) >= lim.max_connections_per_peer:
            return OVERLOADED, (f"too many connections from {host}: the {sensor} socket holds its limit of "
                                f"{lim.max_connections_per_peer} per peer")
        if self._pending.get(sensor, 0) >= lim.max_pending_hello:
            return OVERLOADED, (f"too many connections waiting for their hello on the {sensor} socket "
                                f"(limit {lim.max_pending_hello}; each has {lim.hello_timeout_s:g} s)")
        self._open[sensor] = self._open.get(sensor, 0) + 1
        self._per_peer[(sensor, host)] = self._per_peer.get((sensor, host), 0) + 1
        self._pending[sensor] = self._pending.get(sensor, 0) + 1
        return None

    def hello_done(self, sensor: str) -> None:
        self._pending[sensor] = max(0, self._pending.get(sensor, 0) - 1)

    def leave(self, sensor: str, host: str, pending: bool) -> None:
        self._open[sensor] = max(0, self._open.get(sensor, 0) - 1)
        key = (sensor, host)
        n = self._per_peer.get(key, 0) - 1
        if n > 0:
            self._per_peer[key] = n
        else:
            self._per_peer.pop(key, None)
        if pending:
            self.hello_done(sensor)

    def open_count(self, sensor: str) -> int:
        return self._open.get(sensor, 0)

    def auth_failed(self, host: str) -> None:
        q = self._failures.setdefault(host, deque())
        q.append(self._clock())
        while len(q) > self.limits.auth_failures:
            q.popleft()
        if len(self._failures) > 4096:  # forget the stalest peers first
            for stale in list(self._failures)[:1024]:
                if stale != host:
                    del self._failures[stale]

    def locked_out_s(self, host: str) -> float:
        """Seconds until host may try again (0: it may)."""
        q = self._failures.get(host)
        if not q:
            return 0.0
        now = self._clock()
        while q and now - q[0] > self.limits.auth_window_s:
            q.popleft()
        if not q:
            del self._failures[host]
            return 0.0
        if len(q) < self.limits.auth_failures:
            return 0.0
        return max(0.0, self.limits.auth_window_s - (now - q[0]))


class JsonLog:
    """One JSON object per line: ts, event, sensor, peer, detail. Thread-safe and rate-limited.

    Each event name has a bucket of `burst` lines refilled at `rate_per_s`; lines past it are
    counted, and the next line of that event that gets through is preceded by a
    `log_suppressed` line {"event": name, "count": n}. So a flood (a refused-connection
    storm, out of file descriptors) writes a bounded amount however long it lasts.
    """

    def __init__(self, stream: TextIO | None, burst: int = 200, rate_per_s: float = 20.0, clock=time.monotonic):
        self._stream = stream
        self._lock = threading.Lock()
        self._burst = float(burst)
        self._rate = float(rate_per_s)
        self._clock = clock
        self._buckets: dict[str, list[float]] = {}  # event -> [tokens, last refill time]
        self._suppressed: dict[str, int] = {}

    def _line(self, event: str, sensor: str | None, peer: str | None, detail: Any) -> str:
        ts = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")
        return json.dumps({"ts": ts, "event": event, "sensor": sensor, "peer": peer, "detail": detail}, default=str)

    def __call__(self, event: str, sensor: str | None = None, peer: str | None = None, detail: Any = None) -> None:
        if self._stream is None:
            return
        with self._lock:
            now = self._clock()
            b = self._buckets.setdefault(event, [self._burst, now])
            b[0] = min(self._burst, b[0] + (now - b[1]) * self._rate)
            b[1] = now
            if b[0] < 1.0:
                self._suppressed[event] = self._suppressed.get(event, 0) + 1
                return
            b[0] -= 1.0
            lines = []
            skipped = self._suppressed.pop(event, 0)
            if skipped:
                lines.append(self._line("log_suppressed", sensor, None, {"event": event, "count": skipped}))
            lines.append(self._line(event, sensor, peer, detail))
            try:
                self._stream.write("\n".join(lines) + "\n")
                self._stream.flush()
            except (OSError, ValueError):
                pass  # a closed log stream must not take the daemon down


# ---------------------------------------------------------------- memory given back
def _libc():
    try:
        import ctypes

        lib = ctypes.CDLL(None)
        lib.mallopt, lib.malloc_trim  # glibc only
        return lib
    except (OSError, AttributeError):
        return None


_LIBC = _libc()


def tune_allocator() -> None:
    """Make glibc map allocations over 4 MiB on their own, unmapped again when freed (the daemon process).

    By default glibc raises that threshold after a large block is freed and serves the next ones
    from its heap, which it seldom gives back: a burst of large requests would leave the
    daemon's resident memory at its peak. (A lower threshold costs page faults on every frame.)
    """
    if _LIBC is not None:
        _LIBC.mallopt(-3, 4 * MIB)   # M_MMAP_THRESHOLD (a fixed value turns off the dynamic rise)
        _LIBC.mallopt(-1, 16 * MIB)  # M_TRIM_THRESHOLD: give back heap tops over 16 MiB


def trim_heap() -> None:
    """Return the heap's free pages to the system (glibc malloc_trim; a no-op elsewhere)."""
    if _LIBC is not None:
        _LIBC.malloc_trim(0)
