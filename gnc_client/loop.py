"""The closed landing loop: Algorithm 1 of the paper as a seeded reset/step simulation.

::

    initialise (scene, seed) -> truth state, IMU, navigation, guidance, HDA
    pre-loop HDA (whatever the sensors see at the approach gate)
    plan G-FOLD to the nominal site (to the terminal gate above it)
    loop every dt:
        control      thrust command from the plan and the NAVIGATION estimate
        truth        RK4 in the rotating scene frame (inverse-square gravity)
        navigation   IMU prediction; camera, thermal and Lidar frames requested
                     over the sockets at the TRUE sensor poses, at their rates
        HDA          at its rate, inside its altitude window, from sensor data
        retarget     hysteresis in the HDA; a new target triggers a re-plan
        site         a site a map judged safe is held relative to the terrain in the
                     filter ([hda] anchor_site); the target follows its estimate
        re-plan      at the guidance period, from the navigation estimate
        stop         at touchdown or failure (crash, fuel, lost navigation, time)

The GN&C side sees the world only through the sensor sockets. The truth
socket is used for what a simulator needs and a lander would not have:
detecting ground contact, scoring the touchdown and the hazard maps, and the
terrain backdrop of the plots.

:class:`LandingSimulation` exposes ``reset()``/``step()`` in the manner of
Gymnasium; :func:`run_landing` drives it to the end and writes the run
directory (see :mod:`gnc_client.recorder`).
"""
from __future__ import annotations

import dataclasses
import math
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scenes.frames import T_body_sensor, invert_transform, quat_to_matrix, transform_points
from scenes.schema import Scene, load_scene, replace_seed
from scenes.seeding import subsystem_rng

from . import hazard as hda
from .client import RemoteError
from .control import Controller, ControllerParams, ReferenceTrajectory, terminal_gate_point_m
from .dynamics import DynamicsParams, GravityModel, ThrustCommand, TruthDynamics, TruthState
from .dynamics import mean_thrust_over_step_N
from .dynamics import T_scene_sensor as truth_T_scene_sensor
from .dynamics import sensor_motion as truth_sensor_motion
from .embedded_server import EmbeddedServer, ServerAddress
from .guidance import GfoldPlanner
from .guidance.to_gate import problem_to_gate
from .imu import Imu, ImuParams
from .nav_block import NavigationBlock
from .navigation.geometry import so3_log
from .truth.score import touchdown_truth, verdict
from .truth.sensor_link import CAPTURE_SENSORS, SensorLink
from .truth.vehicle import draw_vehicle, nominal_vehicle
from .star_tracker import StarTracker, StarTrackerParams
from .recorder import RunRecorder

# Imagers whose HDA frame is gimballed onto the target (the Lidar always is, _hda_scan).
HDA_GIMBALLED_IMAGERS = ("camera",)


class LoopError(RuntimeError):
    """The loop cannot go on (e.g. the server went away)."""


def hda_dither_offsets_rad(range_m: float, fov_rad: float, beams_across: int, map_cell_m: float,
                           k_max: int) -> np.ndarray:
    """(k*k, 2) gimbal offsets (about the sensor's x, y) of an HDA Lidar mosaic, 1/k of a beam apart.

    k is the smallest that brings the mosaic's beam spacing at ``range_m`` under the map cell's
    diagonal, so that most cells of a footprint are measured (the plane fit needs half of them),
    capped at ``k_max``. At 500 m one scan of the default 128 x 128, 20 deg flash Lidar spaces its
    beams 1.4 m apart: fewer than half of a 2 m footprint's 0.5 m cells get a point.
    """
    beam_rad = fov_rad / beams_across
    k = int(np.clip(math.ceil(range_m * beam_rad / (math.sqrt(2.0) * map_cell_m)), 1, k_max))
    steps = (np.arange(k) - 0.5 * (k - 1)) / k * beam_rad
    ox, oy = np.meshgrid(steps, steps)
    return np.column_stack([ox.ravel(), oy.ravel()])


def _rotation_about_x_then_y(angle_x_rad: float, angle_y_rad: float) -> np.ndarray:
    """R_x(angle_x) @ R_y(angle_y): tilts a +z boresight by the two angles."""
    cx, sx = math.cos(angle_x_rad), math.sin(angle_x_rad)
    cy, sy = math.cos(angle_y_rad), math.sin(angle_y_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]]) @ np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0],
                                                                                    [-sy, 0.0, cy]])


@dataclass(frozen=True)
class Mounts:
    """T_body_sensor of each sensor, from the scene."""

    T_body_sensor: dict

    @classmethod
    def from_scene(cls, scene: Scene) -> "Mounts":
        out = {}
        for name in CAPTURE_SENSORS:
            m = getattr(scene.sensors, name).mount
            out[name] = T_body_sensor(m.position_m, m.boresight_tilt_deg, m.roll_deg)
        return cls(out)


def plan_overran(tf_s: float, remaining_s: float) -> bool:
    """True when a re-plan takes far longer than what was left of the plan it replaces
    (over 3x, and over 30 s more): the sign that no short plan was feasible."""
    return bool(tf_s > 3.0 * remaining_s and tf_s > remaining_s + 30.0)


@dataclass
class LoopState:
    """Everything that changes during a run (the truth, the estimate, the plan, the target)."""

    t_s: float
    truth: TruthState
    target_m: np.ndarray
    plan_t0_s: float = 0.0
    plan_tf_s: float = math.nan
    last_plan_t_s: float | None = None
    mass_estimate_kg: float = 0.0
    phase: str = "approach"
    retargets: int = 0
    replans: int = 0
    request_id: int = 0
    next_capture_t_s: dict = field(default_factory=dict)
    next_hda_t_s: float = 0.0
    latest_frames: dict = field(default_factory=dict)
    done: bool = False
    landed: bool = False
    failure_reason: str | None = None
    command_N: np.ndarray = field(default_factory=lambda: np.zeros(3))
    deadline_misses: int = 0
    block_wall_s: dict = field(default_factory=dict)
    # how far the terrain-anchored site has moved with the navigation's corrections (not retargets)
    site_shift_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    chosen_ground_xy_m: np.ndarray | None = None   # truth: where the last chosen site truly lies


class _Timer:
    """Adds the wall time of a block to ``LoopState.block_wall_s`` (sim/wall ratios per block)."""

    def __init__(self, state: "LoopState", block: str):
        self.state, self.block = state, block

    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        d = self.state.block_wall_s
        d[self.block] = d.get(self.block, 0.0) + time.perf_counter() - self.t0


class LandingSimulation:
    """One landing. ``reset()`` initialises it from the scene and seed; ``step()`` advances one tick."""

    def __init__(self, scene: Scene, link: SensorLink, seed: int | None = None, target_xy_m=None,
                 recorder: RunRecorder | None = None, realtime: bool = False):
        self.scene = scene if seed is None else replace_seed(scene, seed)
        self.seed = self.scene.seed
        self.link = link
        self.recorder = recorder or RunRecorder(None)
        self.realtime = realtime
        self.mounts = Mounts.from_scene(self.scene)
        s = self.scene
        L = s.lander
        # Body +x (where the forward-tilted sensors look) points from the approach gate toward
        # the target, so the camera, thermal camera and Lidar see the landing area on the way in.
        self.meta = link.truth.scene()
        approach = np.asarray(self.meta["target_m"][:2], float) - np.asarray(s.initial_state.position_m[:2], float)
        heading = (approach[0], approach[1], 0.0) if np.linalg.norm(approach) > 1.0 else (1.0, 0.0, 0.0)
        # The vehicle the flight software believes (guidance, control, mass estimate) and the real
        # one of this run (dynamics, IMU, sensor mounts), drawn from [lander.dispersion].
        self.vehicle = nominal_vehicle(L, heading)
        draw = draw_vehicle(self.vehicle, L.dispersion, subsystem_rng(self.seed, "plant.vehicle"), CAPTURE_SENSORS)
        self.truth_vehicle = draw.vehicle
        self.true_mount_rotation = {n: R for n, R in draw.mount_rotation.items() if not np.array_equal(R, np.eye(3))}
        self.gravity = GravityModel.from_site(s.site_frame)
        self.dynamics = TruthDynamics(DynamicsParams(self.truth_vehicle, self.gravity))
        self.controller_params = ControllerParams.from_scene(s)
        self.planner = GfoldPlanner()
        self.dt_s = s.simulation.dt_s
        self.nominal_target_m = np.asarray(self.meta["target_m"], dtype=float)
        if target_xy_m is not None:
            xy = np.asarray(target_xy_m, dtype=float).reshape(2)
            z = float(link.truth.heights(xy[None, :])[0])
            if not math.isfinite(z):
                raise ValueError(f"--target {xy.tolist()} is off the map")
            self.nominal_target_m = np.array([xy[0], xy[1], z])
        self.plumes_m = np.asarray(self.meta.get("plume_sources_m") or np.zeros((0, 3)), dtype=float).reshape(-1, 3)
        self.sun_dir_scene = np.asarray(self.meta["sun_direction_scene"], dtype=float)
        self.state: LoopState | None = None
        self.controller: Controller | None = None
        self.nav: NavigationBlock | None = None
        self.imu: Imu | None = None
        self.star_tracker: StarTracker | None = None
        self.wall_t0 = time.perf_counter()
        self._hda_lander = hda.LanderParams(L.footprint_radius_m, math.radians(L.tipover_slope_deg), L.clearance_m)
        # Reachability from this lander's divert authority; the ellipse is not shrunk because,
        # for this vehicle, G-FOLD reaches more than the ballistic ellipse already says (see RULES.md).
        g0 = float(np.linalg.norm(self.gravity_at(self.nominal_target_m)))
        reach = hda.ReachParams.from_lander(0.9 * L.thrust_max_N, L.wet_mass_kg, math.radians(L.pointing_max_deg),
                                            gravity_m_per_s2=g0, shrink=1.0)
        retarget = hda.RetargetParams(margin=s.hda.retarget_margin, min_clearance_m=s.hda.min_clearance_m,
                                      nominal_target_xy_m=(float(self.nominal_target_m[0]),
                                                           float(self.nominal_target_m[1])),
                                      max_divert_m=s.hda.max_divert_m)
        self._hda_params = hda.HdaParams(reach=reach, retarget=retarget,
                                         camera_variance_max=s.hda.camera_variance_max,
                                         camera_variance_max_x_median=s.hda.camera_variance_max_x_median,
                                         thermal_variance_max=s.hda.thermal_variance_max,
                                         hazard_margin_m=s.hda.hazard_margin_m)
        self._lidar_clouds: list[np.ndarray] = []  # recent Lidar clouds in the scene frame (nav pose)
        self._hda_scans: list[np.ndarray] = []    # gimballed HDA scans of the target area (scene frame)
        self._last_maps = None
        self._camera_sunlit: np.ndarray | None = None  # HDA grid cells the sun reaches (orbital DEM horizon)

    # ------------------------------------------------------------------------------
    def event(self, kind: str, **fields) -> None:
        t = self.state.t_s if self.state is not None else 0.0
        self.recorder.event({"t_s": round(float(t), 6), "kind": kind, **fields})

    def reset(self) -> dict:
        """Initialise truth, IMU, navigation; run the pre-loop HDA; plan to the nominal site."""
        s = self.scene
        rng = subsystem_rng(self.seed, "loop.dispersion")
        ini = s.initial_state
        p0 = np.asarray(ini.position_m) + rng.normal(size=3) * np.asarray(ini.position_sigma_m)
        v0 = np.asarray(ini.velocity_m_per_s) + rng.normal(size=3) * np.asarray(ini.velocity_sigma_m_per_s)
        tv = self.truth_vehicle
        hover_N = tv.wet_mass_kg * float(np.linalg.norm(self.gravity_at(p0)))
        truth = TruthState.upright(ini.t_s, p0, v0, tv.wet_mass_kg,
                                   thrust_N=min(max(hover_N, tv.thrust_min_N), tv.thrust_max_N),
                                   heading_scene=tv.heading_scene)
        self.dynamics.reset(truth)
        self.imu = Imu(ImuParams.from_scene(s.sensors.imu), self.truth_vehicle, self.gravity,
                       subsystem_rng(self.seed, "imu"))
        self.star_tracker = (StarTracker(StarTrackerParams.from_scene(s.sensors.star_tracker),
                                         subsystem_rng(self.seed, "star_tracker"))
                             if s.sensors.star_tracker.enabled else None)
        self.nav = NavigationBlock.create(s, truth, self.gravity, self.mounts.T_body_sensor, self.link.models,
                                          subsystem_rng(self.seed, "navigation.init"))
        self.nav.navigator.dem_rng = subsystem_rng(self.seed, "navigation.dem_fix")
        prior = self._load_prior_map()
        self._camera_sunlit = self._hda_camera_sunlit(prior)
        self.controller = Controller(self.controller_params, self.vehicle, self.gravity)
        self.state = LoopState(t_s=ini.t_s, truth=truth, target_m=self.nominal_target_m.copy(),
                               mass_estimate_kg=self.vehicle.wet_mass_kg)
        st = self.state
        for name in CAPTURE_SENSORS:
            sensor = getattr(s.sensors, name)
            st.next_capture_t_s[name] = ini.t_s if sensor.enabled else math.inf
        st.next_hda_t_s = ini.t_s
        self.event("phase", phase="initialise", truth_position_m=p0, truth_velocity_m_per_s=v0, seed=self.seed)
        # Pre-loop HDA: the frames the sensors give at the approach gate.
        self._capture_due(force=True)
        self._run_hda(pre_loop=True)
        if not self._plan(reason="initial plan to the nominal site"):
            self.event("warning", reason="no initial plan: holding attitude until a re-plan succeeds")
        self.event("phase", phase="approach")
        return self.observation()

    def _load_prior_map(self):
        """The orbital reconnaissance map of the approach (camera socket), if navigation uses it; or None."""
        nav = self.scene.navigation
        if not nav.map_relative:
            return
        ini = self.scene.initial_state
        span = float(np.max(np.abs(np.asarray(ini.position_m[:2]) - self.nominal_target_m[:2])))
        spacing = nav.orbital_map_spacing_m
        # The camera looks ahead and down from high gate: cover well beyond the ground track (up to
        # 2048 posts: a 2 m product still reaches the approach gate 1.2 km out)
        extent = min(max(2.0 * span + 2000.0, 512.0), spacing * 2048)
        lo, hi = np.asarray(self.meta["extent_m"][:2], float), np.asarray(self.meta["extent_m"][2:], float)
        extent = min(extent, float(np.min(hi - lo)) - 4.0 * spacing)
        half = 0.5 * extent
        centre = np.clip(self.nominal_target_m[:2], lo + half + spacing, hi - half - spacing)
        try:
            prior = self.link.clients["camera"].prior_map(0, centre.tolist(), extent, spacing,
                                                           nav.orbital_sun_azimuth_deg, nav.orbital_sun_elevation_deg,
                                                           timeout_s=300.0)
        except (RemoteError, ValueError) as exc:
            self.recorder.event({"t_s": 0.0, "kind": "dropout", "sensor": "prior_map", "reason": str(exc)})
            return
        self.nav.attach_prior_map(prior)
        self.recorder.event({"t_s": 0.0, "kind": "prior_map", "extent_m": extent, "spacing_m": spacing,
                             "centre_m": centre, "dem_sigma_m": prior.dem_sigma_m})
        return prior

    def gravity_at(self, position_m) -> np.ndarray:
        from .dynamics import gravitational_acceleration_m_per_s2

        return np.asarray(gravitational_acceleration_m_per_s2(np.asarray(position_m, float), self.gravity)).reshape(3)

    def observation(self) -> dict:
        est = self.nav.estimate()
        st = self.state
        return {"t_s": st.t_s, "phase": st.phase, "truth_position_m": st.truth.position_m.copy(),
                "truth_velocity_m_per_s": st.truth.velocity_m_per_s.copy(), "estimate_position_m": est.position_m.copy(),
                "estimate_velocity_m_per_s": est.velocity_m_per_s.copy(), "target_m": st.target_m.copy(),
                "mass_kg": st.truth.mass_kg}

    # ------------------------------------------------------------------------------
    def _plan(self, reason: str) -> bool:
        """G-FOLD from the navigation estimate to the terminal gate above the target."""
        st = self.state
        s = self.scene
        est = self.nav.estimate()
        gate = terminal_gate_point_m(st.target_m, self.controller_params)
        problem = problem_to_gate(est.position_m, est.velocity_m_per_s, st.mass_estimate_kg, gate,
                                  self.gravity_at(gate), self.vehicle, s.guidance, s.lander.pointing_max_deg,
                                  self.gravity.rotation_rate_scene_rad_per_s)
        if problem is None:
            return False
        warm = None
        if math.isfinite(st.plan_tf_s):
            warm = max(st.plan_t0_s + st.plan_tf_s - st.t_s, 5.0)
        t0 = time.perf_counter()
        with _Timer(st, "guidance"):
            result = self.planner.solve(problem, warm=warm)
            if (result.status in ("optimal", "min_error") and warm is not None
                    and plan_overran(result.tf_s, warm) and s.guidance.plan_thrust_max_fraction < 1.0):
                # The lander is behind its plan and the short plans are infeasible inside the
                # reserve; the tf search then finds only long, drifting solutions (coarse time
                # steps). Spend the reserve: plan with the whole engine, keep the shorter plan.
                full = self.planner.solve(dataclasses.replace(problem, thrust_max_N=self.vehicle.thrust_max_N),
                                          warm=warm)
                if full.status in ("optimal", "min_error") and full.tf_s < result.tf_s:
                    result = full
                    reason = f"{reason}; the reserve plan overran ({warm:.0f} s left), planned with full thrust"
        elapsed = time.perf_counter() - t0
        ok = result.status in ("optimal", "min_error")
        self.event("plan", reason=reason, status=result.status, tf_s=result.tf_s, fuel_kg=result.fuel_kg,
                   landing_error_m=result.landing_error_m, solve_time_s=elapsed, socp_solves=result.socp_solves,
                   target_m=st.target_m, message=result.message)
        if not ok:
            return False
        ref = ReferenceTrajectory.from_guidance(result, st.t_s, target_scene_m=gate)
        self.controller.set_reference(ref, target_m=st.target_m)
        self.recorder.plan(st.t_s, ref.position_m)
        st.plan_t0_s, st.plan_tf_s, st.last_plan_t_s = st.t_s, result.tf_s, st.t_s
        st.replans += 1
        return True

    # ------------------------------------------------------------------------------
    def _capture_due(self, force: bool = False) -> None:
        st = self.state
        for name in CAPTURE_SENSORS:
            if not force and st.t_s + 1e-9 < st.next_capture_t_s[name]:
                continue
            sensor = getattr(self.scene.sensors, name)
            if not sensor.enabled:
                continue
            st.next_capture_t_s[name] = st.t_s + 1.0 / sensor.rate_hz
            T = self._true_T_scene_sensor(name, self.mounts.T_body_sensor[name])
            st.request_id += 1
            try:
                motion = {}
                if name == "lidar" and sensor.mode == "scan":
                    motion = truth_sensor_motion(st.truth, self.mounts.T_body_sensor[name])
                with _Timer(st, f"sensor.{name}"):
                    frame = self.link.capture(name, st.request_id, st.t_s, T, **motion)
            except RemoteError as exc:
                self.event("dropout", sensor=name, reason=f"server error {exc.code}: {exc.message}")
                self.nav.frame(name, st.t_s, None)
                continue
            st.latest_frames[name] = (st.t_s, frame, self.nav.estimate())
            self.recorder.sensor_frame(name, st.t_s, frame, self.link.models.get(name))
            with _Timer(st, f"navigation.{name}"):
                self.nav.frame(name, st.t_s, frame)
            if name == "lidar" and frame.points_m is not None and len(frame.points_m):
                T = self.nav.T_scene_sensor(self.nav.estimate(), "lidar")
                self._lidar_clouds.append(transform_points(T, np.asarray(frame.points_m, dtype=float)))
                del self._lidar_clouds[:-5]
            self._keep_samples(name, frame)

    def _true_T_scene_sensor(self, name: str, T_body_sensor_nominal: np.ndarray) -> np.ndarray:
        """Where sensor ``name`` truly looks from: the true body pose, and the mount (or the
        gimbal's commanded pointing) turned by the run's mounting error ([lander.dispersion])."""
        R_err = self.true_mount_rotation.get(name)
        if R_err is None:
            return truth_T_scene_sensor(self.state.truth, T_body_sensor_nominal)
        T = np.array(T_body_sensor_nominal, dtype=float)
        T[:3, :3] = R_err @ T[:3, :3]
        return truth_T_scene_sensor(self.state.truth, T)

    def _keep_samples(self, name: str, frame) -> None:
        rec = self.recorder
        if name == "camera" and frame.image is not None:
            rec.video_frame(frame.image)
        k = rec.sample_counts.get(name, 0)
        alt = self._altitude_estimate()
        # Sample frames at the gate and at a few altitudes on the way down.
        marks = (math.inf, 600.0, 250.0, 80.0, 30.0)
        if k < len(marks) and alt <= marks[k]:
            fields = {"data": frame.image} if frame.image is not None else {}
            if name == "lidar":
                fields = {"points_m": frame.points_m, "ranges_m": frame.ranges_m}
            fields = {k2: v for k2, v in fields.items() if v is not None}
            if fields:
                rec.sample_frame(name, fields)

    def _altitude_estimate(self) -> float:
        est = self.nav.estimate()
        return float(est.position_m[2] - self.state.target_m[2])

    # ------------------------------------------------------------------------------
    def _run_hda(self, pre_loop: bool = False) -> None:
        st = self.state
        s = self.scene
        alt = self._altitude_estimate()
        if not pre_loop and not (s.hda.stop_altitude_m <= alt <= s.hda.start_altitude_m):
            return
        est = self.nav.estimate()
        # The navigation Lidar frames plus the gimballed HDA scans of the target area: the
        # body-fixed boresight looks ahead of the lander, not at a site far down-range.
        self._hda_scan(est)
        # Only recent clouds: older ones were placed with an older estimate, and the drift
        # between them reads as roughness.
        clouds = list(self._lidar_clouds[-1:]) + list(self._hda_scans[-1:])
        # The camera frame gimballed onto the target like the Lidar; the thermal camera's latest
        # navigation frame (RULES.md "Camera image roughness": gimballed, its warm and cold
        # "blocks" at altitude were texture and added 3 points of false alarms for none of
        # detection). Where the camera capture fails its navigation frame stands in.
        obs = self._hda_images(est)
        for name in ("camera", "thermal"):
            if name not in obs and name in st.latest_frames:
                t_f, frame, est_f = st.latest_frames[name]
                if frame.image is not None:
                    obs[name] = self._image_observation(name, frame.image, self.nav.T_scene_sensor(est_f, name))
        grid = self._hda_grid()
        t0 = time.perf_counter()
        try:
            with _Timer(st, "hda"):
                maps, decision = hda.assess(
                    grid=grid, lander=self._hda_lander, position_m=est.position_m,
                    velocity_m_per_s=est.velocity_m_per_s, current_target_m=st.target_m, point_clouds_scene_m=clouds,
                    camera=obs.get("camera"), thermal=obs.get("thermal"), sun_dir_scene=self.sun_dir_scene,
                    plume_sources_m=self.plumes_m,
                    exclusion_radius_m=[p.exclusion_radius_m for p in s.plumes] or 25.0, params=self._hda_params,
                    camera_sunlit=self._camera_sunlit, position_covariance_m2=est.position_covariance[:2, :2])
        except ValueError as exc:
            self.event("hda", pre_loop=pre_loop, error=str(exc))
            return
        elapsed = time.perf_counter() - t0
        self._last_maps = maps
        self.event("hda", pre_loop=pre_loop, cycle_time_s=elapsed, reason=decision.reason, changed=decision.changed,
                   safe_site_known=decision.safe_site_known, goodness=decision.goodness, altitude_m=alt,
                   lidar_points=int(sum(len(c) for c in clouds)), blocks=len(maps.blocks),
                   camera_cells_sunlit=maps.info.get("camera_cells_sunlit"),
                   camera_cells_seen=maps.info.get("camera_cells_seen"))
        self._record_maps(maps, grid, decision, obs)
        allow_retarget = alt >= s.hda.stop_altitude_m
        if decision.changed and decision.safe_site_known and allow_retarget:
            new = np.asarray(decision.target_m, dtype=float).reshape(-1)
            if new.size == 2 or not math.isfinite(new[2]):
                new = np.array([new[0], new[1], st.target_m[2]])
            self.event("retarget", old_target_m=st.target_m, new_target_m=new, reason=decision.reason,
                       score=decision.score, goodness=decision.goodness)
            st.target_m = new
            st.retargets += 1
            self._site_chosen(decision.reason)
            if not pre_loop:
                self._plan(reason="retarget")
        elif (decision.safe_site_known and math.isfinite(decision.current_score) and decision.current_score > 0
              and st.chosen_ground_xy_m is None):
            self._site_chosen(decision.reason)   # the current target, judged safe on this map

    def _site_chosen(self, reason: str) -> None:
        """The target is now a site this cycle's map judged safe: note the true ground it names (for
        scoring only: the map is placed with the estimate, so that is the target less the
        navigation error now), and hold it relative to the terrain (``[hda] anchor_site``)."""
        st = self.state
        err_xy = self.nav.estimate().position_m[:2] - st.truth.position_m[:2]
        st.chosen_ground_xy_m = st.target_m[:2] - err_xy
        if not self.scene.hda.anchor_site:
            return
        sigma = self.scene.hda.map_cell_m / math.sqrt(12.0)
        self.nav.anchor_site(st.t_s, st.target_m, placement_sigma_m=sigma)
        rel = self.nav.site_relative_covariance()
        self.event("site_anchor", site_m=st.target_m, reason=reason,
                   relative_sigma_xy_m=np.sqrt(np.clip(np.diag(rel)[:2], 0, None)))

    def _follow_site(self) -> None:
        """Move the target (and the plan with it) to where the navigation now puts the anchored site."""
        st = self.state
        site = self.nav.site_m()
        if site is None:
            return
        d = site[:2] - st.target_m[:2]
        if not np.any(d):
            return
        st.target_m = np.array([site[0], site[1], st.target_m[2]])
        st.site_shift_m = st.site_shift_m + d
        ctl = self.controller
        if ctl.target_m is not None:
            ctl.target_m = st.target_m.copy()
        if ctl.reference is not None:
            ctl.reference = dataclasses.replace(ctl.reference,
                                                position_m=ctl.reference.position_m + np.array([d[0], d[1], 0.0]))

    def _hda_scan(self, est) -> None:
        """One Lidar scan with the sensor gimballed onto the current target (like ALHAT's HDS).

        The gimbal angles are chosen from the navigation estimate (the lander knows only that),
        the scan is taken at the TRUE lander pose with those angles, and its points go back to
        the scene with the estimate and the same angles, so navigation errors map into the
        hazard map as they would on board. HDA uses these scans; navigation does not.
        """
        st = self.state
        if not self.scene.sensors.lidar.enabled:
            return
        aim = self._gimbal_onto_target(est, "lidar")
        if aim is None or aim[1] > self.scene.sensors.lidar.range_max_m:
            return
        T_body_aimed, rng = aim
        T_scene_est_body = self._T_scene_est_body(est, "lidar")
        clouds = []
        lid = self.scene.sensors.lidar
        offsets_rad = hda_dither_offsets_rad(rng, math.radians(lid.fov_deg), max(lid.width_px, lid.height_px),
                                             self.scene.hda.map_cell_m, self.scene.hda.scan_dither_max)
        for offset_rad in offsets_rad:
            # a sub-beam offset of the gimbal (ALHAT's HDS mosaics its flash-Lidar frames the same way)
            T_body_gimbal = T_body_aimed.copy()
            T_body_gimbal[:3, :3] = T_body_aimed[:3, :3] @ _rotation_about_x_then_y(*offset_rad)
            T_true = self._true_T_scene_sensor("lidar", T_body_gimbal)
            st.request_id += 1
            try:
                with _Timer(st, "sensor.lidar_hda"):
                    frame = self.link.capture("lidar", st.request_id, st.t_s, T_true)
            except RemoteError as exc:
                self.event("dropout", sensor="lidar_hda", reason=f"server error {exc.code}: {exc.message}")
                continue
            if frame.points_m is None or not len(frame.points_m):
                continue
            clouds.append(transform_points(T_scene_est_body @ T_body_gimbal, np.asarray(frame.points_m, dtype=float)))
        if clouds:
            self._hda_scans.append(np.concatenate(clouds))
            del self._hda_scans[:-3]

    def _gimbal_onto_target(self, est, name: str):
        """``(T_body_gimbal, range_m)``: sensor ``name`` at its mount, boresight turned onto the target.

        Chosen from the navigation estimate (all the lander knows); the optical x axis is kept
        horizontal. None when the lander is within a metre of the target.
        """
        mount = self.mounts.T_body_sensor[name]
        boresight = self.state.target_m - est.position_m
        rng = float(np.linalg.norm(boresight))
        if rng <= 1.0:
            return None
        z = boresight / rng
        x = np.cross(z, [0.0, 0.0, 1.0])
        x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0.0, 0.0])
        R_scene_sensor = np.column_stack([x, np.cross(z, x), z])
        T_body_gimbal = np.eye(4)
        T_body_gimbal[:3, :3] = quat_to_matrix(est.attitude_wxyz).T @ R_scene_sensor
        T_body_gimbal[:3, 3] = mount[:3, 3]
        return T_body_gimbal, rng

    def _T_scene_est_body(self, est, name: str) -> np.ndarray:
        """The estimated body pose, through sensor ``name``'s own mounting (and its estimated errors)."""
        return self.nav.T_scene_sensor(est, name) @ invert_transform(self.mounts.T_body_sensor[name])

    def _image_observation(self, name: str, image, T_scene_sensor: np.ndarray) -> hda.ImageObservation:
        m = self.link.models[name]
        img = np.asarray(image, dtype=np.float32)
        if img.ndim == 3:
            img = img.mean(axis=2)
        return hda.ImageObservation(img, m["fx_px"], m["fy_px"], m["cx_px"], m["cy_px"], T_scene_sensor)

    def _hda_images(self, est, sensors=HDA_GIMBALLED_IMAGERS) -> dict:
        """Frames of the target area, taken at the TRUE pose with the gimbal angles chosen from the
        estimate, and put on the ground with the estimate (as ``_hda_scan``)."""
        st = self.state
        obs = {}
        for name in sensors:
            if not getattr(self.scene.sensors, name).enabled or name not in self.link.models:
                continue
            aim = self._gimbal_onto_target(est, name)
            if aim is None:
                continue
            T_body_gimbal = aim[0]
            st.request_id += 1
            try:
                with _Timer(st, f"sensor.{name}_hda"):
                    frame = self.link.capture(name, st.request_id, st.t_s,
                                              self._true_T_scene_sensor(name, T_body_gimbal))
            except RemoteError as exc:
                self.event("dropout", sensor=f"{name}_hda", reason=f"server error {exc.code}: {exc.message}")
                continue
            if frame.image is not None:
                obs[name] = self._image_observation(name, frame.image, self._T_scene_est_body(est, name) @ T_body_gimbal)
        return obs

    def _hda_grid(self) -> hda.GridSpec:
        # Centred on the nominal target, not the current one: candidates lie within max_divert_m
        # of it, and a map that followed each retarget let the choice walk away cycle by cycle.
        s = self.scene
        return hda.GridSpec.centred(self.nominal_target_m[:2], s.hda.map_cell_m, (s.hda.map_cells, s.hda.map_cells))

    def _hda_camera_sunlit(self, prior) -> np.ndarray | None:
        """Where the sun reaches the HDA map, from the orbital DEM's horizon (None: not known or not needed).

        The camera's shadow-block detector needs direct sun; a camera with its own lamp lights
        the ground itself, and its detector (sun-cast shadows) finds nothing either way.
        """
        cam = self.link.models.get("camera")
        if cam is None or not self.scene.sensors.camera.enabled:
            return None
        if float(cam.get("illuminator_W", 0.0) or 0.0) > 0.0:
            self.event("hda_illumination", reason="camera has its own illuminator: cells not limited to sunlit ground")
            return None
        if prior is None:
            self.event("hda_illumination", reason="no orbital DEM: every camera cell taken as sunlit for blocks")
            return None
        dem_grid = hda.GridSpec(tuple(float(v) for v in prior.origin_m), float(prior.spacing_m),
                                tuple(np.shape(prior.dem_m)))
        vis = hda.sun_visibility(self._hda_grid(), np.asarray(prior.dem_m, dtype=float), dem_grid,
                                 self.sun_dir_scene, dem_sigma_m=float(prior.dem_sigma_m))
        self.event("hda_illumination", reason=vis.summary(), sunlit_fraction=float(vis.sunlit.mean()),
                   shadowed_fraction=float(vis.shadowed.mean()),
                   horizon_median_deg=float(np.degrees(np.nanmedian(vis.horizon_rad))),
                   sun_elevation_deg=float(np.degrees(vis.sun_elevation_rad)))
        return vis.sunlit

    def _record_maps(self, maps, grid, decision, obs=None) -> None:
        if self.recorder.out_dir is None:
            return
        arrays = {}
        for f in dataclasses.fields(maps):
            v = getattr(maps, f.name)
            if isinstance(v, np.ndarray) and v.dtype != object:
                arrays[f.name] = v
        for name, o in (obs or {}).items():  # the images the HDA used, for re-scoring offline
            arrays[f"{name}_image"] = np.asarray(o.image, dtype=np.float32)
            arrays[f"{name}_T_scene_sensor"] = np.asarray(o.T_scene_sensor, dtype=float)
            arrays[f"{name}_intrinsics_px"] = np.array([o.fx, o.fy, o.cx, o.cy])
        if self._camera_sunlit is not None:
            arrays["camera_sunlit"] = self._camera_sunlit
        for key, value in maps.info.items():   # the cycle's scalars (scales, counts), for the report tools
            arrays[f"info_{key}"] = np.asarray(float(value))
        ny, nx = grid.shape
        try:  # ground truth of the same grid, for scoring the detection (never fed back)
            patch = self.link.truth.hazard_patch([grid.origin_m[0] + nx * grid.cell_m / 2,
                                                  grid.origin_m[1] + ny * grid.cell_m / 2],
                                                 nx * grid.cell_m, cell_m=grid.cell_m)
            arrays["truth_hazard"] = np.asarray(patch.mask)
            arrays["truth_slope_rad"] = np.asarray(patch.slope_rad)
        except (RemoteError, ValueError):
            pass
        arrays.update(origin_m=np.asarray(grid.origin_m), cell_m=np.asarray(grid.cell_m),
                      nominal_target_m=self.nominal_target_m, current_target_m=self.state.target_m,
                      chosen_target_m=np.asarray(decision.target_m), t_s=np.asarray(self.state.t_s))
        self.recorder.hazard_maps(arrays)

    # ------------------------------------------------------------------------------
    def step(self) -> dict:
        """One tick: control, truth, navigation, HDA, retarget and re-plan, stop checks."""
        st = self.state
        if st.done:
            raise LoopError("step() after the run ended: call reset()")
        tick_start = time.perf_counter()
        s = self.scene
        dt = self.dt_s
        with _Timer(st, "navigation.imu"):
            est = self.nav.estimate()
        # 1. control, from the estimate
        R_est = quat_to_matrix(est.attitude_wxyz)
        cmd = self.controller.command(st.t_s, est.position_m, est.velocity_m_per_s, st.mass_estimate_kg,
                                      thrust_axis_scene=R_est[:, 2]) if self.controller.reference is not None else None
        if cmd is None:
            hover = self.gravity_at(est.position_m) * -st.mass_estimate_kg
            command = ThrustCommand(hover, True)
            st.command_N = hover
        else:
            command = cmd
            st.command_N = np.asarray(cmd.thrust_scene_N, dtype=float)
            if cmd.phase != st.phase:
                self.event("phase", phase=cmd.phase)
                st.phase = cmd.phase
        if st.truth.mass_kg <= self.truth_vehicle.dry_mass_kg + 1e-6:
            command = ThrustCommand(np.zeros(3), False)
            if st.failure_reason is None:
                st.failure_reason = "fuel exhausted"
                self.event("failure", reason="fuel exhausted")
        # 2. truth propagation
        truth_before = st.truth
        with _Timer(st, "truth"):
            st.truth = self.dynamics.step(command, dt)
        st.t_s = st.truth.t_s
        on = command.engine_on if command.engine_on is not None else bool(np.any(command.thrust_scene_N))
        cmd_mag = float(np.linalg.norm(command.thrust_scene_N)) if on else 0.0
        cmd_mag = min(max(cmd_mag, self.vehicle.thrust_min_N), self.vehicle.thrust_max_N) if on else 0.0
        st.mass_estimate_kg -= cmd_mag * self.vehicle.mass_flow_per_thrust_kg_per_N_s * dt
        # 3. navigation: IMU, then frames at the true sensor poses
        n_imu = max(1, int(round(dt * self.imu.params.rate_hz)))
        f_sum = np.zeros(3)
        w_sum = np.zeros(3)
        with _Timer(st, "imu"):
            # each sample sees the mean thrust of its own period (an accelerometer integrates)
            thrust_N = mean_thrust_over_step_N(truth_before, command.thrust_scene_N, dt, self.truth_vehicle, n_imu,
                                               command.engine_on)
            for k in range(n_imu):
                sample = self.imu.sample(dataclasses.replace(st.truth, thrust_N=float(thrust_N[k])))
                f_sum += sample.specific_force_m_per_s2
                w_sum += sample.angular_rate_rad_per_s
        with _Timer(st, "navigation.imu"):
            self.nav.imu(st.t_s, f_sum / n_imu, w_sum / n_imu)
        if self.star_tracker is not None and self.star_tracker.due(st.t_s):
            with _Timer(st, "navigation.star_tracker"):
                sample = self.star_tracker.sample(st.t_s, st.truth.attitude_wxyz, self.sun_dir_scene)
                self.nav.star_tracker(st.t_s, sample, self.star_tracker.params.covariance_scene)
        self._capture_due()
        for ev in self.nav.drain_events():
            self.recorder.event(ev)
        self._follow_site()
        # 4. HDA at its rate
        if st.t_s + 1e-9 >= st.next_hda_t_s:
            st.next_hda_t_s = st.t_s + 1.0 / s.hda.rate_hz
            self._run_hda()
        # 5. re-plan at the guidance period
        if (st.phase in ("approach", "track") and st.last_plan_t_s is not None
                and st.t_s - st.last_plan_t_s >= s.guidance.replan_period_s
                and st.t_s < st.plan_t0_s + st.plan_tf_s - 5.0):
            self._plan(reason="periodic re-plan")
        # 6. record and stop checks
        with _Timer(st, "navigation.imu"):
            est = self.nav.estimate()
        with _Timer(st, "record"):
            self._record_row(est)
            self._check_stop(est)
        if self.realtime:
            spent = time.perf_counter() - tick_start
            if spent > dt:
                st.deadline_misses += 1
                self.event("deadline_miss", tick_wall_s=spent, dt_s=dt)
            else:
                time.sleep(dt - spent)
        return self.observation()

    def _record_row(self, est) -> None:
        st = self.state
        t = st.truth
        sig_p = np.sqrt(np.clip(np.diag(est.position_covariance), 0, None))
        sig_v = np.sqrt(np.clip(np.diag(est.velocity_covariance), 0, None))
        nees = self.nav.nees(t.position_m, t.velocity_m_per_s, t.attitude_wxyz)
        # global attitude error (scene frame): R_true = Exp(att_err) R_est, the filter's convention
        att_err = so3_log(quat_to_matrix(t.attitude_wxyz) @ quat_to_matrix(est.attitude_wxyz).T)
        sig_a = np.sqrt(np.clip(np.diag(est.attitude_covariance), 0, None))
        self.recorder.row({
            "t_s": st.t_s, "phase": st.phase,
            "x_m": t.position_m[0], "y_m": t.position_m[1], "z_m": t.position_m[2],
            "vx_m_per_s": t.velocity_m_per_s[0], "vy_m_per_s": t.velocity_m_per_s[1], "vz_m_per_s": t.velocity_m_per_s[2],
            "qw": t.attitude_wxyz[0], "qx": t.attitude_wxyz[1], "qy": t.attitude_wxyz[2], "qz": t.attitude_wxyz[3],
            "mass_kg": t.mass_kg, "thrust_N": t.thrust_N,
            "cmd_thrust_x_N": st.command_N[0], "cmd_thrust_y_N": st.command_N[1], "cmd_thrust_z_N": st.command_N[2],
            "est_x_m": est.position_m[0], "est_y_m": est.position_m[1], "est_z_m": est.position_m[2],
            "est_vx_m_per_s": est.velocity_m_per_s[0], "est_vy_m_per_s": est.velocity_m_per_s[1],
            "est_vz_m_per_s": est.velocity_m_per_s[2],
            "sigma_x_m": sig_p[0], "sigma_y_m": sig_p[1], "sigma_z_m": sig_p[2],
            "sigma_vx_m_per_s": sig_v[0], "sigma_vy_m_per_s": sig_v[1], "sigma_vz_m_per_s": sig_v[2],
            "altitude_m": self._true_altitude(), "target_x_m": st.target_m[0], "target_y_m": st.target_m[1],
            "target_z_m": st.target_m[2], "site_shift_x_m": st.site_shift_m[0], "site_shift_y_m": st.site_shift_m[1],
            # not trajectory.csv columns: the estimated attitude, for the Foxglove log's poses
            "est_qw": est.attitude_wxyz[0], "est_qx": est.attitude_wxyz[1], "est_qy": est.attitude_wxyz[2],
            "est_qz": est.attitude_wxyz[3],
            "nees": nees, "landmarks": len(est.landmark_ids),
            "att_err_x_rad": att_err[0], "att_err_y_rad": att_err[1], "att_err_z_rad": att_err[2],
            "sigma_att_x_rad": sig_a[0], "sigma_att_y_rad": sig_a[1], "sigma_att_z_rad": sig_a[2],
        })

    def _true_altitude(self) -> float:
        """Height above the true ground (simulator only: contact and plots), once per tick."""
        st = self.state
        if getattr(self, "_alt_cache", (None,))[0] == st.t_s:
            return self._alt_cache[1]
        p = st.truth.position_m
        z = float(self.link.truth.heights(np.array([[p[0], p[1]]]))[0])
        alt = float(p[2] - z) if math.isfinite(z) else math.nan
        self._alt_cache = (st.t_s, alt)
        return alt

    def _check_stop(self, est) -> None:
        st = self.state
        s = self.scene
        alt = self._true_altitude()
        if not math.isfinite(alt):
            st.done, st.failure_reason = True, st.failure_reason or "left the map"
        elif alt <= 0.0:
            st.done = True
            st.landed = True
            self.event("phase", phase="touchdown", velocity_m_per_s=st.truth.velocity_m_per_s)
        elif st.t_s - s.initial_state.t_s >= s.simulation.max_time_s:
            st.done, st.failure_reason = True, st.failure_reason or "timeout: no touchdown within simulation.max_time_s"
        elif not np.all(np.isfinite(est.position_m)) or np.sqrt(np.trace(est.position_covariance)) > 1000.0:
            st.done, st.failure_reason = True, "lost navigation: position uncertainty over 1 km"
        if st.done and st.failure_reason:
            self.event("failure", reason=st.failure_reason)

    # ------------------------------------------------------------------------------
    def summary(self) -> dict:
        st = self.state
        s = self.scene
        t = st.truth
        est = self.nav.estimate()
        out: dict[str, Any] = {k: None for k in ("touchdown_slope_deg", "touchdown_on_hazard")}
        v = t.velocity_m_per_s
        horiz = float(np.hypot(v[0], v[1]))
        vert = float(-v[2])
        out.update(
            landed=bool(st.landed), touchdown_position_m=t.position_m.tolist(), touchdown_velocity_m_per_s=v.tolist(),
            landing_error_m=float(np.hypot(*(t.position_m[:2] - st.target_m[:2]))),
            distance_to_nominal_m=float(np.hypot(*(t.position_m[:2] - self.nominal_target_m[:2]))),
            # how far from the ground the last HDA map chose the lander truly came down (None: no
            # map judged a site safe); landing_error_m is from the target as the lander estimates it
            touchdown_from_chosen_ground_m=(None if st.chosen_ground_xy_m is None else
                                            float(np.hypot(*(t.position_m[:2] - st.chosen_ground_xy_m)))),
            site_shift_m=st.site_shift_m.tolist(),
            fuel_used_kg=float(self.truth_vehicle.wet_mass_kg - t.mass_kg),
            nav_position_error_at_touchdown_m=float(np.linalg.norm(est.position_m - t.position_m)),
            nav_velocity_error_at_touchdown_m_per_s=float(np.linalg.norm(est.velocity_m_per_s - v)),
            retargets=st.retargets, replans=st.replans, sim_time_s=float(st.t_s - s.initial_state.t_s),
            wall_time_s=float(time.perf_counter() - self.wall_t0), seed=self.seed, scene=s.source_label,
            scene_name=s.scene.name, scene_sha256=s.source_sha256,
            versions=versions(), failure_reason=st.failure_reason, target_m=st.target_m.tolist(),
            nominal_target_m=self.nominal_target_m.tolist(), deadline_misses=st.deadline_misses,
            touchdown_vertical_speed_m_per_s=vert, touchdown_horizontal_speed_m_per_s=horiz,
            map_fixes=self.nav.map_fixes, nav_updates=self.nav.update_counts(),
            block_wall_s={k: round(v, 3) for k, v in sorted(st.block_wall_s.items())},
            sim_to_wall_ratio_per_block={k: (float(st.t_s - s.initial_state.t_s) / v if v > 0 else None)
                                         for k, v in sorted(st.block_wall_s.items())},
        )
        if st.landed:
            td = touchdown_truth(self.link.truth, t.position_m, s.lander.footprint_radius_m)
            if td is not None:
                out["touchdown_slope_deg"] = math.degrees(td["slope_rad"])
                out["touchdown_on_hazard"] = td["on_hazard"]
        reasons = verdict(st.landed, st.failure_reason, out["distance_to_nominal_m"], vert, horiz,
                          out["touchdown_on_hazard"], s.requirements)
        out["success"] = not reasons
        if reasons and out["failure_reason"] is None:
            out["failure_reason"] = "; ".join(reasons)
        return out


def versions() -> dict:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("tigerstripe", "numpy", "scipy", "opencv-python-headless", "open3d-cpu", "cvxpy", "clarabel", "moderngl"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    return out


def run_landing(scene_path: str | Path | None = None, seed: int | None = None, out_dir: str | Path | None = None,
                server: str | None = None, target_xy_m=None, realtime: bool = False, progress: bool = True,
                report: bool = True, token: str | None = None, scene_label: str | None = None,
                mcap: bool = True, live_port: int | None = None) -> dict:
    """Fly one landing end to end and write its run directory; returns the summary.

    ``scene_label`` names the scene in the records when the path loaded is not the one the user gave
    (a campaign hands its workers a resolved path). ``mcap``: write ``run.mcap`` (Foxglove's
    schemas; needs ``out_dir``); ``live_port``: serve the same channels over Foxglove's WebSocket
    protocol on 127.0.0.1 while the landing flies (0: a free port).
    """
    scene = load_scene(scene_path)
    if scene_label is not None:
        scene = dataclasses.replace(scene, source_label=scene_label)
    if seed is not None:
        scene = replace_seed(scene, seed)
    out = Path(out_dir) if out_dir is not None else None
    fox = None
    if (mcap and out is not None) or live_port is not None:
        from .report.foxglove_log import MCAP_NAME, FoxgloveLog

        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
        fox = FoxgloveLog(out / MCAP_NAME if (mcap and out is not None) else None, live_port=live_port)
        if fox.live_port is not None:
            print(f"foxglove live: ws://127.0.0.1:{fox.live_port}", file=sys.stderr, flush=True)
    recorder = RunRecorder(out, keep_frames=report, foxglove=fox,
                           T_body_sensor=Mounts.from_scene(scene).T_body_sensor)
    if out is not None:
        # The exact scene text beside the records, so the run directory is read on its own.
        (out / "scene.toml").write_bytes(Path(scene.source_path).read_bytes())
    embedded = None
    try:
        if server:
            address = ServerAddress.from_base(server)
        else:
            # The embedded server builds the terrain of this run's seed.
            embedded = EmbeddedServer(scene.source_path, log_path=(out / "server.log") if out else None,
                                      seed=scene.seed)
            address = embedded.start()
        # A shared daemon (--server) serves many runs: the run's seed keys its noise there, so each
        # run flies its own DEM error and sensor noise. An embedded server is started with the seed.
        link = SensorLink(address, token=token, run_seed=scene.seed if server else None)
        try:
            sim = LandingSimulation(scene, link, target_xy_m=target_xy_m, recorder=recorder, realtime=realtime)
            sim.reset()
            bar = None
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=None, desc="landing", unit="s", file=sys.stderr, mininterval=1.0,
                           miniters=1 if sys.stderr.isatty() else 10,
                           bar_format="{desc}: {n:.0f} s sim [{elapsed}] {postfix}")
            last = sim.state.t_s
            while not sim.state.done:
                obs = sim.step()
                if bar is not None and obs["t_s"] - last >= 1.0:
                    bar.update(obs["t_s"] - last)
                    last = obs["t_s"]
                    alt = obs["truth_position_m"][2] - sim.state.target_m[2]
                    bar.set_postfix_str(f"{obs['phase']} alt {alt:7.1f} m speed "
                                        f"{np.linalg.norm(obs['truth_velocity_m_per_s']):5.1f} m/s fuel "
                                        f"{obs['mass_kg'] - sim.vehicle.dry_mass_kg:6.1f} kg")
            if bar is not None:
                bar.close()
            summary = sim.summary()
            if out is not None:
                _terrain_context(sim, recorder)
        finally:
            link.close()
        recorder.summary(summary)
    finally:
        recorder.close()
        if embedded is not None:
            embedded.stop()
    if report and out is not None:
        from .report import write_report

        write_report(out)
    return summary


def _terrain_context(sim: LandingSimulation, recorder: RunRecorder) -> None:
    """Truth heights under the flight path, for the 3-D trajectory plot only."""
    import csv

    path = recorder.out_dir / "trajectory.csv"
    recorder._csv.flush() if recorder._csv else None
    xs, ys = [], []
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            if row["x_m"]:
                xs.append(float(row["x_m"]))
                ys.append(float(row["y_m"]))
    if not xs:
        return
    pad = 150.0
    x0, x1 = min(xs + [sim.state.target_m[0]]) - pad, max(xs + [sim.state.target_m[0]]) + pad
    y0, y1 = min(ys + [sim.state.target_m[1]]) - pad, max(ys + [sim.state.target_m[1]]) + pad
    n = 160
    gx, gy = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    z = sim.link.truth.heights(np.column_stack([gx.ravel(), gy.ravel()])).reshape(n, n)
    recorder.terrain_context({"x_m": gx, "y_m": gy, "z_m": z})
