"""Does a rendered sequence carry trackable texture? ORB matches checked against true geometry.

A match (keypoint a in frame A, keypoint b in frame B) is *correct* when the
terrain point seen at a (pixel ray intersected with the height field) projects
into frame B within ``tol_px`` of b. This is the renderer's own acceptance
check (at least 50 correct matches between consecutive frames); the
navigation filter does its own feature tracking in gnc_client.
"""
from __future__ import annotations

import cv2
import numpy as np

from scenes.frames import invert_transform, transform_points

from .camera import CameraIntrinsics
from .raycast import intersect_heightfield


def orb_matches(img_a: np.ndarray, img_b: np.ndarray, n_features: int = 2000, fast_threshold: int = 5):
    """ORB keypoints matched by Hamming distance with cross-check: (pts_a (N,2), pts_b (N,2))."""
    orb = cv2.ORB_create(nfeatures=n_features, fastThreshold=fast_threshold)
    a8 = _to_u8(img_a)
    b8 = _to_u8(img_b)
    ka, da = orb.detectAndCompute(a8, None)
    kb, db = orb.detectAndCompute(b8, None)
    if da is None or db is None or len(ka) == 0 or len(kb) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    m = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(da, db)
    pa = np.array([ka[x.queryIdx].pt for x in m], dtype=float).reshape(-1, 2)
    pb = np.array([kb[x.trainIdx].pt for x in m], dtype=float).reshape(-1, 2)
    return pa, pb


def _to_u8(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return img
    a = img.astype(np.float64)
    return np.clip(a / max(np.percentile(a, 99.5), 1e-12) * 255.0, 0, 255).astype(np.uint8)


def correct_matches(pts_a, pts_b, T_scene_a, T_scene_b, intr: CameraIntrinsics, terrain, tol_px: float = 2.0,
                    n_steps: int = 1500) -> np.ndarray:
    """Bool per match: frame-A ray -> height field -> frame B pixel within tol_px of pts_b.

    Geometric ray steps (0.3 % of the range with the default n_steps) plus bisection.
    """
    if len(pts_a) == 0:
        return np.zeros(0, dtype=bool)
    d = intr.rays_optical(pts_a[:, 0], pts_a[:, 1]) @ np.asarray(T_scene_a)[:3, :3].T
    eye = np.asarray(T_scene_a)[:3, 3]
    clear = eye[2] - float(terrain.height_m(np.array([eye[0]]), np.array([eye[1]]))[0])
    t_max = 4.0 * clear / max(float(np.min(-d[:, 2])), 0.05) + 50.0
    t = intersect_heightfield(terrain.height_m, eye, d, t_max, t_min_m=0.0, n_steps=n_steps, geometric=True,
                              refine=30, chunk=512)
    ok = np.isfinite(t)
    p_scene = eye + d * np.where(ok, t, 0.0)[:, None]
    p_b = transform_points(invert_transform(T_scene_b), p_scene)
    uv = intr.project(p_b)
    err = np.linalg.norm(uv - pts_b, axis=1)
    return ok & (p_b[:, 2] > 0) & (err < tol_px)
