"""The flight software's side of the vehicle socket (SPEC.md section 10), and its in-process twin.

:class:`VehicleClient` talks to ``tigerstripe plant`` over TCP; :class:`InProcessVehicle` hands the
same request messages to a :class:`gnc_client.truth.plant_server.PlantSession` in this process.
Both decode the same reply messages with the same functions, so they give the flight software
identical measurements. Neither exposes the truth.
"""
from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field

import numpy as np

from protocol import errors as E
from protocol.errors import ProtocolError, RemoteError, RequestError
from protocol.messages import ErrorReply, PriorMapRequest
from protocol.vehicle import (VEHICLE_SOCKET, CommandRequest, MeasurementsPush, ResetRequest, ScoreRequest,
                              StepRequest, VehicleCaptureRequest, frame_from_entry)

from .client import Frame, PriorMap, _Client


@dataclass
class Measurements:
    """What fell due during one step (or at reset), decoded.

    ``imu_*``: (N,), (N, 3), (N, 3) float64 increments over each IMU period ending at ``imu_t_s``.
    ``star_tracker``: dicts ``{t_s, attitude_wxyz (np array or None), reason}``. ``frames``:
    :class:`gnc_client.client.Frame` objects; ``dropouts``: dicts ``{sensor, t_s, dropout}``.
    """

    t_s: float
    imu_t_s: np.ndarray
    imu_delta_v_body_m_per_s: np.ndarray
    imu_delta_angle_body_rad: np.ndarray
    star_tracker: list = field(default_factory=list)
    frames: list = field(default_factory=list)
    dropouts: list = field(default_factory=list)
    contact: bool = False
    landed: bool = False
    done: bool = False
    failure_reason: str | None = None
    events: list = field(default_factory=list)


def _split_frames(entries: list) -> tuple[list, list]:
    frames, dropouts = [], []
    for e in entries:
        if "dropout" in e:
            dropouts.append(dict(e))
        else:
            frames.append(Frame.from_message(frame_from_entry(e)))
    return frames, dropouts


def decode_reset(reply) -> dict:
    f = reply.fields
    h = f["handover"]
    frames, dropouts = _split_frames(f["frames"])
    return {"t_s": reply.t_s, "seed": reply.seed, "frames": frames, "dropouts": dropouts,
            "nominal_target_m": np.asarray(f["nominal_target_m"], dtype=float),
            "handover": {"position_m": np.asarray(h["position_m"], float),
                         "velocity_m_per_s": np.asarray(h["velocity_m_per_s"], float),
                         "attitude_wxyz": np.asarray(h["attitude_wxyz"], float),
                         "position_sigma_m": float(h["position_sigma_m"]),
                         "velocity_sigma_m_per_s": float(h["velocity_sigma_m_per_s"]),
                         "attitude_sigma_rad": float(h["attitude_sigma_rad"])}}


def decode_step(reply) -> Measurements:
    n = reply.imu_count
    frames, dropouts = _split_frames(reply.frames)
    stars = [{"t_s": float(s["t_s"]),
              "attitude_wxyz": None if s.get("attitude_wxyz") is None else np.asarray(s["attitude_wxyz"], float),
              "reason": s.get("reason", "")} for s in reply.star_tracker]
    return Measurements(
        t_s=reply.t_s, imu_t_s=np.frombuffer(reply.imu_t_s, "<f8").reshape(n),
        imu_delta_v_body_m_per_s=np.frombuffer(reply.imu_delta_v_body_m_per_s, "<f8").reshape(n, 3),
        imu_delta_angle_body_rad=np.frombuffer(reply.imu_delta_angle_body_rad, "<f8").reshape(n, 3),
        star_tracker=stars, frames=frames, dropouts=dropouts, contact=reply.contact,
        landed=bool(reply.fields.get("landed", False)), done=reply.done,
        failure_reason=reply.fields.get("failure_reason"), events=list(reply.fields.get("events", [])))


def decode_score(reply) -> dict:
    return {"success": reply.success, "landed": reply.landed, **reply.fields}


class _VehicleApi:
    """reset / step / capture / prior_map / score over ``self.request(msg)``."""

    _next_id = 0

    def _id(self) -> int:
        self._next_id += 1
        return self._next_id

    def reset(self, seed: int | None = None, realtime: bool = False) -> dict:
        """A new run; ``realtime``: the plant then advances on the wall clock (socket only), takes
        :meth:`command` and pushes what falls due (:meth:`measurements`)."""
        return decode_reset(self.request(ResetRequest(id=self._id(), seed=seed, realtime=realtime or None)))

    def command(self, thrust_N: float, attitude_wxyz=None, body_rate_rad_per_s=None, t_s: float | None = None) -> dict:
        """Real time: the command the plant applies from its next tick; ``t_s`` the time it is meant for."""
        reply = self.request(CommandRequest(
            id=self._id(), thrust_N=float(thrust_N),
            attitude_wxyz=None if attitude_wxyz is None else tuple(float(x) for x in attitude_wxyz),
            body_rate_rad_per_s=None if body_rate_rad_per_s is None else tuple(float(x) for x in body_rate_rad_per_s),
            t_s=None if t_s is None else float(t_s)))
        return {"t_s": reply.t_s, "late": reply.late}

    def step(self, thrust_N: float, duration_s: float, attitude_wxyz=None, body_rate_rad_per_s=None) -> Measurements:
        return decode_step(self.request(StepRequest(
            id=self._id(), thrust_N=float(thrust_N), duration_s=float(duration_s),
            attitude_wxyz=None if attitude_wxyz is None else tuple(float(x) for x in attitude_wxyz),
            body_rate_rad_per_s=None if body_rate_rad_per_s is None else tuple(float(x) for x in body_rate_rad_per_s))))

    def capture(self, sensor: str, gimbal_wxyz=None) -> Frame:
        reply = self.request(VehicleCaptureRequest(id=self._id(), sensor=sensor, gimbal_wxyz=None if gimbal_wxyz is None
                                                   else tuple(float(x) for x in gimbal_wxyz)))
        return Frame.from_message(reply)

    def prior_map(self, centre_m, extent_m: float, spacing_m: float, sun_azimuth_deg: float,
                  sun_elevation_deg: float) -> PriorMap:
        reply = self.request(PriorMapRequest(id=self._id(), centre_m=tuple(centre_m), extent_m=extent_m,
                                             spacing_m=spacing_m, sun_azimuth_deg=sun_azimuth_deg,
                                             sun_elevation_deg=sun_elevation_deg))
        return PriorMap.from_message(reply)

    def score(self, estimate_position_m=None, estimate_velocity_m_per_s=None) -> dict:
        return decode_score(self.request(ScoreRequest(
            id=self._id(),
            estimate_position_m=None if estimate_position_m is None else tuple(map(float, estimate_position_m)),
            estimate_velocity_m_per_s=(None if estimate_velocity_m_per_s is None
                                       else tuple(map(float, estimate_velocity_m_per_s))))))


class VehicleClient(_VehicleApi, _Client):
    """A blocking client of the vehicle socket: ``VehicleClient.connect(host, port, name, token=...)``.

    In a real-time run the plant's pushed measurements arriving between a request and its reply
    are kept, in order, for :meth:`measurements` (at most ``PUSH_QUEUE_MAX``; older ones are
    dropped and counted in ``pushes_dropped``).
    """

    _socket_kind = VEHICLE_SOCKET
    PUSH_QUEUE_MAX = 10_000

    def _check_sensor(self, sensor: str) -> None:
        if sensor != VEHICLE_SOCKET:
            raise ValueError(f"{self.where} serves {sensor!r}, not the vehicle socket")

    def _pushes(self) -> collections.deque:
        if not hasattr(self, "_push_queue"):
            self._push_queue = collections.deque()
            self.pushes_dropped = 0
        return self._push_queue

    def _keep(self, msg) -> None:
        q = self._pushes()
        if len(q) >= self.PUSH_QUEUE_MAX:
            q.popleft()
            self.pushes_dropped += 1
        q.append(msg)

    def request(self, msg):
        if self.hello is None:          # the hello itself: no pushes yet
            return super().request(msg)
        self.send(msg)
        while True:
            reply = self.receive()
            if isinstance(reply, MeasurementsPush):
                self._keep(reply)
                continue
            if isinstance(reply, ErrorReply):
                if reply.code in E.FATAL_CODES:
                    self.close()
                raise RemoteError(reply.code, reply.message, reply.id)
            if reply.id != msg.id:
                self.close()
                raise ProtocolError(E.BAD_STATE, f"{self.where} answered request {msg.id} with id {reply.id}")
            return reply

    def measurements(self, timeout_s: float | None = None) -> Measurements:
        """Real time: the next pushed tick of measurements (waits up to ``timeout_s``)."""
        q = self._pushes()
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while not q:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"{self.where}: no measurements within {timeout_s} s")
            msg = self.receive(timeout_s=remaining)
            if isinstance(msg, MeasurementsPush):
                q.append(msg)
            elif isinstance(msg, ErrorReply):
                raise RemoteError(msg.code, msg.message, msg.id)
            else:
                raise ProtocolError(E.BAD_STATE, f"{self.where} sent {msg.op} with no request outstanding")
        return decode_step(q.popleft())


class InProcessVehicle(_VehicleApi):
    """The vehicle socket without the socket: requests go straight to a plant session.

    ``model`` is what the socket's hello reply carries.
    """

    def __init__(self, session):
        self._session = session
        self.model = session.model

    def request(self, msg):
        try:
            return self._session.handle(msg)
        except RequestError as exc:     # what a socket client would read as an error reply
            raise RemoteError(exc.code, exc.message, exc.request_id) from None

    def close(self) -> None:
        self._session.close()
