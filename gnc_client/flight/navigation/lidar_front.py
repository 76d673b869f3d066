"""Lidar front end: the two-sighting track check, new Lidar landmarks, the ICP velocity.

Lidar frames arrive as ``points_sensor_m`` organised (H, W, 3) or a list (N, 3) in the Lidar
optical frame (ranges + beam directions convert with ``fusion.points_from_ranges``). They feed

* features of the local-relief elevation image
  (:func:`~gnc_client.flight.navigation.features.lidar_relief_image`): 3-D landmarks observed as
  3-D points, bilinear between the beams around each keypoint, with the point noise slid along
  the local surface. A Lidar track feeds the filter only where its last two sightings, each placed
  with the estimated pose, agree within their noise (:func:`track_check`: a false match moves on
  the ground), and a landmark starts only from such a confirmed track;
* the altimeter (boresight range, :func:`centre_range`: median of the 3x3 centre beams);
* the velocity aid (:func:`icp_velocity`): point-to-plane ICP between consecutive clouds gives the
  sensor displacement; divided by the frame gap and shifted by half a gap of the current
  acceleration it measures the current velocity *in the current Lidar frame*, so the attitude
  stays in H. Its covariance is the ICP information inverse x ``icp_covariance_inflation``
  (residuals of resampled surfaces are correlated) plus a floor; flat terrain leaves the
  horizontal directions weak by itself. The same cloud also feeds the Lidar landmark updates (a
  small double count, covered by the inflation). Lever-arm rotation terms are neglected.
"""
from __future__ import annotations

import cv2
import numpy as np

from . import ekf_slam as E
from . import features as FT
from . import models as M
from .camera_front import spread
from .config import LidarMount, NavigatorConfig
from .icp import point_to_plane_icp
from .updates import VelocityAid


def centre_range(grid: np.ndarray) -> float | None:
    """The boresight range of an organised cloud: the median depth of its 3x3 centre beams."""
    H, W = grid.shape[:2]
    cy, cx = H // 2, W // 2
    centre = grid[max(cy - 1, 0):cy + 2, max(cx - 1, 0):cx + 2].reshape(-1, 3)
    centre = centre[np.all(np.isfinite(centre), axis=1)]
    return float(np.median(centre[:, 2])) if len(centre) else None


def relief_tracks(grid: np.ndarray, R_ss: np.ndarray, ledger: FT.TrackLedger, t_s: float, lidar: LidarMount,
                  config: NavigatorConfig):
    """Tracks of the Lidar relief image: ``(ids, points_sensor_m, normals_sensor)``, or None where
    the frame shows no relief above the range noise (``lidar_min_relief_sigmas``).

    Low down the beams are finer than any relief the range noise lets through, and the features
    of a noise image are noise. ``ledger`` (the Lidar's track ledger) takes the frame.
    """
    H, W = grid.shape[:2]
    img, relief_m = FT.lidar_relief_image(grid, R_ss, return_spread=True)
    if relief_m < config.lidar_min_relief_sigmas * lidar.sigma_range_m:
        return None
    scale = max(1, int(np.ceil(256 / min(H, W))))
    if scale > 1:
        img = cv2.resize(img, (W * scale, H * scale), interpolation=cv2.INTER_LINEAR)
    obs = ledger.update(img, t_s)
    uv = obs.uv_px / scale
    ui = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
    normals = FT.organised_normals(grid, vi, ui)
    # A keypoint on an occlusion edge moves over the ground with the viewpoint, and one
    # next to a missed beam has no normal: both are left out (NaN rows are dropped).
    normals[FT.depth_step_mask(grid, vi, ui, lidar.pixel_angle_rad, lidar.sigma_range_m)] = np.nan
    return np.asarray(obs.track_ids, np.int64), FT.organised_points_at(grid, uv), normals


def track_check(ids: np.ndarray, y: np.ndarray, normals: np.ndarray, R_ss: np.ndarray, c: np.ndarray,
                previous: dict[int, np.ndarray], lidar: LidarMount, config: NavigatorConfig):
    """Which Lidar tracks to use (``keep``) and which may start a landmark (``confirmed``), and
    each track's sighting in the scene for the next frame: ``(keep, confirmed, sightings)``.

    Each sighting is put into the scene with the estimated pose (``R_ss``, ``c``: the Lidar's
    rotation and centre); the filter's relative motion over one Lidar period is good to
    centimetres, so a track whose two sightings land farther apart than their point noise allows
    (chi-square(3), 99 %) is a false match. A sighting that fails is dropped; a landmark starts
    only from a track whose last two sightings agree. ``previous``: track id -> last sighting.
    """
    p_scene = y @ R_ss.T + c
    prev = previous
    keep = np.ones(len(ids), bool)
    confirmed = np.zeros(len(ids), bool)
    seen = np.array([int(t) in prev for t in ids.tolist()], bool) & np.all(np.isfinite(p_scene), axis=1)
    if seen.any():
        k = np.flatnonzero(seen)
        sig_lat = lidar.sigma_keypoint_px * lidar.pixel_angle_rad
        R_pt = M.lidar_point_noise_batch(y[k], lidar.sigma_range_m, sig_lat, normals[k])
        before = np.array([prev[int(t)] for t in ids[k].tolist()])
        d_s = (p_scene[k] - before) @ R_ss                     # sensor frame
        S = 2.0 * R_pt + np.eye(3) * config.lidar_track_motion_sigma_m**2
        m2 = np.einsum("ki,ki->k", d_s, np.linalg.solve(S, d_s[..., None])[..., 0])
        ok = m2 <= M.gate_threshold(3, config.filter.gate_probability)
        keep[k] = ok
        confirmed[k] = ok
    sightings = {int(t): p for t, p in zip(ids.tolist(), p_scene) if np.all(np.isfinite(p))}
    return keep, confirmed, sightings


def init_lidar_landmarks(state: E.NavState, t_s: float, ids: np.ndarray, y: np.ndarray, normals: np.ndarray | None,
                         new: np.ndarray, map_cap: int, lidar: LidarMount, config: NavigatorConfig) -> E.NavState:
    """``state`` with landmarks from the unmapped tracks ``new`` (indices into ``ids``/``y``),
    spread in beam-angle space, nearest first."""
    sig_lat = lidar.sigma_keypoint_px * lidar.pixel_angle_rad
    n_free = min(E.free_slots(state, map_cap), config.max_new_landmarks_per_frame)
    if not (len(new) and n_free):
        return state
    uvn = np.stack([y[new, 0] / y[new, 2], y[new, 1] / y[new, 2]], 1)
    uvn = (uvn - uvn.min(0)) * 1000.0
    pick = new[spread(uvn, -y[new, 2], n_free, float(uvn[:, 0].max() + 1), float(uvn[:, 1].max() + 1),
                      config.new_landmark_grid)]
    Rsb = state.R_scene_body
    P_, GR, GW, RW = [], [], [], []
    for i in pick:
        p, G_R, G_w = M.landmark_from_sensor_point(state.position_m, Rsb, lidar.T_body_sensor, y[i])
        P_.append(p)
        GR.append(G_R)
        GW.append(G_w)
        RW.append(M.lidar_point_noise(y[i], lidar.sigma_range_m, sig_lat, None if normals is None else normals[i]))
    return E.add_landmarks(state, ids[pick], np.array(P_), np.array(GR), np.array(GW), np.array(RW), t_s)


def icp_velocity(previous: dict, t_s: float, points_sensor_m: np.ndarray, R_ss: np.ndarray, c: np.ndarray,
                 accel_scene_m_per_s2: np.ndarray, lidar: LidarMount,
                 config: NavigatorConfig) -> tuple[VelocityAid | None, str, bool]:
    """The Lidar's velocity in its current frame from ICP on the previous cloud: ``(aid, reason, warn)``.

    ``previous``: the last frame's ``points_sensor``, ``R_scene_sensor``, ``c`` and ``t_s``;
    ``R_ss``, ``c``: this frame's estimated Lidar rotation and centre; ``accel_scene_m_per_s2``:
    the current acceleration estimate. ``aid`` None: no measurement, ``reason`` why ("" for a
    frame gap too short to measure), ``warn`` whether that deserves a warning.
    """
    prev = previous
    flat = points_sensor_m
    dt = t_s - prev["t_s"]
    if dt <= 1e-6:
        return None, "", False
    # initial guess: current cloud in the previous sensor frame from the estimated motion
    R0 = prev["R_scene_sensor"].T @ R_ss
    t0 = prev["R_scene_sensor"].T @ (c - prev["c"])
    src = flat[:: max(1, len(flat) // 3000)]
    tgt = prev["points_sensor"][:: max(1, len(prev["points_sensor"]) // 6000)]
    res = point_to_plane_icp(src, tgt, R0, t0)
    if not res.converged or res.n_pairs < 50:
        return None, "ICP did not converge", False
    # displacement of the sensor in the *current* sensor frame
    disp = res.R.T @ res.t
    cov = res.R.T @ res.covariance[3:, 3:] @ res.R * config.icp_covariance_inflation
    # the average velocity over the gap is the current one minus half a gap of acceleration
    v_meas = disp / dt + 0.5 * dt * (R_ss.T @ accel_scene_m_per_s2)
    R = cov / dt**2 + np.eye(3) * config.velocity_aid_floor_m_per_s**2
    if not (np.all(np.isfinite(v_meas)) and np.all(np.isfinite(R))):
        return None, "non-finite ICP result", True
    return VelocityAid(t_s, v_meas, R, lidar.T_body_sensor), "", False
