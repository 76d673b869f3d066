"""The reference flight software: navigation, hazard detection and avoidance, guidance, control.

It flies any vehicle that speaks the vehicle socket (SPEC.md section 11): a
:class:`gnc_client.vehicle_client.VehicleClient` to ``tigerstripe plant`` in another process, or
its in-process twin :class:`gnc_client.vehicle_client.InProcessVehicle`. It sees the plant's
measurements and its own models only: the nominal vehicle and sensors of the scene, the plant's
hello model (intrinsics, mounts, the orbital knowledge of the site), and the handover estimate.

Each tick (paper, Algorithm 1)::

    command()        control from the estimate: thrust and a target attitude for the next tick
    update(meas)     IMU, star tracker and frames into the filter; the site followed; HDA at its
                     rate (retargets re-plan); G-FOLD re-planned at the guidance period
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np

from scenes.frames import transform_points
from scenes.seeding import subsystem_rng

from ..attitude import attitude_from_axis_and_heading
from ..client import RemoteError
from .config import FlightConfig
from .control import Controller, ReferenceTrajectory, terminal_gate_point_m
from ..dynamics import GravityModel, ThrustCommand, gravitational_acceleration_m_per_s2, nominal_vehicle
from .guidance import GfoldPlanner
from .guidance.to_gate import problem_to_gate
from .nav_block import NavigationBlock
from .navigation.sensor_health import SensorExpectation, SensorHealthMonitor
from .hda_cycle import HdaCycle

SENSORS = ("camera", "thermal", "lidar")


@dataclass(frozen=True)
class FlightCommand:
    """The actuator command of one tick: axial thrust (0 = engine off) and the target attitude
    q_scene_body the plant's ACS slews to (None: hold)."""

    thrust_N: float
    attitude_wxyz: tuple | None


def plan_overran(tf_s: float, remaining_s: float) -> bool:
    """True when a re-plan takes far longer than what was left of the plan it replaces
    (over 3x, and over 30 s more): the sign that no short plan was feasible."""
    return bool(tf_s > 3.0 * remaining_s and tf_s > remaining_s + 30.0)


class BlockTimer:
    """Adds the wall time of a block to ``totals[block]`` (the per-block sim/wall ratios)."""

    def __init__(self, totals: dict, block: str):
        self.totals, self.block = totals, block

    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.totals[self.block] = self.totals.get(self.block, 0.0) + time.perf_counter() - self.t0


class NullSink:
    """Records nothing (a sink is the run's recorder: events, frames, plans, maps)."""

    out_dir = None
    sample_counts: dict = {}

    def __getattr__(self, name):
        return lambda *a, **k: None


@dataclass
class FlightState:
    """What the flight software knows and decides, tick by tick."""

    t_s: float
    target_m: np.ndarray
    mass_estimate_kg: float
    phase: str = "approach"
    plan_t0_s: float = 0.0
    plan_tf_s: float = math.nan
    last_plan_t_s: float | None = None
    retargets: int = 0
    replans: int = 0
    next_hda_t_s: float = 0.0
    command_N: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust_command: ThrustCommand | None = None
    # how far the terrain-anchored site has moved with the navigation's corrections (not retargets)
    site_shift_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    # (t_s, site xy, estimated position xy) when a map last judged the target safe: the run's
    # records find the true ground it names from the truth at t_s
    site_choice: tuple | None = None
    failure_reason: str | None = None


class ReferenceFlightSoftware:
    """The project's GN&C on one vehicle link. ``start(reset)``, then per tick ``command()`` and
    ``update(measurements)``; ``failure_reason`` set means it gave up (lost navigation)."""

    def __init__(self, config: FlightConfig, vehicle, sink=None):
        self.config = s = config
        self.vehicle = vehicle
        self.sink = sink if sink is not None else NullSink()
        model = vehicle.model
        self.models = {n: dict(e["model"]) for n, e in model["sensors"].items() if "model" in e}
        self.T_body_sensor = {n: np.asarray(e["T_body_sensor"], float).reshape(4, 4)
                              for n, e in model["sensors"].items()}
        self.terrain_extent_m = np.asarray(model["terrain_extent_m"], float)
        self.plume_sources_m = np.asarray(model["plume_sources_m"] or np.zeros((0, 3)), float).reshape(-1, 3)
        self.sun_direction_scene = np.asarray(model["sun_direction_scene"], float)
        self.dt_s = s.dt_s
        self.gravity = GravityModel.from_site(s.site_frame)
        self.controller_params = s.controller
        self.planner = GfoldPlanner()
        self.star_tracker_params = s.star_tracker
        self.block_wall_s: dict[str, float] = {}
        self.state: FlightState | None = None
        self.nav: NavigationBlock | None = None
        self.lidar_clouds: list[np.ndarray] = []   # recent navigation Lidar clouds, scene frame (estimate)
        self.latest_frames: dict = {}

    # ------------------------------------------------------------------ life cycle
    def timer(self, block: str) -> BlockTimer:
        return BlockTimer(self.block_wall_s, block)

    @property
    def t_s(self) -> float:
        return self.state.t_s if self.state is not None else 0.0

    def event(self, kind: str, **fields) -> None:
        self.sink.event({"t_s": round(float(self.t_s), 6), "kind": kind, **fields})

    def gravity_at(self, position_m) -> np.ndarray:
        return np.asarray(gravitational_acceleration_m_per_s2(np.asarray(position_m, float), self.gravity)).reshape(3)

    def start(self, reset: dict) -> None:
        """Take over at the approach gate from the plant's reset reply (decoded): the handover
        estimate, the nominal target and the first frames; then the pre-loop HDA and the first plan."""
        s = self.config
        seed = int(reset["seed"])
        self.nominal_target_m = np.asarray(reset["nominal_target_m"], float)
        approach = self.nominal_target_m[:2] - np.asarray(s.approach_gate_m[:2], float)
        heading = (approach[0], approach[1], 0.0) if np.linalg.norm(approach) > 1.0 else (1.0, 0.0, 0.0)
        self.nominal = nominal_vehicle(s.lander, heading)   # the vehicle the software believes
        self.nav = NavigationBlock.from_handover(s, float(reset["t_s"]), reset["handover"], self.gravity,
                                                 self.T_body_sensor, self.models,
                                                 dem_rng=subsystem_rng(seed, "navigation.dem_fix"))
        self.hda = HdaCycle(self, plane_fit_rng=subsystem_rng(seed, "hda.plane_fit"))
        self.controller = Controller(self.controller_params, self.nominal, self.gravity)
        self.state = FlightState(t_s=float(reset["t_s"]), target_m=self.nominal_target_m.copy(),
                                 mass_estimate_kg=self.nominal.wet_mass_kg, next_hda_t_s=float(reset["t_s"]))
        self.health = SensorHealthMonitor(self._health_expectations(), start_t_s=float(reset["t_s"]))
        self.event("phase", phase="initialise", seed=seed, estimate_position_m=self.nav.estimate().position_m)
        prior = self._load_prior_map()
        self.hda.sunlit_cells(prior)
        self._ingest(reset["frames"], reset["dropouts"])
        self._run_hda(pre_loop=True)
        if not self._plan(reason="initial plan to the nominal site"):
            self.event("warning", reason="no initial plan: holding attitude until a re-plan succeeds")
        self.event("phase", phase="approach")

    def _health_expectations(self) -> dict:
        """What each enabled sensor should deliver, for the health monitor (rates, full scale, reach)."""
        s = self.config
        out = {}
        for name in SENSORS:
            sec = getattr(s.sensors, name)
            if not sec.enabled:
                continue
            if name == "lidar":
                out[name] = SensorExpectation(1.0 / sec.rate_hz, "lidar", range_max_m=float(sec.range_max_m))
            else:
                bits = self.models.get(name, {}).get("bits")
                full = float(2 ** int(bits) - 1) if name == "camera" and bits else None
                out[name] = SensorExpectation(1.0 / sec.rate_hz, "imager", full_scale=full)
        if s.sensors.star_tracker.enabled:
            out["star_tracker"] = SensorExpectation(1.0 / s.sensors.star_tracker.rate_hz, "attitude")
        return out

    def _health(self, events: list) -> None:
        for ev in events:
            self.sink.event({**ev, "t_s": round(float(ev["t_s"]), 6)})

    def _load_prior_map(self):
        """The orbital reconnaissance map of the approach, if navigation uses it; or None."""
        nav = self.config.navigation
        if not nav.map_relative:
            return None
        span = float(np.max(np.abs(np.asarray(self.config.approach_gate_m[:2]) - self.nominal_target_m[:2])))
        spacing = nav.orbital_map_spacing_m
        # The camera looks ahead and down from high gate: cover well beyond the ground track (up to
        # 2048 posts: a 2 m product still reaches the approach gate 1.2 km out)
        extent = min(max(2.0 * span + 2000.0, 512.0), spacing * 2048)
        lo, hi = self.terrain_extent_m[:2], self.terrain_extent_m[2:]
        extent = min(extent, float(np.min(hi - lo)) - 4.0 * spacing)
        half = 0.5 * extent
        centre = np.clip(self.nominal_target_m[:2], lo + half + spacing, hi - half - spacing)
        try:
            prior = self.vehicle.prior_map(centre.tolist(), extent, spacing, nav.orbital_sun_azimuth_deg,
                                           nav.orbital_sun_elevation_deg)
        except (RemoteError, ValueError) as exc:
            self.event("dropout", sensor="prior_map", reason=str(exc))
            return None
        self.nav.attach_prior_map(prior)
        self.event("prior_map", extent_m=extent, spacing_m=spacing, centre_m=centre, dem_sigma_m=prior.dem_sigma_m)
        return prior

    # ------------------------------------------------------------------ one tick
    def command(self) -> FlightCommand:
        """Control from the estimate: the thrust and attitude to hold over the next tick."""
        st = self.state
        with self.timer("navigation.imu"):
            est = self.nav.estimate()
        from scenes.frames import quat_to_matrix

        cmd = None
        if self.controller.reference is not None:
            cmd = self.controller.command(st.t_s, est.position_m, est.velocity_m_per_s, st.mass_estimate_kg,
                                          thrust_axis_scene=quat_to_matrix(est.attitude_wxyz)[:, 2])
        if cmd is None:
            command = ThrustCommand(self.gravity_at(est.position_m) * -st.mass_estimate_kg, True)
        else:
            command = ThrustCommand(np.asarray(cmd.thrust_scene_N, dtype=float), cmd.engine_on)
            if cmd.phase != st.phase:
                self.event("phase", phase=cmd.phase)
                st.phase = cmd.phase
        st.command_N = np.asarray(command.thrust_scene_N, dtype=float)
        st.thrust_command = command
        return self.actuator_command(command)

    def actuator_command(self, command: ThrustCommand) -> FlightCommand:
        """A scene-frame thrust vector as the vehicle socket's command: its magnitude within the
        nominal engine's range (0 when off), and the attitude that points the thrust axis along it."""
        v = self.nominal
        vec = np.asarray(command.thrust_scene_N, dtype=float)
        mag = math.sqrt(float(vec @ vec))
        on = command.engine_on if command.engine_on is not None else mag > 0.0
        thrust_N = float(min(max(mag, v.thrust_min_N), v.thrust_max_N)) if on else 0.0
        q = None
        if mag > 0.0:
            q = tuple(float(x) for x in attitude_from_axis_and_heading(vec / mag, v.heading_scene))
        return FlightCommand(thrust_N, q)

    def update(self, meas) -> None:
        """The measurements of the tick just flown (:class:`gnc_client.vehicle_client.Measurements`)."""
        st = self.state
        s = self.config
        dt = meas.t_s - st.t_s
        st.t_s = float(meas.t_s)
        cmd = self.actuator_command(st.thrust_command)
        st.mass_estimate_kg -= cmd.thrust_N * self.nominal.mass_flow_per_thrust_kg_per_N_s * dt
        n = len(meas.imu_t_s)
        if n:
            with self.timer("navigation.imu"):
                # the IMU's increments over the tick, as its mean specific force and rate
                span = dt if dt > 0 else self.dt_s
                self.nav.imu(st.t_s, meas.imu_delta_v_body_m_per_s.sum(axis=0) / span,
                             meas.imu_delta_angle_body_rad.sum(axis=0) / span)
        for answer in meas.star_tracker:
            with self.timer("navigation.star_tracker"):
                sample = _StarAnswer(answer["t_s"], answer["attitude_wxyz"], answer.get("reason", ""))
                self._health(self.health.attitude(sample.t_s, sample.attitude_wxyz, sample.reason))
                if self.health.usable("star_tracker") or sample.attitude_wxyz is None:
                    self.nav.star_tracker(answer["t_s"], sample, self.star_tracker_params.covariance_scene)
        self._ingest(meas.frames, meas.dropouts)
        self._health(self.health.tick(st.t_s))
        for ev in self.nav.drain_events():
            self.sink.event(ev)
        self._follow_site()
        if st.t_s + 1e-9 >= st.next_hda_t_s:
            st.next_hda_t_s = st.t_s + 1.0 / s.hda.rate_hz
            self._run_hda()
        if (st.phase in ("approach", "track") and st.last_plan_t_s is not None
                and st.t_s - st.last_plan_t_s >= s.guidance.replan_period_s
                and st.t_s < st.plan_t0_s + st.plan_tf_s - 5.0):
            self._plan(reason="periodic re-plan")
        est = self.nav.estimate()
        if not np.all(np.isfinite(est.position_m)) or np.sqrt(np.trace(est.position_covariance)) > 1000.0:
            if st.failure_reason is None:
                st.failure_reason = "lost navigation: position uncertainty over 1 km"

    def _ingest(self, frames: list, dropouts: list) -> None:
        """Frames (and dropouts) of one tick into the filter, in the sensors' fixed order."""
        by_sensor = {f.sensor: f for f in frames}
        missing = {d["sensor"]: d for d in dropouts}
        for name in SENSORS:
            if name in missing:
                d = missing[name]
                t = float(d.get("t_s", self.t_s))
                self.event("dropout", sensor=name, reason=d["dropout"])
                if name in self.health.sensors:
                    self._health(self.health.dropout(name, t, d["dropout"]))
                self.nav.frame(name, t, None)
            frame = by_sensor.get(name)
            if frame is None:
                continue
            t = float(frame.t_s)
            if not self._healthy(name, t, frame):
                # a sensor the monitor holds failed, stuck or blind: its frames are not fused
                self.nav.frame(name, t, None)
                continue
            self.latest_frames[name] = (t, frame, self.nav.estimate())
            self.sink.sensor_frame(name, t, frame, self.models.get(name))
            with self.timer(f"navigation.{name}"):
                self.nav.frame(name, t, frame)
            if name == "lidar" and frame.points_m is not None and len(frame.points_m):
                T = self.nav.T_scene_sensor(self.nav.estimate(), "lidar")
                self.lidar_clouds.append(transform_points(T, np.asarray(frame.points_m, dtype=float)))
                del self.lidar_clouds[:-5]
            self._keep_samples(name, frame)

    def _healthy(self, name: str, t_s: float, frame) -> bool:
        if name not in self.health.sensors:
            return True
        if name == "lidar":
            ranges = frame.ranges_m
            if ranges is None:
                pts = np.zeros((0, 3)) if frame.points_m is None else np.asarray(frame.points_m, dtype=np.float64)
                ranges = np.linalg.norm(pts, axis=1)
            self._health(self.health.lidar(t_s, ranges))
        elif frame.image is not None:
            self._health(self.health.image(name, t_s, frame.image))
        return self.health.usable(name)

    def _keep_samples(self, name: str, frame) -> None:
        """Sample frames for the report: at the gate and at a few altitudes on the way down."""
        sink = self.sink
        if name == "camera" and frame.image is not None:
            sink.video_frame(frame.image)
        k = sink.sample_counts.get(name, 0)
        marks = (math.inf, 600.0, 250.0, 80.0, 30.0)
        if k < len(marks) and self.altitude_estimate_m() <= marks[k]:
            fields = {"data": frame.image} if frame.image is not None else {}
            if name == "lidar":
                fields = {"points_m": frame.points_m, "ranges_m": frame.ranges_m}
            fields = {k2: v for k2, v in fields.items() if v is not None}
            if fields:
                sink.sample_frame(name, fields)

    def altitude_estimate_m(self) -> float:
        return float(self.nav.estimate().position_m[2] - self.state.target_m[2])

    # ------------------------------------------------------------------ guidance
    def _plan(self, reason: str) -> bool:
        """G-FOLD from the navigation estimate to the terminal gate above the target."""
        st = self.state
        s = self.config
        est = self.nav.estimate()
        gate = terminal_gate_point_m(st.target_m, self.controller_params)
        problem = problem_to_gate(est.position_m, est.velocity_m_per_s, st.mass_estimate_kg, gate,
                                  self.gravity_at(gate), self.nominal, s.guidance, s.lander.pointing_max_deg,
                                  self.gravity.rotation_rate_scene_rad_per_s)
        if problem is None:
            return False
        warm = max(st.plan_t0_s + st.plan_tf_s - st.t_s, 5.0) if math.isfinite(st.plan_tf_s) else None
        t0 = time.perf_counter()
        with self.timer("guidance"):
            result = self.planner.solve(problem, warm=warm)
            if (result.status in ("optimal", "min_error") and warm is not None
                    and plan_overran(result.tf_s, warm) and s.guidance.plan_thrust_max_fraction < 1.0):
                # Behind the plan with the short plans infeasible inside the reserve, the tf search
                # finds only long, drifting solutions: spend the reserve, keep the shorter plan.
                full = self.planner.solve(dataclasses.replace(problem, thrust_max_N=self.nominal.thrust_max_N),
                                          warm=warm)
                if full.status in ("optimal", "min_error") and full.tf_s < result.tf_s:
                    result = full
                    reason = f"{reason}; the reserve plan overran ({warm:.0f} s left), planned with full thrust"
        ok = result.status in ("optimal", "min_error")
        self.event("plan", reason=reason, status=result.status, tf_s=result.tf_s, fuel_kg=result.fuel_kg,
                   landing_error_m=result.landing_error_m, solve_time_s=time.perf_counter() - t0,
                   socp_solves=result.socp_solves, target_m=st.target_m, message=result.message)
        if not ok:
            return False
        ref = ReferenceTrajectory.from_guidance(result, st.t_s, target_scene_m=gate)
        self.controller.set_reference(ref, target_m=st.target_m)
        self.sink.plan(st.t_s, ref.position_m)
        st.plan_t0_s, st.plan_tf_s, st.last_plan_t_s = st.t_s, result.tf_s, st.t_s
        st.replans += 1
        return True

    # ------------------------------------------------------------------ hazard avoidance
    def _run_hda(self, pre_loop: bool = False) -> None:
        st = self.state
        s = self.config
        alt = self.altitude_estimate_m()
        if not pre_loop and not (s.hda.stop_altitude_m <= alt <= s.hda.start_altitude_m):
            return
        out = self.hda.assess(self.nav.estimate(), st.target_m, pre_loop)
        if out is None:
            return
        _, decision = out
        if decision.changed and decision.safe_site_known and alt >= s.hda.stop_altitude_m:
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
              and st.site_choice is None):
            self._site_chosen(decision.reason)   # the current target, judged safe on this map

    def _site_chosen(self, reason: str) -> None:
        """The target is now a site this cycle's map judged safe: note it for the records and hold
        it relative to the terrain (``[hda] anchor_site``)."""
        st = self.state
        st.site_choice = (st.t_s, st.target_m[:2].copy(), self.nav.estimate().position_m[:2].copy())
        if not self.config.hda.anchor_site:
            return
        self.nav.anchor_site(st.t_s, st.target_m, placement_sigma_m=self.config.hda.map_cell_m / math.sqrt(12.0))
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


@dataclass(frozen=True)
class _StarAnswer:
    """One star-tracker answer as the navigation block reads it."""

    t_s: float
    attitude_wxyz: np.ndarray | None
    reason: str
