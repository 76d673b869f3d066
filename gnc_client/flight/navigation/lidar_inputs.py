"""The navigator's Lidar inputs: whole frames, ready-made Lidar tracks, the ICP velocity aid.

:class:`LidarInputs` is the part of :class:`~gnc_client.flight.navigation.fusion.TerrainRelativeNavigator`
that takes Lidar data; it holds no maths of its own (that is in
:mod:`~gnc_client.flight.navigation.lidar_front`, :mod:`~gnc_client.flight.navigation.updates`
and :mod:`~gnc_client.flight.navigation.dem_update`) and reads the navigator's state, config,
mount, ledgers and event log.
"""
from __future__ import annotations

import numpy as np

from . import ekf_slam as E
from . import features as FT
from . import lidar_front as LF
from . import updates as U


class LidarInputs:
    """Lidar frames and tracks for the navigator (mixed into ``TerrainRelativeNavigator``)."""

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
        if self.config.lidar_landmarks:
            self._lidar_landmark_frame(t_s, grid, R_ss, c)
        # absolute fix on the prior DEM (it contains the altimeter); else the altimeter: centre beams
        if self.dem is not None:
            if t_s - self._last_dem_fix_t_s >= self.config.dem_fix_period_s:
                self._last_dem_fix_t_s = t_s
                self.dem_fix(t_s, flat)
        else:
            r = LF.centre_range(grid)
            if r is not None:
                self.altimeter(t_s, r)
        self._lidar_prev = {"t_s": t_s, "points_sensor": flat, "points_scene": flat @ R_ss.T + c,
                            "R_scene_sensor": R_ss, "c": c}

    def _lidar_landmark_frame(self, t_s: float, grid: np.ndarray, R_ss: np.ndarray, c: np.ndarray) -> None:
        """Features of the Lidar relief image -> 3-D landmark observations, where it shows relief
        (:func:`lidar_front.relief_tracks`) and most re-sighted tracks pass the two-sighting check."""
        lid = self.lidar
        tracks = LF.relief_tracks(grid, R_ss, self.ledgers[lid.name], t_s, lid, self.config)
        if tracks is None:
            self.ledgers[lid.name].reset()
            self._lidar_track_points = {}
            return
        ids, y, normals = tracks
        seen_before = np.isin(ids, np.fromiter(self._lidar_track_points.keys(), np.int64))
        keep, confirmed = self._lidar_track_check(ids, y, normals, R_ss, c)
        n_seen = int(np.count_nonzero(seen_before & np.all(np.isfinite(y), axis=1)))
        if n_seen and np.count_nonzero(confirmed) < self.config.lidar_min_track_pass_fraction * n_seen:
            return      # most re-sighted tracks moved on the ground: this frame's matches are not trusted
        self.lidar_tracks(t_s, ids[keep], y[keep], normals[keep], may_initialise=confirmed[keep])

    def _lidar_track_check(self, ids: np.ndarray, y: np.ndarray, normals: np.ndarray, R_ss: np.ndarray,
                           c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which Lidar tracks to use and which may start a landmark (:func:`lidar_front.track_check`);
        the sightings are kept for the next frame's check."""
        keep, confirmed, self._lidar_track_points = LF.track_check(ids, y, normals, R_ss, c, self._lidar_track_points,
                                                                   self.lidar, self.config)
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
        self.state = LF.init_lidar_landmarks(self.state, t_s, ids, y, nrm, np.flatnonzero(~mapped & init),
                                             self._map_cap(), lid, self.config)
        self._prune(t_s)
        return rep

    def _icp_velocity(self, t_s: float, flat: np.ndarray, R_ss: np.ndarray, c: np.ndarray) -> None:
        """The ICP velocity aid from the previous Lidar cloud (:func:`lidar_front.icp_velocity`)."""
        a = np.zeros(3)
        if self._last_imu is not None:
            f, _ = self._last_imu
            a = self.state.R_scene_body @ (f - self.state.accel_bias_m_per_s2) + self.gravity(self.state.position_m)
        aid, reason, warn = LF.icp_velocity(self._lidar_prev, t_s, flat, R_ss, c, a, self.lidar, self.config)
        if aid is None:
            if reason:
                self._event(t_s, "dropout", self.lidar.name + ".velocity", reason, warn=warn)
            return
        self.state, rep = U.velocity_update(self.state, aid, self.config)
        self.reports.append(rep)
        self._watch(self.lidar.name + ".velocity", t_s, rep, "velocity", rep.innovation_to_scene, rep.innovation)
