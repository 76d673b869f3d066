"""Where the sensor daemon listens: host resolution, the loopback rule, argument checks, the ready line.

    resolve_host(host) -> the one IP address every sensor binds
    is_loopback_host(host), check_listen_args(host, base_port, token, max_frame_bytes, send_timeout_s)
    format_ready_line({sensor: (host, port)}) -> "ready camera=HOST:PORT ..."
"""
from __future__ import annotations

import ipaddress
import socket
from collections.abc import Mapping

from protocol.framing import MAX_FRAME_LIMIT

from .backends import ALL_SENSORS
from .limits import ServerLimits

__all__ = ["resolve_host", "is_loopback_host", "check_listen_args", "fmt_addr", "format_ready_line"]

DEFAULT_SEND_TIMEOUT_S = ServerLimits.send_timeout_s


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


def fmt_addr(host: str, port: int) -> str:
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def format_ready_line(addresses: Mapping[str, tuple[str, int]]) -> str:
    """`ready camera=HOST:PORT thermal=HOST:PORT lidar=HOST:PORT truth=HOST:PORT` (sensors in that order)."""
    parts = [f"{s}={fmt_addr(*addresses[s])}" for s in ALL_SENSORS if s in addresses]
    return "ready " + " ".join(parts)
