"""The terrain-relative navigator: one EKF-SLAM state fed by every navigation sensor.

:class:`TerrainRelativeNavigator` owns one :class:`~gnc_client.flight.navigation.ekf_slam.NavState`
and is a thin class around pure functions; it adds the bookkeeping (IMU batching, dropout events,
reject counters, the consistency monitor, the silent-sensor check, feature ledgers). It feeds the
state from

* IMU samples (:meth:`~TerrainRelativeNavigator.imu`): prediction; the filter time is the time of
  the last sample.
* camera or thermal frames (``camera_frame``, or ``camera_tracks`` with ready-made tracks):
  pinhole bearing updates of mapped landmarks; new landmarks from Lidar depth or delayed start
  (:mod:`~gnc_client.flight.navigation.camera_front`).
* Lidar frames (``lidar_frame``, in :mod:`~gnc_client.flight.navigation.lidar_inputs`):
  elevation-image tracks, the altimeter or the DEM fix, and the ICP velocity aid
  (:mod:`~gnc_client.flight.navigation.lidar_front`).
* the absolute updates of :mod:`~gnc_client.flight.navigation.updates` and
  :mod:`~gnc_client.flight.navigation.dem_update`: the star-tracker attitude (``attitude_fix``),
  the altimeter (``altimeter``), the Lidar-to-DEM fix (``dem_fix``), the map-relative position fix
  (``map_fix`` / ``position_fix``), the velocity aid (``velocity_aid``) and the landing site
  (``anchor_site``).

Two map slots are filter states but no terrain feature (:class:`~gnc_client.flight.navigation.keys.PseudoLandmark`:
never pruned, never a ground reference for the altimeter, left out of :class:`NavEstimate`): the
DEM-fix bias, and the landing site that the HDA chose (``anchor_site``). The site enters as a
point fixed to the pose of the map that chose it, so absolute corrections after the map move it
with the lander, and the lander lands on the ground the map judged, not on the scene point the
map's misplacement gave it.

Dropouts (a dark frame with no features, a missing frame, a non-finite sample, a silent sensor)
never raise: the filter goes on with what is left and ``events`` receives
``{"t_s", "kind": "dropout", "sensor", "reason"}`` dicts (``"recovered"`` when a silent sensor
comes back) for the run log.

The mounts and the configuration live in :mod:`~gnc_client.flight.navigation.config` and are
re-exported here.
"""
from __future__ import annotations

import warnings
from dataclasses import replace
from typing import Callable

import numpy as np

from . import camera_front as CF
from . import dem_update as DU
from . import ekf_slam as E
from . import features as FT
from . import models as M
from . import updates as U
from .config import (CAMERA_KINDS, DEM_FIX_FLOORS_REFERENCE_SIGMA_M, CameraMount, LidarMount,  # noqa: F401
                     NavigatorConfig, dem_fix_config_for)
from .consistency import ConsistencyMonitor, Detection
from .estimate import NavEstimate, count_updates, estimate_of, points_from_ranges  # noqa: F401
from .keys import PSEUDO_LANDMARK_IDS, PseudoLandmark
from .lidar_inputs import LidarInputs

__all__ = ["CAMERA_KINDS", "DEM_FIX_FLOORS_REFERENCE_SIGMA_M", "CameraMount", "LidarMount", "NavEstimate",
           "NavigatorConfig", "PseudoLandmark", "TerrainRelativeNavigator", "dem_fix_config_for", "estimate_of",
           "points_from_ranges"]


class TerrainRelativeNavigator(LidarInputs):
    """The navigation block of the loop (thin orchestration over :mod:`ekf_slam`)."""

    def __init__(self, state: E.NavState, gravity: E.GravityFn, cameras: list[CameraMount] = (),
                 lidar: LidarMount | None = None, config: NavigatorConfig = NavigatorConfig(),
                 terrain_height_fn: Callable[[float, float], float] | None = None,
                 terrain_height_sigma_m: float = 2.0, dem_rng: np.random.Generator | None = None):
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
        # draws the DEM error for the fixes' bootstrap: the run's seeded subsystem generator; the
        # default keeps a bare navigator deterministic too
        self.dem_rng: np.random.Generator = dem_rng if dem_rng is not None else np.random.default_rng(0)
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
        """Hold ``site_m`` (scene frame) as the terrain point that the HDA map put there at ``t_s``
        (:func:`updates.anchor_site_update`). ``placement_sigma_m``: the site's own placement noise
        on the map (a cell's size / sqrt(12)). Replaces the previous site."""
        anchor = U.SiteAnchor(t_s, site_m, placement_sigma_m)
        self._advance_to(float(t_s))
        self.state, _ = U.anchor_site_update(self.state, anchor)

    def site_m(self) -> np.ndarray | None:
        """The anchored site's current estimate (scene frame), or None when none is anchored."""
        # Read without applying the buffered IMU samples: prediction never moves a landmark, and
        # the loop asks every tick, which would otherwise break up the batched covariance update.
        return U.site_of(self._state)

    def _map_cap(self) -> int:
        """The landmark cap in slots: the anchored site takes none of the terrain features' room."""
        return self.config.filter.max_landmarks + int(self._state.has(PseudoLandmark.SITE))

    def site_relative_covariance(self) -> np.ndarray | None:
        """3x3 covariance of (site - position): how well the lander knows where it is over the site."""
        return U.site_relative_covariance(self.state)

    def release_site(self) -> None:
        """Forget the anchored site (the loop then flies its target as a fixed scene point)."""
        self.state = U.release_site(self.state)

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
        return CF.camera_pose(self.state, cam)

    def _lidar_synced(self, t_s: float) -> bool:
        """Whether the latest Lidar cloud is recent enough to give depth to a frame at ``t_s``."""
        return CF.lidar_synced(self._lidar_prev, t_s, self.config)

    def _lidar_depth(self, cam: CameraMount, t_s: float, uv: np.ndarray) -> np.ndarray:
        """Range along each pixel's ray from the latest Lidar cloud (NaN where not covered)."""
        return CF.lidar_depth(self.state, cam, self.lidar, self._lidar_prev, t_s, uv, self.config)

    def _init_camera_landmarks(self, cam: CameraMount, t_s: float, ids: np.ndarray, uv: np.ndarray, sig: float):
        depth = self._lidar_depth(cam, t_s, uv) if len(ids) else None
        self.state = CF.init_camera_landmarks(self.state, cam, t_s, ids, uv, sig, depth, self._lidar_synced(t_s),
                                              self._anchors, self._map_cap(), self.lidar, self.config)

    # -- absolute updates (the maths in updates.py and dem_update.py) ----------------------------
    def altimeter(self, t_s: float, range_m: float) -> E.UpdateReport | None:
        """Lidar boresight range to the ground (:func:`updates.altimeter_update`)."""
        lid = self.lidar
        if lid is None:
            raise ValueError("altimeter: this navigator has no LidarMount")
        if not np.isfinite(range_m) or range_m <= 0:
            self._event(t_s, "dropout", lid.name + ".altimeter", f"invalid range {range_m!r}", warn=True)
            return None
        self._advance_to(t_s)
        cfg = U.AltimeterConfig.of(self.config, self.terrain_height_fn, self.terrain_height_sigma_m)
        st, rep = U.altimeter_update(self.state, U.AltimeterRange(t_s, range_m, lid.T_body_sensor,
                                                                   lid.altimeter_sigma_m), cfg)
        if rep.declined:
            self._event(t_s, "dropout", lid.name + ".altimeter", rep.reason)
            return None
        self.state = st
        self.reports.append(rep)
        return rep

    def update_counts(self) -> dict[str, dict[str, int]]:
        """Accepted and gate-rejected observations so far, by source (:func:`estimate.count_updates`)."""
        return count_updates(self.reports, {name: led.id_base for name, led in self.ledgers.items()})

    def dem_fix(self, t_s: float, points_sensor_m: np.ndarray) -> E.UpdateReport | None:
        """Register one Lidar cloud (sensor frame, (N, 3)) on :attr:`dem` -> 3-D position fix
        (:func:`dem_update.register_cloud`, :func:`dem_update.dem_fix_update`)."""
        lid = self.lidar
        cfg = self.config
        self._advance_to(t_s)
        fix, extent_cells = DU.register_cloud(self.state, points_sensor_m, lid.T_body_sensor, self.dem, cfg,
                                              self.dem_rng)
        if not fix.ok:
            self._event(t_s, "dropout", lid.name + ".dem", fix.reason)
            return None
        self.state, rep = DU.dem_fix_update(self.state, DU.DemFixMeasurement(t_s, fix, extent_cells,
                                                                             self._dem_bias_t_s), cfg)
        if cfg.dem_fix_bias:
            self._dem_bias_t_s = t_s
        self.reports.append(rep)
        self._watch(lid.name + ".dem", t_s, rep, "position", rep.innovation_to_scene, rep.innovation)
        if rep.n_accepted == 0:
            self._event(t_s, "rejected", lid.name + ".dem", f"fix failed the gate (NIS {float(rep.nis[0]):.1f})")
            self._dem_rejects += 1
            if self._dem_rejects >= cfg.dem_fix_max_rejects:
                # the filter is confidently wrong (every fix fails the gate): widen the position by
                # the innovation so that the next fix can pull it back
                st = self.state
                P = st.covariance.copy()
                widen = rep.innovation_to_scene @ np.asarray(rep.innovation, float)   # back on the scene axes
                P[0:3, 0:3] += np.diag(widen**2)
                self.state = replace(st, covariance=P)
                self._dem_rejects = 0
                self._event(t_s, "reset", lid.name + ".dem",
                            f"{cfg.dem_fix_max_rejects} DEM fixes in a row failed the gate: position covariance widened")
        else:
            self._dem_rejects = 0
            self.dem_fixes += 1
        return rep

    def velocity_aid(self, t_s: float, velocity_m_per_s, covariance) -> E.UpdateReport | None:
        """Scene-frame velocity measurement with its 3x3 covariance (:func:`updates.velocity_update`)."""
        v = np.asarray(velocity_m_per_s, float).reshape(3)
        R = np.asarray(covariance, float).reshape(3, 3)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(R))):
            self._event(t_s, "dropout", "velocity", "non-finite velocity aid", warn=True)
            return None
        self._advance_to(t_s)
        self.state, rep = U.velocity_update(self.state, U.VelocityAid(t_s, v, R), self.config)
        self.reports.append(rep)
        return rep

    def attitude_fix(self, t_s: float, attitude_wxyz, covariance) -> E.UpdateReport | None:
        """Absolute attitude (star tracker, scene <- body) with the 3x3 covariance of its rotation error
        (:func:`updates.attitude_fix_update`)."""
        q = np.asarray(attitude_wxyz, float).reshape(4)
        R = np.asarray(covariance, float).reshape(3, 3)
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(R)) and np.linalg.norm(q) > 0.5):
            self._event(t_s, "dropout", "star_tracker", "non-finite attitude", warn=True)
            return None
        self._advance_to(t_s)
        self.state, rep = U.attitude_fix_update(self.state, U.AttitudeFix(t_s, q, R), self.config)
        self.reports.append(rep)
        self._watch("star_tracker", t_s, rep, "attitude", rep.innovation_to_scene, rep.innovation)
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
        """Absolute horizontal position (map-relative localisation) with its 2x2 covariance
        (:func:`updates.position_fix_update`).

        ``J_attitude`` (2x3, optional): how the fix answers an attitude error (``MapFix.J_attitude``).
        """
        xy = np.asarray(position_xy_m, float).reshape(2)
        R = np.asarray(covariance_xy, float).reshape(2, 2)
        if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(R))):
            self._event(t_s, "dropout", "map_relative", "non-finite position fix", warn=True)
            return None
        self._advance_to(t_s)
        self.state, rep = U.position_fix_update(self.state, U.PositionFix(t_s, xy, R, J_attitude), self.config)
        self.reports.append(rep)
        self._watch("map_relative", t_s, rep, "position", rep.innovation_to_scene, rep.innovation)
        if rep.n_accepted == 0:
            self._event(t_s, "rejected", "map_relative", f"fix failed the gate (NIS {float(rep.nis[0]):.1f})")
        return rep
