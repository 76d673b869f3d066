"""Multi-sensor front end: optical, thermal and Lidar tracks, Lidar altimeter, velocity aid.

:class:`TerrainRelativeNavigator` owns one :class:`~gnc_client.flight.navigation.ekf_slam.NavState`
and feeds it from

* IMU samples (:meth:`imu`): prediction; the filter time is the time of the last sample.
* camera or thermal frames (:meth:`camera_frame`, or :meth:`camera_tracks` with ready-made
  tracks): pinhole bearing updates of mapped landmarks; new landmarks
    1. straight into 3-D with a Lidar range when a Lidar frame no older than
       ``lidar_camera_sync_s`` (one Lidar period: the cloud is kept in scene
       coordinates) covers the pixel (pixel + range, eqs. (16)-(22)), or else
    2. by **delayed start**: every ray (camera centre and direction from the estimate at that
       frame) of a not-yet-mapped track is kept; once the first and the latest ray are
       ``min_parallax_rad`` apart the rays are triangulated (weighted least squares) and, when
       the range sigma along the current ray is below ``max_relative_depth_sigma`` of the range,
       the landmark enters as current pixel + triangulated range (eqs. (16)-(22) with
       ``w = (u, v, range)``) with the triangulation's range variance x ``triangulation_inflation^2``.
    We chose delayed start over inverse depth to keep one 3-D landmark type in the map (every
    model, Jacobian and the map cap then count 3 entries per landmark).  The price, measured on
    the synthetic descents: camera-only runs keep the *position* NEES in band but velocity and
    attitude become over-confident after ~10 s (pose NEES 30-50 at 20 s, 9 dof), because the past
    poses the rays came from are not in the state and their correlation is dropped.  With a Lidar
    the camera landmarks get their range from the Lidar cloud instead and the pose NEES stays in
    the 95 % band.  Inverse depth (Civera 2008) is the upgrade path if camera-only matters.
* Lidar frames (:meth:`lidar_frame`: ``points_sensor_m`` organised (H, W, 3) or a list (N, 3)
  in the Lidar optical frame; ranges + beam directions convert with :func:`points_from_ranges`):
  features of the local-relief elevation image (:func:`~gnc_client.flight.navigation.features.lidar_relief_image`;
  3-D landmarks observed as 3-D points, bilinear between the beams around each keypoint, with the
  point noise slid along the local surface), the altimeter (boresight range, median of the 3x3
  centre beams) and the ICP velocity aid. A Lidar track feeds the filter only where its last two
  sightings, each placed with the estimated pose, agree within their noise (a false match moves on
  the ground), a landmark starts only from such a confirmed track, and frames with no relief above
  the range noise or where most re-sighted tracks fail give no tracks (:meth:`_lidar_landmark_frame`).
* the altimeter (:meth:`altimeter`): range along the Lidar boresight to the ground.  The local
  ground height is ``terrain_height_fn(x, y)`` when one is given (an orbital DEM), else the
  mean height of the mapped landmarks within ``altimeter_radius_m`` of the boresight footprint;
  those landmarks get their columns in H so the map and the altitude stay consistent, and the
  spread of their heights is added to the noise (terrain roughness).
* the velocity aid (:meth:`velocity_aid` for an external scene-frame velocity, or automatically
  from consecutive Lidar frames): point-to-plane ICP between clouds gives the sensor
  displacement; divided by the frame gap and shifted by half a gap of the current acceleration it
  measures the current velocity *in the current Lidar frame* (model
  :func:`~gnc_client.flight.navigation.models.sensor_velocity_model`, so the attitude stays in H; rotating
  it to the scene with the estimated attitude made the filter over-confident).  Its covariance is
  the ICP information inverse x ``icp_covariance_inflation`` (residuals of resampled surfaces are
  correlated) plus a floor; flat terrain leaves the horizontal directions weak by itself.  The
  same cloud also feeds the Lidar landmark updates (a small double count, covered by the
  inflation).  Lever-arm rotation terms are neglected.
* absolute position fixes from :mod:`~gnc_client.flight.navigation.map_relative` (:meth:`position_fix`).
* absolute attitude from a star tracker (:meth:`attitude_fix`, model
  :func:`~gnc_client.flight.navigation.models.attitude_model`): the residual ``Log(R_meas R_est^T)``
  with the tracker's covariance rotated into the scene frame. The terrain sensors alone leave
  the attitude at 0.1-0.25 deg (a landmark map that turns with the lander fits the images as
  well), and that error times the slant range misplaces every Lidar point.

Two map slots are filter states but no terrain feature (keys.PseudoLandmark: never pruned,
never a ground reference for the altimeter, left out of :class:`NavEstimate`): the DEM-fix bias,
and the landing site that the HDA chose (:meth:`anchor_site`). The site enters as a point fixed
to the pose of the map that chose it, so absolute corrections after the map move it with the
lander, and the lander lands on the ground the map judged, not on the scene point the map's
misplacement gave it.

Dropouts (a dark frame with no features, a missing frame, a non-finite sample, a silent sensor)
never raise: the filter goes on with what is left and :attr:`events` receives
``{"t_s", "kind": "dropout", "sensor", "reason"}`` dicts (``"recovered"`` when a silent sensor
comes back) for the run log.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace
from typing import Callable

import cv2
import numpy as np

from . import ekf_slam as E
from . import features as FT
from . import models as M
from .consistency import ConsistencyConfig, ConsistencyMonitor, Detection
from .icp import point_to_plane_icp
from .keys import PSEUDO_LANDMARK_IDS, PseudoLandmark
from .geometry import quat_to_matrix

CAMERA_KINDS = ("optical", "thermal")


@dataclass(frozen=True)
class CameraMount:
    """A camera or thermal imager bolted to the body (OpenCV optical frame)."""

    name: str
    kind: str                     # "optical" or "thermal"
    T_body_sensor: np.ndarray
    intrinsics: M.CameraIntrinsics
    sigma_px: float = 1.0         # ~1 px for ORB (keypoints ~0.75 px off); ~0.3 for SIFT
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
    T_body_sensor: np.ndarray
    hfov_rad: float
    grid_shape: tuple[int, int] = (128, 128)
    sigma_range_m: float = 0.1
    sigma_keypoint_px: float = 1.0
    altimeter_sigma_m: float = 0.3
    features: FT.FeatureConfig = field(default_factory=FT.FeatureConfig)

    def __post_init__(self) -> None:
        T = np.asarray(self.T_body_sensor, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"LidarMount {self.name!r}: T_body_sensor must be a finite 4x4, got shape {T.shape}")
        if not (0 < self.hfov_rad < np.pi):
            raise ValueError(f"LidarMount {self.name!r}: hfov_rad must be in (0, pi), got {self.hfov_rad!r}")

    @property
    def pixel_angle_rad(self) -> float:
        return self.hfov_rad / self.grid_shape[1]


@dataclass(frozen=True)
class NavigatorConfig:
    filter: E.FilterConfig = field(default_factory=E.FilterConfig)
    min_features: int = 8                   # fewer than this in a frame: "no features" dropout
    max_new_landmarks_per_frame: int = 20
    new_landmark_grid: int = 6              # spread new landmarks over an n x n grid of the image
    min_parallax_rad: float = 0.02           # first-to-last ray angle before triangulating
    max_relative_depth_sigma: float = 0.05   # delayed start waits until sigma_range / range is below
    triangulation_inflation: float = 1.5
    # Triangulation takes the estimated camera centres as exact, but the estimate moves between
    # views: a baseline error sigma_b adds a depth error range * sigma_b / baseline to the
    # ray-noise term (without it, short-baseline landmarks come out too close).
    triangulation_baseline_sigma_m: float = 0.5
    # Camera-only landmarks (delayed start) only while the Lidar gives no depth to the frame
    # (Lidar off, failed or out of sync): beside working Lidar depth they only add error.
    triangulate_beside_lidar: bool = False
    max_landmark_range_m: float = 5000.0
    # the cloud is kept in scene coordinates, so a 1 Hz Lidar still gives depth to 2 Hz camera frames
    # (the estimated relative motion over one Lidar period is accurate to centimetres)
    lidar_camera_sync_s: float = 1.05
    lidar_depth_window_px: int = 5
    lidar_depth_step_fraction: float = 0.03   # a window spanning more depth than this is a step
    altimeter_radius_m: float = 30.0
    # Lidar elevation-image landmarks: off by default, since a coarse Lidar's elevation-image
    # tracks are mostly false matches; the Lidar still gives the camera landmarks their depth,
    # the ICP velocity and the DEM fixes.
    lidar_landmarks: bool = False
    velocity_aid: bool = True
    velocity_aid_floor_m_per_s: float = 0.02
    # ICP residuals are spatially correlated (surface resampling), so sigma^2 (J^T J)^-1 is optimistic
    icp_covariance_inflation: float = 6.0
    # the estimated relative motion's error over one Lidar period, in the two-sighting check of the
    # Lidar tracks (fusion._lidar_track_check)
    lidar_track_motion_sigma_m: float = 0.2
    # Lidar tracks only while the relief image's robust spread is this many range sigmas: under it
    # the image is range noise and its keypoints do not repeat
    lidar_min_relief_sigmas: float = 1.1
    # ... and only from a frame where this share of the re-sighted tracks pass the two-sighting check
    lidar_min_track_pass_fraction: float = 0.6
    silent_after_s: float = 2.0             # a sensor with no frame for this long is reported
    # Lidar-to-DEM fix (dem_match): at most one per period; consecutive clouds overlap and see the
    # same DEM error, so each fix's covariance is inflated by dem_fix_inflation
    dem_fix_period_s: float = 2.0
    dem_fix_inflation: float = 2.0
    dem_fix_n_sigma: float = 3.0             # the coarse search spans this many position sigmas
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
    dem_fix_bias_tau_s: float = 20.0
    # dem_match "Bootstrap": each fix repeated on this many fresh draws of the DEM's error, whose
    # spread becomes the bias's covariance (0: off; the floors above). Off by default: the fit's
    # own covariance already leaves the directions the terrain does not constrain open
    # (dem_match "Relief the DEM error makes"), at a fraction of the cost.
    dem_fix_bootstrap_draws: int = 0
    # times the bootstrap's covariance before the filter uses it
    dem_fix_bootstrap_variance_scale: float = 1.0
    # see _dem_fix_directions (inf: every direction of a bootstrapped fix is used)
    dem_fix_max_bias_to_position_sigma: float = float("inf")
    dem_fix_bootstrap_floor_xy_m: float = 0.5   # the least xy sigma of the bias (a few draws can all agree)
    dem_fix_white_xy_m: float = 2.0
    dem_fix_white_z_m: float = 0.3
    dem_fix_tilt: bool = True               # fit the cloud's tilt too (dem_match "Tilt")
    # The tilt's ridge prior is this times the filter's attitude sigma: a fix every 2 s must not
    # re-use the filter's attitude knowledge as if new.
    dem_fix_tilt_prior_scale: float = 3.0
    # ... but never under this: the fitted tilt also takes the DEM's own correlated height error
    # (tenths of a degree over a few hundred metres), which an arcsecond star-tracker attitude
    # sigma would otherwise pin into the horizontal fix.
    dem_fix_tilt_floor_rad: float = float(np.radians(0.2))
    dem_fix_max_rejects: int = 3            # consecutive gate failures before the position is widened
    # Low in the descent the cloud covers a few DEM cells, where a horizontal registration on a
    # noisy DEM is a guess: below this extent (the smaller side of the cloud's bounding box, in
    # DEM cells) only the fix's height is used.
    dem_fix_min_extent_cells: float = 16.0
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


@dataclass(frozen=True)
class NavEstimate:
    t_s: float
    position_m: np.ndarray
    velocity_m_per_s: np.ndarray
    attitude_wxyz: np.ndarray
    accel_bias_m_per_s2: np.ndarray
    gyro_bias_rad_per_s: np.ndarray
    covariance: np.ndarray            # robot error-state covariance 15x15 (p, v, dtheta, ba, bg)
    landmarks_m: np.ndarray
    landmark_ids: np.ndarray

    @property
    def position_covariance(self) -> np.ndarray:
        return self.covariance[0:3, 0:3]

    @property
    def velocity_covariance(self) -> np.ndarray:
        return self.covariance[3:6, 3:6]

    @property
    def attitude_covariance(self) -> np.ndarray:
        return self.covariance[6:9, 6:9]


def estimate_of(state: E.NavState) -> NavEstimate:
    real = ~state.pseudo_landmark_mask
    return NavEstimate(state.t_s, state.position_m.copy(), state.velocity_m_per_s.copy(), state.attitude_wxyz.copy(),
                       state.accel_bias_m_per_s2.copy(), state.gyro_bias_rad_per_s.copy(), state.robot_covariance,
                       state.landmarks_m[real].copy(), state.landmark_ids[real].copy())


def points_from_ranges(ranges_m: np.ndarray, directions_sensor: np.ndarray) -> np.ndarray:
    """Lidar points in the sensor frame from ranges (H, W) or (N,) and unit beam directions (..., 3)."""
    r = np.asarray(ranges_m, float)
    d = np.asarray(directions_sensor, float)
    if d.shape != r.shape + (3,):
        raise ValueError(f"points_from_ranges: directions shape {d.shape} must be ranges shape {r.shape} + (3,)")
    return r[..., None] * d


def _triangulate(centres: np.ndarray, dirs: np.ndarray, sigma_theta: float):
    """Weighted least-squares intersection of rays (unit ``dirs``) and its covariance.

    Each ray constrains the two directions across it with sigma ``range * sigma_theta``;
    the first pass gives the ranges, the second weights with them.
    """
    l = None
    w = np.ones(len(centres))
    for _ in range(2):
        Pm = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]          # (n,3,3) projectors
        A = np.einsum("n,nij->ij", w, Pm)
        b = np.einsum("n,nij,nj->i", w, Pm, centres)
        if np.linalg.cond(A) > 1e12:
            return None, None
        l = np.linalg.solve(A, b)
        r = np.maximum(np.linalg.norm(l - centres, axis=1), 1e-3)
        w = 1.0 / (r * sigma_theta) ** 2
    A = np.einsum("n,nij->ij", w, Pm)
    return l, np.linalg.inv(A)


def _spread(uv: np.ndarray, priority: np.ndarray, n_max: int, width: int, height: int, grid: int) -> np.ndarray:
    """Indices of at most ``n_max`` candidates, best ``priority`` first, at most one per grid cell."""
    if len(uv) == 0 or n_max <= 0:
        return np.zeros(0, np.int64)
    cx = np.clip((uv[:, 0] / max(width, 1) * grid).astype(int), 0, grid - 1)
    cy = np.clip((uv[:, 1] / max(height, 1) * grid).astype(int), 0, grid - 1)
    order = np.argsort(-priority, kind="stable")
    _, first = np.unique((cy * grid + cx)[order], return_index=True)
    chosen = order[first]
    chosen = chosen[np.argsort(-priority[chosen], kind="stable")]
    return chosen[:n_max]


def _scale_bootstrap(fix, scale: float):
    """``fix`` with its bootstrap covariance (and that share of its covariance) times ``scale``."""
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"NavigatorConfig.dem_fix_bootstrap_variance_scale must be finite and > 0, got {scale!r}")
    if fix.bootstrap_covariance is None or scale == 1.0:
        return fix
    boot = scale * np.asarray(fix.bootstrap_covariance, float)
    return replace(fix, covariance=fix.covariance - fix.bootstrap_covariance + boot, bootstrap_covariance=boot)


def _with_horizontal_variances(C: np.ndarray, new_variances) -> np.ndarray:
    """A copy of the 3x3 ``C`` whose horizontal block keeps its principal directions ``V`` and takes
    the variances ``new_variances(w, V)`` in place of its own ``w``."""
    C = np.array(C, float)
    w, V = np.linalg.eigh(0.5 * (C[:2, :2] + C[:2, :2].T))
    C[:2, :2] = (V * new_variances(w, V)) @ V.T
    return C


class TerrainRelativeNavigator:
    """The navigation block of the loop (thin orchestration over :mod:`ekf_slam`)."""

    def __init__(self, state: E.NavState, gravity: E.GravityFn, cameras: list[CameraMount] = (),
                 lidar: LidarMount | None = None, config: NavigatorConfig = NavigatorConfig(),
                 terrain_height_fn: Callable[[float, float], float] | None = None,
                 terrain_height_sigma_m: float = 2.0):
        self._state = state
        self._imu_buffer: list = []     # IMU steps not yet applied to the covariance
        self._buffer_dt = 0.0
        self.gravity = gravity
        self.config = config
        self.cameras = {c.name: c for c in cameras}
        self.lidar = lidar
        self.terrain_height_fn = terrain_height_fn
        self.terrain_height_sigma_m = float(terrain_height_sigma_m)
        self.events: list[dict] = []
        self.reports: list[E.UpdateReport] = []
        base = 1_000_000_000
        self.ledgers = {name: FT.TrackLedger(c.features, id_base=(i + 1) * base) for i, (name, c) in
                        enumerate(self.cameras.items())}
        if lidar is not None:
            self.ledgers[lidar.name] = FT.TrackLedger(lidar.features, id_base=(len(self.cameras) + 1) * base)
        self._anchors: dict[int, list[tuple[np.ndarray, np.ndarray, float]]] = {}
        self._last_imu: tuple[np.ndarray, np.ndarray] | None = None
        self._last_frame_t: dict[str, float] = {}
        self._silent: set[str] = set()
        self._lidar_prev: dict | None = None      # last Lidar frame: points, scene pose, t_s
        self._lidar_track_points: dict[int, np.ndarray] = {}   # Lidar track id -> last sighting (scene)
        self.dem = None                            # dem_match.DemGrid: Lidar-to-DEM fixes when set
        # draws the DEM error for the fixes' bootstrap; the loop sets its own seeded subsystem
        # generator, this default keeps a bare navigator deterministic too
        self.dem_rng: np.random.Generator = np.random.default_rng(0)
        self._last_dem_fix_t_s = -np.inf
        self._dem_bias_t_s = -np.inf
        self._dem_rejects = 0
        self.dem_fixes = 0
        self.monitor = ConsistencyMonitor(config.consistency)

    # -- bookkeeping -------------------------------------------------------------------------
    @property
    def state(self) -> E.NavState:
        """The filter state, with every buffered IMU sample applied."""
        if self._imu_buffer:
            buf, self._imu_buffer, self._buffer_dt = self._imu_buffer, [], 0.0
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", E.NavigationWarning)
                self._state = E.predict_many(self._state, buf, self.gravity, self.config.filter)
        return self._state

    @state.setter
    def state(self, value: E.NavState) -> None:
        self._imu_buffer, self._buffer_dt = [], 0.0
        self._state = value

    @property
    def t_s(self) -> float:
        """Filter time including buffered IMU samples."""
        return self._state.t_s + self._buffer_dt

    def _event(self, t_s: float, kind: str, sensor: str, reason: str, warn: bool = False, **fields) -> None:
        self.events.append({"t_s": float(t_s), "kind": kind, "sensor": sensor, "reason": reason, **fields})
        if warn:
            warnings.warn(f"navigation {kind}: {sensor} at t={t_s:.3f} s: {reason}", E.NavigationWarning, stacklevel=3)

    def dropout(self, t_s: float, sensor: str, reason: str) -> None:
        """Record that ``sensor`` gave nothing at ``t_s`` (for sensors simulated outside the navigator)."""
        self._event(t_s, "dropout", sensor, reason)

    def drain_events(self) -> list[dict]:
        out, self.events = self.events, []
        return out

    _BLOCKS = {"position": M.P_SL, "velocity": M.V_SL, "attitude": M.TH_SL}

    def _watch(self, sensor: str, t_s: float, rep: E.UpdateReport | None, block: str, to_block: np.ndarray,
               innovation) -> None:
        """Feed one gated measurement (accepted or rejected) to the consistency monitor and act on
        a detection at once: the ``block`` covariance grows by the window's excess innovation
        second moment, a DEM-fix detection also resets the fix bias, and an event says so.
        ``to_block`` (3 x m) maps the measurement's innovation onto the block's scene axes."""
        if not self.config.consistency_monitor or rep is None or len(rep.nis) == 0:
            return
        A = np.asarray(to_block, float)
        nu = np.asarray(innovation, float).reshape(-1)
        S = None if rep.innovation_covariance is None else A @ rep.innovation_covariance @ A.T
        det = self.monitor.add(sensor, t_s, float(rep.nis[0]), len(nu), block, A @ nu, S)
        if det is not None:
            self._inflate(det)

    def _inflate(self, det: Detection) -> None:
        st = self.state
        P = st.covariance.copy()
        sl = self._BLOCKS[det.block]
        P[sl, sl] += det.inflation
        st = replace(st, covariance=P)
        if det.sensor.endswith(".dem") and st.has(PseudoLandmark.DEM_BIAS):
            st = E.remove_landmarks(st, [PseudoLandmark.DEM_BIAS])
        self.state = st
        w, V = np.linalg.eigh(det.inflation)
        self._event(det.t_s, "consistency", det.sensor, det.describe(), block=det.block, nis_sum=det.nis_sum,
                    bound=det.bound, count=det.count, inflation_sigma=float(np.sqrt(max(w[-1], 0.0))),
                    direction=[float(v) for v in V[:, -1]])

    def estimate(self) -> NavEstimate:
        return estimate_of(self.state)

    def nees(self, position_m=None, velocity_m_per_s=None, attitude_wxyz=None) -> float:
        return E.nees(self.state, position_m, velocity_m_per_s, attitude_wxyz)

    def _frame_seen(self, sensor: str, t_s: float) -> None:
        self._last_frame_t[sensor] = t_s
        if sensor in self._silent:
            self._silent.discard(sensor)
            self._event(t_s, "recovered", sensor, "frames again")

    def check_silent_sensors(self, t_s: float) -> None:
        for sensor, t_last in self._last_frame_t.items():
            if sensor not in self._silent and t_s - t_last > self.config.silent_after_s:
                self._silent.add(sensor)
                self._event(t_s, "dropout", sensor, f"no frame for {t_s - t_last:.2f} s")

    def _advance_to(self, t_s: float) -> None:
        """Bring the filter to ``t_s`` with the last IMU sample held (frames between IMU samples)."""
        dt = t_s - self.state.t_s
        if dt > 1e-9:
            f, w = self._last_imu if self._last_imu is not None else (np.zeros(3), np.zeros(3))
            self.state = E.predict(self.state, f, w, dt, self.gravity, self.config.filter)

    def _prune(self, t_s: float) -> None:
        st = self.state
        slots = st.landmark_index(PSEUDO_LANDMARK_IDS)
        slots = slots[slots >= 0]
        if len(slots):     # the DEM-fix bias and the site are no sensor tracks: they never time out
            seen = st.landmark_last_seen_s.copy()
            seen[slots] = t_s
            st = replace(st, landmark_last_seen_s=seen)
        self.state, lost = E.prune_landmarks(st, t_s, self.config.filter.landmark_timeout_s)

    # -- the landing site, held relative to the terrain ----------------------------------------
    def anchor_site(self, t_s: float, site_m, placement_sigma_m: float = 0.0) -> None:
        """Hold ``site_m`` (scene frame) as the terrain point that the HDA map put there at ``t_s``.

        The HDA grids the Lidar cloud with the navigation pose, so a site chosen on its map lies
        truly at ``site_m`` less the navigation error of that moment: the site's error *is* the
        pose error at ``t_s``. It enters the map as a pseudo-landmark ``s = p + R (R^T (site - p))``
        with the Jacobians of :func:`models.landmark_from_sensor_point`, fully correlated with the
        pose. A later update that corrects the position with absolute information (a DEM fix, a
        map fix) then moves the site by the same amount, and a lander flying to :meth:`site_m`
        still lands on the ground the map judged safe. Drift after ``t_s`` is not shared, rightly:
        it moves the lander, not the terrain. ``placement_sigma_m``: the site's own placement noise
        on the map (a cell's size / sqrt(12)). Replaces the previous site.
        """
        site = np.asarray(site_m, dtype=float).reshape(-1)
        if site.shape != (3,) or not np.all(np.isfinite(site)):
            raise ValueError(f"anchor_site: site_m must be a finite (x, y, z) scene point, got {site_m!r}")
        sig = float(placement_sigma_m)
        if not (math.isfinite(sig) and sig >= 0.0):
            raise ValueError(f"anchor_site: placement_sigma_m must be finite and >= 0, got {placement_sigma_m!r}")
        if not math.isfinite(float(t_s)):
            raise ValueError(f"anchor_site: t_s must be finite, got {t_s!r}")
        self._advance_to(float(t_s))
        st = self.state
        if st.has(PseudoLandmark.SITE):
            st = E.remove_landmarks(st, [PseudoLandmark.SITE])
        Rsb = st.R_scene_body
        p, G_R, G_w = M.landmark_from_sensor_point(st.position_m, Rsb, np.eye(4), Rsb.T @ (site - st.position_m))
        self.state = E.add_landmarks(st, [PseudoLandmark.SITE], p[None], G_R[None], G_w[None],
                                     (sig * sig * np.eye(3))[None], float(t_s))

    def site_m(self) -> np.ndarray | None:
        """The anchored site's current estimate (scene frame), or None when none is anchored."""
        # Read without applying the buffered IMU samples: prediction never moves a landmark, and
        # the loop asks every tick, which would otherwise break up the batched covariance update.
        st = self._state
        slot = st.slot_of(PseudoLandmark.SITE)
        return None if slot < 0 else st.landmarks_m[slot].copy()

    def _map_cap(self) -> int:
        """The landmark cap in slots: the anchored site takes none of the terrain features' room."""
        return self.config.filter.max_landmarks + int(self._state.has(PseudoLandmark.SITE))

    def site_relative_covariance(self) -> np.ndarray | None:
        """3x3 covariance of (site - position): how well the lander knows where it is over the site."""
        st = self.state
        slot = st.slot_of(PseudoLandmark.SITE)
        if slot < 0:
            return None
        i = np.r_[M.P_SL.start:M.P_SL.stop, E.ROBOT_DIM + 3 * slot + np.arange(3)]
        J = np.hstack([-np.eye(3), np.eye(3)])
        return J @ st.covariance[np.ix_(i, i)] @ J.T

    def release_site(self) -> None:
        """Forget the anchored site (the loop then flies its target as a fixed scene point)."""
        self.state = E.remove_landmarks(self.state, [PseudoLandmark.SITE])

    # -- IMU ---------------------------------------------------------------------------------
    def imu(self, t_s: float, specific_force_body_m_per_s2, angular_rate_body_rad_per_s) -> None:
        """Propagate from the filter time to ``t_s`` with this sample (held over the interval)."""
        f = np.asarray(specific_force_body_m_per_s2, float).reshape(3)
        w = np.asarray(angular_rate_body_rad_per_s, float).reshape(3)
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(w))):
            self._event(t_s, "dropout", "imu", "non-finite IMU sample; last good sample held", warn=True)
            if self._last_imu is not None:
                f, w = self._last_imu
            else:
                f, w = np.full(3, np.nan), np.full(3, np.nan)   # predict() falls back to free fall
        else:
            self._last_imu = (f, w)
        dt = t_s - self.t_s
        if dt <= 0:
            if dt < -1e-9:
                self._event(t_s, "dropout", "imu", f"sample {-dt:.4f} s older than the filter time ignored")
            return
        # buffered: the mean and the robot covariance are brought up to date in one batch at the
        # next measurement or read of .state (identical result, P_RM touched once per batch)
        self._imu_buffer.append((f, w, dt))
        self._buffer_dt += dt
        if len(self._imu_buffer) >= 200:
            _ = self.state
        self.check_silent_sensors(t_s)

    # -- cameras -----------------------------------------------------------------------------
    def camera_frame(self, sensor: str, t_s: float, image: np.ndarray | None,
                     intrinsics: M.CameraIntrinsics | None = None) -> E.UpdateReport | None:
        """Detect and track features on one optical/thermal frame and correct the filter."""
        cam = self._camera(sensor, intrinsics)
        if image is None:
            self._event(t_s, "dropout", sensor, "missing frame")
            return None
        img = np.asarray(image)
        if img.dtype != np.uint8 and not np.any(np.isfinite(img)):
            self._event(t_s, "dropout", sensor, "frame has no finite pixel", warn=True)
            return None
        self._frame_seen(sensor, t_s)
        obs = self.ledgers[sensor].update(img, t_s, cam.intrinsics.K)
        if obs.n_features < self.config.min_features:
            self.ledgers[sensor].reset()     # nothing to match the next frame against
        return self.camera_tracks(sensor, t_s, obs.track_ids, obs.uv_px, intrinsics=cam.intrinsics)

    def _camera(self, sensor: str, intrinsics) -> CameraMount:
        if sensor not in self.cameras:
            raise ValueError(f"unknown camera sensor {sensor!r}: mounted are {sorted(self.cameras)}")
        cam = self.cameras[sensor]
        return cam if intrinsics is None else replace(cam, intrinsics=intrinsics)

    def camera_tracks(self, sensor: str, t_s: float, track_ids, uv_px, intrinsics: M.CameraIntrinsics | None = None,
                      sigma_px: float | None = None) -> E.UpdateReport:
        """Correct with ready-made tracks (ids unique per physical feature) and grow the map."""
        cam = self._camera(sensor, intrinsics)
        self._frame_seen(sensor, t_s)
        self._advance_to(t_s)
        ids = np.asarray(track_ids, np.int64).reshape(-1)
        uv = np.asarray(uv_px, float).reshape(-1, 2)
        finite = np.all(np.isfinite(uv), axis=1)
        if not np.all(finite):
            self._event(t_s, "dropout", sensor, f"{int((~finite).sum())} non-finite pixels dropped", warn=True)
            ids, uv = ids[finite], uv[finite]
        if len(ids) < self.config.min_features:
            self._event(t_s, "dropout", sensor, f"only {len(ids)} features (dark or featureless frame)")
        sig = cam.sigma_px if sigma_px is None else float(sigma_px)
        mapped = self.state.landmark_index(ids) >= 0
        self.state, rep = E.observe_pinhole(self.state, ids[mapped], uv[mapped], cam.intrinsics, cam.T_body_sensor,
                                            sig, self.config.filter.gate_probability)
        self.reports.append(rep)
        if mapped.sum() >= 4 and rep.n_accepted == 0:
            self._event(t_s, "dropout", sensor, f"all {int(mapped.sum())} landmark observations failed the gate")
        self._init_camera_landmarks(cam, t_s, ids[~mapped], uv[~mapped], sig)
        self._prune(t_s)
        return rep

    def _camera_pose(self, cam: CameraMount):
        Rsb = self.state.R_scene_body
        c = self.state.position_m + Rsb @ cam.T_body_sensor[:3, 3]
        return c, Rsb @ cam.T_body_sensor[:3, :3]

    def _lidar_synced(self, t_s: float) -> bool:
        """Whether the latest Lidar cloud is recent enough to give depth to a frame at ``t_s``."""
        prev = self._lidar_prev
        return prev is not None and abs(t_s - prev["t_s"]) <= self.config.lidar_camera_sync_s

    def _lidar_depth(self, cam: CameraMount, t_s: float, uv: np.ndarray) -> np.ndarray:
        """Range along each pixel's ray from the latest Lidar cloud (NaN where not covered)."""
        out = np.full(len(uv), np.nan)
        if not self._lidar_synced(t_s) or len(uv) == 0:
            return out
        prev = self._lidar_prev
        c, Rsc = self._camera_pose(cam)
        x = (prev["points_scene"] - c) @ Rsc            # scene -> camera
        x = x[x[:, 2] > 0]
        K = cam.intrinsics
        W, H = K.width_px, K.height_px
        u = np.round(K.fx_px * x[:, 0] / x[:, 2] + K.cx_px).astype(np.int64)
        v = np.round(K.fy_px * x[:, 1] / x[:, 2] + K.cy_px).astype(np.int64)
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        depth = np.full(H * W, np.inf, np.float32)
        np.minimum.at(depth, v[ok] * W + u[ok], x[ok, 2].astype(np.float32))
        depth = depth.reshape(H, W)
        # window at least one Lidar beam spacing wide (in camera pixels)
        spacing = K.fx_px * self.lidar.pixel_angle_rad if self.lidar is not None else 1.0
        k = max(self.config.lidar_depth_window_px, 2 * int(np.ceil(0.5 * spacing)) + 1)
        box = np.ones((k, k), np.uint8)
        has = np.isfinite(depth)
        near = cv2.erode(depth, box)                                    # nearest return in the window
        far = cv2.dilate(np.where(has, depth, -np.inf).astype(np.float32), box)
        total = cv2.boxFilter(np.where(has, depth, 0.0).astype(np.float32), -1, (k, k), normalize=False,
                              borderType=cv2.BORDER_CONSTANT)
        count = cv2.boxFilter(has.astype(np.float32), -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            mean = total / count
            smooth = (far - near) <= self.config.lidar_depth_step_fraction * near
        # On a continuous surface the window's mean is the depth at its centre; the nearest
        # return was biased short by the depth gradient across half a window (0.3-0.5 % on the
        # default scene's oblique views, against ray casts on the truth terrain). Across a depth
        # step (a block's edge) the nearest return is kept: the feature is on the near surface.
        depth = np.where(smooth, mean, near)
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
        z = depth[vi, ui].astype(float)
        ray_norm = np.sqrt(((uv[:, 0] - K.cx_px) / K.fx_px) ** 2 + ((uv[:, 1] - K.cy_px) / K.fy_px) ** 2 + 1.0)
        good = np.isfinite(z)
        out[good] = z[good] * ray_norm[good]
        return out

    def _init_camera_landmarks(self, cam: CameraMount, t_s: float, ids: np.ndarray, uv: np.ndarray, sig: float):
        cfg = self.config
        # forget the rays of tracks that stopped
        for k in [k for k, a in self._anchors.items() if t_s - a[-1][2] > cfg.filter.landmark_timeout_s]:
            del self._anchors[k]
        if len(ids) == 0:
            return
        c, Rsc = self._camera_pose(cam)
        K = cam.intrinsics
        rays = np.stack([(uv[:, 0] - K.cx_px) / K.fx_px, (uv[:, 1] - K.cy_px) / K.fy_px, np.ones(len(uv))], 1)
        d_scene = rays @ Rsc.T
        d_scene /= np.linalg.norm(d_scene, axis=1, keepdims=True)
        rng = self._lidar_depth(cam, t_s, uv)
        sigma_r = np.full(len(ids), np.nan)
        lid_sig = self.lidar.sigma_range_m if self.lidar is not None else 0.1
        sigma_r[np.isfinite(rng)] = lid_sig + 0.02 * rng[np.isfinite(rng)]
        # delayed start for the rest: multi-view triangulation of the rays kept since the first view
        sigma_theta = sig / K.fx_px
        delayed = np.flatnonzero(~np.isfinite(rng))
        if self._lidar_synced(t_s) and not cfg.triangulate_beside_lidar:
            delayed = delayed[:0]
        for i in delayed:
            tid = int(ids[i])
            rays_i = self._anchors.setdefault(tid, [])
            rays_i.append((c.copy(), d_scene[i].copy(), t_s))
            if len(rays_i) < 2:
                continue
            cs = np.array([a[0] for a in rays_i])
            ds = np.array([a[1] for a in rays_i])
            if np.arccos(np.clip(ds[0] @ ds[-1], -1.0, 1.0)) < cfg.min_parallax_rad:
                continue
            l, cov = _triangulate(cs, ds, sigma_theta)
            if l is None:
                continue
            r_now = float(d_scene[i] @ (l - c))
            if r_now <= 0 or r_now > cfg.max_landmark_range_m or np.any(np.einsum("ij,ij->i", l - cs, ds) <= 0):
                del self._anchors[tid]
                continue
            base = cs[-1] - cs[0]
            base_perp = float(np.linalg.norm(base - (base @ d_scene[i]) * d_scene[i]))
            s_base = r_now * cfg.triangulation_baseline_sigma_m / max(base_perp, 1e-6)
            s_r = cfg.triangulation_inflation * float(np.hypot(np.sqrt(d_scene[i] @ cov @ d_scene[i]), s_base))
            if s_r / r_now > cfg.max_relative_depth_sigma:
                continue
            rng[i] = r_now                      # distance along the current unit ray
            sigma_r[i] = s_r
        ready = np.flatnonzero(np.isfinite(rng))
        if len(ready) == 0:
            return
        n_free = min(E.free_slots(self.state, self._map_cap()), cfg.max_new_landmarks_per_frame)
        pick = ready[_spread(uv[ready], -sigma_r[ready] / rng[ready], n_free, K.width_px, K.height_px,
                             cfg.new_landmark_grid)]
        if len(pick) == 0:
            return
        Rsb = self.state.R_scene_body
        P_, GR, GW, RW = [], [], [], []
        for i in pick:
            p, G_R, G_w = M.landmark_from_pixel_range(self.state.position_m, Rsb, cam.T_body_sensor, K, uv[i], rng[i])
            P_.append(p)
            GR.append(G_R)
            GW.append(G_w)
            RW.append(np.diag([sig**2, sig**2, sigma_r[i] ** 2]))
        self.state = E.add_landmarks(self.state, ids[pick], np.array(P_), np.array(GR), np.array(GW), np.array(RW), t_s)
        for i in pick:
            self._anchors.pop(int(ids[i]), None)

    # -- Lidar -------------------------------------------------------------------------------
    def lidar_frame(self, t_s: float, points_sensor_m: np.ndarray | None) -> None:
        """One Lidar frame: features on the elevation image, altimeter, velocity aid."""
        lid = self.lidar
        if lid is None:
            raise ValueError("lidar_frame: this navigator has no LidarMount")
        if points_sensor_m is None:
            self._event(t_s, "dropout", lid.name, "missing frame")
            return
        pts = np.asarray(points_sensor_m, float)
        if pts.ndim == 2 and pts.shape[1] == 3:
            grid = FT.organise_points(pts, lid.grid_shape, lid.hfov_rad)
        elif pts.ndim == 3 and pts.shape[2] == 3:
            grid = pts
        else:
            raise ValueError(f"lidar_frame: points_sensor_m must be (N, 3) or (H, W, 3), got {pts.shape}")
        valid = np.all(np.isfinite(grid), axis=2)
        if valid.sum() < 50:
            self._event(t_s, "dropout", lid.name, f"only {int(valid.sum())} valid returns")
            self._lidar_prev = None
            self.ledgers[lid.name].reset()
            self._lidar_track_points = {}
            return
        self._frame_seen(lid.name, t_s)
        self._advance_to(t_s)
        T = lid.T_body_sensor
        Rsb = self.state.R_scene_body
        R_ss = Rsb @ T[:3, :3]
        c = self.state.position_m + Rsb @ T[:3, 3]
        flat = grid[valid]
        # velocity aid from the previous cloud
        if self.config.velocity_aid and self._lidar_prev is not None:
            self._icp_velocity(t_s, flat, R_ss, c)
        H, W = grid.shape[:2]
        if self.config.lidar_landmarks:
            self._lidar_landmark_frame(t_s, grid, R_ss, c)
        # absolute fix on the prior DEM (it contains the altimeter); else the altimeter: centre beams
        if self.dem is not None:
            if t_s - self._last_dem_fix_t_s >= self.config.dem_fix_period_s:
                self._last_dem_fix_t_s = t_s
                self.dem_fix(t_s, flat)
        else:
            cy, cx = H // 2, W // 2
            centre = grid[max(cy - 1, 0):cy + 2, max(cx - 1, 0):cx + 2].reshape(-1, 3)
            centre = centre[np.all(np.isfinite(centre), axis=1)]
            if len(centre):
                self.altimeter(t_s, float(np.median(centre[:, 2])))
        self._lidar_prev = {"t_s": t_s, "points_sensor": flat, "points_scene": flat @ R_ss.T + c,
                            "R_scene_sensor": R_ss, "c": c}

    def _lidar_landmark_frame(self, t_s: float, grid: np.ndarray, R_ss: np.ndarray, c: np.ndarray) -> None:
        """Features of the Lidar relief image -> 3-D landmark observations, where it shows relief.

        Low down the beams are finer than any relief the range noise lets through, and the
        features of a noise image are noise: at the true poses of two default descents, below
        40 m every track between frames 1 s apart was wrong by metres. Below
        ``lidar_min_relief_sigmas`` range sigmas of relief the frame gives no tracks.
        """
        lid = self.lidar
        H, W = grid.shape[:2]
        img, relief_m = FT.lidar_relief_image(grid, R_ss, return_spread=True)
        if relief_m < self.config.lidar_min_relief_sigmas * lid.sigma_range_m:
            self.ledgers[lid.name].reset()
            self._lidar_track_points = {}
            return
        scale = max(1, int(np.ceil(256 / min(H, W))))
        if scale > 1:
            img = cv2.resize(img, (W * scale, H * scale), interpolation=cv2.INTER_LINEAR)
        obs = self.ledgers[lid.name].update(img, t_s)
        uv = obs.uv_px / scale
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
        normals = FT.organised_normals(grid, vi, ui)
        # A keypoint on an occlusion edge moves over the ground with the viewpoint, and one
        # next to a missed beam has no normal: both are left out (NaN rows are dropped).
        normals[FT.depth_step_mask(grid, vi, ui, lid.pixel_angle_rad, lid.sigma_range_m)] = np.nan
        ids, y = np.asarray(obs.track_ids, np.int64), FT.organised_points_at(grid, uv)
        seen_before = np.isin(ids, np.fromiter(self._lidar_track_points.keys(), np.int64))
        keep, confirmed = self._lidar_track_check(ids, y, normals, R_ss, c)
        n_seen = int(np.count_nonzero(seen_before & np.all(np.isfinite(y), axis=1)))
        if n_seen and np.count_nonzero(confirmed) < self.config.lidar_min_track_pass_fraction * n_seen:
            return      # most re-sighted tracks moved on the ground: this frame's matches are not trusted
        self.lidar_tracks(t_s, ids[keep], y[keep], normals[keep], may_initialise=confirmed[keep])

    def _lidar_track_check(self, ids: np.ndarray, y: np.ndarray, normals: np.ndarray, R_ss: np.ndarray,
                           c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which Lidar tracks to use (``keep``) and which may start a landmark (``confirmed``).

        Each sighting is put into the scene with the estimated pose; the filter's relative motion
        over one Lidar period is good to centimetres (the attitude to arcseconds with a star
        tracker), so a track whose two sightings land farther apart than their point noise allows
        (chi-square(3), 99 %) is a false match: at the true poses, half the elevation-image tracks
        of the default scene were more than two beams off. A sighting that fails is dropped; a
        landmark starts only from a track whose last two sightings agree.
        """
        lid = self.lidar
        p_scene = y @ R_ss.T + c
        prev = self._lidar_track_points
        keep = np.ones(len(ids), bool)
        confirmed = np.zeros(len(ids), bool)
        seen = np.array([int(t) in prev for t in ids.tolist()], bool) & np.all(np.isfinite(p_scene), axis=1)
        if seen.any():
            k = np.flatnonzero(seen)
            sig_lat = lid.sigma_keypoint_px * lid.pixel_angle_rad
            R_pt = M.lidar_point_noise_batch(y[k], lid.sigma_range_m, sig_lat, normals[k])
            before = np.array([prev[int(t)] for t in ids[k].tolist()])
            d_s = (p_scene[k] - before) @ R_ss                     # sensor frame
            S = 2.0 * R_pt + np.eye(3) * self.config.lidar_track_motion_sigma_m**2
            m2 = np.einsum("ki,ki->k", d_s, np.linalg.solve(S, d_s[..., None])[..., 0])
            ok = m2 <= M.gate_threshold(3, self.config.filter.gate_probability)
            keep[k] = ok
            confirmed[k] = ok
        self._lidar_track_points = {int(t): p for t, p in zip(ids.tolist(), p_scene) if np.all(np.isfinite(p))}
        return keep, confirmed

    def lidar_tracks(self, t_s: float, track_ids, points_sensor_m, normals_sensor=None,
                     may_initialise=None) -> E.UpdateReport:
        """Correct with Lidar feature tracks (3-D points in the Lidar frame) and map new ones.

        ``normals_sensor`` (k, 3): the surface normal at each point (see
        :func:`models.lidar_point_noise`); None: the noise is taken across the beam only.
        ``may_initialise`` (k,) bool: which unmapped tracks may start a landmark (default all).
        """
        lid = self.lidar
        self._advance_to(t_s)
        ids = np.asarray(track_ids, np.int64).reshape(-1)
        y = np.asarray(points_sensor_m, float).reshape(-1, 3)
        nrm = None if normals_sensor is None else np.asarray(normals_sensor, float).reshape(-1, 3)
        if nrm is not None and nrm.shape != y.shape:
            raise ValueError(f"lidar_tracks: normals_sensor must have shape {y.shape}, got {nrm.shape}")
        init = np.ones(len(ids), bool) if may_initialise is None else np.asarray(may_initialise, bool).reshape(-1)
        if init.shape != ids.shape:
            raise ValueError(f"lidar_tracks: may_initialise must have shape {ids.shape}, got {init.shape}")
        finite = np.all(np.isfinite(y), axis=1)
        if nrm is not None:
            finite &= np.all(np.isfinite(nrm), axis=1)
        ids, y, init = ids[finite], y[finite], init[finite]
        nrm = None if nrm is None else nrm[finite]
        sig_lat = lid.sigma_keypoint_px * lid.pixel_angle_rad
        mapped = self.state.landmark_index(ids) >= 0
        self.state, rep = E.observe_points(self.state, ids[mapped], y[mapped], lid.T_body_sensor, lid.sigma_range_m,
                                           sig_lat, self.config.filter.gate_probability,
                                           None if nrm is None else nrm[mapped])
        self.reports.append(rep)
        new = np.flatnonzero(~mapped & init)
        n_free = min(E.free_slots(self.state, self._map_cap()), self.config.max_new_landmarks_per_frame)
        if len(new) and n_free:
            # spread in beam-angle space, nearest first
            uvn = np.stack([y[new, 0] / y[new, 2], y[new, 1] / y[new, 2]], 1)
            uvn = (uvn - uvn.min(0)) * 1000.0
            pick = new[_spread(uvn, -y[new, 2], n_free, float(uvn[:, 0].max() + 1), float(uvn[:, 1].max() + 1),
                               self.config.new_landmark_grid)]
            Rsb = self.state.R_scene_body
            P_, GR, GW, RW = [], [], [], []
            for i in pick:
                p, G_R, G_w = M.landmark_from_sensor_point(self.state.position_m, Rsb, lid.T_body_sensor, y[i])
                P_.append(p)
                GR.append(G_R)
                GW.append(G_w)
                RW.append(M.lidar_point_noise(y[i], lid.sigma_range_m, sig_lat, None if nrm is None else nrm[i]))
            self.state = E.add_landmarks(self.state, ids[pick], np.array(P_), np.array(GR), np.array(GW),
                                         np.array(RW), t_s)
        self._prune(t_s)
        return rep

    def altimeter(self, t_s: float, range_m: float) -> E.UpdateReport | None:
        """Lidar boresight range to the ground (see the module docstring for the ground height)."""
        lid = self.lidar
        if lid is None:
            raise ValueError("altimeter: this navigator has no LidarMount")
        if not np.isfinite(range_m) or range_m <= 0:
            self._event(t_s, "dropout", lid.name + ".altimeter", f"invalid range {range_m!r}", warn=True)
            return None
        self._advance_to(t_s)
        st = self.state
        Rsb = st.R_scene_body
        T = lid.T_body_sensor
        c = st.position_m + Rsb @ T[:3, 3]
        d = Rsb @ T[:3, 2]
        foot = c + range_m * d
        Hl: dict[int, np.ndarray] = {}
        if self.terrain_height_fn is not None:
            zg = float(self.terrain_height_fn(float(foot[0]), float(foot[1])))
            var_g = self.terrain_height_sigma_m**2
        else:
            if st.n_landmarks == 0:
                self._event(t_s, "dropout", lid.name + ".altimeter", "no ground reference (empty map)")
                return None
            dist = np.linalg.norm(st.landmarks_m[:, :2] - foot[:2], axis=1)
            dist[st.pseudo_landmark_mask] = np.inf
            near = np.flatnonzero(dist < max(self.config.altimeter_radius_m, 0.1 * range_m))
            if len(near) < 3:
                self._event(t_s, "dropout", lid.name + ".altimeter", f"{len(near)} landmarks near the footprint")
                return None
            zs = st.landmarks_m[near, 2]
            zg = float(zs.mean())
            var_g = float(zs.var())
        r_hat, H_r, dr_dz = M.altimeter_model(st.position_m, Rsb, T, zg)
        if not np.isfinite(r_hat):
            self._event(t_s, "dropout", lid.name + ".altimeter", "boresight does not point at the ground")
            return None
        if self.terrain_height_fn is None:
            Hl = {int(s): np.array([[0.0, 0.0, dr_dz / len(near)]]) for s in near}
        R = np.array([[lid.altimeter_sigma_m**2 + dr_dz**2 * var_g]])
        self.state, rep = E.observe_robot(st, "altimeter", np.array([range_m - r_hat]), H_r, R,
                                          self.config.filter.gate_probability, Hl)
        self.reports.append(rep)
        return rep

    def update_counts(self) -> dict[str, dict[str, int]]:
        """Accepted and gate-rejected observations so far, by source.

        Landmark observations are counted by the sensor whose track made the landmark (each
        ledger has its own id range), so a Lidar range to a camera landmark counts for that
        camera; the others by kind (altimeter, dem_fix, velocity, position_fix, attitude).
        """
        bases = sorted((led.id_base, name) for name, led in self.ledgers.items())
        out: dict[str, dict[str, int]] = {}

        def add(source: str, key: str, n: int) -> None:
            if n:
                d = out.setdefault(source, {"accepted": 0, "rejected": 0})
                d[key] += int(n)

        starts = np.array([b for b, _ in bases], dtype=np.int64)
        for rep in self.reports:
            if rep.kind in ("pinhole", "lidar_point"):
                for key, ids in (("accepted", rep.accepted_ids), ("rejected", rep.rejected_ids)):
                    ids = np.asarray(ids, dtype=np.int64)
                    if ids.size == 0 or starts.size == 0:
                        continue
                    which = np.searchsorted(starts, ids, side="right") - 1
                    for k in np.unique(which[which >= 0]):
                        add(bases[int(k)][1], key, int(np.sum(which == k)))
            else:
                add(rep.kind, "accepted", rep.n_accepted)
                add(rep.kind, "rejected", len(rep.rejected_ids))
        return out

    def dem_fix(self, t_s: float, points_sensor_m: np.ndarray) -> E.UpdateReport | None:
        """Register one Lidar cloud (sensor frame, (N, 3)) on :attr:`dem` -> 3-D position fix."""
        from .dem_match import match_cloud

        lid = self.lidar
        self._advance_to(t_s)
        st = self.state
        Rsb = st.R_scene_body
        T = lid.T_body_sensor
        R_ss = Rsb @ T[:3, :3]
        c = st.position_m + Rsb @ T[:3, 3]
        pts = np.asarray(points_sensor_m, float).reshape(-1, 3) @ R_ss.T + c
        sig = float(np.sqrt(np.max(np.linalg.eigvalsh(st.position_covariance[:2, :2]))))
        tilt_sigma_rad = (max(self.config.dem_fix_tilt_prior_scale
                              * float(np.sqrt(np.max(np.linalg.eigvalsh(st.attitude_covariance)))),
                              self.config.dem_fix_tilt_floor_rad)
                          if self.config.dem_fix_tilt else 0.0)
        fix = match_cloud(pts, st.position_m, self.dem, sig, n_sigma=self.config.dem_fix_n_sigma,
                          tilt_sigma_rad=tilt_sigma_rad, bootstrap_draws=self.config.dem_fix_bootstrap_draws,
                          rng=self.dem_rng)
        if not fix.ok:
            self._event(t_s, "dropout", lid.name + ".dem", fix.reason)
            return None
        fix = _scale_bootstrap(fix, self.config.dem_fix_bootstrap_variance_scale)
        H = np.zeros((3, E.ROBOT_DIM))
        H[:, 0:3] = np.eye(3)
        H[:, 6:9] = fix.J_attitude
        cfg = self.config
        z = np.asarray(fix.offset_m, float)
        H_l = None
        local = fix.covariance if fix.bootstrap_covariance is None else fix.covariance - fix.bootstrap_covariance
        shared = self._dem_bias_covariance(fix)
        Q = self._dem_fix_directions(shared, fix.bootstrap_covariance is not None, st.position_covariance,
                                     self._cloud_extent_cells(pts))
        if cfg.dem_fix_bias:
            # the slot's stationary covariance no wider than the fix is ever used: a 50 m along-axis
            # sigma of an unused direction would stay in the slot for tens of seconds and take the
            # later, usable fixes' innovation
            slot_cov = (self._cap_to_position(shared, st.position_covariance)
                        if fix.bootstrap_covariance is not None else shared)
            st, slot = self._dem_bias(t_s, slot_cov)
            z = z - st.landmarks_m[slot]
            H_l = {int(slot): np.eye(3)}
            white = np.array([cfg.dem_fix_white_xy_m, cfg.dem_fix_white_xy_m, cfg.dem_fix_white_z_m])
            R = local * cfg.dem_fix_inflation + np.diag(white**2)
        else:
            R = local * cfg.dem_fix_inflation + shared
        z, H, R = Q @ z, Q @ H, Q @ R @ Q.T
        if H_l is not None:
            H_l = {k: Q @ v for k, v in H_l.items()}
        self.state, rep = E.observe_robot(st, "dem_fix", z, H, R, self.config.filter.gate_probability, H_l)
        self.reports.append(rep)
        self._watch(lid.name + ".dem", t_s, rep, "position", Q.T, z)
        if rep.n_accepted == 0:
            self._event(t_s, "rejected", lid.name + ".dem", f"fix failed the gate (NIS {float(rep.nis[0]):.1f})")
            self._dem_rejects += 1
            if self._dem_rejects >= cfg.dem_fix_max_rejects:
                # the filter is confidently wrong (every fix fails the gate): widen the position by
                # the innovation so that the next fix can pull it back
                st = self.state
                P = st.covariance.copy()
                widen = Q.T @ np.asarray(z, float)          # the innovation, back on the scene axes
                P[0:3, 0:3] += np.diag(widen**2)
                self.state = replace(st, covariance=P)
                self._dem_rejects = 0
                self._event(t_s, "reset", lid.name + ".dem",
                            f"{cfg.dem_fix_max_rejects} DEM fixes in a row failed the gate: position covariance widened")
        else:
            self._dem_rejects = 0
            self.dem_fixes += 1
        return rep

    def _cloud_extent_cells(self, points_scene_m: np.ndarray) -> float:
        """The smaller side of the cloud's horizontal bounding box, in DEM cells."""
        on_dem = points_scene_m[np.all(np.isfinite(points_scene_m), axis=1)]
        return float(np.min(np.ptp(on_dem[:, :2], axis=0))) / self.dem.cell_m if len(on_dem) else 0.0

    def _dem_fix_directions(self, shared: np.ndarray, bootstrapped: bool, position_covariance: np.ndarray,
                            extent_cells: float) -> np.ndarray:
        """The scene directions (rows of unit vectors, height last) along which a fix is used;
        ``shared``: its shared-error covariance (:meth:`_dem_bias_covariance`), ``bootstrapped``:
        whether that came from a bootstrap (the rule below needs one).

        The height always. The horizontal only over a cloud of at least ``dem_fix_min_extent_cells``,
        and then each principal direction of the fix's shared error only where that error's sigma
        is at most ``dem_fix_max_bias_to_position_sigma`` times the position's sigma along it: a
        fix that knows a direction far worse than the filter adds next to nothing to the position,
        but its bias slot still takes the innovation, and later fixes then split their innovation
        against that junk.
        """
        cfg = self.config
        rows = []
        if extent_cells >= cfg.dem_fix_min_extent_cells:
            w, V = np.linalg.eigh(np.asarray(shared, float)[:2, :2])
            P = np.asarray(position_covariance, float)[:2, :2]
            for k in range(2):
                u = V[:, k]
                if (not bootstrapped
                        or np.sqrt(w[k]) <= cfg.dem_fix_max_bias_to_position_sigma * np.sqrt(float(u @ P @ u))):
                    rows.append([u[0], u[1], 0.0])
        rows.append([0.0, 0.0, 1.0])
        return np.array(rows)

    def _cap_to_position(self, C: np.ndarray, position_covariance: np.ndarray) -> np.ndarray:
        """``C`` (3x3) with each horizontal principal sigma at most ``dem_fix_max_bias_to_position_sigma``
        times the position's sigma along it."""
        P = np.asarray(position_covariance, float)[:2, :2]
        ratio2 = self.config.dem_fix_max_bias_to_position_sigma ** 2
        return _with_horizontal_variances(C, lambda w, V: np.minimum(w, ratio2 * np.einsum("ik,ij,jk->k", V, P, V)))

    def _dem_bias_covariance(self, fix) -> np.ndarray:
        """The stationary covariance of the DEM-fix error that consecutive fixes share (3x3).

        With a bootstrap (:mod:`dem_match` "Bootstrap") its spread, the horizontal part floored at
        ``dem_fix_bootstrap_floor_xy_m`` and the height at ``dem_fix_floor_z_m``; without one the
        isotropic floors."""
        cfg = self.config
        if fix.bootstrap_covariance is None:
            return np.diag(np.array([cfg.dem_fix_floor_xy_m, cfg.dem_fix_floor_xy_m, cfg.dem_fix_floor_z_m]) ** 2)
        C = _with_horizontal_variances(fix.bootstrap_covariance,
                                       lambda w, V: np.maximum(w, cfg.dem_fix_bootstrap_floor_xy_m ** 2))
        C[2, 2] = max(C[2, 2], cfg.dem_fix_floor_z_m ** 2)
        return C

    def _dem_bias(self, t_s: float, stationary: np.ndarray) -> tuple[E.NavState, int]:
        """The DEM-fix bias slot brought to ``t_s`` (Gauss-Markov decay towards ``stationary``, its
        covariance now), added on first use."""
        cfg = self.config
        st = self.state
        sig2 = np.asarray(stationary, float)
        slot = st.slot_of(PseudoLandmark.DEM_BIAS)
        if slot < 0:
            st = E.add_landmarks(st, [PseudoLandmark.DEM_BIAS], np.zeros((1, 3)), np.zeros((1, 3, E.ROBOT_DIM)),
                                 np.eye(3)[None], sig2[None], t_s)
            self._dem_bias_t_s = t_s
            return st, st.n_landmarks - 1
        a = float(np.exp(-max(t_s - self._dem_bias_t_s, 0.0) / cfg.dem_fix_bias_tau_s))
        self._dem_bias_t_s = t_s
        j = E.ROBOT_DIM + 3 * slot + np.arange(3)
        P = st.covariance.copy()
        P[j, :] *= a
        P[:, j] *= a
        P[np.ix_(j, j)] += (1.0 - a * a) * sig2
        lm = st.landmarks_m.copy()
        lm[slot] *= a
        return replace(st, covariance=P, landmarks_m=lm), slot

    def _icp_velocity(self, t_s: float, flat: np.ndarray, R_ss: np.ndarray, c: np.ndarray) -> None:
        prev = self._lidar_prev
        dt = t_s - prev["t_s"]
        if dt <= 1e-6:
            return
        # initial guess: current cloud in the previous sensor frame from the estimated motion
        R0 = prev["R_scene_sensor"].T @ R_ss
        t0 = prev["R_scene_sensor"].T @ (c - prev["c"])
        src = flat[:: max(1, len(flat) // 3000)]
        tgt = prev["points_sensor"][:: max(1, len(prev["points_sensor"]) // 6000)]
        res = point_to_plane_icp(src, tgt, R0, t0)
        if not res.converged or res.n_pairs < 50:
            self._event(t_s, "dropout", self.lidar.name + ".velocity", "ICP did not converge")
            return
        # displacement of the sensor in the *current* sensor frame
        disp = res.R.T @ res.t
        cov = res.R.T @ res.covariance[3:, 3:] @ res.R * self.config.icp_covariance_inflation
        a = np.zeros(3)
        if self._last_imu is not None:
            f, _ = self._last_imu
            a = self.state.R_scene_body @ (f - self.state.accel_bias_m_per_s2) + self.gravity(self.state.position_m)
        # the average velocity over the gap is the current one minus half a gap of acceleration
        v_meas = disp / dt + 0.5 * dt * (R_ss.T @ a)
        R = cov / dt**2 + np.eye(3) * self.config.velocity_aid_floor_m_per_s**2
        if not (np.all(np.isfinite(v_meas)) and np.all(np.isfinite(R))):
            self._event(t_s, "dropout", self.lidar.name + ".velocity", "non-finite ICP result", warn=True)
            return
        h, H = M.sensor_velocity_model(self.state.velocity_m_per_s, self.state.R_scene_body, self.lidar.T_body_sensor)
        self.state, rep = E.observe_robot(self.state, "velocity", v_meas - h, H, R, self.config.filter.gate_probability)
        self.reports.append(rep)
        self._watch(self.lidar.name + ".velocity", t_s, rep, "velocity", R_ss, v_meas - h)

    def velocity_aid(self, t_s: float, velocity_m_per_s, covariance) -> E.UpdateReport | None:
        """Scene-frame velocity measurement with its 3x3 covariance."""
        v = np.asarray(velocity_m_per_s, float).reshape(3)
        R = np.asarray(covariance, float).reshape(3, 3)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(R))):
            self._event(t_s, "dropout", "velocity", "non-finite velocity aid", warn=True)
            return None
        self._advance_to(t_s)
        h, H = M.velocity_model(self.state.velocity_m_per_s)
        self.state, rep = E.observe_robot(self.state, "velocity", v - h, H, R, self.config.filter.gate_probability)
        self.reports.append(rep)
        return rep

    def attitude_fix(self, t_s: float, attitude_wxyz, covariance) -> E.UpdateReport | None:
        """Absolute attitude (star tracker, scene <- body) with the 3x3 covariance of its rotation error."""
        q = np.asarray(attitude_wxyz, float).reshape(4)
        R = np.asarray(covariance, float).reshape(3, 3)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(R)) and np.linalg.norm(q) > 0.5):
            self._event(t_s, "dropout", "star_tracker", "non-finite attitude", warn=True)
            return None
        self._advance_to(t_s)
        h, H = M.attitude_model(self.state.R_scene_body)
        z = M.attitude_residual(quat_to_matrix(q / np.linalg.norm(q)), h)
        self.state, rep = E.observe_robot(self.state, "attitude", z, H, R, self.config.filter.gate_probability)
        self.reports.append(rep)
        self._watch("star_tracker", t_s, rep, "attitude", np.eye(3), z)
        if rep.n_accepted == 0:
            self._event(t_s, "rejected", "star_tracker", f"attitude failed the gate (NIS {float(rep.nis[0]):.1f})")
        return rep

    def map_fix(self, sensor: str, t_s: float, image: np.ndarray, orbital_map, ground_height_m: float = 0.0,
                intrinsics: M.CameraIntrinsics | None = None, covariance_inflation: float = 1.0, **localise_kw):
        """Map-relative localisation of one camera frame against ``orbital_map`` -> position fix.

        Returns the :class:`~gnc_client.flight.navigation.map_relative.MapFix` (``ok`` False: no update,
        an event says why).
        """
        from .map_relative import localise
        cam = self._camera(sensor, intrinsics)
        self._advance_to(t_s)
        c, Rsc = self._camera_pose(cam)
        T_sc = np.eye(4)
        T_sc[:3, :3], T_sc[:3, 3] = Rsc, c
        T_sb = np.eye(4)
        T_sb[:3, :3], T_sb[:3, 3] = self.state.R_scene_body, self.state.position_m
        sig = float(np.sqrt(np.max(np.linalg.eigvalsh(self.state.position_covariance[:2, :2]))))
        # the attitude error enters through H (fix.J_attitude), not as extra noise: taken as
        # noise, the fixes' dependence on the attitude was lost and the filter's attitude became
        # over-confident (9-dof NEES above its band for 57-65 % of three default landings)
        fix = localise(image, cam.intrinsics, T_sc, T_sb, orbital_map, sig, ground_height_m, **localise_kw)
        if not fix.ok:
            self._event(t_s, "dropout", "map_relative", fix.reason)
            return fix
        self.position_fix(t_s, fix.position_xy_m, fix.covariance_xy * covariance_inflation, fix.J_attitude)
        return fix

    def position_fix(self, t_s: float, position_xy_m, covariance_xy, J_attitude=None) -> E.UpdateReport | None:
        """Absolute horizontal position (map-relative localisation) with its 2x2 covariance.

        ``J_attitude`` (2x3, optional): how the fix answers an attitude error (``MapFix.J_attitude``).
        """
        xy = np.asarray(position_xy_m, float).reshape(2)
        R = np.asarray(covariance_xy, float).reshape(2, 2)
        if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(R))):
            self._event(t_s, "dropout", "map_relative", "non-finite position fix", warn=True)
            return None
        self._advance_to(t_s)
        h, H = M.horizontal_position_model(self.state.position_m)
        if J_attitude is not None:
            H[:, 6:9] = np.asarray(J_attitude, float).reshape(2, 3)
        self.state, rep = E.observe_robot(self.state, "position_fix", xy - h, H, R, self.config.filter.gate_probability)
        self.reports.append(rep)
        self._watch("map_relative", t_s, rep, "position", np.eye(3)[:, :2], xy - h)
        if rep.n_accepted == 0:
            self._event(t_s, "rejected", "map_relative", f"fix failed the gate (NIS {float(rep.nis[0]):.1f})")
        return rep
