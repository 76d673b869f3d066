"""The plant: the real vehicle of one run, stepped by actuator commands.

It owns what a GN&C engineer least wants to write and a simulator exists to own: the true
dynamics (:mod:`gnc_client.dynamics`), the engine and its throttle lag, the IMU, the star
tracker, the vehicle's dispersions (:mod:`.vehicle`), the camera, thermal and Lidar frames taken
at the true sensor poses (from the sensor server), ground contact and the truth verdict
(:mod:`.score`). Flight software talks to it with :class:`ActuatorCommand` and reads
:class:`StepResult` measurements; it never sees the truth state.

One plant tick is the scene's ``[simulation] dt_s``. ``step(command, duration_s)`` holds the
command for a whole number of ticks. Within each tick, in this order: the dynamics step, the IMU
samples of the tick (each the mean over its own period), the star tracker when due, then the
frames that fall due at the tick's end. The touchdown (true height above the ground <= 0) ends the
step early and the run.

Sensor faults (the scene's ``[sensors.<name>.fault]``, :mod:`.faults`) act between the sensors
and the flight software: a frame lost, repeated, biased or blinded, from a scene time or from the
first tick at or below a true height. Their onsets are plant events (kind "fault") for the run's
records.

The attitude control system is the plant's: the command gives a target attitude (or a body
rate), and the ACS slews the true attitude to it within the vehicle's rate and acceleration
limits, as the in-process loop's ACS does for a thrust direction.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from scenes.schema import FAULT_SENSORS, Scene
from scenes.seeding import subsystem_rng

from ..client import RemoteError
from ..dynamics import (DynamicsParams, GravityModel, TruthState, attitude_rate_toward_rad_per_s, handover_estimate,
                        body_rate_command_limited_rad_per_s, gravitational_acceleration_m_per_s2,
                        mean_thrust_over_step_N, rk4_step, sensor_motion)
from ..dynamics import T_scene_sensor as truth_T_scene_sensor
from ..imu import Imu, ImuParams
from ..star_tracker import StarTracker, StarTrackerParams
from .faults import SensorFaults, fault_rngs
from .score import touchdown_truth, verdict
from .sensor_link import CAPTURE_SENSORS
from .truth_log import truth_row
from .vehicle import draw_vehicle, nominal_vehicle

#: Longest step one command may ask for: bounds the reply (IMU samples and frames) of one step.
MAX_STEP_S = 10.0


class PlantError(ValueError):
    """A command the plant refuses; ``code`` is the protocol's error code (bad_field, bad_state)."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True)
class ActuatorCommand:
    """What the flight software commands for the next step.

    ``thrust_N``: effective (axial) thrust along the thrust axis, in [0, thrust_max_N]; 0 shuts the
    engine, and a lit engine runs at no less than thrust_min_N. ``attitude_wxyz``: the target
    attitude q_scene_body the ACS slews to; or ``body_rate_rad_per_s``: a body rate (relative to
    the scene frame, body axes); neither: hold the present attitude.
    """

    thrust_N: float
    attitude_wxyz: tuple | None = None
    body_rate_rad_per_s: tuple | None = None

    def checked(self, thrust_max_N: float) -> "ActuatorCommand":
        t = self.thrust_N
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(float(t)):
            raise PlantError("bad_field", f"step.thrust_N: must be a finite number, got {t!r}")
        if not 0.0 <= float(t) <= thrust_max_N:
            raise PlantError("bad_field", f"step.thrust_N: must be in [0, {thrust_max_N:g}] N (the engine's "
                                          f"maximum), got {t!r}")
        if self.attitude_wxyz is not None and self.body_rate_rad_per_s is not None:
            raise PlantError("bad_field", "step: give attitude_wxyz or body_rate_rad_per_s, not both")
        q = None
        if self.attitude_wxyz is not None:
            q = _finite_vector("step.attitude_wxyz", self.attitude_wxyz, 4)
            n = float(np.linalg.norm(q))
            if abs(n - 1.0) > 1e-6:
                raise PlantError("bad_field", f"step.attitude_wxyz: must be a unit quaternion (|q| = 1 within 1e-6), "
                                              f"got |q| = {n!r}")
            q = tuple(q / n)
        w = None
        if self.body_rate_rad_per_s is not None:
            w = tuple(_finite_vector("step.body_rate_rad_per_s", self.body_rate_rad_per_s, 3))
        return ActuatorCommand(float(t), q, w)


def _finite_vector(name: str, value: Any, n: int) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise PlantError("bad_field", f"{name}: must be {n} numbers, got {value!r}") from None
    if a.shape != (n,) or not np.all(np.isfinite(a)):
        raise PlantError("bad_field", f"{name}: must be {n} finite numbers, got {value!r}")
    return a


@dataclass
class StepResult:
    """The measurements that fell due during a step, and the contact state at its end.

    ``imu_t_s`` (N), ``imu_delta_v_body_m_per_s`` (N, 3) and ``imu_delta_angle_body_rad`` (N, 3):
    the IMU's increments over each sample period ending at ``imu_t_s`` (specific force and inertial
    rate times the period). ``star_tracker``: ``(t_s, attitude_wxyz or None, reason)``. ``frames``:
    ``(sensor, frame, None, t_s)`` with the sensor server's frame (:class:`gnc_client.client.Frame`),
    or ``(sensor, None, reason, t_s)`` for a dropout.
    """

    t_s: float
    imu_t_s: np.ndarray
    imu_delta_v_body_m_per_s: np.ndarray
    imu_delta_angle_body_rad: np.ndarray
    star_tracker: list = field(default_factory=list)
    frames: list = field(default_factory=list)
    contact: bool = False
    landed: bool = False
    events: list = field(default_factory=list)


class Plant:
    """One vehicle on one scene, reset with a run seed, stepped by actuator commands.

    ``link`` is a :class:`gnc_client.truth.sensor_link.SensorLink` to the sensor server (frames, truth heights
    and the hazard truth for contact and scoring).
    """

    def __init__(self, scene: Scene, link, target_xy_m=None, truth_log=None):
        self.scene = scene
        self.link = link
        # the run's records (gnc_client.truth.truth_log.TruthLog): one row per tick; None keeps none
        self.truth_log = truth_log
        self.block_wall_s: dict[str, float] = {}     # wall time per block (truth, imu, sensor.*)
        self.meta = link.truth.scene()
        s = scene
        self.nominal_target_m = np.asarray(self.meta["target_m"], dtype=float)
        if target_xy_m is not None:
            xy = np.asarray(target_xy_m, dtype=float).reshape(2)
            z = float(link.truth.heights(xy[None, :])[0])
            if not math.isfinite(z):
                raise PlantError("bad_field", f"target {xy.tolist()} is off the map")
            self.nominal_target_m = np.array([xy[0], xy[1], z])
        approach = self.nominal_target_m[:2] - np.asarray(s.initial_state.position_m[:2], float)
        self.heading_scene = ((approach[0], approach[1], 0.0) if np.linalg.norm(approach) > 1.0
                              else (1.0, 0.0, 0.0))
        self.nominal_vehicle = nominal_vehicle(s.lander, self.heading_scene)
        self.gravity = GravityModel.from_site(s.site_frame)
        self.dt_s = float(s.simulation.dt_s)
        self.sun_direction_scene = np.asarray(self.meta["sun_direction_scene"], dtype=float)
        from scenes.frames import T_body_sensor
        self.T_body_sensor = {n: T_body_sensor(getattr(s.sensors, n).mount.position_m,
                                               getattr(s.sensors, n).mount.boresight_tilt_deg,
                                               getattr(s.sensors, n).mount.roll_deg) for n in CAPTURE_SENSORS}
        self.seed: int | None = None
        self._truth: TruthState | None = None
        self.done = False

    # ------------------------------------------------------------------ life cycle
    def reset(self, seed: int | None = None) -> dict:
        """A new run: the real vehicle drawn, the truth at the approach gate, the first frames.

        Returns the handover (what the lander knows at the gate): time, the initial navigation
        estimate with its sigmas, and the frames at the gate.
        """
        s = self.scene
        self.seed = int(s.seed if seed is None else seed)
        if not 0 <= self.seed < 2**63:
            raise PlantError("bad_field", f"reset.seed: must be in [0, 2^63), got {seed!r}")
        draw = draw_vehicle(self.nominal_vehicle, s.lander.dispersion, subsystem_rng(self.seed, "plant.vehicle"),
                            CAPTURE_SENSORS)
        self.vehicle = draw.vehicle
        self.mount_rotation = {n: R for n, R in draw.mount_rotation.items() if not np.array_equal(R, np.eye(3))}
        self.params = DynamicsParams(self.vehicle, self.gravity)
        rng = subsystem_rng(self.seed, "loop.dispersion")
        ini = s.initial_state
        p0 = np.asarray(ini.position_m) + rng.normal(size=3) * np.asarray(ini.position_sigma_m)
        v0 = np.asarray(ini.velocity_m_per_s) + rng.normal(size=3) * np.asarray(ini.velocity_sigma_m_per_s)
        g = float(np.linalg.norm(gravitational_acceleration_m_per_s2(p0, self.gravity)))
        hover_N = self.vehicle.wet_mass_kg * g
        self._truth = TruthState.upright(ini.t_s, p0, v0, self.vehicle.wet_mass_kg,
                                         thrust_N=min(max(hover_N, self.vehicle.thrust_min_N), self.vehicle.thrust_max_N),
                                         heading_scene=self.vehicle.heading_scene)
        self.imu = Imu(ImuParams.from_scene(s.sensors.imu), self.vehicle, self.gravity, subsystem_rng(self.seed, "imu"))
        self.star_tracker = (StarTracker(StarTrackerParams.from_scene(s.sensors.star_tracker),
                                         subsystem_rng(self.seed, "star_tracker"))
                             if s.sensors.star_tracker.enabled else None)
        self.faults = SensorFaults(s.sensors, fault_rngs(s.sensors, self.seed, FAULT_SENSORS, subsystem_rng))
        self.request_id = 0
        self.next_capture_t_s = {n: (ini.t_s if getattr(s.sensors, n).enabled else math.inf) for n in CAPTURE_SENSORS}
        self.done = False
        self.landed = False
        self.failure_reason: str | None = None
        self._fuel_out = False
        self._alt = (None, math.nan)
        if self.truth_log is not None:
            self.truth_log.start()
            self.truth_log.append(truth_row(self._truth, self.true_altitude_m()))
        if self.faults.needs_altitude:      # a fault by height may act from the gate on
            self.faults.tick(self._truth.t_s, self.true_altitude_m())
        handover = handover_estimate(self._truth, s.initial_state, subsystem_rng(self.seed, "navigation.init"))
        frames = self._frames_due(force=True)
        return {"t_s": self._truth.t_s, "seed": self.seed, "handover": handover, "frames": frames,
                "nominal_target_m": self.nominal_target_m.copy(), "heading_scene": np.asarray(self.heading_scene)}

    def _require_running(self, what: str) -> None:
        if self._truth is None:
            raise PlantError("bad_state", f"{what} before reset: reset the plant with a seed first")
        if self.done:
            raise PlantError("bad_state", f"{what} after the run ended ({self.failure_reason or 'landed'}): "
                                          "score it or reset")

    # ------------------------------------------------------------------ stepping
    def step(self, command: ActuatorCommand, duration_s: float) -> StepResult:
        """Hold ``command`` for ``duration_s`` (a whole number of ticks, at most MAX_STEP_S)."""
        self._require_running("step")
        cmd = command.checked(self.nominal_vehicle.thrust_max_N)
        ticks = self._ticks(duration_s)
        n_imu = max(1, int(round(self.dt_s * self.imu.params.rate_hz)))
        period = self.dt_s / n_imu
        t_imu, dv, dth, stars, frames, events = [], [], [], [], [], []
        for _ in range(ticks):
            before = self._truth
            thrust_scene_N, omega = self._actuation(before, cmd)
            on = cmd.thrust_N > 0.0
            t0 = time.perf_counter()
            self._truth = rk4_step(before, thrust_scene_N, self.dt_s, self.params, engine_on=on,
                                   body_rate_rad_per_s=omega)
            t1 = time.perf_counter()
            if on and before.mass_kg <= self.vehicle.dry_mass_kg and not self._fuel_out:
                self._fuel_out = True
                events.append({"t_s": self._truth.t_s, "kind": "engine", "reason": "fuel exhausted: the engine is out"})
            thrust_N = mean_thrust_over_step_N(before, thrust_scene_N, self.dt_s, self.vehicle, n_imu, on)
            for k in range(n_imu):
                sample = self.imu.sample(dataclasses.replace(self._truth, thrust_N=float(thrust_N[k])))
                t_imu.append(self._truth.t_s - (n_imu - 1 - k) * period)
                dv.append(np.asarray(sample.specific_force_m_per_s2, dtype=float) * period)
                dth.append(np.asarray(sample.angular_rate_rad_per_s, dtype=float) * period)
            self._add_wall("truth", t1 - t0)
            self._add_wall("imu", time.perf_counter() - t1)
            t = self._truth.t_s
            if self.faults.needs_altitude:  # faults by height switch at the tick's true height
                self.faults.tick(t, self.true_altitude_m())
            if self.star_tracker is not None and self.star_tracker.due(t):
                st = self.star_tracker.sample(t, self._truth.attitude_wxyz, self.sun_direction_scene)
                stars.append(self.faults.star_sample(st.t_s, st.attitude_wxyz, st.reason))
            frames += self._frames_due()
            events += self.faults.take_events()     # fault onsets and ends (a reset's come with the first step)
            ended = self._contact_or_end()
            if self.truth_log is not None:
                self.truth_log.append(truth_row(self._truth, self.true_altitude_m()))
            if ended:
                break
        return StepResult(t_s=self._truth.t_s, imu_t_s=np.asarray(t_imu, dtype=float),
                          imu_delta_v_body_m_per_s=np.asarray(dv, dtype=float).reshape(-1, 3),
                          imu_delta_angle_body_rad=np.asarray(dth, dtype=float).reshape(-1, 3),
                          star_tracker=stars, frames=frames, contact=self.landed, landed=self.landed, events=events)

    def _add_wall(self, block: str, seconds: float) -> None:
        self.block_wall_s[block] = self.block_wall_s.get(block, 0.0) + seconds

    def _ticks(self, duration_s: float) -> int:
        if isinstance(duration_s, bool) or not isinstance(duration_s, (int, float)) or not math.isfinite(duration_s):
            raise PlantError("bad_field", f"step.duration_s: must be a finite number, got {duration_s!r}")
        if not 0.0 < duration_s <= MAX_STEP_S:
            raise PlantError("bad_field", f"step.duration_s: must be in (0, {MAX_STEP_S:g}] s, got {duration_s!r}")
        n = duration_s / self.dt_s
        ticks = int(round(n))
        if ticks < 1 or abs(n - ticks) > 1e-6:
            raise PlantError("bad_field", f"step.duration_s: must be a whole number of {self.dt_s:g} s ticks "
                                          f"([simulation] dt_s), got {duration_s!r}")
        return ticks

    def _actuation(self, state: TruthState, cmd: ActuatorCommand):
        """(thrust vector along the present true thrust axis, the body rate the ACS holds)."""
        from ..attitude import quat_rotate

        axis = np.asarray(quat_rotate(state.attitude_wxyz, self.vehicle.thrust_axis_body), dtype=float)
        if cmd.body_rate_rad_per_s is not None:
            omega = body_rate_command_limited_rad_per_s(state.angular_velocity_rad_per_s, cmd.body_rate_rad_per_s,
                                                        self.vehicle, self.dt_s)
        else:
            omega = attitude_rate_toward_rad_per_s(state.attitude_wxyz, state.angular_velocity_rad_per_s,
                                                   cmd.attitude_wxyz, self.vehicle, self.dt_s)
        return cmd.thrust_N * axis, omega

    def _contact_or_end(self) -> bool:
        alt = self.true_altitude_m()
        s = self.scene
        if not math.isfinite(alt):
            self.done, self.failure_reason = True, "left the map"
        elif alt <= 0.0:
            self.done = self.landed = True
        elif self._truth.t_s - s.initial_state.t_s >= s.simulation.max_time_s:
            self.done, self.failure_reason = True, "timeout: no touchdown within simulation.max_time_s"
        return self.done

    def true_altitude_m(self) -> float:
        """Height above the true ground (contact and scoring), once per tick."""
        t = self._truth
        if self._alt[0] == t.t_s:
            return self._alt[1]
        z = float(self.link.truth.heights(np.array([[t.position_m[0], t.position_m[1]]]))[0])
        alt = float(t.position_m[2] - z) if math.isfinite(z) else math.nan
        self._alt = (t.t_s, alt)
        return alt

    # ------------------------------------------------------------------ sensors
    def _true_T_scene_sensor(self, name: str, T_body_sensor_nominal: np.ndarray) -> np.ndarray:
        R_err = self.mount_rotation.get(name)
        T = np.array(T_body_sensor_nominal, dtype=float)
        if R_err is not None:
            T[:3, :3] = R_err @ T[:3, :3]
        return truth_T_scene_sensor(self._truth, T)

    def _take(self, name: str, T_body_sensor_nominal: np.ndarray, scanning_motion: bool):
        self.request_id += 1
        T = self._true_T_scene_sensor(name, T_body_sensor_nominal)
        motion = sensor_motion(self._truth, T_body_sensor_nominal) if scanning_motion else {}
        return self.link.capture(name, self.request_id, self._truth.t_s, T, **motion)

    def _frames_due(self, force: bool = False) -> list:
        out = []
        t = self._truth.t_s
        for name in CAPTURE_SENSORS:
            sensor = getattr(self.scene.sensors, name)
            if not sensor.enabled or (not force and t + 1e-9 < self.next_capture_t_s[name]):
                continue
            self.next_capture_t_s[name] = t + 1.0 / sensor.rate_hz
            scanning = name == "lidar" and sensor.mode == "scan"
            lost = self.faults.drop(name, t)
            if lost is not None:
                self.request_id += 1        # counted, so that no other sensor's noise moves
                out.append((name, None, lost, t))
                continue
            t0 = time.perf_counter()
            try:
                out.append((name, self.faults.frame(name, self._take(name, self.T_body_sensor[name], scanning), t),
                            None, t))
                self._add_wall(f"sensor.{name}", time.perf_counter() - t0)
            except RemoteError as exc:
                out.append((name, None, f"server error {exc.code}: {exc.message}", t))
        return out

    def capture(self, sensor: str, gimbal_wxyz=None):
        """A frame now, at the true pose, from the sensor's mount turned to ``gimbal_wxyz``
        (R_body_sensor as a quaternion, OpenCV optical frame; None: as mounted)."""
        self._require_running("capture")
        if sensor not in CAPTURE_SENSORS:
            raise PlantError("bad_field", f"capture.sensor: must be one of {', '.join(CAPTURE_SENSORS)}, got {sensor!r}")
        if not getattr(self.scene.sensors, sensor).enabled:
            raise PlantError("bad_field", f"capture.sensor: {sensor} is disabled in the scene")
        T = np.array(self.T_body_sensor[sensor], dtype=float)
        if gimbal_wxyz is not None:
            from scenes.frames import quat_to_matrix

            q = _finite_vector("capture.gimbal_wxyz", gimbal_wxyz, 4)
            if abs(float(np.linalg.norm(q)) - 1.0) > 1e-6:
                raise PlantError("bad_field", f"capture.gimbal_wxyz: must be a unit quaternion, got {gimbal_wxyz!r}")
            T[:3, :3] = quat_to_matrix(q)
        lost = self.faults.drop(sensor, self._truth.t_s)
        if lost is not None:
            self.request_id += 1
            raise PlantError("internal", f"capture: no {sensor} frame: {lost}")
        try:
            return self.faults.frame(sensor, self._take(sensor, T, False), self._truth.t_s)
        except RemoteError as exc:
            raise PlantError("internal", f"the sensor server refused the {sensor} capture: {exc.code}: {exc.message}")

    def prior_map(self, centre_m, extent_m: float, spacing_m: float, sun_azimuth_deg: float,
                  sun_elevation_deg: float):
        """The orbital reconnaissance products, passed through from the sensor server."""
        try:
            return self.link.clients["camera"].prior_map(0, list(centre_m), extent_m, spacing_m, sun_azimuth_deg,
                                                         sun_elevation_deg, timeout_s=300.0)
        except RemoteError as exc:
            raise PlantError(exc.code if exc.code in ("bad_field",) else "internal", exc.message) from None

    # ------------------------------------------------------------------ scoring
    def score(self, estimate_position_m=None, estimate_velocity_m_per_s=None) -> dict:
        """The truth verdict of the run so far (the touchdown when it has landed)."""
        if self._truth is None:
            raise PlantError("bad_state", "score before reset: reset the plant with a seed first")
        t = self._truth
        s = self.scene
        v = t.velocity_m_per_s
        out = {"landed": bool(self.landed), "done": bool(self.done), "t_s": t.t_s,
               "distance_to_nominal_m": float(np.hypot(*(t.position_m[:2] - self.nominal_target_m[:2]))),
               "touchdown_vertical_speed_m_per_s": float(-v[2]),
               "touchdown_horizontal_speed_m_per_s": float(np.hypot(v[0], v[1])),
               "fuel_used_kg": float(self.vehicle.wet_mass_kg - t.mass_kg),
               "touchdown_slope_deg": None, "touchdown_on_hazard": None,
               "failure_reason": self.failure_reason}
        if self.landed:
            td = touchdown_truth(self.link.truth, t.position_m, s.lander.footprint_radius_m)
            if td is not None:
                out["touchdown_slope_deg"] = math.degrees(td["slope_rad"])
                out["touchdown_on_hazard"] = td["on_hazard"]
        if estimate_position_m is not None:
            p = _finite_vector("score.estimate_position_m", estimate_position_m, 3)
            out["nav_position_error_m"] = float(np.linalg.norm(p - t.position_m))
        if estimate_velocity_m_per_s is not None:
            w = _finite_vector("score.estimate_velocity_m_per_s", estimate_velocity_m_per_s, 3)
            out["nav_velocity_error_m_per_s"] = float(np.linalg.norm(w - v))
        reasons = verdict(self.landed, self.failure_reason or ("still flying" if not self.done else None),
                          out["distance_to_nominal_m"], out["touchdown_vertical_speed_m_per_s"],
                          out["touchdown_horizontal_speed_m_per_s"], out["touchdown_on_hazard"], s.requirements)
        out["success"] = not reasons
        out["reasons"] = reasons
        return out

    @property
    def truth(self) -> TruthState:
        """The true state, for the run machinery's records and plots only (never flight software)."""
        if self._truth is None:
            raise PlantError("bad_state", "no truth before reset")
        return self._truth
