"""The navigator's sensor mounts and tuning: :class:`CameraMount`, :class:`LidarMount`, :class:`NavigatorConfig`.

All frozen: a navigator and the pure updates of :mod:`~gnc_client.flight.navigation.updates`
read them and never change them. Units are SI; sensor frames are OpenCV optical (x right,
y down, z boresight) and ``T_body_sensor`` maps sensor points into the body frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from . import ekf_slam as E
from . import features as FT
from . import models as M
from .consistency import ConsistencyConfig

CAMERA_KINDS = ("optical", "thermal")


@dataclass(frozen=True)
class CameraMount:
    """A camera or thermal imager bolted to the body (OpenCV optical frame)."""

    name: str
    # "optical" or "thermal": which image stream of the sensor server the camera reads
    kind: str
    # the camera's pose on the body (p_body = T_body_sensor @ p_sensor)
    T_body_sensor: np.ndarray
    intrinsics: M.CameraIntrinsics
    # noise of one tracked keypoint, per axis (1 sigma, px): ORB keypoints sit about a pixel off
    # the feature; a detector with sub-pixel refinement (SIFT) allows about a third of that
    sigma_px: float = 1.0
    # the detector and matcher that make this camera's tracks
    features: FT.FeatureConfig = field(default_factory=FT.FeatureConfig)

    def __post_init__(self) -> None:
        if self.kind not in CAMERA_KINDS:
            raise ValueError(f"CameraMount {self.name!r}: kind must be one of {CAMERA_KINDS}, got {self.kind!r}")
        T = np.asarray(self.T_body_sensor, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"CameraMount {self.name!r}: T_body_sensor must be a finite 4x4, got shape {T.shape}")
        if not self.sigma_px > 0:
            raise ValueError(f"CameraMount {self.name!r}: sigma_px must be > 0, got {self.sigma_px!r}")


@dataclass(frozen=True)
class LidarMount:
    """A scanning/flash Lidar: beams on a pinhole-like grid of ``grid_shape`` over ``hfov_rad``."""

    name: str
    # the Lidar's pose on the body (p_body = T_body_sensor @ p_sensor)
    T_body_sensor: np.ndarray
    # full horizontal field of view of the beam grid (rad)
    hfov_rad: float
    # beams (rows, columns); an unorganised cloud is binned onto this grid
    grid_shape: tuple[int, int] = (128, 128)
    # noise of one return's range (1 sigma, m)
    sigma_range_m: float = 0.1
    # placement noise of a feature on the elevation image, in beam spacings (1 sigma)
    sigma_keypoint_px: float = 1.0
    # noise of the altimeter's boresight range (1 sigma, m): the centre beams' median also sees
    # the ground's roughness under the footprint, so this is wider than one return's noise
    altimeter_sigma_m: float = 0.3
    # the detector and matcher that track features on the Lidar's elevation image
    features: FT.FeatureConfig = field(default_factory=FT.FeatureConfig)

    def __post_init__(self) -> None:
        T = np.asarray(self.T_body_sensor, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"LidarMount {self.name!r}: T_body_sensor must be a finite 4x4, got shape {T.shape}")
        if not (0 < self.hfov_rad < np.pi):
            raise ValueError(f"LidarMount {self.name!r}: hfov_rad must be in (0, pi), got {self.hfov_rad!r}")

    @property
    def pixel_angle_rad(self) -> float:
        """The angle between neighbouring beams (rad)."""
        return self.hfov_rad / self.grid_shape[1]


@dataclass(frozen=True)
class NavigatorConfig:
    """How the terrain-relative navigator uses its sensors (see each field)."""

    # the EKF-SLAM core: IMU noise, the chi-square gate, the map's size and landmark timeout
    filter: E.FilterConfig = field(default_factory=E.FilterConfig)

    # -- camera tracks and new landmarks ---------------------------------------------------------
    # a frame with fewer tracked features is reported as a "no features" dropout and the track
    # ledger restarts, since nothing is left to match the next frame against
    min_features: int = 8
    # the most landmarks one frame may add: a new frame's map grows gradually, so one bad frame
    # cannot fill the map
    max_new_landmarks_per_frame: int = 20
    # new landmarks are spread over an n x n grid of the image, at most one per cell, so the map
    # constrains the pose from many directions rather than one textured patch
    new_landmark_grid: int = 6
    # a camera-only (delayed start) track is triangulated only once its first and latest rays are
    # this far apart (rad): a narrower angle gives a depth too uncertain to be worth a slot
    min_parallax_rad: float = 0.02
    # ... and enters the map only when its range sigma is below this share of the range
    max_relative_depth_sigma: float = 0.05
    # the triangulated range sigma is widened by this factor: the rays' own noise model ignores
    # the correlation between past poses that the state no longer holds
    triangulation_inflation: float = 1.5
    # Triangulation takes the estimated camera centres as exact, but the estimate moves between
    # views: a baseline error sigma_b adds a depth error range * sigma_b / baseline to the
    # ray-noise term (without it, short-baseline landmarks come out too close).
    triangulation_baseline_sigma_m: float = 0.5
    # Camera-only landmarks (delayed start) only while the Lidar gives no depth to the frame
    # (Lidar off, failed or out of sync): beside working Lidar depth they only add error.
    triangulate_beside_lidar: bool = False
    # landmarks triangulated farther than this (m) are dropped: at such ranges a pixel's noise
    # is metres on the ground and the landmark adds little
    max_landmark_range_m: float = 5000.0

    # -- Lidar depth for camera landmarks --------------------------------------------------------
    # The cloud is kept in scene coordinates, so a Lidar frame gives depth to camera frames up to
    # this far apart in time (s): about one Lidar period, over which the estimated relative
    # motion is good to centimetres.
    lidar_camera_sync_s: float = 1.05
    # side of the window (camera px) over which the Lidar depth at a pixel is read; widened to at
    # least one beam spacing so every pixel sees a return
    lidar_depth_window_px: int = 5
    # a window whose returns span more depth than this share of the nearest is a depth step (an
    # edge): the nearest return is used there, the window's mean elsewhere
    lidar_depth_step_fraction: float = 0.03

    # -- altimeter -------------------------------------------------------------------------------
    # without a DEM the ground height under the boresight is the mean of the mapped landmarks
    # within this radius (m) of the footprint (or a tenth of the range, if wider)
    altimeter_radius_m: float = 30.0

    # -- Lidar elevation-image landmarks and the ICP velocity aid -------------------------------
    # Lidar elevation-image landmarks: off by default, since a coarse Lidar's elevation-image
    # tracks are mostly false matches; the Lidar still gives the camera landmarks their depth,
    # the ICP velocity and the DEM fixes.
    lidar_landmarks: bool = False
    # velocity from point-to-plane ICP between consecutive Lidar clouds
    velocity_aid: bool = True
    # the least sigma of the ICP velocity per axis (m/s): the ICP information alone can claim
    # millimetres per second on a rich surface, beyond what the model's neglected terms allow
    velocity_aid_floor_m_per_s: float = 0.02
    # ICP residuals are spatially correlated (surface resampling), so sigma^2 (J^T J)^-1 is
    # optimistic; the velocity's covariance is that times this factor
    icp_covariance_inflation: float = 6.0
    # the estimated relative motion's error over one Lidar period (m), in the two-sighting
    # check of the Lidar tracks (lidar_front.track_check)
    lidar_track_motion_sigma_m: float = 0.2
    # Lidar tracks only while the relief image's robust spread is this many range sigmas: under it
    # the image is range noise and its keypoints do not repeat
    lidar_min_relief_sigmas: float = 1.1
    # ... and only from a frame where this share of the re-sighted tracks pass the two-sighting check
    lidar_min_track_pass_fraction: float = 0.6

    # -- dropouts --------------------------------------------------------------------------------
    # a sensor with no frame for this long (s) is reported silent (a dropout event), and
    # "recovered" when its frames come back
    silent_after_s: float = 2.0

    # -- Lidar-to-DEM fixes (dem_match, dem_update) ----------------------------------------------
    # at most one fix per this period (s): consecutive clouds overlap and see the same DEM error
    dem_fix_period_s: float = 2.0
    # the fit's own covariance is widened by this factor for that overlap between fixes
    dem_fix_inflation: float = 2.0
    # the coarse search spans this many horizontal position sigmas around the estimate
    dem_fix_n_sigma: float = 3.0
    # Floors of the fix's sigma for the reference DEM (DEM_FIX_FLOORS_REFERENCE_SIGMA_M; scaled by
    # dem_fix_config_for): the DEM error that consecutive fixes share, and the height's bias from
    # the stereo DEM's smoothing against the nearest Lidar returns.
    dem_fix_floor_xy_m: float = 4.0
    dem_fix_floor_z_m: float = 0.8
    # With dem_fix_bias the floors are the sigma of a 3-D first-order Gauss-Markov bias (time
    # constant dem_fix_bias_tau_s) carried in the map as one pseudo-landmark, so consecutive
    # fixes that share one DEM error do not average it down; only dem_fix_white_xy_m / _z_m of
    # each fix is independent.
    dem_fix_bias: bool = True
    # the bias's correlation time (s): how long consecutive fixes go on sharing one DEM error as
    # the cloud moves over the terrain; the bias decays towards its stationary sigma over it
    dem_fix_bias_tau_s: float = 20.0
    # dem_match "Bootstrap": each fix repeated on this many fresh draws of the DEM's error, whose
    # spread becomes the bias's covariance (0: off; the floors above). Off by default: the fit's
    # own covariance already leaves the directions the terrain does not constrain open
    # (dem_match "Relief the DEM error makes"), at a fraction of the cost.
    dem_fix_bootstrap_draws: int = 0
    # the bootstrap's covariance is multiplied by this before the filter uses it
    dem_fix_bootstrap_variance_scale: float = 1.0
    # a bootstrapped fix's horizontal direction is used only where the bias sigma along it is at
    # most this many position sigmas (dem_update.fix_directions; inf: every direction is used)
    dem_fix_max_bias_to_position_sigma: float = float("inf")
    # the least horizontal sigma of a bootstrapped bias (m): a few draws can all agree by chance
    dem_fix_bootstrap_floor_xy_m: float = 0.5
    # the independent part of each fix's error, horizontal and vertical (1 sigma, m), beside the
    # shared bias
    dem_fix_white_xy_m: float = 2.0
    dem_fix_white_z_m: float = 0.3
    # fit the cloud's tilt too (dem_match "Tilt"), so an attitude error does not shift the fix
    dem_fix_tilt: bool = True
    # The tilt's ridge prior is this times the filter's attitude sigma: a fix every 2 s must not
    # re-use the filter's attitude knowledge as if new.
    dem_fix_tilt_prior_scale: float = 3.0
    # ... but never under this: the fitted tilt also takes the DEM's own correlated height error
    # (tenths of a degree over a few hundred metres), which an arcsecond star-tracker attitude
    # sigma would otherwise pin into the horizontal fix.
    dem_fix_tilt_floor_rad: float = float(np.radians(0.2))
    # this many fixes in a row failing the gate mean the filter is confidently wrong: the
    # position covariance is then widened by the innovation so the next fix can pull it back
    dem_fix_max_rejects: int = 3
    # Low in the descent the cloud covers a few DEM cells, where a horizontal registration on a
    # noisy DEM is a guess: below this extent (the smaller side of the cloud's bounding box, in
    # DEM cells) only the fix's height is used.
    dem_fix_min_extent_cells: float = 16.0

    # -- consistency monitor ---------------------------------------------------------------------
    # the windowed chi-square test on each absolute sensor's innovations (consistency.py); on a
    # detection the covariance is inflated along the offending direction and an event is logged
    consistency_monitor: bool = True
    consistency: ConsistencyConfig = field(default_factory=ConsistencyConfig)


#: the prior DEM's height sigma for which the DEM-fix floors of :class:`NavigatorConfig` hold
#: (a 4 m-post stereo DEM, 1 m sigma correlated over 16 m)
DEM_FIX_FLOORS_REFERENCE_SIGMA_M = 1.0


def dem_fix_config_for(config: NavigatorConfig, dem_sigma_m: float) -> NavigatorConfig:
    """``config`` with the DEM-fix floors scaled to a prior DEM of height sigma ``dem_sigma_m``.

    The floors and white parts hold for the reference DEM. A DEM of finer posts has both a
    smaller height error and a shorter error correlation (the orbital product's sigma and
    correlation length both scale with its post spacing), and the height floor's smoothing bias
    shrinks with the posts too, so the floors are scaled linearly with the sigma (a model;
    docs/validation.md holds its checks). Where the terrain itself carries no information along a
    direction a finer DEM buys little there; the fit's covariance says so (dem_match). The tilt
    floor is left alone (a DEM tilt over a few hundred metres also comes from the attitude). A
    reference-sigma DEM gives ``config`` itself.
    """
    s = float(dem_sigma_m)
    if not (math.isfinite(s) and s > 0):
        raise ValueError(f"dem_fix_config_for: dem_sigma_m must be finite and > 0, got {dem_sigma_m!r}")
    k = s / DEM_FIX_FLOORS_REFERENCE_SIGMA_M
    if k == 1.0:
        return config
    return replace(config, dem_fix_floor_xy_m=config.dem_fix_floor_xy_m * k,
                   dem_fix_floor_z_m=config.dem_fix_floor_z_m * k,
                   dem_fix_white_xy_m=config.dem_fix_white_xy_m * k,
                   dem_fix_white_z_m=config.dem_fix_white_z_m * k,
                   dem_fix_bootstrap_floor_xy_m=config.dem_fix_bootstrap_floor_xy_m * k)
