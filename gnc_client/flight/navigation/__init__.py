"""Terrain-relative navigation: features, EKF-SLAM, multi-sensor fusion, map-relative fixes.

Typical use by the loop::

    from gnc_client.flight.navigation import (TerrainRelativeNavigator, CameraMount, LidarMount,
                                       CameraIntrinsics, initial_state, FilterConfig, NavigatorConfig)
    nav = TerrainRelativeNavigator(initial_state(t0, p0, v0, q0_wxyz), gravity_fn,
                                   cameras=[CameraMount("nav_cam", "optical", T_body_cam, intr)],
                                   lidar=LidarMount("lidar", T_body_lidar, hfov_rad))
    nav.imu(t_s, specific_force_body_m_per_s2, angular_rate_body_rad_per_s)   # every IMU sample
    nav.camera_frame("nav_cam", t_s, image)                                   # optical / thermal
    nav.lidar_frame(t_s, points_sensor_m)                                     # (H, W, 3) or (N, 3)
    est = nav.estimate()            # NavEstimate: position_m, velocity_m_per_s, attitude_wxyz, covariance
    log.extend(nav.drain_events())  # dropout / recovered events

Conventions: scene frame for landmarks and the state, Hamilton ``wxyz`` body-to-scene attitude,
sensor frames are OpenCV optical (x right, y down, z boresight), mounts are ``T_body_sensor``.
"""
from .ekf_slam import (EkfSlam, FilterConfig, ImuNoise, NavigationWarning, NavState, UpdateReport, initial_state,
                       nees)
from .features import DETECTORS, FeatureConfig, Features, TrackLedger, detect, match_frames, to_uint8
from .fusion import CameraMount, LidarMount, NavEstimate, NavigatorConfig, TerrainRelativeNavigator, estimate_of
from .map_relative import MapFix, OrbitalMap, localise
from .models import CameraIntrinsics

__all__ = [
    "CameraIntrinsics", "CameraMount", "DETECTORS", "EkfSlam", "FeatureConfig", "Features", "FilterConfig",
    "ImuNoise", "LidarMount", "MapFix", "NavEstimate", "NavState", "NavigationWarning", "NavigatorConfig",
    "OrbitalMap", "TerrainRelativeNavigator", "TrackLedger", "UpdateReport", "detect", "estimate_of",
    "initial_state", "localise", "match_frames", "nees", "to_uint8",
]
