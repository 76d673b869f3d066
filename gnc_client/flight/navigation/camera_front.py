"""Camera front end: the camera pose, Lidar depth for pixels, and new camera landmarks.

New landmarks of an optical or thermal camera enter the map

1. straight into 3-D with a Lidar range when a Lidar frame no older than ``lidar_camera_sync_s``
   (one Lidar period: the cloud is kept in scene coordinates) covers the pixel (pixel + range,
   paper eqs. (16)-(22)), or else
2. by **delayed start**: every ray (camera centre and direction from the estimate at that frame)
   of a not-yet-mapped track is kept; once the first and the latest ray are ``min_parallax_rad``
   apart the rays are triangulated (weighted least squares) and, when the range sigma along the
   current ray is below ``max_relative_depth_sigma`` of the range, the landmark enters as current
   pixel + triangulated range (eqs. (16)-(22) with ``w = (u, v, range)``) with the
   triangulation's range variance x ``triangulation_inflation^2``.

Delayed start rather than inverse depth keeps one 3-D landmark type in the map (every model,
Jacobian and the map cap then count 3 entries per landmark). The price: in camera-only runs the
position stays consistent but velocity and attitude grow over-confident after some seconds,
because the past poses the rays came from are not in the state and their correlation is dropped.
With a Lidar the camera landmarks get their range from the Lidar cloud instead. Inverse depth
(Civera 2008) is the upgrade path if camera-only matters.
"""
from __future__ import annotations

import cv2
import numpy as np

from . import ekf_slam as E
from . import models as M
from .config import CameraMount, LidarMount, NavigatorConfig

#: rays kept per not-yet-mapped track: track id -> [(camera centre, unit direction, t_s), ...]
RayStore = dict[int, list[tuple[np.ndarray, np.ndarray, float]]]


def camera_pose(state: E.NavState, cam: CameraMount) -> tuple[np.ndarray, np.ndarray]:
    """The camera's estimated centre (scene) and ``R_scene_camera``."""
    Rsb = state.R_scene_body
    c = state.position_m + Rsb @ cam.T_body_sensor[:3, 3]
    return c, Rsb @ cam.T_body_sensor[:3, :3]


def triangulate(centres: np.ndarray, dirs: np.ndarray, sigma_theta: float):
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


def spread(uv: np.ndarray, priority: np.ndarray, n_max: int, width: int, height: int, grid: int) -> np.ndarray:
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


def lidar_synced(lidar_prev: dict | None, t_s: float, config: NavigatorConfig) -> bool:
    """Whether the latest Lidar cloud is recent enough to give depth to a frame at ``t_s``."""
    return lidar_prev is not None and abs(t_s - lidar_prev["t_s"]) <= config.lidar_camera_sync_s


def lidar_depth(state: E.NavState, cam: CameraMount, lidar: LidarMount | None, lidar_prev: dict | None, t_s: float,
                uv: np.ndarray, config: NavigatorConfig) -> np.ndarray:
    """Range along each pixel's ray from the latest Lidar cloud (NaN where not covered).

    ``lidar_prev["points_scene"]``: the latest cloud in scene coordinates, taken at ``["t_s"]``.
    """
    out = np.full(len(uv), np.nan)
    if not lidar_synced(lidar_prev, t_s, config) or len(uv) == 0:
        return out
    c, Rsc = camera_pose(state, cam)
    x = (lidar_prev["points_scene"] - c) @ Rsc            # scene -> camera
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
    spacing = K.fx_px * lidar.pixel_angle_rad if lidar is not None else 1.0
    k = max(config.lidar_depth_window_px, 2 * int(np.ceil(0.5 * spacing)) + 1)
    box = np.ones((k, k), np.uint8)
    has = np.isfinite(depth)
    near = cv2.erode(depth, box)                                    # nearest return in the window
    far = cv2.dilate(np.where(has, depth, -np.inf).astype(np.float32), box)
    total = cv2.boxFilter(np.where(has, depth, 0.0).astype(np.float32), -1, (k, k), normalize=False,
                          borderType=cv2.BORDER_CONSTANT)
    count = cv2.boxFilter(has.astype(np.float32), -1, (k, k), normalize=False, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        mean = total / count
        smooth = (far - near) <= config.lidar_depth_step_fraction * near
    # On a continuous surface the window's mean is the depth at its centre, while the nearest
    # return is biased short by the depth gradient across half a window (oblique views). Across a
    # depth step (a block's edge) the nearest return is kept: the feature is on the near surface.
    depth = np.where(smooth, mean, near)
    ui = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
    z = depth[vi, ui].astype(float)
    ray_norm = np.sqrt(((uv[:, 0] - K.cx_px) / K.fx_px) ** 2 + ((uv[:, 1] - K.cy_px) / K.fy_px) ** 2 + 1.0)
    good = np.isfinite(z)
    out[good] = z[good] * ray_norm[good]
    return out


def init_camera_landmarks(state: E.NavState, cam: CameraMount, t_s: float, ids: np.ndarray, uv: np.ndarray,
                          sig: float, depth_m: np.ndarray | None, synced: bool, rays: RayStore, map_cap: int,
                          lidar: LidarMount | None, config: NavigatorConfig) -> E.NavState:
    """``state`` with new landmarks from the unmapped tracks ``ids`` at pixels ``uv`` (see the module).

    ``depth_m``: the Lidar range along each pixel's ray (:func:`lidar_depth`, NaN where none);
    ``synced``: whether a Lidar cloud is recent (:func:`lidar_synced`). ``rays`` (updated in
    place): the delayed-start rays, forgotten when their track stops or enters the map.
    """
    cfg = config
    # forget the rays of tracks that stopped
    for k in [k for k, a in rays.items() if t_s - a[-1][2] > cfg.filter.landmark_timeout_s]:
        del rays[k]
    if len(ids) == 0:
        return state
    c, Rsc = camera_pose(state, cam)
    K = cam.intrinsics
    ray_cam = np.stack([(uv[:, 0] - K.cx_px) / K.fx_px, (uv[:, 1] - K.cy_px) / K.fy_px, np.ones(len(uv))], 1)
    d_scene = ray_cam @ Rsc.T
    d_scene /= np.linalg.norm(d_scene, axis=1, keepdims=True)
    rng = depth_m
    sigma_r = np.full(len(ids), np.nan)
    lid_sig = lidar.sigma_range_m if lidar is not None else 0.1
    sigma_r[np.isfinite(rng)] = lid_sig + 0.02 * rng[np.isfinite(rng)]
    # delayed start for the rest: multi-view triangulation of the rays kept since the first view
    sigma_theta = sig / K.fx_px
    delayed = np.flatnonzero(~np.isfinite(rng))
    if synced and not cfg.triangulate_beside_lidar:
        delayed = delayed[:0]
    for i in delayed:
        tid = int(ids[i])
        rays_i = rays.setdefault(tid, [])
        rays_i.append((c.copy(), d_scene[i].copy(), t_s))
        if len(rays_i) < 2:
            continue
        cs = np.array([a[0] for a in rays_i])
        ds = np.array([a[1] for a in rays_i])
        if np.arccos(np.clip(ds[0] @ ds[-1], -1.0, 1.0)) < cfg.min_parallax_rad:
            continue
        l, cov = triangulate(cs, ds, sigma_theta)
        if l is None:
            continue
        r_now = float(d_scene[i] @ (l - c))
        if r_now <= 0 or r_now > cfg.max_landmark_range_m or np.any(np.einsum("ij,ij->i", l - cs, ds) <= 0):
            del rays[tid]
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
        return state
    n_free = min(E.free_slots(state, map_cap), cfg.max_new_landmarks_per_frame)
    pick = ready[spread(uv[ready], -sigma_r[ready] / rng[ready], n_free, K.width_px, K.height_px,
                        cfg.new_landmark_grid)]
    if len(pick) == 0:
        return state
    Rsb = state.R_scene_body
    P_, GR, GW, RW = [], [], [], []
    for i in pick:
        p, G_R, G_w = M.landmark_from_pixel_range(state.position_m, Rsb, cam.T_body_sensor, K, uv[i], rng[i])
        P_.append(p)
        GR.append(G_R)
        GW.append(G_w)
        RW.append(np.diag([sig**2, sig**2, sigma_r[i] ** 2]))
    state = E.add_landmarks(state, ids[pick], np.array(P_), np.array(GR), np.array(GW), np.array(RW), t_s)
    for i in pick:
        rays.pop(int(ids[i]), None)
    return state
