"""Sensor faults as they happen in flight, applied on the truth side between a sensor and the
flight software.

A scene's ``[sensors.<name>.fault]`` table (:mod:`scenes.schema`) names one fault per sensor and
the scene-time window ``[start_s, end_s)`` it acts in, or a height: with ``start_altitude_m`` it
acts from the first tick whose true height above the ground is at or below it (and with
``end_altitude_m`` it ends at the first tick at or below that), latched, so that a lander that
climbs again does not get its sensor back. The plant tells :meth:`SensorFaults.tick` its true
height each tick. The plant asks this module, for every frame or star-tracker answer that falls
due, what the flight software receives instead:

- ``fail``: nothing: a dropout entry "sensor failed: no output" (a rangefinder that never came
  on, as on the IM-1 lander in 2024).
- ``dropout``: each frame (answer) is lost with ``dropout_probability``: "dropout: frame lost".
- ``stuck``: the last good frame (attitude) before the onset, repeated under the new time tag and
  frame number. Not announced: a stuck output looks like an output.
- ``bias`` (Lidar): every range ``r`` reported as ``r + bias_m`` along its beam; (star tracker):
  a fixed rotation by ``bias_arcsec`` about the tracker's x axis. Not announced.
- ``blind`` (camera, thermal camera): a frame comes, but it shows nothing: ``saturated``
  (landing into the sun: every pixel at full scale) or ``black`` (a shadow the camera sees
  nothing in: read noise about zero).

Frames the plant does not deliver are still counted in the request sequence, so a fault on one
sensor never changes another sensor's noise. Every random draw comes from the generator the
plant passes in (``subsystem_rng(seed, "plant.faults.<sensor>")``). The onset and the end of a
fault are truth-side events for the run's records; the flight software is not told.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from protocol.messages import Frame as FrameMessage
from protocol.messages import array_to_bin
from scenes.frames import axis_angle_to_quat, quat_multiply, quat_normalize, quat_to_matrix

from ..client import Frame
from ..star_tracker import ARCSEC_RAD, R_body_tracker

FAILED_REASON = "sensor failed: no output"
DROPOUT_REASON = "dropout: frame lost"
#: Plant event kinds that are the run's truth record only: the vehicle socket does not send them.
TRUTH_EVENT_KINDS = ("fault", "fault_end")
#: Times are sums of ticks: 1.0 s may be 0.9999999999999999 s (the plant's due test uses the same).
TIME_TOLERANCE_S = 1e-9


def is_active(fault: Any, t_s: float) -> bool:
    """Whether ``fault`` (a scene fault table) acts at scene time ``t_s``: in ``[start_s, end_s)``,
    with the plant's 1 ns tolerance on times summed tick by tick."""
    return fault.mode != "none" and fault.start_s <= t_s + TIME_TOLERANCE_S and t_s + TIME_TOLERANCE_S < fault.end_s


def by_altitude(fault: Any) -> bool:
    """Whether ``fault`` starts or ends at a height (then :meth:`SensorFaults.tick` switches it)."""
    return fault.mode != "none" and (getattr(fault, "start_altitude_m", None) is not None
                                     or getattr(fault, "end_altitude_m", None) is not None)


def dropout_reason(fault: Any, rng: np.random.Generator) -> str | None:
    """The reason no frame comes (fail; dropout when the draw loses it), else None.

    A dropout fault draws one uniform per sample whether it loses it or not."""
    if fault.mode == "fail":
        return FAILED_REASON
    if fault.mode == "dropout" and rng.random() < fault.dropout_probability:
        return DROPOUT_REASON
    return None


def with_fields(frame: Frame, fields: dict) -> Frame:
    """``frame`` with its fields replaced (and its arrays decoded again from them)."""
    return Frame.from_message(FrameMessage(id=frame.id, t_s=frame.t_s, frame_index=frame.frame_index,
                                           sensor=frame.sensor, fields=dict(fields)))


def stuck_frame(fresh: Frame, held: Frame) -> Frame:
    """The held frame's content under the fresh frame's id, time tag and frame number."""
    return with_fields(fresh, held.fields)


def blind_frame(frame: Frame, level: str, rng: np.random.Generator, full_scale: float | None = None,
                read_noise_e: float = 0.0) -> Frame:
    """A camera or thermal frame that shows nothing.

    Camera (integer data): ``saturated`` is every pixel at ``full_scale`` (the ADC's top, 2^bits - 1);
    ``black`` is the read noise (``read_noise_e`` over the frame's ``gain_e_per_DN``) about zero,
    rounded and clipped to the ADC's range. Thermal (float radiance): ``saturated`` is every pixel at the frame's
    highest radiance (the plant knows no detector ceiling: the frame's top stands in for it);
    ``black`` is the frame's noise-equivalent radiance (``nedl_W_per_m2_sr``) about zero.
    """
    image = np.asarray(frame.image)
    dtype = image.dtype
    if level == "saturated":
        top = float(full_scale) if np.issubdtype(dtype, np.integer) else float(np.nanmax(image))
        out = np.full(image.shape, top)
    elif level == "black":
        if np.issubdtype(dtype, np.integer):
            sigma = float(read_noise_e) / max(float(frame.fields.get("gain_e_per_DN", 1.0)), 1e-12)
            out = np.clip(np.rint(rng.normal(size=image.shape) * sigma), 0.0, float(full_scale))
        else:
            out = rng.normal(size=image.shape) * float(frame.fields.get("nedl_W_per_m2_sr", 0.0))
    else:
        raise ValueError(f"blind level must be 'saturated' or 'black', got {level!r}")
    fields = dict(frame.fields)
    fields["data"] = array_to_bin(out.astype(dtype), dtype)
    return with_fields(frame, fields)


def biased_lidar_frame(frame: Frame, bias_m: float) -> Frame:
    """Every return ``r`` moved to ``r + bias_m`` along its beam; a return the bias takes to or
    below zero range is lost."""
    fields = dict(frame.fields)
    ranges = np.asarray(frame.ranges_m, dtype=np.float64).reshape(-1)
    points = np.asarray(frame.points_m, dtype=np.float64)
    valid = np.isfinite(ranges)
    r = ranges[valid]
    r_new = r + float(bias_m)
    keep = r_new > 0.0
    scale = np.divide(r_new, r, out=np.zeros_like(r), where=r > 0.0)
    new_points = points * scale[:, None]
    new_ranges = np.full(ranges.shape, np.nan)
    idx = np.flatnonzero(valid)
    new_ranges[idx[keep]] = r_new[keep]
    fields["ranges_m"] = array_to_bin(new_ranges.reshape(frame.ranges_m.shape), "<f4")
    fields["points_m"] = array_to_bin(new_points[keep], "<f4")
    fields["count"] = int(keep.sum())
    return with_fields(frame, fields)


def biased_attitude(attitude_wxyz, bias_arcsec: float, boresight_tilt_deg: float) -> np.ndarray:
    """``attitude_wxyz`` (scene <- body) turned by ``bias_arcsec`` about the tracker's x axis."""
    q = np.asarray(attitude_wxyz, dtype=float)
    axis_scene = quat_to_matrix(q) @ R_body_tracker(boresight_tilt_deg)[:, 0]
    return quat_normalize(quat_multiply(axis_angle_to_quat(axis_scene, float(bias_arcsec) * ARCSEC_RAD), q))


class SensorFaults:
    """The faults of one run: what each sensor's output becomes, and the onset and end events.

    ``sensors``: the scene's :class:`scenes.schema.Sensors`; ``rngs``: one generator per sensor
    with a fault (``subsystem_rng(seed, "plant.faults.<sensor>")``).
    """

    def __init__(self, sensors: Any, rngs: dict):
        self._faults = {n: getattr(sensors, n).fault for n in rngs if getattr(sensors, n).fault.mode != "none"}
        self._rng = rngs
        self._camera_full_scale = float(2 ** sensors.camera.bits - 1)
        self._camera_read_noise_e = float(sensors.camera.read_noise_e)
        self._tracker_tilt_deg = float(sensors.star_tracker.boresight_tilt_deg)
        self._held: dict[str, Any] = {}
        self._phase: dict[str, str] = {n: "before" for n in self._faults}
        self._events: list = []
        # the faults switched by height: their phase moves only in tick(), once per plant tick
        self._by_altitude = tuple(n for n, f in self._faults.items() if by_altitude(f))

    @property
    def any(self) -> bool:
        return bool(self._faults)

    @property
    def needs_altitude(self) -> bool:
        """Whether a fault starts or ends at a height: the plant then calls :meth:`tick` each tick."""
        return bool(self._by_altitude)

    def tick(self, t_s: float, altitude_m: float) -> None:
        """One plant tick at scene time ``t_s`` and true height ``altitude_m`` above the ground:
        the height-switched faults start (and end) here, each once. A start by height acts from
        the first tick at or below ``start_altitude_m``; a start by time as :func:`is_active` says;
        the end likewise by ``end_altitude_m`` or ``end_s``. A NaN height (off the map) switches nothing."""
        alt = float(altitude_m)
        for sensor in self._by_altitude:
            f = self._faults[sensor]
            phase = self._phase[sensor]
            if phase == "before":
                started = (alt <= f.start_altitude_m if f.start_altitude_m is not None
                           else f.start_s <= t_s + TIME_TOLERANCE_S)
                if not started:
                    continue
                self._phase[sensor] = phase = "on"
                self._events.append(self._event("fault", sensor, f, t_s, alt))
            if phase == "on":
                ended = (alt <= f.end_altitude_m if f.end_altitude_m is not None
                         else t_s + TIME_TOLERANCE_S >= f.end_s)
                if ended:
                    self._phase[sensor] = "over"
                    self._events.append(self._event("fault_end", sensor, f, t_s, alt))

    @staticmethod
    def _event(kind: str, sensor: str, f: Any, t_s: float, altitude_m: float) -> dict:
        """A height-switched fault's onset or end, with the true height it happened at."""
        ev = {"t_s": float(t_s), "kind": kind, "sensor": sensor, "mode": f.mode, "altitude_m": float(altitude_m)}
        if kind == "fault":
            ev.update({"start_altitude_m": f.start_altitude_m} if f.start_altitude_m is not None
                      else {"start_s": f.start_s})
            ev.update({"end_altitude_m": f.end_altitude_m} if f.end_altitude_m is not None else {"end_s": f.end_s})
        return ev

    def _active(self, sensor: str, t_s: float) -> Any:
        """The sensor's fault when it acts at ``t_s`` (None otherwise), logging its onset and end once."""
        fault = self._faults.get(sensor)
        if fault is None:
            return None
        if sensor in self._by_altitude:
            return fault if self._phase[sensor] == "on" else None
        on = is_active(fault, t_s)
        phase = self._phase[sensor]
        if on and phase == "before":
            self._phase[sensor] = "on"
            self._events.append({"t_s": float(t_s), "kind": "fault", "sensor": sensor, "mode": fault.mode,
                                 "start_s": fault.start_s, "end_s": fault.end_s})
        elif not on and phase == "on" and t_s + TIME_TOLERANCE_S >= fault.end_s:
            self._phase[sensor] = "over"
            self._events.append({"t_s": float(t_s), "kind": "fault_end", "sensor": sensor, "mode": fault.mode})
        return fault if on else None

    def drop(self, sensor: str, t_s: float) -> str | None:
        """Before a capture: the dropout reason when no frame comes at ``t_s``, else None."""
        fault = self._active(sensor, t_s)
        return None if fault is None else dropout_reason(fault, self._rng[sensor])

    def frame(self, sensor: str, frame: Frame, t_s: float) -> Frame:
        """After a capture: the frame the flight software receives in place of ``frame``."""
        fault = self._active(sensor, t_s)
        if fault is None:
            if self._phase.get(sensor) == "before":     # the last good frame, for a stuck fault
                self._held[sensor] = frame
            return frame
        if fault.mode == "stuck":
            held = self._held.setdefault(sensor, frame)
            return stuck_frame(frame, held)
        if fault.mode == "blind":
            if sensor == "camera":
                return blind_frame(frame, fault.blind_level, self._rng[sensor], self._camera_full_scale,
                                   self._camera_read_noise_e)
            return blind_frame(frame, fault.blind_level, self._rng[sensor])
        if fault.mode == "bias":
            return biased_lidar_frame(frame, fault.bias_m)
        return frame

    def star_sample(self, t_s: float, attitude_wxyz, reason: str) -> tuple:
        """A star-tracker answer ``(t_s, attitude_wxyz or None, reason)`` as the flight software receives it."""
        fault = self._active("star_tracker", t_s)
        if fault is None:
            if attitude_wxyz is not None and self._phase.get("star_tracker") == "before":
                self._held["star_tracker"] = attitude_wxyz
            return t_s, attitude_wxyz, reason
        if fault.mode == "stuck":
            if "star_tracker" not in self._held and attitude_wxyz is not None:
                self._held["star_tracker"] = attitude_wxyz
            held = self._held.get("star_tracker")
            return (t_s, attitude_wxyz, reason) if held is None else (t_s, np.array(held, copy=True), "")
        if fault.mode == "bias":
            if attitude_wxyz is None:
                return t_s, None, reason
            return t_s, biased_attitude(attitude_wxyz, fault.bias_arcsec, self._tracker_tilt_deg), reason
        why = dropout_reason(fault, self._rng["star_tracker"])
        return (t_s, None, why) if why is not None else (t_s, attitude_wxyz, reason)

    def take_events(self) -> list:
        """The onset and end events since the last call."""
        out, self._events = self._events, []
        return out


def fault_rngs(sensors: Any, seed: int, names, make_rng) -> dict:
    """One generator per sensor whose fault mode is not none: ``make_rng(seed, "plant.faults.<name>")``."""
    return {n: make_rng(seed, f"plant.faults.{n}") for n in names if getattr(sensors, n).fault.mode != "none"}

