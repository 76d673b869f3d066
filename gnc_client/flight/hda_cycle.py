"""One hazard-detection cycle of the reference flight software (paper section 2.3).

The sensors are gimballed onto the current target with angles chosen from the navigation
estimate; the plant takes the frames at the true pose with those angles (``vehicle.capture``),
and the flight software puts them back on the ground with the estimate and the same angles, so
navigation errors map into the hazard map as they would on board.
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from scenes.frames import invert_transform, matrix_to_quat, quat_to_matrix, transform_points

from . import hazard as hda
from ..client import RemoteError

# Imagers whose HDA frame is gimballed onto the target (the Lidar always is).
HDA_GIMBALLED_IMAGERS = ("camera",)
# The scene's [hda] plane_fit names, as the hazard block spells them.
PLANE_FIT_METHODS = {"lstsq": "ls", "lmeds": "lmeds"}


def hda_dither_offsets_rad(range_m: float, fov_rad: float, beams_across: int, map_cell_m: float,
                           k_max: int) -> np.ndarray:
    """(k*k, 2) gimbal offsets (about the sensor's x, y) of an HDA Lidar mosaic, 1/k of a beam apart.

    k is the smallest that brings the mosaic's beam spacing at ``range_m`` under the map cell's
    diagonal, so that most cells of a footprint are measured (the plane fit needs half of them),
    capped at ``k_max``. At 500 m one scan of a 128 x 128, 20 deg flash Lidar spaces its beams
    1.4 m apart: fewer than half of a 2 m footprint's 0.5 m cells get a point.
    """
    beam_rad = fov_rad / beams_across
    k = int(np.clip(math.ceil(range_m * beam_rad / (math.sqrt(2.0) * map_cell_m)), 1, k_max))
    steps = (np.arange(k) - 0.5 * (k - 1)) / k * beam_rad
    ox, oy = np.meshgrid(steps, steps)
    return np.column_stack([ox.ravel(), oy.ravel()])


def rotation_about_x_then_y(angle_x_rad: float, angle_y_rad: float) -> np.ndarray:
    """R_x(angle_x) @ R_y(angle_y): tilts a +z boresight by the two angles."""
    cx, sx = math.cos(angle_x_rad), math.sin(angle_x_rad)
    cy, sy = math.cos(angle_y_rad), math.sin(angle_y_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]]) @ np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0],
                                                                                    [-sy, 0.0, cy]])


def gimbal_onto_target(T_body_mount: np.ndarray, target_m, estimate):
    """``(T_body_gimbal, range_m)``: a sensor at its mount, boresight turned onto the target.

    Chosen from the navigation estimate; the optical x axis is kept horizontal. None when the
    lander is within a metre of the target.
    """
    boresight = np.asarray(target_m, float) - estimate.position_m
    rng = float(np.linalg.norm(boresight))
    if rng <= 1.0:
        return None
    z = boresight / rng
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0.0, 0.0])
    R_scene_sensor = np.column_stack([x, np.cross(z, x), z])
    T_body_gimbal = np.eye(4)
    T_body_gimbal[:3, :3] = quat_to_matrix(estimate.attitude_wxyz).T @ R_scene_sensor
    T_body_gimbal[:3, 3] = T_body_mount[:3, 3]
    return T_body_gimbal, rng


class HdaCycle:
    """The HDA's sensing and assessment; the flight software acts on the decision it returns.

    ``fsw`` is the :class:`gnc_client.flight.software.ReferenceFlightSoftware` it serves (its config,
    navigation, vehicle link, models, records and timers). ``plane_fit_rng`` draws the LMedS
    plane fit's samples (``[hda] plane_fit = "lmeds"``; unused with least squares).
    """

    def __init__(self, fsw, plane_fit_rng: np.random.Generator | None = None):
        self.fsw = fsw
        s = fsw.config
        L = s.lander
        self.lander = hda.LanderParams(L.footprint_radius_m, math.radians(L.tipover_slope_deg), L.clearance_m)
        plane_fit = PLANE_FIT_METHODS[s.hda.plane_fit]
        if plane_fit == "lmeds" and plane_fit_rng is None:
            raise ValueError("HdaCycle: [hda] plane_fit = 'lmeds' needs plane_fit_rng (a numpy Generator)")
        self.plane_fit_rng = plane_fit_rng if plane_fit == "lmeds" else None
        # Reachability from this lander's divert authority, its ellipse scaled by [hda] reach_shrink
        # (default 1: for this vehicle G-FOLD reaches more than the ballistic ellipse already says, RULES.md).
        g0 = float(np.linalg.norm(fsw.gravity_at(fsw.nominal_target_m)))
        reach = hda.ReachParams.from_lander(0.9 * L.thrust_max_N, L.wet_mass_kg, math.radians(L.pointing_max_deg),
                                            gravity_m_per_s2=g0, shrink=float(s.hda.reach_shrink))
        retarget = hda.RetargetParams(margin=s.hda.retarget_margin, min_clearance_m=s.hda.min_clearance_m,
                                      nominal_target_xy_m=(float(fsw.nominal_target_m[0]),
                                                           float(fsw.nominal_target_m[1])),
                                      max_divert_m=s.hda.max_divert_m, preference=s.hda.site_preference,
                                      closer_by_m=s.hda.closer_by_m)
        self.params = hda.HdaParams(plane_fit=plane_fit, reach=reach, retarget=retarget,
                                    camera_variance_max=s.hda.camera_variance_max,
                                    camera_variance_max_x_median=s.hda.camera_variance_max_x_median,
                                    thermal_variance_max=s.hda.thermal_variance_max,
                                    hazard_margin_m=s.hda.hazard_margin_m)
        self.scans: list[np.ndarray] = []       # gimballed HDA scans of the target area (scene frame)
        self.last_maps = None
        self.camera_sunlit: np.ndarray | None = None  # grid cells the sun reaches (orbital DEM horizon)

    # ------------------------------------------------------------------ the cycle
    def assess(self, estimate, target_m, pre_loop: bool):
        """Sense and assess; returns ``(maps, decision)`` or None when the assessment failed."""
        f = self.fsw
        s = f.config
        alt = f.altitude_estimate_m()
        self.scan(estimate, target_m)
        # Only recent clouds: older ones were placed with an older estimate, and the drift
        # between them reads as roughness.
        clouds = list(f.lidar_clouds[-1:]) + list(self.scans[-1:])
        # The camera frame gimballed onto the target like the Lidar; the thermal camera's latest
        # navigation frame (RULES.md "Camera image roughness"). Where the camera capture fails,
        # its navigation frame stands in.
        obs = self.images(estimate, target_m)
        for name in ("camera", "thermal"):
            if name not in obs and name in f.latest_frames:
                _, frame, est_f = f.latest_frames[name]
                if frame.image is not None:
                    obs[name] = self.image_observation(name, frame.image, f.nav.T_scene_sensor(est_f, name))
        grid = self.grid()
        t0 = time.perf_counter()
        try:
            with f.timer("hda"):
                maps, decision = hda.assess(
                    grid=grid, lander=self.lander, position_m=estimate.position_m,
                    velocity_m_per_s=estimate.velocity_m_per_s, current_target_m=target_m,
                    point_clouds_scene_m=clouds, camera=obs.get("camera"), thermal=obs.get("thermal"),
                    sun_dir_scene=f.sun_direction_scene, plume_sources_m=f.plume_sources_m,
                    exclusion_radius_m=[p.exclusion_radius_m for p in s.plumes] or 25.0, params=self.params,
                    camera_sunlit=self.camera_sunlit, position_covariance_m2=estimate.position_covariance[:2, :2],
                    rng=self.plane_fit_rng)
        except ValueError as exc:
            f.event("hda", pre_loop=pre_loop, error=str(exc))
            return None
        self.last_maps = maps
        f.event("hda", pre_loop=pre_loop, cycle_time_s=time.perf_counter() - t0, reason=decision.reason,
                changed=decision.changed, safe_site_known=decision.safe_site_known, goodness=decision.goodness,
                altitude_m=alt, lidar_points=int(sum(len(c) for c in clouds)), blocks=len(maps.blocks),
                camera_cells_sunlit=maps.info.get("camera_cells_sunlit"),
                camera_cells_seen=maps.info.get("camera_cells_seen"))
        self.record(maps, grid, decision, target_m, obs)
        return maps, decision

    def _capture(self, name: str, T_body_gimbal: np.ndarray, what: str):
        """A frame through the gimbal from the plant (None on a refusal, logged as a dropout)."""
        f = self.fsw
        try:
            with f.timer(f"sensor.{what}"):
                return f.vehicle.capture(name, matrix_to_quat(T_body_gimbal[:3, :3]))
        except RemoteError as exc:
            f.event("dropout", sensor=what, reason=f"server error {exc.code}: {exc.message}")
            return None

    def scan(self, estimate, target_m) -> None:
        """One Lidar mosaic with the sensor gimballed onto the target (like ALHAT's HDS); HDA uses
        these scans, navigation does not."""
        f = self.fsw
        lid = f.config.sensors.lidar
        if not lid.enabled:
            return
        aim = gimbal_onto_target(f.T_body_sensor["lidar"], target_m, estimate)
        if aim is None or aim[1] > lid.range_max_m:
            return
        T_body_aimed, rng = aim
        T_scene_est_body = self.T_scene_estimated_body(estimate, "lidar")
        clouds = []
        offsets_rad = hda_dither_offsets_rad(rng, math.radians(lid.fov_deg), max(lid.width_px, lid.height_px),
                                             f.config.hda.map_cell_m, f.config.hda.scan_dither_max)
        for offset_rad in offsets_rad:
            # a sub-beam offset of the gimbal (ALHAT's HDS mosaics its flash-Lidar frames the same way)
            T_body_gimbal = T_body_aimed.copy()
            T_body_gimbal[:3, :3] = T_body_aimed[:3, :3] @ rotation_about_x_then_y(*offset_rad)
            frame = self._capture("lidar", T_body_gimbal, "lidar_hda")
            if frame is None or frame.points_m is None or not len(frame.points_m):
                continue
            clouds.append(transform_points(T_scene_est_body @ T_body_gimbal, np.asarray(frame.points_m, dtype=float)))
        if clouds:
            self.scans.append(np.concatenate(clouds))
            del self.scans[:-3]

    def images(self, estimate, target_m, sensors=HDA_GIMBALLED_IMAGERS) -> dict:
        """Frames of the target area through the gimbal, put on the ground with the estimate."""
        f = self.fsw
        obs = {}
        for name in sensors:
            if not getattr(f.config.sensors, name).enabled or name not in f.models:
                continue
            aim = gimbal_onto_target(f.T_body_sensor[name], target_m, estimate)
            if aim is None:
                continue
            frame = self._capture(name, aim[0], f"{name}_hda")
            if frame is not None and frame.image is not None:
                obs[name] = self.image_observation(name, frame.image,
                                                   self.T_scene_estimated_body(estimate, name) @ aim[0])
        return obs

    def T_scene_estimated_body(self, estimate, name: str) -> np.ndarray:
        """The estimated body pose, through sensor ``name``'s own mounting (and its estimated errors)."""
        f = self.fsw
        return f.nav.T_scene_sensor(estimate, name) @ invert_transform(f.T_body_sensor[name])

    def image_observation(self, name: str, image, T_scene_sensor: np.ndarray) -> hda.ImageObservation:
        m = self.fsw.models[name]
        img = np.asarray(image, dtype=np.float32)
        if img.ndim == 3:
            img = img.mean(axis=2)
        return hda.ImageObservation(img, m["fx_px"], m["fy_px"], m["cx_px"], m["cy_px"], T_scene_sensor)

    def grid(self) -> hda.GridSpec:
        # Centred on the nominal target, not the current one: candidates lie within max_divert_m
        # of it, and a map that followed each retarget let the choice walk away cycle by cycle.
        s = self.fsw.config
        return hda.GridSpec.centred(self.fsw.nominal_target_m[:2], s.hda.map_cell_m, (s.hda.map_cells, s.hda.map_cells))

    def sunlit_cells(self, prior) -> np.ndarray | None:
        """Where the sun reaches the HDA map, from the orbital DEM's horizon (None: not known or not needed).

        The camera's shadow-block detector needs direct sun; a camera with its own lamp lights
        the ground itself, and its detector (sun-cast shadows) finds nothing either way.
        """
        f = self.fsw
        cam = f.models.get("camera")
        if cam is None or not f.config.sensors.camera.enabled:
            return None
        if float(cam.get("illuminator_W", 0.0) or 0.0) > 0.0:
            f.event("hda_illumination", reason="camera has its own illuminator: cells not limited to sunlit ground")
            return None
        if prior is None:
            f.event("hda_illumination", reason="no orbital DEM: every camera cell taken as sunlit for blocks")
            return None
        dem_grid = hda.GridSpec(tuple(float(v) for v in prior.origin_m), float(prior.spacing_m),
                                tuple(np.shape(prior.dem_m)))
        vis = hda.sun_visibility(self.grid(), np.asarray(prior.dem_m, dtype=float), dem_grid, f.sun_direction_scene,
                                 dem_sigma_m=float(prior.dem_sigma_m))
        f.event("hda_illumination", reason=vis.summary(), sunlit_fraction=float(vis.sunlit.mean()),
                shadowed_fraction=float(vis.shadowed.mean()),
                horizon_median_deg=float(np.degrees(np.nanmedian(vis.horizon_rad))),
                sun_elevation_deg=float(np.degrees(vis.sun_elevation_rad)))
        self.camera_sunlit = vis.sunlit
        return vis.sunlit

    def record(self, maps, grid, decision, target_m, obs=None) -> None:
        """The cycle's maps and the images it used, for the report and for re-scoring offline."""
        sink = self.fsw.sink
        if sink.out_dir is None:
            return
        arrays = {}
        for fld in dataclasses.fields(maps):
            v = getattr(maps, fld.name)
            if isinstance(v, np.ndarray) and v.dtype != object:
                arrays[fld.name] = v
        for name, o in (obs or {}).items():
            arrays[f"{name}_image"] = np.asarray(o.image, dtype=np.float32)
            arrays[f"{name}_T_scene_sensor"] = np.asarray(o.T_scene_sensor, dtype=float)
            arrays[f"{name}_intrinsics_px"] = np.array([o.fx, o.fy, o.cx, o.cy])
        if self.camera_sunlit is not None:
            arrays["camera_sunlit"] = self.camera_sunlit
        for key, value in maps.info.items():   # the cycle's scalars (scales, counts), for the report tools
            arrays[f"info_{key}"] = np.asarray(float(value))
        arrays.update(origin_m=np.asarray(grid.origin_m), cell_m=np.asarray(grid.cell_m),
                      nominal_target_m=self.fsw.nominal_target_m, current_target_m=np.asarray(target_m, float),
                      chosen_target_m=np.asarray(decision.target_m), t_s=np.asarray(self.fsw.t_s))
        sink.hazard_maps(arrays, grid)
