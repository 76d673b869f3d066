"""``tigerstripe replay``: a finished run's ``run.mcap`` served over Foxglove's WebSocket protocol.

The channels, schemas and message bytes are the file's own (read with the ``mcap`` reader), served
by the Foxglove SDK's WebSocket server on 127.0.0.1, so the Foxglove app opens a replay exactly as
it opens ``tigerstripe land --live``. Messages go out in log-time order (the simulation time the
landing stamped them with), paced so that one simulated second lasts ``1 / speed`` wall seconds;
``speed = 0`` sends them as fast as the server takes them.

Playback starts when the first client subscribes (a message with no subscriber is dropped by the
server), after a short grace so that the subscriptions a client sends together all take effect.
The server also advertises the run's time range and answers the app's play, pause, speed and seek
controls. Without ``loop`` it closes after the last message; with it the file starts over until
SIGINT or SIGTERM, which close the server cleanly.

Limits: the wait for a first client is bounded (``wait_s``); each client's outgoing queue is the
SDK's (``message_backlog_size``, oldest data dropped when full), which only a client slower than
the replay (``speed = 0``, a slow link) ever fills.
"""
from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .foxglove_log import MCAP_NAME

MAX_SPEED = 1000.0           # a factor of simulated time; beyond it pacing means nothing on a 1 kHz loop
DEFAULT_WAIT_S = 600.0       # how long a replay waits for its first client before it gives up
SUBSCRIBE_GRACE_S = 0.25     # after the first subscription: the rest of that client's request lands
FLUSH_S = 1.0                # after the last message: the server's queues drain before it stops
POLL_S = 0.05                # the longest a pacing wait sleeps before it looks at stop and controls again
BACKLOG_MESSAGES = 1024      # per client; the SDK drops the oldest data message past it


# ---------------------------------------------------------------------------------------- input
def find_mcap(run_dir: str | Path) -> Path:
    """The ``run.mcap`` of a run directory (or an ``.mcap`` file given directly); ValueError names
    RUN_DIR and what is wrong."""
    p = Path(run_dir)
    if p.is_file() and p.suffix == ".mcap":
        return p
    if not p.exists():
        raise ValueError(f"RUN_DIR {str(run_dir)!r} does not exist")
    if not p.is_dir():
        raise ValueError(f"RUN_DIR {str(run_dir)!r} is neither a run directory nor an .mcap file")
    f = p / MCAP_NAME
    if not f.is_file():
        raise ValueError(f"RUN_DIR {str(run_dir)!r} has no {MCAP_NAME} (was the run flown with --no-mcap?)")
    return f


def _speed(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and 0.0 <= v <= MAX_SPEED):
        raise argparse.ArgumentTypeError(
            f"--speed must be a number in [0, {MAX_SPEED:g}] (0: as fast as possible), got {text!r}")
    return v


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"--port must be a port number in [0, 65535] (0: a free port), got {text!r}")
    return v


def _wait(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"--wait must be a positive number of seconds, got {text!r}")
    return v


@dataclass(frozen=True)
class McapInfo:
    path: Path
    channels: dict[int, tuple[str, str, str | None]]   # MCAP channel id -> (topic, message encoding, schema name)
    message_count: int
    start_ns: int
    end_ns: int


def read_info(path: Path) -> McapInfo:
    """The file's channels and time range from its summary; ValueError if it is no readable MCAP."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except (McapError, OSError, ValueError, EOFError) as exc:
        raise ValueError(f"{path}: not a readable MCAP file ({exc})") from None
    if summary is None or summary.statistics is None:
        raise ValueError(f"{path}: the MCAP file has no summary (was the landing cut off before it closed?)")
    st = summary.statistics
    if st.message_count == 0:
        raise ValueError(f"{path}: the MCAP file holds no messages")
    channels = {cid: (c.topic, c.message_encoding,
                      summary.schemas[c.schema_id].name if c.schema_id else None)
                for cid, c in summary.channels.items()}
    return McapInfo(path, channels, int(st.message_count), int(st.message_start_time), int(st.message_end_time))


# ---------------------------------------------------------------------------------------- playback
class _Clock:
    """Wall time against log time: ``due(t_ns)`` is the monotonic second a message is due.
    Re-anchored on every start, resume, speed change and seek."""

    def __init__(self, speed: float):
        self.speed = speed
        self.anchor_wall_s = 0.0
        self.anchor_log_ns = 0

    def anchor(self, log_ns: int) -> None:
        self.anchor_wall_s, self.anchor_log_ns = time.monotonic(), int(log_ns)

    def due(self, log_ns: int) -> float:
        if self.speed <= 0:
            return -math.inf
        return self.anchor_wall_s + (log_ns - self.anchor_log_ns) * 1e-9 / self.speed


class Replay:
    """One replay server. ``run()`` blocks until the file has played (every pass with ``loop``),
    ``stop()`` (any thread, or a signal) ends it early; the server is stopped either way."""

    def __init__(self, mcap_path: str | Path, port: int = 8765, speed: float = 1.0, loop: bool = False,
                 wait_s: float = DEFAULT_WAIT_S, out=None):
        import foxglove
        from foxglove.websocket import Capability

        if not (math.isfinite(speed) and 0.0 <= speed <= MAX_SPEED):
            raise ValueError(f"speed must be in [0, {MAX_SPEED:g}], got {speed!r}")
        self.info = read_info(Path(mcap_path))
        self.loop = bool(loop)
        self.wait_s = float(wait_s)
        self._out = out if out is not None else sys.stdout
        self._stop = threading.Event()
        self._subscribed = threading.Event()
        self._lock = threading.Lock()          # guards the playback state the app's controls change
        self._clock = _Clock(speed)
        self._paused = False
        self._seek_ns: int | None = None
        self._position_ns = self.info.start_ns
        self.sent = 0
        self.passes = 0

        self._fx = foxglove
        self.context = foxglove.Context()
        self._channels = self._make_channels()
        self._server = foxglove.start_server(
            name=f"tigerstripe replay {self.info.path.parent.name}", host="127.0.0.1", port=int(port),
            capabilities=[Capability.Time], server_listener=_Listener(self), context=self.context,
            playback_time_range=(self.info.start_ns, self.info.end_ns), message_backlog_size=BACKLOG_MESSAGES)
        self.port = self._server.port

    def _make_channels(self) -> dict[int, object]:
        """One SDK channel per MCAP channel, with the file's topic, encoding and schema bytes."""
        from mcap.reader import make_reader

        with open(self.info.path, "rb") as f:
            summary = make_reader(f).get_summary()
        out = {}
        for cid, c in summary.channels.items():
            schema = None
            if c.schema_id:
                s = summary.schemas[c.schema_id]
                schema = self._fx.Schema(name=s.name, encoding=s.encoding, data=bytes(s.data))
            out[cid] = self._fx.Channel(c.topic, message_encoding=c.message_encoding, schema=schema,
                                        metadata=dict(c.metadata) or None, context=self.context)
        return out

    # ------------------------------------------------------------------ controls (server threads)
    def stop(self) -> None:
        self._stop.set()

    def _control(self, request):
        from foxglove.websocket import PlaybackCommand

        with self._lock:
            if request.playback_speed and math.isfinite(request.playback_speed) and request.playback_speed > 0:
                self._clock.speed = min(float(request.playback_speed), MAX_SPEED)
            if request.seek_time is not None:
                self._seek_ns = min(max(int(request.seek_time), self.info.start_ns), self.info.end_ns)
            self._paused = request.playback_command == PlaybackCommand.Pause
            self._clock.anchor(self._position_ns if self._seek_ns is None else self._seek_ns)
            return self._state(request.request_id, did_seek=request.seek_time is not None)

    def _state(self, request_id=None, did_seek=False, ended=False):
        from foxglove.websocket import PlaybackState, PlaybackStatus

        status = (PlaybackStatus.Ended if ended else PlaybackStatus.Paused if self._paused
                  else PlaybackStatus.Playing)
        return PlaybackState(status=status, current_time=int(self._position_ns), playback_speed=self._clock.speed,
                             did_seek=did_seek, request_id=request_id)

    # ------------------------------------------------------------------ the loop (calling thread)
    def run(self) -> int:
        """Serve the file; returns the number of messages sent. Raises TimeoutError when no client
        subscribes within ``wait_s``."""
        try:
            t_end = time.monotonic() + self.wait_s
            while not self._subscribed.is_set():
                if self._stop.is_set():
                    return self.sent
                if time.monotonic() > t_end:
                    raise TimeoutError(f"no client subscribed to ws://127.0.0.1:{self.port} within "
                                       f"{self.wait_s:g} s (--wait)")
                self._subscribed.wait(POLL_S)
            if self._stop.wait(SUBSCRIBE_GRACE_S):
                return self.sent
            start_ns = self.info.start_ns
            while not self._stop.is_set():
                seek = self._play_from(start_ns)
                if seek is not None:
                    start_ns = seek
                    continue
                self.passes += 1
                if not self.loop:
                    self._server.broadcast_playback_state(self._state(ended=True))
                    self._stop.wait(FLUSH_S)
                    break
                start_ns = self.info.start_ns
                with self._lock:
                    self._position_ns = start_ns
                self._server.broadcast_playback_state(self._state(did_seek=True))
            return self.sent
        finally:
            self.close()

    def _play_from(self, start_ns: int) -> int | None:
        """One pass from ``start_ns`` to the end; returns a seek target if the app asked for one."""
        from mcap.reader import make_reader

        with self._lock:
            self._position_ns = start_ns
            self._clock.anchor(start_ns)
        with open(self.info.path, "rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages(start_time=start_ns, log_time_order=True):
                while True:
                    if self._stop.is_set():
                        return None
                    with self._lock:
                        if self._seek_ns is not None:
                            seek, self._seek_ns = self._seek_ns, None
                            return seek
                        paused = self._paused
                        wait_s = self._clock.due(message.log_time) - time.monotonic()
                    if not paused and wait_s <= 0:
                        break
                    self._stop.wait(POLL_S if paused else min(wait_s, POLL_S))
                self._channels[channel.id].log(message.data, log_time=message.log_time)
                with self._lock:
                    self._position_ns = message.log_time
                self._server.broadcast_time(message.log_time)
                self.sent += 1
        return None

    def close(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None


class _Listener:
    """The SDK's ServerListener protocol: the first subscription starts playback; the app's
    playback controls change it."""

    def __init__(self, replay: Replay):
        self._replay = replay

    def on_subscribe(self, client, channel) -> None:
        self._replay._subscribed.set()

    def on_playback_control_request(self, request):
        return self._replay._control(request)


@contextmanager
def _stop_on_signals(replay: Replay):
    """SIGINT and SIGTERM end the replay through ``stop()``, so the server closes in order."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in previous:
        signal.signal(s, lambda signum, frame: replay.stop())
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def main_replay(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="tigerstripe replay",
                                description="Serve a finished run's run.mcap over Foxglove WebSocket on 127.0.0.1.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory holding run.mcap (or an .mcap file)")
    p.add_argument("--port", type=_port, default=8765, help="WebSocket port on 127.0.0.1 (default 8765; 0: a free port)")
    p.add_argument("--speed", type=_speed, default=1.0,
                   help=f"simulated seconds per wall second (default 1; 0: as fast as possible; at most {MAX_SPEED:g})")
    p.add_argument("--loop", action="store_true", help="start over at the end until Ctrl-C or SIGTERM")
    p.add_argument("--wait", type=_wait, default=DEFAULT_WAIT_S, metavar="S",
                   help=f"give up when no client subscribes within S seconds (default {DEFAULT_WAIT_S:g})")
    a = p.parse_args(argv)
    path = find_mcap(a.run_dir)
    try:
        replay = Replay(path, port=a.port, speed=a.speed, loop=a.loop, wait_s=a.wait)
    except RuntimeError as exc:             # the SDK's error when the port cannot be bound
        raise ValueError(f"--port {a.port}: cannot serve on 127.0.0.1 ({exc})") from None
    info = replay.info
    span_s = (info.end_ns - info.start_ns) * 1e-9
    print(f"replay: serving {path} on ws://127.0.0.1:{replay.port} ({len(info.channels)} channels, "
          f"{info.message_count} messages, {span_s:.1f} s of simulation time, speed {a.speed:g}"
          f"{', looping' if a.loop else ''}); open it in Foxglove: Open connection -> Foxglove WebSocket",
          flush=True)
    with _stop_on_signals(replay):
        try:
            sent = replay.run()
        except TimeoutError as exc:
            print(f"replay: {exc}", file=sys.stderr)
            return 1
    print(f"replay: stopped after {sent} messages ({replay.passes} full passes)", flush=True)
    return 0
