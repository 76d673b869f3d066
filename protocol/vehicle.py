"""Messages of the vehicle socket (SPEC.md section 11): flight software <-> the plant.

The same framing, hello, token and error rules as the sensor sockets; these ops instead:

    reset   {id, seed?}                                   -> reset {id, t_s, seed, handover, frames, ...}
    step    {id, thrust_N, duration_s, attitude_wxyz? | body_rate_rad_per_s?}
                                                          -> step {id, t_s, imu_*, star_tracker, frames, contact, ...}
    capture {id, sensor, gimbal_wxyz?}                    -> frame (as the sensor sockets' frame)
    prior_map {as on the camera socket}                   -> prior_map
    score   {id, estimate_position_m?, estimate_velocity_m_per_s?} -> score {id, success, ...}
    command {id, thrust_N, attitude_wxyz? | body_rate_rad_per_s?, t_s?} -> command {id, t_s, late}  (real time)
    (pushed, real time)                                   measurements {id: 0, as step}

Requests validate themselves (bad_field names the op, the field, the rule and the value);
the plant checks what needs its state (thrust bounds, whole ticks, a step before reset).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

from .messages import (Frame, Message, PriorMapReply, PriorMapRequest, _bad, _need, _set, check_bin,
                       check_float, check_int, check_quaternion, check_str, check_vec, check_wire_value)

VEHICLE_SOCKET = "vehicle"
CAPTURE_SENSORS = ("camera", "thermal", "lidar")
#: Largest run seed a reset may carry.
SEED_MAX = 2**63 - 1


def _optional_vec(op: str, name: str, v: Any, n: int):
    return None if v is None else check_vec(op, name, v, n)


def _check_actuator_command(msg) -> None:
    """id, thrust_N >= 0, and at most one of attitude_wxyz (unit) and body_rate_rad_per_s."""
    op = msg.op
    _set(msg, "id", check_int(op, "id", msg.id))
    _set(msg, "thrust_N", check_float(op, "thrust_N", msg.thrust_N))
    if msg.thrust_N < 0:
        raise _bad(op, "thrust_N", "must be >= 0", msg.thrust_N)
    if msg.attitude_wxyz is not None and msg.body_rate_rad_per_s is not None:
        raise _bad(op, "attitude_wxyz", "give attitude_wxyz or body_rate_rad_per_s, not both", "both")
    if msg.attitude_wxyz is not None:
        _set(msg, "attitude_wxyz", check_quaternion(op, "attitude_wxyz", msg.attitude_wxyz))
    _set(msg, "body_rate_rad_per_s", _optional_vec(op, "body_rate_rad_per_s", msg.body_rate_rad_per_s, 3))


# ---------------------------------------------------------------- requests
@dataclass(frozen=True)
class ResetRequest(Message):
    """Start a new run; ``seed`` absent: the scene's seed."""

    op: ClassVar[str] = "reset"
    id: int
    seed: int | None = None
    # true: the run advances on the wall clock and the plant pushes measurements (SPEC.md 11.8)
    realtime: bool | None = None

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))
        if self.seed is not None:
            _set(self, "seed", check_int(self.op, "seed", self.seed, 0, SEED_MAX))
        if self.realtime is not None and not isinstance(self.realtime, bool):
            raise _bad(self.op, "realtime", "must be true or false", self.realtime)


@dataclass(frozen=True)
class CommandRequest(Message):
    """Real time: the actuator command the plant applies from its next tick until the next command.

    ``t_s``: the simulation time the flight software meant it for; one behind the plant is late.
    """

    op: ClassVar[str] = "command"
    id: int
    thrust_N: float
    attitude_wxyz: tuple[float, float, float, float] | None = None
    body_rate_rad_per_s: tuple[float, float, float] | None = None
    t_s: float | None = None

    def __post_init__(self):
        _check_actuator_command(self)
        if self.t_s is not None:
            _set(self, "t_s", check_float(self.op, "t_s", self.t_s))


@dataclass(frozen=True)
class StepRequest(Message):
    """Hold an actuator command for ``duration_s`` (a whole number of the plant's ticks)."""

    op: ClassVar[str] = "step"
    id: int
    thrust_N: float
    duration_s: float
    attitude_wxyz: tuple[float, float, float, float] | None = None
    body_rate_rad_per_s: tuple[float, float, float] | None = None

    def __post_init__(self):
        _check_actuator_command(self)
        _set(self, "duration_s", check_float(self.op, "duration_s", self.duration_s, positive=True))


@dataclass(frozen=True)
class VehicleCaptureRequest(Message):
    """A frame now, at the true pose; ``gimbal_wxyz`` turns the sensor (R_body_sensor, optical frame)."""

    op: ClassVar[str] = "capture"
    id: int
    sensor: str
    gimbal_wxyz: tuple[float, float, float, float] | None = None

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))
        if self.sensor not in CAPTURE_SENSORS:
            raise _bad(self.op, "sensor", f"must be one of {', '.join(CAPTURE_SENSORS)}", self.sensor)
        if self.gimbal_wxyz is not None:
            _set(self, "gimbal_wxyz", check_quaternion(self.op, "gimbal_wxyz", self.gimbal_wxyz))


@dataclass(frozen=True)
class ScoreRequest(Message):
    """The truth verdict; the flight software may hand in its estimate to have its error scored."""

    op: ClassVar[str] = "score"
    id: int
    estimate_position_m: tuple[float, float, float] | None = None
    estimate_velocity_m_per_s: tuple[float, float, float] | None = None

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))
        _set(self, "estimate_position_m", _optional_vec(self.op, "estimate_position_m", self.estimate_position_m, 3))
        _set(self, "estimate_velocity_m_per_s",
             _optional_vec(self.op, "estimate_velocity_m_per_s", self.estimate_velocity_m_per_s, 3))


# ---------------------------------------------------------------- replies
@dataclass(frozen=True)
class ResetReply(Message):
    """t_s, seed, and in ``fields``: handover, nominal_target_m, frames (SPEC.md 11.3)."""

    op: ClassVar[str] = "reset"
    _extras_field: ClassVar[str | None] = "fields"
    id: int
    t_s: float
    seed: int
    fields: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))
        _set(self, "t_s", check_float(self.op, "t_s", self.t_s))
        _set(self, "seed", check_int(self.op, "seed", self.seed, 0, SEED_MAX))
        f = dict(self.fields)
        h = _need(self.op, f, "handover")
        if not isinstance(h, dict):
            raise _bad(self.op, "handover", "must be a map", type(h).__name__)
        for key, n in (("position_m", 3), ("velocity_m_per_s", 3)):
            check_vec(self.op, f"handover.{key}", _need(self.op, h, key), n)
        check_quaternion(self.op, "handover.attitude_wxyz", _need(self.op, h, "attitude_wxyz"))
        f["frames"] = _check_frames(self.op, _need(self.op, f, "frames"))
        _set(self, "fields", {k: check_wire_value(self.op, k, v) for k, v in f.items()})


@dataclass(frozen=True)
class StepReply(Message):
    """The measurements that fell due during the step (SPEC.md 11.4); arrays as float64 bins."""

    op: ClassVar[str] = "step"
    _extras_field: ClassVar[str | None] = "fields"
    id: int
    t_s: float
    imu_count: int
    imu_t_s: bytes
    imu_delta_v_body_m_per_s: bytes
    imu_delta_angle_body_rad: bytes
    star_tracker: list
    frames: list
    contact: bool
    done: bool
    fields: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        op = self.op
        _set(self, "id", check_int(op, "id", self.id))
        _set(self, "t_s", check_float(op, "t_s", self.t_s))
        n = check_int(op, "imu_count", self.imu_count, 0, 2**24)
        _set(self, "imu_count", n)
        for name, per in (("imu_t_s", 1), ("imu_delta_v_body_m_per_s", 3), ("imu_delta_angle_body_rad", 3)):
            buf = check_bin(op, name, getattr(self, name), "<f8")
            if len(buf) != 8 * per * n:
                raise _bad(op, name, f"must hold imu_count x {per} float64 = {n} x {per} ({8 * per * n} bytes)",
                           f"<{len(buf)} bytes>")
            _set(self, name, buf)
        if not isinstance(self.star_tracker, list):
            raise _bad(op, "star_tracker", "must be an array", type(self.star_tracker).__name__)
        for i, s in enumerate(self.star_tracker):
            if not isinstance(s, dict):
                raise _bad(op, f"star_tracker[{i}]", "must be a map", type(s).__name__)
            check_float(op, f"star_tracker[{i}].t_s", _need(op, s, "t_s"))
            q = s.get("attitude_wxyz")
            if q is not None:
                check_quaternion(op, f"star_tracker[{i}].attitude_wxyz", q)
        _set(self, "star_tracker", check_wire_value(op, "star_tracker", self.star_tracker))
        _set(self, "frames", _check_frames(op, self.frames))
        for name in ("contact", "done"):
            if not isinstance(getattr(self, name), bool):
                raise _bad(op, name, "must be true or false", getattr(self, name))
        _set(self, "fields", {k: check_wire_value(op, k, v) for k, v in self.fields.items()})


@dataclass(frozen=True)
class MeasurementsPush(StepReply):
    """Real time: what fell due in one tick, pushed by the plant unasked (id 0; SPEC.md 11.8)."""

    op: ClassVar[str] = "measurements"


@dataclass(frozen=True)
class CommandReply(Message):
    """Real time: the command is taken; ``t_s`` is the plant's time, ``late`` whether it came late."""

    op: ClassVar[str] = "command"
    id: int
    t_s: float
    late: bool

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))
        _set(self, "t_s", check_float(self.op, "t_s", self.t_s))
        if not isinstance(self.late, bool):
            raise _bad(self.op, "late", "must be true or false", self.late)


@dataclass(frozen=True)
class ScoreReply(Message):
    """The truth verdict: success and its reasons, distance to the nominal target, touchdown state."""

    op: ClassVar[str] = "score"
    _extras_field: ClassVar[str | None] = "fields"
    id: int
    success: bool
    landed: bool
    fields: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        _set(self, "id", check_int(self.op, "id", self.id))
        for name in ("success", "landed"):
            if not isinstance(getattr(self, name), bool):
                raise _bad(self.op, name, "must be true or false", getattr(self, name))
        _set(self, "fields", {k: check_wire_value(self.op, k, v) for k, v in self.fields.items()})


def _check_frames(op: str, frames: Any) -> list:
    """Each entry: a sensor frame map (as the sensor sockets send it, with its op dropped) or a
    dropout ``{sensor, t_s, dropout}``."""
    if not isinstance(frames, list):
        raise _bad(op, "frames", "must be an array", type(frames).__name__)
    out = []
    for i, f in enumerate(frames):
        if not isinstance(f, dict):
            raise _bad(op, f"frames[{i}]", "must be a map", type(f).__name__)
        if f.get("sensor") not in CAPTURE_SENSORS:
            raise _bad(op, f"frames[{i}].sensor", f"must be one of {', '.join(CAPTURE_SENSORS)}", f.get("sensor"))
        if "dropout" in f:
            check_str(op, f"frames[{i}].dropout", f["dropout"])
            check_float(op, f"frames[{i}].t_s", _need(op, f, "t_s"))
            out.append(check_wire_value(op, f"frames[{i}]", f))
            continue
        frame = frame_from_entry(f)                       # validates like a sensor socket's frame
        out.append({k: v for k, v in frame.to_pairs() if k != "op"})
    return out


def frame_entry(frame_message: Frame) -> dict:
    """A sensor frame message as an entry of a step or reset reply."""
    return {k: v for k, v in frame_message.to_pairs() if k != "op"}


def frame_from_entry(entry: dict) -> Frame:
    d = dict(entry)
    d.setdefault("id", 0)
    return Frame.from_wire(d)


#: op -> class, as the plant reads them.
VEHICLE_REQUESTS: dict[str, type[Message]] = {
    c.op: c for c in (ResetRequest, StepRequest, CommandRequest, VehicleCaptureRequest, PriorMapRequest, ScoreRequest)
}
#: op -> class, as the flight software reads them (frame and prior_map as on the sensor sockets).
VEHICLE_REPLIES: dict[str, type[Message]] = {
    c.op: c for c in (ResetReply, StepReply, CommandReply, MeasurementsPush, Frame, PriorMapReply, ScoreReply)
}
VEHICLE_REPLY_TO = {"reset": "reset", "step": "step", "command": "command", "capture": "frame",
                    "prior_map": "prior_map", "score": "score"}

__all__ = ["VEHICLE_SOCKET", "ResetRequest", "StepRequest", "CommandRequest", "VehicleCaptureRequest", "ScoreRequest",
           "ResetReply", "StepReply", "CommandReply", "MeasurementsPush", "ScoreReply", "VEHICLE_REQUESTS", "VEHICLE_REPLIES", "VEHICLE_REPLY_TO", "frame_entry",
           "frame_from_entry"]
