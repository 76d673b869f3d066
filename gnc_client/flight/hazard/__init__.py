"""Hazard detection and avoidance (paper 2.3): sensor data in, hazard maps and a target decision out.

One call per HDA cycle::

    from gnc_client.flight.hazard import assess, GridSpec, LanderParams, HdaParams, ImageObservation, ReachParams

    grid = GridSpec.centred(target_xy_m, cell_m=0.5, shape=(256, 256))        # scene [hda] map_cells, map_cell_m
    params = HdaParams(reach=ReachParams.from_lander(thrust_max_N, mass_kg, np.radians(pointing_max_deg),
                                                      gravity_m_per_s2=g, shrink=0.5))
    maps, decision = assess(
        grid=grid, lander=LanderParams(footprint_radius_m=2.0, tip_over_slope_rad=np.radians(12), clearance_m=0.4),
        position_m=nav.position_m, velocity_m_per_s=nav.velocity_m_per_s,   # NAVIGATION estimate, scene frame
        current_target_m=target_m,
        point_clouds_scene_m=[cloud_scene_m],          # lidar points already in the scene frame (nav pose)
        camera=ImageObservation(img, fx, fy, cx, cy, T_scene_camera),
        thermal=ImageObservation(timg, fx, fy, cx, cy, T_scene_thermal),
        sun_dir_scene=sun_unit_vector, plume_sources_m=vents_xy_m, exclusion_radius_m=25.0,
        params=params)
    if decision.changed: target_m = decision.target_m           # log decision.reason either way

Nothing here reads the truth: every input is a sensor product or the
navigation estimate.  All maps are in the scene frame (x east, y north, z up).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import Block, ImageObservation, camera_variance_image, camera_variance_map, detect_blocks_shadow, \
    image_to_grid, intensity_variance, project_pixels_to_ground, project_points_to_pixels, robust_median
from .illumination import SunVisibility, sun_visibility, terrain_horizon_rad
from .fuzzy import RuleSet, default_rules, evaluate, fuse_safety, load_rules
from .maps import GridSpec, HazardMaps, footprint_fraction, grid_points, hazard_margin_safety, rasterise_disks
from .plane_fit import PlaneFit, fit_planes_lmeds, fit_planes_ls
from .reachability import ReachParams, gfold_agreement, reachability_map
from .retarget import RetargetDecision, RetargetParams, select_target
from .science import science_map
from .thermal import detect_blocks_thermal, thermal_variance_map

__all__ = [
    "Block", "GridSpec", "HazardMaps", "HdaParams", "ImageObservation", "LanderParams", "PlaneFit",
    "ReachParams", "RetargetDecision", "RetargetParams", "RuleSet", "assess", "default_rules",
    "detect_blocks_shadow", "detect_blocks_thermal", "evaluate", "fit_planes_lmeds", "fit_planes_ls",
    "fuse_safety", "gfold_agreement", "grid_points", "intensity_variance", "load_rules",
    "project_pixels_to_ground", "project_points_to_pixels", "reachability_map", "science_map",
    "select_target", "SunVisibility", "sun_visibility", "terrain_horizon_rad",
]


@dataclass(frozen=True)
class LanderParams:
    """What the fuzzy memberships are normalised by (x / x_max)."""

    footprint_radius_m: float         # plane-fit footprint and rock-density footprint
    tip_over_slope_rad: float         # slope x_max
    clearance_m: float                # roughness x_max
    max_rock_area_frac: float = 0.1   # rock-density x_max: footprint area fraction covered by blocks
    rock_min_height_frac: float = 0.5 # blocks lower than this x clearance are ignored

    def __post_init__(self) -> None:
        for name in ("footprint_radius_m", "tip_over_slope_rad", "clearance_m", "max_rock_area_frac"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"LanderParams.{name} must be finite and > 0, got {v!r}")
        if not (0.0 < self.tip_over_slope_rad < np.pi / 2):
            raise ValueError(f"LanderParams.tip_over_slope_rad must be in (0, pi/2), got {self.tip_over_slope_rad!r}")


@dataclass(frozen=True)
class HdaParams:
    plane_fit: str = "ls"                     # "ls" (fast) or "lmeds" (robust, slow): [hda] plane_fit
    lmeds_p_success: float = 0.99
    lmeds_inlier_frac: float = 0.5
    roughness: str = "max_abs"                # LMedS roughness: "max_abs" or "max_positive"
    lidar_min_points_frac: float = 0.5        # a footprint needs this fraction of its cells measured
    camera_variance_max: float = 0.1          # x_max of the median-normalised intensity variance (absolute)
    # x_max as a multiple of the frame's own median variance (RULES.md "Camera image roughness"):
    # a constant-false-alarm scale that holds under sunlight, terrain shadow and a lamp alike.
    # 0 uses camera_variance_max instead.
    camera_variance_max_x_median: float = 6.0
    thermal_variance_max: float = 4.0         # x_max of the thermal variance, image units^2 (K^2)
    sensor_confidence: tuple[float, float, float] = (1.0, 1.0, 1.0)  # lidar, camera, thermal
    science_radius_m: float = 300.0
    # Keep-out margin around flagged hazards (RULES.md "Hazard margin"): the Lidar's gridded
    # residual misses block rims by about one 0.5 m cell, and 2.5 cells of margin flag them.
    hazard_margin_m: float = 1.25
    # ... grown by this many navigation sigmas along each axis (root-sum-square with the above):
    # the maps are placed with the navigation estimate, so a flag lies as far from its hazard as
    # the estimate is off at the time of the map (assess's position_covariance_m2)
    hazard_margin_nav_sigmas: float = 1.0
    detect_blocks: bool = True
    reach: ReachParams = field(default_factory=ReachParams)
    retarget: RetargetParams = field(default_factory=RetargetParams)

    def __post_init__(self) -> None:
        if not (0.0 < self.lidar_min_points_frac <= 1.0):
            raise ValueError(f"HdaParams.lidar_min_points_frac must be in (0, 1], got {self.lidar_min_points_frac!r}")
        if self.plane_fit not in ("ls", "lmeds"):
            raise ValueError(f"HdaParams.plane_fit must be 'ls' or 'lmeds', got {self.plane_fit!r}")
        for name in ("camera_variance_max", "thermal_variance_max", "science_radius_m"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"HdaParams.{name} must be finite and > 0, got {v!r}")
        if not (np.isfinite(self.camera_variance_max_x_median) and self.camera_variance_max_x_median >= 0):
            raise ValueError("HdaParams.camera_variance_max_x_median must be finite and >= 0 (0: absolute scale), "
                             f"got {self.camera_variance_max_x_median!r}")
        if not (np.isfinite(self.hazard_margin_m) and self.hazard_margin_m >= 0):
            raise ValueError(f"HdaParams.hazard_margin_m must be finite and >= 0, got {self.hazard_margin_m!r}")
        if not (np.isfinite(self.hazard_margin_nav_sigmas) and self.hazard_margin_nav_sigmas >= 0):
            raise ValueError("HdaParams.hazard_margin_nav_sigmas must be finite and >= 0, "
                             f"got {self.hazard_margin_nav_sigmas!r}")


def _stack_clouds(point_clouds_scene_m) -> np.ndarray:
    if isinstance(point_clouds_scene_m, np.ndarray):
        point_clouds_scene_m = [point_clouds_scene_m]
    parts = []
    for k, c in enumerate(point_clouds_scene_m):
        a = np.asarray(c, dtype=float)
        if a.size == 0:
            continue
        a = a.reshape(-1, a.shape[-1])
        if a.shape[1] != 3:
            raise ValueError(f"point_clouds_scene_m[{k}] must have shape (N, 3), got {np.shape(c)}")
        parts.append(a)
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def _on_mask(point_m, mask: np.ndarray, grid: GridSpec) -> bool:
    """Whether a scene point lies on a True cell of ``mask`` (False off the grid)."""
    row, col, inside = grid.cell_of(np.asarray(point_m, dtype=float)[:2])
    return bool(inside) and bool(mask[int(row), int(col)])


def assess(*, grid: GridSpec, lander: LanderParams, position_m, velocity_m_per_s, current_target_m,
           point_clouds_scene_m=(), camera: ImageObservation | None = None,
           thermal: ImageObservation | None = None, sun_dir_scene=None, plume_sources_m=(),
           exclusion_radius_m=25.0, params: HdaParams = HdaParams(), rules: RuleSet | None = None,
           rng: np.random.Generator | None = None,
           camera_sunlit: np.ndarray | None = None,
           position_covariance_m2=None) -> tuple[HazardMaps, RetargetDecision]:
    """One HDA cycle: hazard maps from the sensors, then the retarget decision.

    Inputs (scene frame, x east / y north / z up, SI):
      grid: the map grid (cell size, origin, shape).
      lander: footprint radius, tip-over slope, clearance (membership x_max).
      position_m, velocity_m_per_s: the navigation estimate of the lander.
      current_target_m: (x, y[, z]) the target guidance is flying to.
      point_clouds_scene_m: one (N, 3) array or a list of them, lidar returns
        transformed into the scene with the navigation pose; NaN rows = misses.
      camera, thermal: :class:`ImageObservation` (image, fx, fy, cx, cy,
        T_scene_sensor 4x4 in the OpenCV optical convention) or None.
      sun_dir_scene: unit vector towards the sun (needed for camera blocks).
      plume_sources_m: (M, 2|3) vent positions; exclusion_radius_m: float or (M,).
      rng: Generator for the LMedS fit (only used with plane_fit="lmeds").
      camera_sunlit: optional bool map on ``grid``, where direct sunlight reaches
        the ground (:func:`sun_visibility` on the orbital DEM).  Elsewhere no
        block casts a shadow and a dark patch is the terrain's: the camera's
        block density is unknown there (NaN in the maps, and its safety rests on
        the variance alone, which fill light or a lamp still shade).  None:
        every cell is taken as sunlit.
      position_covariance_m2: optional 2x2 (x, y) covariance of the navigation position now,
        with which the maps are placed: the keep-out margin grows by
        ``params.hazard_margin_nav_sigmas`` of it along each axis. None: the margin alone.
    Returns ``(HazardMaps, RetargetDecision)``.  Degenerate inputs (no
    points, all NaN, nothing safe) give maps with invalid masks and a "no safe
    site known" decision that keeps the current target; they never raise.
    """
    rules = rules or default_rules()
    rb = rules.rulebases
    shape = grid.shape
    nan = np.full(shape, np.nan)
    false = np.zeros(shape, dtype=bool)
    info: dict[str, float] = {}

    # ---- lidar: elevation, slope, roughness
    cloud = _stack_clouds(point_clouds_scene_m)
    elevation, count = grid_points(cloud, grid)
    info["lidar_points"] = float(cloud.shape[0])
    if np.isfinite(elevation).sum() >= 3:
        if params.plane_fit == "lmeds":
            if rng is None:
                raise ValueError("assess: plane_fit='lmeds' needs rng (a numpy Generator)")
            fit = fit_planes_lmeds(elevation, grid.cell_m, lander.footprint_radius_m, rng,
                                   p_success=params.lmeds_p_success, inlier_frac=params.lmeds_inlier_frac,
                                   roughness=params.roughness, min_points_frac=params.lidar_min_points_frac)
        else:
            fit = fit_planes_ls(elevation, grid.cell_m, lander.footprint_radius_m,
                                min_points_frac=params.lidar_min_points_frac)
        slope, rough, lidar_valid = fit.slope_rad, fit.roughness_m, fit.valid
        ground_z = robust_median(np.where(fit.valid, fit.c_m, np.nan)) if fit.valid.any() else robust_median(elevation)
    else:
        slope, rough, lidar_valid = nan, nan, false
        tz = np.asarray(current_target_m, dtype=float).reshape(-1)
        ground_z = float(tz[2]) if tz.size == 3 and np.isfinite(tz[2]) else 0.0
    info["ground_z_m"] = ground_z
    s_lidar = np.where(lidar_valid, evaluate(rb["lidar"], slope / lander.tip_over_slope_rad,
                                             rough / lander.clearance_m), np.nan)
    elev_for_proj = elevation if np.isfinite(elevation).any() else None

    # ---- camera / thermal: variance roughness and blocks
    min_h = lander.rock_min_height_frac * lander.clearance_m
    blocks: list[Block] = []

    def rock_map(found) -> np.ndarray:
        keep = [b for b in found if b.height_m >= min_h]
        if not keep:
            return np.zeros(shape)
        mask = rasterise_disks(np.array([b.centre_m[:2] for b in keep]), np.array([0.5 * b.diameter_m for b in keep]), grid)
        return footprint_fraction(mask, grid.cell_m, lander.footprint_radius_m)

    if camera_sunlit is not None:
        camera_sunlit = np.asarray(camera_sunlit, dtype=bool)
        if camera_sunlit.shape != shape:
            raise ValueError(f"assess: camera_sunlit shape {camera_sunlit.shape} does not match the grid {shape}")
    if camera is not None:
        var_img = camera_variance_image(camera, lander.footprint_radius_m, ground_z)
        if var_img is None:
            cam_var, cam_valid = nan, false
        else:
            cam_var, cam_valid = image_to_grid(var_img, camera, grid, elevation_m=elev_for_proj, ground_z_m=ground_z)
        cam_scale = params.camera_variance_max
        if var_img is not None:
            ref = robust_median(var_img)
            info["camera_variance_frame_median"] = float(ref)
            if params.camera_variance_max_x_median > 0 and ref > 0:
                cam_scale = params.camera_variance_max_x_median * ref
        info["camera_variance_scale"] = float(cam_scale)
        found = ()
        if params.detect_blocks and sun_dir_scene is not None:
            found = detect_blocks_shadow(camera, np.asarray(sun_dir_scene, dtype=float), ground_z_m=ground_z)
        rock_valid = cam_valid
        if camera_sunlit is not None:
            # Cast shadows need direct sun: in terrain shadow no block is seen (and none is ruled out).
            rock_valid = cam_valid & camera_sunlit
            info["camera_cells_seen"] = float(cam_valid.sum())
            info["camera_cells_sunlit"] = float(rock_valid.sum())
            found = tuple(b for b in found if _on_mask(b.centre_m, camera_sunlit, grid))
        blocks.extend(found)
        rock_cam = np.where(rock_valid, rock_map(found), np.nan)
        s_cam = np.where(cam_valid, evaluate(rb["camera"], cam_var / cam_scale,
                                             np.nan_to_num(rock_cam) / lander.max_rock_area_frac), np.nan)
    else:
        cam_var, cam_valid, rock_cam, s_cam = nan, false, nan, nan
    if thermal is not None:
        th_var, th_valid = thermal_variance_map(thermal, grid, lander.footprint_radius_m,
                                                elevation_m=elev_for_proj, ground_z_m=ground_z)
        found = detect_blocks_thermal(thermal, ground_z_m=ground_z) if params.detect_blocks else ()
        blocks.extend(found)
        rock_th = np.where(th_valid, rock_map(found), np.nan)
        s_th = np.where(th_valid, evaluate(rb["thermal"], th_var / params.thermal_variance_max,
                                           rock_th / lander.max_rock_area_frac), np.nan)
    else:
        th_var, th_valid, rock_th, s_th = nan, false, nan, nan
    info["blocks"] = float(len(blocks))
    with np.errstate(invalid="ignore"):
        rock = np.fmax(rock_cam, rock_th)

    # ---- safety fusion
    safety, safety_valid = fuse_safety([s_lidar, s_cam, s_th], [lidar_valid, cam_valid, th_valid],
                                       list(params.sensor_confidence))
    placement = None
    if position_covariance_m2 is not None:
        placement = np.asarray(position_covariance_m2, dtype=float)
        if placement.shape != (2, 2) or not np.all(np.isfinite(placement)):
            raise ValueError(f"assess: position_covariance_m2 must be a finite 2x2, got {np.shape(position_covariance_m2)}")
        placement = placement / grid.cell_m**2
        info["margin_nav_sigma_x_m"] = float(np.sqrt(max(placement[0, 0], 0.0))) * grid.cell_m
        info["margin_nav_sigma_y_m"] = float(np.sqrt(max(placement[1, 1], 0.0))) * grid.cell_m
    safety = hazard_margin_safety(safety, safety_valid, params.hazard_margin_m / grid.cell_m, placement,
                                  params.hazard_margin_nav_sigmas)

    # ---- landing reasoning
    d_reach, reach_cls, ell = reachability_map(grid, position_m, velocity_m_per_s, ground_z, params.reach)
    info.update(fall_time_s=ell.fall_time_s, reach_semi_along_m=ell.semi_along_m,
                reach_semi_cross_m=ell.semi_cross_m, reach_centre_x_m=float(ell.centre_m[0]),
                reach_centre_y_m=float(ell.centre_m[1]))
    science, excluded, _ = science_map(grid, plume_sources_m, exclusion_radius_m=exclusion_radius_m,
                                       science_radius_m=params.science_radius_m, rules=rules)
    goodness = evaluate(rb["goodness"], np.where(safety_valid, safety, 0.0), d_reach, science)
    # Hard limits: unseen, unreachable or excluded sites are unsafe whatever the blend says.
    goodness = np.where(~safety_valid | (reach_cls == 0) | excluded, 8.0, goodness)

    maps = HazardMaps(
        cell_m=grid.cell_m, origin_m=tuple(grid.origin_m), shape=tuple(shape),
        elevation_m=elevation, slope_rad=slope, roughness_m=rough, lidar_valid=lidar_valid,
        camera_variance=cam_var, thermal_variance=th_var, rock_density=rock,
        rock_density_camera=rock_cam, rock_density_thermal=rock_th, camera_valid=cam_valid,
        thermal_valid=th_valid, safety_lidar=s_lidar, safety_camera=s_cam, safety_thermal=s_th,
        safety=safety, safety_valid=safety_valid, reach_distance=d_reach, reach_class=reach_cls,
        science=science, science_excluded=excluded, goodness=goodness, frame="scene",
        blocks=tuple(blocks), info=info)
    return maps, select_target(maps, current_target_m, params.retarget, rules)
