"""The navigation block of the loop: the scene's sensors bound to the terrain-relative navigator.

It builds the EKF-SLAM navigator of :mod:`gnc_client.flight.navigation` from the
scene (mounts, the intrinsics the server announced in its hello, noise, the
detector choice) and an initial estimate dispersed from the truth by the
scene's ``navigation_*_sigma``, then routes IMU samples and sensor frames to
it. Nothing here sees the truth after the initial draw.
"""
from __future__ import annotations

import math

import numpy as np

from scenes.frames import pose_to_transform, quat_to_matrix
from scenes.schema import Scene

from ..dynamics import GravityModel, TruthState, non_thrust_acceleration_m_per_s2
from .config import FlightConfig
from .navigation import ekf_slam as E
from .navigation import features as FT
from .navigation import models as M
from .navigation.dem_match import DemGrid
from .navigation.fusion import (CameraMount, LidarMount, NavigatorConfig, TerrainRelativeNavigator,
                                dem_fix_config_for)


def effective_gravity_fn(gravity: GravityModel):
    """Gravitation plus centrifugal at zero velocity: the EKF adds Coriolis itself."""
    def g(position_m):
        return np.asarray(non_thrust_acceleration_m_per_s2(np.asarray(position_m, float), np.zeros(3), gravity),
                          float).reshape(3)
    return g


def _intrinsics(model: dict) -> M.CameraIntrinsics:
    return M.CameraIntrinsics(float(model["fx_px"]), float(model["fy_px"]), float(model["cx_px"]),
                              float(model["cy_px"]), int(model["width"]), int(model["height"]))


class PriorDem:
    """The orbital stereo DEM as a height function (bilinear), for the Lidar altimeter."""

    def __init__(self, origin_m, spacing_m: float, dem_m: np.ndarray):
        self.x0, self.y0 = float(origin_m[0]), float(origin_m[1])
        self.s = float(spacing_m)
        self.dem = np.asarray(dem_m, dtype=float)

    def __call__(self, x_m: float, y_m: float) -> float:
        from scipy.ndimage import map_coordinates

        col = (float(x_m) - self.x0) / self.s - 0.5
        row = (float(y_m) - self.y0) / self.s - 0.5
        ny, nx = self.dem.shape
        if not (0.0 <= row <= ny - 1 and 0.0 <= col <= nx - 1):
            return math.nan
        return float(map_coordinates(self.dem, [[row], [col]], order=1)[0])


class NavigationBlock:
    """Thin wrapper the loop talks to; see :class:`TerrainRelativeNavigator` for the filter.

    With an orbital prior map (:meth:`attach_prior_map`) it also localises camera
    frames against the map (absolute horizontal fixes, after Mars 2020's LVS)
    while the lander is high enough for the 4 m map to resolve what it sees,
    and gives the Lidar altimeter the prior DEM as its ground height.
    """

    def __init__(self, navigator: TerrainRelativeNavigator, T_body_sensor: dict, sensors: dict,
                 use_dem_fix: bool = True, imu_only: bool = False, descent_sun_scene=None,
                 fill_light_fraction: float = 0.01):
        self.navigator = navigator
        # the navigator's config as built, before a prior map scaled its DEM-fix floors: each map
        # attached scales from this, never from an already scaled config
        self._config_for_reference_dem = navigator.config
        self.T_body_sensor = T_body_sensor
        self.sensors = sensors  # loop sensor name -> navigator sensor name (or None: not used)
        self.orbital_map = None
        self.prior_dem: PriorDem | None = None
        # Consecutive frames see the same terrain, so their fix errors are correlated: one fix per
        # 6 s, with the covariance the matcher states (its competing peaks included). Below 300 m
        # the footprint spans too few map cells for a correlation to be unique.
        self.map_fix_period_s = 6.0
        self.map_fix_min_altitude_m = 300.0
        self.map_fix_inflation = 1.0
        self._last_map_fix_t_s = -math.inf
        self.map_fixes = 0
        self.imu_only = bool(imu_only)
        self._star_tracker_outage: str | None = None
        # absolute Lidar-to-DEM fixes when a prior map comes ([navigation] dem_fix); off, the DEM
        # is only the altimeter's ground height
        self.use_dem_fix = bool(use_dem_fix)
        # the descent sun (ephemeris) and fill light, to relight the orbital map; None: use it as imaged
        self.descent_sun_scene = None if descent_sun_scene is None else np.asarray(descent_sun_scene, float)
        self.fill_light_fraction = float(fill_light_fraction)

    def update_counts(self) -> dict[str, dict[str, int]]:
        """Accepted / gate-rejected observations by source (TerrainRelativeNavigator.update_counts)."""
        return self.navigator.update_counts()

    def attach_prior_map(self, prior) -> None:
        """Use a :class:`gnc_client.client.PriorMap` (rows south to north) for fixes and the altimeter."""
        from .navigation.map_relative import OrbitalMap, relit_map

        if self.imu_only:
            return

        img = np.asarray(prior.image, dtype=np.float32)[::-1]   # north-up, like a GeoTIFF
        dem = np.asarray(prior.dem_m, dtype=np.float32)[::-1]
        s = float(prior.spacing_m)
        ny = img.shape[0]
        x0 = float(prior.origin_m[0]) + 0.5 * s
        y0 = float(prior.origin_m[1]) + (ny - 0.5) * s
        self.orbital_map = OrbitalMap(img, x0, y0, s, dem_m=dem)
        map_sun = getattr(prior, "sun_direction_scene", None)
        if self.descent_sun_scene is not None and map_sun is not None and self.descent_sun_scene[2] > 0:
            self.orbital_map = relit_map(self.orbital_map, np.asarray(map_sun, float), self.descent_sun_scene,
                                         self.fill_light_fraction)
        self.prior_dem = PriorDem(prior.origin_m, s, prior.dem_m)
        sigma = max(float(prior.dem_sigma_m), 0.1)
        extras = getattr(prior, "extras", None) or {}
        corr_cells = float(extras.get("dem_error_correlation_cells", 4.0))
        # Lidar clouds registered on the DEM give absolute 3-D fixes (they replace the boresight altimeter)
        if self.use_dem_fix:
            self.navigator.config = dem_fix_config_for(self._config_for_reference_dem, sigma)
            self.navigator.dem = DemGrid(np.asarray(prior.dem_m, float), float(prior.origin_m[0]) + 0.5 * s,
                                         float(prior.origin_m[1]) + 0.5 * s, s, sigma, max(corr_cells, 1.0) * s)
        self.navigator.terrain_height_fn = self.prior_dem
        self.navigator.terrain_height_sigma_m = sigma

    @classmethod
    def create(cls, scene: Scene, truth: TruthState, gravity: GravityModel, T_body_sensor: dict, models: dict,
               rng: np.random.Generator, dem_rng: np.random.Generator | None = None) -> "NavigationBlock":
        """From a truth state dispersed by the scene's ``navigation_*_sigma`` (offline tools and tests;
        a flight takes the plant's handover, :meth:`from_handover`)."""
        from ..dynamics import handover_estimate

        handover = handover_estimate(truth, scene.initial_state, rng)
        return cls.from_handover(FlightConfig.assemble(scene), truth.t_s, handover, gravity, T_body_sensor, models,
                                 dem_rng=dem_rng)

    @classmethod
    def from_handover(cls, flight: FlightConfig, t_s: float, handover: dict, gravity: GravityModel,
                      T_body_sensor: dict, models: dict, dem_rng: np.random.Generator | None = None) -> "NavigationBlock":
        """From the estimate handed over at the approach gate (the vehicle socket's reset reply:
        position, velocity, attitude and their sigmas), the flight software's navigation settings
        and the sensors' models (intrinsics as the server announced them); ``dem_rng``: the run's
        generator for the DEM fixes' bootstrap."""
        nav_cfg = flight.navigation
        p0 = np.asarray(handover["position_m"], float)
        v0 = np.asarray(handover["velocity_m_per_s"], float)
        q0 = np.asarray(handover["attitude_wxyz"], float)
        sp, sv = float(handover["position_sigma_m"]), float(handover["velocity_sigma_m_per_s"])
        sa = float(handover["attitude_sigma_rad"])
        imu = flight.imu
        state = E.initial_state(
            t_s, p0, v0, q0, sigma_position_m=max(sp, 0.1), sigma_velocity_m_per_s=max(sv, 0.01),
            sigma_attitude_rad=sa, sigma_accel_bias_m_per_s2=max(imu.accel_bias_sigma_m_per_s2, 1e-6),
            sigma_gyro_bias_rad_per_s=max(imu.gyro_bias_sigma_rad_per_s, 1e-8))
        # The filter's noise is the IMU's, floored so that an ideal IMU does not make it overconfident.
        noise = E.ImuNoise(
            accel_noise_m_per_s2_sqrt_hz=max(imu.accel_noise_density_m_per_s2_per_sqrt_hz, 1e-6),
            gyro_noise_rad_per_s_sqrt_hz=max(imu.gyro_noise_density_rad_per_s_per_sqrt_hz, 1e-8),
            accel_bias_rw_m_per_s3_sqrt_hz=max(imu.accel_bias_random_walk_m_per_s3_per_sqrt_hz, 1e-8),
            gyro_bias_rw_rad_per_s2_sqrt_hz=max(imu.gyro_bias_random_walk_rad_per_s2_per_sqrt_hz, 1e-10))
        config = NavigatorConfig(filter=E.FilterConfig(
            imu_noise=noise, max_landmarks=nav_cfg.max_landmarks,
            omega_scene_rad_per_s=tuple(float(w) for w in gravity.rotation_rate_scene_rad_per_s)),
            lidar_landmarks=nav_cfg.lidar_landmarks, dem_fix_bootstrap_draws=nav_cfg.dem_fix_bootstrap_draws)
        features = FT.FeatureConfig(detector=nav_cfg.detector)
        cameras = []
        sensors = {}
        imu_only = nav_cfg.mode == "imu_only"
        if not imu_only and nav_cfg.use_camera and flight.sensors.camera.enabled and "camera" in models:
            cameras.append(CameraMount("camera", "optical", T_body_sensor["camera"], _intrinsics(models["camera"]),
                                       sigma_px=nav_cfg.pixel_sigma_px, features=features))
            sensors["camera"] = "camera"
        if not imu_only and nav_cfg.use_thermal and flight.sensors.thermal.enabled and "thermal" in models:
            cameras.append(CameraMount("thermal", "thermal", T_body_sensor["thermal"], _intrinsics(models["thermal"]),
                                       sigma_px=max(nav_cfg.pixel_sigma_px, 1.0), features=features))
            sensors["thermal"] = "thermal"
        lidar = None
        if not imu_only and nav_cfg.use_lidar and flight.sensors.lidar.enabled and "lidar" in models:
            L = flight.sensors.lidar
            lidar = LidarMount("lidar", T_body_sensor["lidar"], math.radians(L.fov_deg), (L.height_px, L.width_px),
                               sigma_range_m=max(L.range_sigma_m, 0.01), features=features)
            sensors["lidar"] = "lidar"
        nav = TerrainRelativeNavigator(state, effective_gravity_fn(gravity), cameras=cameras, lidar=lidar,
                                       config=config, dem_rng=dem_rng)
        return cls(nav, T_body_sensor, sensors, use_dem_fix=nav_cfg.dem_fix, imu_only=imu_only,
                   descent_sun_scene=flight.sun_direction_scene, fill_light_fraction=flight.fill_light_fraction)

    # -- inputs --------------------------------------------------------------------------
    def imu(self, t_s: float, specific_force_body_m_per_s2, angular_rate_body_rad_per_s) -> None:
        self.navigator.imu(t_s, specific_force_body_m_per_s2, angular_rate_body_rad_per_s)

    def star_tracker(self, t_s: float, sample, covariance_fn) -> None:
        """One star-tracker answer (:class:`gnc_client.star_tracker.StarTrackerSample`).

        ``covariance_fn(R_scene_body)``: its rotation-error covariance in the scene frame,
        evaluated at the estimated attitude (the filter never sees the truth).
        """
        if self.imu_only:
            return
        if sample.attitude_wxyz is None:
            # logged when the reason changes: a sun exclusion lasts minutes at 2 Hz
            if sample.reason != self._star_tracker_outage:
                self.navigator.dropout(t_s, "star_tracker", sample.reason)
            self._star_tracker_outage = sample.reason
            return
        self._star_tracker_outage = None
        est = self.navigator.estimate()
        self.navigator.attitude_fix(t_s, sample.attitude_wxyz, covariance_fn(quat_to_matrix(est.attitude_wxyz)))

    def frame(self, sensor: str, t_s: float, frame) -> None:
        """Route one frame (a client Frame, or None for a missing one) to the navigator."""
        name = self.sensors.get(sensor)
        if name is None:
            return
        if sensor == "lidar":
            self.navigator.lidar_frame(t_s, None if frame is None else frame.points_m)
            return
        self.navigator.camera_frame(name, t_s, None if frame is None else frame.image)
        if sensor == "camera" and frame is not None and self.orbital_map is not None:
            self._map_fix(t_s, frame.image)

    def _map_fix(self, t_s: float, image) -> None:
        est = self.navigator.estimate()
        ground = self.prior_dem(est.position_m[0], est.position_m[1]) if self.prior_dem else math.nan
        if not math.isfinite(ground):
            return
        if est.position_m[2] - ground < self.map_fix_min_altitude_m or t_s - self._last_map_fix_t_s < self.map_fix_period_s:
            return
        self._last_map_fix_t_s = t_s
        fix = self.navigator.map_fix("camera", t_s, np.asarray(image), self.orbital_map, ground_height_m=ground,
                                     covariance_inflation=self.map_fix_inflation)
        if fix.ok:
            self.map_fixes += 1

    # -- outputs -------------------------------------------------------------------------
    def estimate(self):
        return self.navigator.estimate()

    def nees(self, position_m, velocity_m_per_s, attitude_wxyz) -> float:
        return float(self.navigator.nees(position_m, velocity_m_per_s, attitude_wxyz))

    def anchor_site(self, t_s: float, site_m, placement_sigma_m: float = 0.0) -> None:
        """Hold the landing site relative to the terrain (:meth:`TerrainRelativeNavigator.anchor_site`)."""
        self.navigator.anchor_site(t_s, site_m, placement_sigma_m)

    def site_m(self):
        return self.navigator.site_m()

    def site_relative_covariance(self):
        return self.navigator.site_relative_covariance()

    def T_scene_sensor(self, estimate, sensor: str) -> np.ndarray:
        return pose_to_transform(estimate.position_m, estimate.attitude_wxyz) @ self.T_body_sensor[sensor]

    def drain_events(self) -> list[dict]:
        return self.navigator.drain_events()
