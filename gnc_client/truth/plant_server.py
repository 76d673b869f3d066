"""The vehicle socket: the plant served over TCP (SPEC.md section 10), and ``tigerstripe plant``.

    tigerstripe plant SCENE [--server HOST:BASEPORT] [--host 127.0.0.1] [--port P] [--seed N]
                            [--token-file F] [--max-clients 4] [--idle-timeout-s 300] [--realtime]

Each connection is one session with its own plant (so several flight-software instances can fly
on one plant daemon); ``reset`` starts a run with a seed, which also keys the sensor noise the
sensor server gives that run. :class:`PlantSession` turns request messages into reply messages
and is the same code the in-process twin (:class:`gnc_client.vehicle_client.InProcessVehicle`)
calls, so the two give identical measurements. The socket adapter is a thread per connection
with bounded sessions, a hello deadline, an idle deadline, a frame deadline once a frame has
started, and a small request size limit (requests are a few hundred bytes).
"""
from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import threading
import time
from typing import Any

import numpy as np

from protocol import errors as E
from protocol.connection import NEED_DATA, Connection, ConnectionClosed, Role
from protocol.errors import LocalStateError, ProtocolError, RequestError
from protocol.messages import PROTOCOL_VERSION, ErrorReply, Hello, HelloReply, PriorMapReply, PriorMapRequest
from protocol.vehicle import (VEHICLE_SOCKET, CommandReply, CommandRequest, MeasurementsPush, ResetReply, ResetRequest,
                              ScoreReply, ScoreRequest, StepReply, StepRequest, VehicleCaptureRequest, frame_entry)
from scenes.schema import Scene

from .faults import TRUTH_EVENT_KINDS
from .plant import CAPTURE_SENSORS, MAX_STEP_S, ActuatorCommand, Plant, PlantError

#: Largest request frame the vehicle socket reads (its requests are a few hundred bytes).
MAX_REQUEST_BYTES = 64 * 1024
HELLO_TIMEOUT_S = 5.0
FRAME_TIMEOUT_S = 10.0
DEFAULT_IDLE_TIMEOUT_S = 300.0
DEFAULT_MAX_CLIENTS = 4
SEND_TIMEOUT_S = 30.0


def _frame_message(frame):
    """A :class:`gnc_client.client.Frame` back into the wire frame message it came from."""
    from protocol.messages import Frame

    return Frame(id=frame.id, t_s=frame.t_s, frame_index=frame.frame_index, sensor=frame.sensor,
                 fields=dict(frame.fields))


def _frames_field(frames) -> list:
    out = []
    for name, frame, dropout, t_s in frames:
        if frame is None:
            out.append({"sensor": name, "t_s": float(t_s), "dropout": dropout})
        else:
            out.append(frame_entry(_frame_message(frame)))
    return out


class PlantSession:
    """One flight-software session on one plant: request message in, reply message out.

    ``link_factory(run_seed)`` opens a :class:`gnc_client.truth.sensor_link.SensorLink` to the sensor server
    whose hellos carry ``run_seed`` (None: the session's first link, for the models and the scene).
    """

    def __init__(self, scene: Scene, link_factory, target_xy_m=None, realtime: bool = False, truth_log=None):
        self.scene = scene
        self.truth_log = truth_log      # the runs' truth rows (gnc_client.truth.truth_log), for the records
        self.default_realtime = bool(realtime)      # for a reset that does not say
        self._link_factory = link_factory
        self._link = link_factory(None)
        self._target_xy_m = target_xy_m
        self.plant = Plant(scene, self._link, target_xy_m=target_xy_m, truth_log=truth_log)
        self.truth_events: list = []
        self._model = self._static_model()
        # Real time (SPEC.md 11.8): the socket adapter sets ``push`` to send unasked messages;
        # the ticker thread steps the plant on the wall clock with the latest command.
        self.push = None
        self._lock = threading.Lock()
        self._ticker: threading.Thread | None = None
        self._running = threading.Event()
        self._command: ActuatorCommand | None = None
        self._pending_events: list = []
        self.deadline_misses = 0

    def close(self) -> None:
        self._stop_realtime()
        self._link.close()

    @property
    def realtime(self) -> bool:
        return self._running.is_set()

    @property
    def model(self) -> dict:
        return self._model

    def _static_model(self) -> dict:
        """What the flight software may know before a run: its nominal models (hello's ``model``)."""
        s, p = self.scene, self.plant
        v = p.nominal_vehicle
        from ..dynamics import gravitational_acceleration_m_per_s2, non_thrust_acceleration_m_per_s2

        g = gravitational_acceleration_m_per_s2(p.nominal_target_m, p.gravity)
        # what a plumb line at the target measures: gravitation plus the centrifugal term
        g_eff = non_thrust_acceleration_m_per_s2(p.nominal_target_m, np.zeros(3), p.gravity)
        sensors = {}
        for name in CAPTURE_SENSORS:
            sec = getattr(s.sensors, name)
            entry = {"enabled": bool(sec.enabled), "rate_hz": float(sec.rate_hz),
                     "T_body_sensor": [float(x) for x in np.asarray(p.T_body_sensor[name]).reshape(-1)]}
            if name in self._link.models:
                entry["model"] = dict(self._link.models[name])
            sensors[name] = entry
        st = s.sensors.star_tracker
        R = s.requirements
        return {
            "scene": s.scene.name, "scene_sha256": s.source_sha256, "dt_s": p.dt_s, "max_step_s": MAX_STEP_S,
            "vehicle": {"dry_mass_kg": v.dry_mass_kg, "wet_mass_kg": v.wet_mass_kg, "isp_s": v.isp_s,
                        "thrust_min_N": v.thrust_min_N, "thrust_max_N": v.thrust_max_N, "cant_deg": v.cant_deg,
                        "throttle_time_constant_s": v.throttle_time_constant_s,
                        "attitude_rate_max_rad_per_s": v.attitude_rate_max_rad_per_s,
                        "heading_scene": list(v.heading_scene)},
            "gravity_at_target_m_per_s2": [float(x) for x in np.asarray(g).reshape(3)],
            "effective_gravity_at_target_m_per_s2": [float(x) for x in np.asarray(g_eff).reshape(3)],
            "rotation_rate_scene_rad_per_s": [float(x) for x in p.gravity.rotation_rate_scene_rad_per_s],
            "nominal_target_m": [float(x) for x in p.nominal_target_m],
            "requirements": {"landing_radius_m": R.landing_radius_m,
                             "touchdown_vertical_speed_max_m_per_s": R.touchdown_vertical_speed_max_m_per_s,
                             "touchdown_horizontal_speed_max_m_per_s": R.touchdown_horizontal_speed_max_m_per_s},
            "imu": {"rate_hz": float(s.sensors.imu.rate_hz)},
            "star_tracker": {"enabled": bool(st.enabled), "rate_hz": float(st.rate_hz),
                             "sigma_cross_boresight_rad": math.radians(st.sigma_cross_boresight_arcsec / 3600.0),
                             "sigma_roll_rad": math.radians(st.sigma_roll_arcsec / 3600.0)},
            "sensors": sensors,
            # the orbital knowledge of the site: the mapped extent, the plume sources, the sun (ephemeris)
            "terrain_extent_m": [float(x) for x in p.meta["extent_m"]],
            "plume_sources_m": [[float(x) for x in q] for q in (p.meta.get("plume_sources_m") or [])],
            "sun_direction_scene": [float(x) for x in p.sun_direction_scene],
        }

    # ------------------------------------------------------------------ requests
    def handle(self, msg):
        """The reply to one request (RequestError for one the plant refuses)."""
        try:
            if isinstance(msg, ResetRequest):
                return self._reset(msg)
            if isinstance(msg, StepRequest):
                if self.realtime:
                    raise PlantError("bad_state", "step: this run advances on the wall clock (reset with realtime); "
                                                  "send command")
                with self._lock:
                    return self._step(msg)
            if isinstance(msg, CommandRequest):
                return self._realtime_command(msg)
            if isinstance(msg, VehicleCaptureRequest):
                with self._lock:
                    frame = self.plant.capture(msg.sensor, msg.gimbal_wxyz)
                m = _frame_message(frame)
                return type(m)(id=msg.id, t_s=m.t_s, frame_index=m.frame_index, sensor=m.sensor, fields=m.fields)
            if isinstance(msg, PriorMapRequest):
                return self._prior_map(msg)
            if isinstance(msg, ScoreRequest):
                with self._lock:
                    out = self.plant.score(msg.estimate_position_m, msg.estimate_velocity_m_per_s)
                fields = {k: v for k, v in out.items() if k not in ("success", "landed") and v is not None}
                return ScoreReply(id=msg.id, success=bool(out["success"]), landed=bool(out["landed"]), fields=fields)
        except PlantError as exc:
            raise RequestError(exc.code if exc.code in E.ALL_CODES else E.BAD_FIELD, exc.message, msg.id) from None
        raise RequestError(E.UNKNOWN_OP, f"op {msg.op!r} is not served by the vehicle socket", getattr(msg, "id", None))

    def _reset(self, msg: ResetRequest) -> ResetReply:
        seed = self.scene.seed if msg.seed is None else msg.seed
        realtime = self.default_realtime if msg.realtime is None else msg.realtime
        if realtime and self.push is None:
            raise PlantError("bad_field", "reset.realtime: a real-time run needs the socket (the plant pushes its "
                                          "measurements); in process, step in lockstep")
        self._stop_realtime()
        # a new run: the sensor server keys this run's noise by its seed
        self._link.close()
        self._link = self._link_factory(seed)
        self.plant = Plant(self.scene, self._link, target_xy_m=self._target_xy_m, truth_log=self.truth_log)
        self.truth_events = []      # this run's fault onsets and ends (two per sensor at most)
        out = self.plant.reset(seed)
        h = out["handover"]
        handover = {"position_m": [float(x) for x in h["position_m"]],
                    "velocity_m_per_s": [float(x) for x in h["velocity_m_per_s"]],
                    "attitude_wxyz": [float(x) for x in h["attitude_wxyz"]],
                    "position_sigma_m": h["position_sigma_m"], "velocity_sigma_m_per_s": h["velocity_sigma_m_per_s"],
                    "attitude_sigma_rad": h["attitude_sigma_rad"]}
        reply = ResetReply(id=msg.id, t_s=out["t_s"], seed=out["seed"],
                           fields={"handover": handover, "frames": _frames_field(out["frames"]),
                                   "nominal_target_m": [float(x) for x in out["nominal_target_m"]],
                                   "realtime": realtime})
        if realtime:
            self._start_realtime()
        return reply

    # ------------------------------------------------------------------ real time
    def _start_realtime(self) -> None:
        """Hover thrust until the first command: the engine keeps its state at the gate."""
        hover_N = float(self.plant.truth.thrust_N)
        self._command = ActuatorCommand(hover_N, tuple(float(x) for x in self.plant.truth.attitude_wxyz))
        self._pending_events = []
        self.deadline_misses = 0
        self._running.set()
        self._ticker = threading.Thread(target=self._tick_on_the_wall_clock, daemon=True)
        self._ticker.start()

    def _stop_realtime(self) -> None:
        self._running.clear()
        if self._ticker is not None and self._ticker is not threading.current_thread():
            self._ticker.join(timeout=5.0)
        self._ticker = None

    def _realtime_command(self, msg: CommandRequest) -> CommandReply:
        if not self.realtime:
            raise PlantError("bad_state", "command: only in a real-time run (reset with realtime true); "
                                          "in lockstep, send step")
        cmd = ActuatorCommand(msg.thrust_N, msg.attitude_wxyz, msg.body_rate_rad_per_s).checked(
            self.plant.nominal_vehicle.thrust_max_N)
        with self._lock:
            now = self.plant.truth.t_s
            late = msg.t_s is not None and msg.t_s < now - self.plant.dt_s + 1e-9
            if late:
                self._pending_events.append({"t_s": now, "kind": "late_command", "command_t_s": msg.t_s,
                                             "late_by_s": now - msg.t_s})
            self._command = cmd
        return CommandReply(id=msg.id, t_s=now, late=bool(late))

    def _tick_on_the_wall_clock(self) -> None:
        dt = self.plant.dt_s
        next_t = time.monotonic()
        while self._running.is_set():
            next_t += dt
            wait = next_t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            with self._lock:
                if not self._running.is_set() or self.plant.done:
                    break
                behind_s = time.monotonic() - next_t
                if behind_s > dt:
                    self.deadline_misses += 1
                    self._pending_events.append({"t_s": self.plant.truth.t_s, "kind": "deadline_miss",
                                                 "behind_s": behind_s})
                    next_t = time.monotonic()       # catch up: never run faster than real time after a stall
                reply = self._step(StepRequest(id=0, thrust_N=self._command.thrust_N, duration_s=dt,
                                               attitude_wxyz=self._command.attitude_wxyz,
                                               body_rate_rad_per_s=self._command.body_rate_rad_per_s))
                events = reply.fields.get("events", []) + self._pending_events
                self._pending_events = []
                push = MeasurementsPush(**{f: getattr(reply, f) for f in (
                    "id", "t_s", "imu_count", "imu_t_s", "imu_delta_v_body_m_per_s", "imu_delta_angle_body_rad",
                    "star_tracker", "frames", "contact", "done")}, fields={**reply.fields, "events": events})
            try:
                self.push(push)
            except OSError:
                break
            if push.done:
                break
        self._running.clear()

    def _step(self, msg: StepRequest) -> StepReply:
        r = self.plant.step(ActuatorCommand(msg.thrust_N, msg.attitude_wxyz, msg.body_rate_rad_per_s), msg.duration_s)
        stars = [{"t_s": float(t), "attitude_wxyz": None if q is None else [float(x) for x in q], "reason": reason}
                 for t, q, reason in r.star_tracker]
        # fault onsets are the run's record, not news for the flight software: kept here, not sent
        truth_events = [e for e in r.events if e["kind"] in TRUTH_EVENT_KINDS]
        self.truth_events += truth_events
        if self.truth_log is not None:
            for e in truth_events:
                self.truth_log.event(e)
        fields: dict[str, Any] = {"landed": bool(r.landed),
                                  "events": [e for e in r.events if e["kind"] not in TRUTH_EVENT_KINDS]}
        if self.plant.failure_reason:
            fields["failure_reason"] = self.plant.failure_reason
        return StepReply(id=msg.id, t_s=r.t_s, imu_count=int(len(r.imu_t_s)),
                         imu_t_s=np.ascontiguousarray(r.imu_t_s, "<f8").tobytes(),
                         imu_delta_v_body_m_per_s=np.ascontiguousarray(r.imu_delta_v_body_m_per_s, "<f8").tobytes(),
                         imu_delta_angle_body_rad=np.ascontiguousarray(r.imu_delta_angle_body_rad, "<f8").tobytes(),
                         star_tracker=stars, frames=_frames_field(r.frames), contact=bool(r.contact),
                         done=bool(self.plant.done), fields=fields)

    def _prior_map(self, msg: PriorMapRequest) -> PriorMapReply:
        pm = self.plant.prior_map(msg.centre_m, msg.extent_m, msg.spacing_m, msg.sun_azimuth_deg,
                                  msg.sun_elevation_deg)
        ny, nx = np.shape(pm.image)
        return PriorMapReply(id=msg.id, origin_m=pm.origin_m, spacing_m=pm.spacing_m, width=nx, height=ny,
                             image=np.ascontiguousarray(pm.image, "<f4").tobytes(),
                             dem_m=np.ascontiguousarray(pm.dem_m, "<f4").tobytes(), dem_sigma_m=pm.dem_sigma_m,
                             sun_direction_scene=pm.sun_direction_scene, extras=dict(pm.extras))


# ---------------------------------------------------------------------- the socket adapter
class PlantServer:
    """Listens on one TCP port; one thread and one :class:`PlantSession` per connection."""

    def __init__(self, session_factory, host: str = "127.0.0.1", port: int = 0, token: str | None = None,
                 max_clients: int = DEFAULT_MAX_CLIENTS, idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S,
                 log=sys.stderr):
        if max_clients < 1:
            raise ValueError(f"--max-clients must be >= 1, got {max_clients}")
        if not idle_timeout_s > 0:
            raise ValueError(f"--idle-timeout-s must be > 0, got {idle_timeout_s}")
        self._factory = session_factory
        self._token = token
        self.max_clients = max_clients
        self.idle_timeout_s = idle_timeout_s
        self._log = log
        self._sessions = threading.BoundedSemaphore(max_clients)
        self._sock = socket.create_server((host, port), reuse_port=False)
        self._sock.settimeout(0.5)
        self.address = self._sock.getsockname()[:2]
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._last_log: dict[str, float] = {}

    def log(self, event: str, **fields) -> None:
        """One JSON line; the same event at most once a second (a flood of refusals stays small)."""
        now = time.monotonic()
        if now - self._last_log.get(event, -math.inf) < 1.0:
            return
        self._last_log[event] = now
        print(json.dumps({"t": round(time.time(), 3), "event": event, **fields}, default=str), file=self._log,
              flush=True)

    def serve_forever(self) -> None:
        while not self._stop.is_set():
            try:
                conn, peer = self._sock.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError as exc:      # e.g. out of file descriptors: back off, never spin
                self.log("accept_failed", error=str(exc))
                time.sleep(0.1)
                continue
            if not self._sessions.acquire(blocking=False):
                self._refuse(conn, f"the plant serves at most {self.max_clients} sessions")
                continue
            t = threading.Thread(target=self._serve_connection, args=(conn, peer), daemon=True)
            self._threads = [x for x in self._threads if x.is_alive()] + [t]
            t.start()

    def start(self) -> "PlantServer":
        threading.Thread(target=self.serve_forever, daemon=True).start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._sock.close()
        for t in self._threads:
            t.join(timeout=5.0)

    def _refuse(self, conn: socket.socket, why: str) -> None:
        self.log("refused", reason=why)
        try:
            conn.settimeout(1.0)
            conn.sendall(_encode(ErrorReply(id=None, code=E.OVERLOADED, message=why)))
        except OSError:
            pass
        finally:
            conn.close()

    def _serve_connection(self, conn: socket.socket, peer) -> None:
        # small replies in lockstep: without this, delayed ACKs hold each step's reply ~40 ms
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        session = None
        c = Connection(Role.SERVER, sensor=VEHICLE_SOCKET, token=self._token, max_frame_bytes=MAX_REQUEST_BYTES)
        send_lock = threading.Lock()     # replies and real-time pushes share the socket

        def send(msg) -> None:
            with send_lock:
                _send(conn, c, msg)

        try:
            deadline = time.monotonic() + HELLO_TIMEOUT_S
            while True:
                try:
                    ev = c.next_event()
                except RequestError as exc:
                    send(Connection.error_reply(exc))
                    continue
                except ProtocolError as exc:
                    self.log("protocol_error", peer=peer[0], code=exc.code)
                    send(Connection.error_reply(exc))
                    return
                if ev is NEED_DATA:
                    wait = deadline - time.monotonic()
                    if wait <= 0:
                        what = ("no hello" if session is None else
                                "an unfinished frame" if c.buffered_bytes else "an idle connection")
                        send(ErrorReply(id=None, code=E.TIMEOUT, message=f"closed: {what} past its time limit"))
                        return
                    conn.settimeout(wait)
                    try:
                        data = conn.recv(65536)
                    except (socket.timeout, TimeoutError):
                        continue
                    c.receive_data(data)
                    if c.buffered_bytes:      # a frame has started: it must end within its deadline
                        deadline = min(deadline, time.monotonic() + FRAME_TIMEOUT_S)
                    continue
                if isinstance(ev, ConnectionClosed):
                    return
                if isinstance(ev, Hello):
                    session = self._factory()
                    session.push = send
                    send(HelloReply(protocol=PROTOCOL_VERSION, sensor=VEHICLE_SOCKET,
                                              server="tigerstripe-plant", model=session.model))
                else:
                    try:
                        reply = session.handle(ev)
                    except RequestError as exc:
                        reply = Connection.error_reply(exc)
                    except Exception as exc:   # a bug must not take the daemon down: report it, keep serving
                        self.log("internal_error", op=ev.op, error=f"{type(exc).__name__}: {exc}")
                        reply = ErrorReply(id=getattr(ev, "id", None), code=E.INTERNAL,
                                           message=f"{type(exc).__name__}: {exc}")
                    send(reply)
                deadline = time.monotonic() + self.idle_timeout_s
        except (OSError, LocalStateError) as exc:
            self.log("connection_error", peer=peer[0], error=str(exc))
        finally:
            if session is not None:
                session.close()
            conn.close()
            self._sessions.release()


def _encode(msg) -> bytes:
    from protocol.framing import encode_frame

    return encode_frame(msg.to_pairs())


def _send(conn: socket.socket, c: Connection, msg) -> None:
    conn.settimeout(SEND_TIMEOUT_S)
    for part in c.send_parts(msg):
        conn.sendall(part)


# ---------------------------------------------------------------------- the command
def main_plant(argv: list[str]) -> int:
    from ..embedded_server import EmbeddedServer, ServerAddress
    from ..land_cli import _seed, _target, _terminate_cleanly
    from .sensor_link import SensorLink

    p = argparse.ArgumentParser(prog="tigerstripe plant", description="Serve the vehicle socket: the truth side "
                                "of a landing, for any flight software (protocol/SPEC.md section 10).")
    p.add_argument("scene", help="scene TOML file")
    p.add_argument("--server", help="a running sensor server HOST:BASEPORT (default: start one for the scene)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (a non-loopback one needs --token-file)")
    p.add_argument("--port", type=int, default=0, help="port (default: a free one, printed on the ready line)")
    p.add_argument("--seed", type=_seed, help="the embedded sensor server's terrain seed (default: the scene's)")
    p.add_argument("--token-file", help="file holding the token every hello must carry (mode 0600)")
    p.add_argument("--max-clients", type=int, default=DEFAULT_MAX_CLIENTS, help="concurrent sessions (default 4)")
    p.add_argument("--realtime", action="store_true",
                   help="runs advance on the wall clock (hardware in the loop) unless a reset says otherwise")
    p.add_argument("--idle-timeout-s", type=float, default=DEFAULT_IDLE_TIMEOUT_S,
                   help="close a session idle this long (default 300)")
    p.add_argument("--target", type=_target, help="nominal target X,Y in the scene frame [m] instead of the scene's")
    p.add_argument("--server-token-file", help="file holding the --server's token (mode 0600)")
    p.add_argument("--truth-log", help="write each run's true state, one float64 row per tick "
                   "(gnc_client/truth/truth_log.py), to this file for the records; needs --max-clients 1")
    a = p.parse_args(argv)
    from protocol.tokens import read_token_file
    from scenes.schema import load_scene, replace_seed

    if not 0 <= a.port <= 65535:
        raise ValueError(f"--port must be in [0, 65535], got {a.port}")
    if a.truth_log and a.max_clients != 1:
        raise ValueError(f"--truth-log records one session's runs: it needs --max-clients 1, got {a.max_clients}")
    token = read_token_file(a.token_file) if a.token_file else None
    server_token = read_token_file(a.server_token_file) if a.server_token_file else None
    if a.host not in ("127.0.0.1", "localhost", "::1") and token is None:
        raise ValueError(f"--host {a.host}: a non-loopback address needs --token-file")
    scene = load_scene(a.scene)
    if a.seed is not None:
        scene = replace_seed(scene, a.seed)
    _terminate_cleanly()
    embedded = None
    if a.server:
        address = ServerAddress.from_base(a.server)
    else:
        embedded = EmbeddedServer(scene.source_path, seed=scene.seed)
        address = embedded.start()
    server = None
    from .truth_log import TruthLog

    truth_log = TruthLog(a.truth_log) if a.truth_log else None
    try:
        def session():
            return PlantSession(scene, lambda run_seed: SensorLink(address, token=server_token,
                                                                   client_name="tigerstripe-plant", run_seed=run_seed),
                                target_xy_m=a.target, realtime=a.realtime, truth_log=truth_log)

        server = PlantServer(session, host=a.host, port=a.port, token=token, max_clients=a.max_clients,
                             idle_timeout_s=a.idle_timeout_s)
        host, port = server.address
        print(f"ready vehicle={host}:{port}", flush=True)
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        if server is not None:
            server.stop()
        if truth_log is not None:
            truth_log.close()
        if embedded is not None:
            embedded.stop()
    return 0
