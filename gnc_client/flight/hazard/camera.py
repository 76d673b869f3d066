"""Optical-camera hazard features: intensity-variance roughness and shadow-based blocks.

Camera model: pinhole with intrinsics (fx, fy, cx, cy) in pixels, pixel
(u, v) = (column, row), pixel centres at integer coordinates.  The camera
frame follows the OpenCV convention by default (+x right, +y down, +z along
the optical axis); ``convention="opengl"`` accepts +x right, +y up, looking
along -z.  ``T_scene_camera`` (4x4) maps camera-frame points into the scene:
``p_scene = T_scene_camera @ p_camera`` and comes from the *navigation* pose
composed with the camera mounting.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .maps import GridSpec

_GL_TO_CV = np.diag([1.0, -1.0, -1.0])


def robust_median(a: np.ndarray, max_samples: int = 16384) -> float:
    """Median of the finite values of ``a`` from a regular subsample (thresholds need no more)."""
    flat = np.asarray(a, dtype=np.float64).reshape(-1)
    step = max(1, flat.size // max_samples)
    sub = flat[::step]
    sub = sub[np.isfinite(sub)]
    if sub.size == 0:
        fin = flat[np.isfinite(flat)]
        return float(np.median(fin)) if fin.size else float("nan")
    return float(np.median(sub))


@dataclass(frozen=True)
class ImageObservation:
    """One camera or thermal image with what is needed to put it on the ground."""

    image: np.ndarray                 # (H, W), any real unit (thermal: kelvin or radiance)
    fx: float
    fy: float
    cx: float
    cy: float
    T_scene_sensor: np.ndarray        # 4x4, p_scene = T @ p_sensor
    convention: str = "opencv"        # or "opengl"

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.ndim != 2:
            raise ValueError(f"ImageObservation.image must be 2-D (grey), got shape {img.shape}")
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ImageObservation.{name} must be finite and > 0, got {v!r}")
        T = np.asarray(self.T_scene_sensor, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"ImageObservation.T_scene_sensor must be a finite 4x4 matrix, got shape {T.shape}")
        if self.convention not in ("opencv", "opengl"):
            raise ValueError(f"ImageObservation.convention must be 'opencv' or 'opengl', got {self.convention!r}")

    @property
    def R_scene_cv(self) -> np.ndarray:
        """Rotation from the OpenCV-convention camera frame into the scene."""
        R = np.asarray(self.T_scene_sensor, dtype=float)[:3, :3]
        return R @ _GL_TO_CV if self.convention == "opengl" else R

    @property
    def position_m(self) -> np.ndarray:
        return np.asarray(self.T_scene_sensor, dtype=float)[:3, 3]


@dataclass(frozen=True)
class Block:
    """A rock / ice block found in an image, placed in the scene."""

    centre_m: np.ndarray              # (3,) scene frame
    diameter_m: float                 # the estimate used downstream
    diameter_from_shadow_m: float     # from shadow length and sun elevation
    diameter_from_width_m: float      # from the extent across the sun direction
    height_m: float
    n_pixels: int
    sensor: str = "camera"


# --------------------------------------------------------------------------- roughness
def intensity_variance(image: np.ndarray, window_px: int) -> np.ndarray:
    """Eq. (25): variance of the intensity over a ``window_px`` square around each pixel.

    ``E[c^2] - E[c]^2`` from two normalised box filters (O(pixels)); clipped at
    zero against round-off.  Borders are reflected.
    """
    if int(window_px) < 2:
        raise ValueError(f"window_px must be >= 2, got {window_px!r}")
    c = np.asarray(image, dtype=np.float64)
    k = (int(window_px), int(window_px))
    m1 = cv2.boxFilter(c, cv2.CV_64F, k, normalize=True, borderType=cv2.BORDER_REFLECT)
    m2 = cv2.boxFilter(c * c, cv2.CV_64F, k, normalize=True, borderType=cv2.BORDER_REFLECT)
    return np.maximum(m2 - m1 * m1, 0.0)


# --------------------------------------------------------------------------- geometry
def pixel_rays(u, v, obs: ImageObservation) -> tuple[np.ndarray, np.ndarray]:
    """Scene-frame ray origin (3,) and unit directions (..., 3) through pixels (u, v)."""
    u = np.asarray(u, dtype=float)
    v = np.asarray(v, dtype=float)
    d_cam = np.stack([(u - obs.cx) / obs.fx, (v - obs.cy) / obs.fy, np.ones_like(u)], axis=-1)
    d = d_cam @ obs.R_scene_cv.T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return obs.position_m, d


def project_points_to_pixels(p_scene_m: np.ndarray, obs: ImageObservation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of scene points and a mask of points in front of the camera."""
    p = np.asarray(p_scene_m, dtype=float)
    q = (p - obs.position_m) @ obs.R_scene_cv  # scene -> camera (R^T p)
    z = q[..., 2]
    front = z > 1e-9
    zs = np.where(front, z, 1.0)
    return obs.fx * q[..., 0] / zs + obs.cx, obs.fy * q[..., 1] / zs + obs.cy, front


def _bilinear(map_: np.ndarray, grid: GridSpec, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    fx = (x - grid.origin_m[0]) / grid.cell_m - 0.5
    fy = (y - grid.origin_m[1]) / grid.cell_m - 0.5
    ny, nx = map_.shape
    fx = np.clip(fx, 0, nx - 1)
    fy = np.clip(fy, 0, ny - 1)
    j0 = np.minimum(np.floor(fx).astype(np.int64), nx - 2 if nx > 1 else 0)
    i0 = np.minimum(np.floor(fy).astype(np.int64), ny - 2 if ny > 1 else 0)
    j1 = np.minimum(j0 + 1, nx - 1)
    i1 = np.minimum(i0 + 1, ny - 1)
    tx = fx - j0
    ty = fy - i0
    return ((1 - ty) * ((1 - tx) * map_[i0, j0] + tx * map_[i0, j1])
            + ty * ((1 - tx) * map_[i1, j0] + tx * map_[i1, j1]))


def project_pixels_to_ground(u, v, obs: ImageObservation, *, ground_z_m: float = 0.0,
                             elevation_m: np.ndarray | None = None, grid: GridSpec | None = None,
                             max_steps: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Intersect the rays through pixels (u, v) with the ground.

    Ground is the horizontal reference plane ``z = ground_z_m`` or, when
    ``elevation_m`` and its ``grid`` are given, the elevation map (missing
    cells take the map median).  The map case marches every ray at once in
    steps no longer than half a cell between the map's top and bottom, then
    interpolates linearly inside the crossing step.  Returns ``(p_scene_m
    (..., 3), hit)``; rays that miss (pointing up, beyond the map) have
    ``hit = False`` and NaN points.
    """
    o, d = pixel_rays(u, v, obs)
    if elevation_m is None:
        dz = d[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ground_z_m - o[2]) / dz
        hit = np.isfinite(t) & (t > 0)
        p = o + np.where(hit, t, np.nan)[..., None] * d
        return p, hit
    if grid is None:
        raise ValueError("project_pixels_to_ground: elevation_m given without its grid")
    elev = np.asarray(elevation_m, dtype=float)
    if elev.shape != grid.shape:
        raise ValueError(f"elevation_m shape {elev.shape} does not match grid shape {grid.shape}")
    fin = np.isfinite(elev)
    if not fin.any():
        return project_pixels_to_ground(u, v, obs, ground_z_m=ground_z_m)
    elev = np.where(fin, elev, np.median(elev[fin]))
    z_top, z_bot = float(elev.max()), float(elev.min())
    dz = d[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.where(dz < 0, np.maximum((z_top - o[2]) / dz, 0.0), np.nan)
        t1 = np.where(dz < 0, (z_bot - o[2]) / dz, np.nan)
    horiz = np.sqrt(np.maximum(1.0 - dz * dz, 0.0))
    seg = np.nan_to_num((t1 - t0) * np.maximum(horiz, np.abs(dz)), nan=0.0)
    n_steps = int(np.clip(np.ceil(np.max(seg, initial=0.0) / (0.5 * grid.cell_m)), 1, max_steps))
    ts = np.linspace(0.0, 1.0, n_steps + 1)
    t_prev = t0
    f_prev = None
    t_hit = np.full(dz.shape, np.nan)
    for s in ts:  # loop over march steps, vectorised over all rays
        t = t0 + s * (t1 - t0)
        p = o + np.nan_to_num(t)[..., None] * d
        f = p[..., 2] - _bilinear(elev, grid, p[..., 0], p[..., 1])  # > 0 above ground
        if f_prev is not None:
            cross = np.isnan(t_hit) & (f <= 0) & (f_prev > 0)
            w = f_prev / np.where(cross, f_prev - f, 1.0)
            t_hit = np.where(cross, t_prev + w * (t - t_prev), t_hit)
        else:
            t_hit = np.where(f <= 0, t, t_hit)
        t_prev, f_prev = t, f
    hit = np.isfinite(t_hit)
    p = o + np.where(hit, t_hit, np.nan)[..., None] * d
    return p, hit


def image_to_grid(feature: np.ndarray, obs: ImageObservation, grid: GridSpec, *,
                  elevation_m: np.ndarray | None = None, ground_z_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Resample a per-pixel feature image onto the map grid.

    Forward projection: each cell centre (at its elevation, or on the
    reference plane where the map has none) is projected into the image and
    the feature is read there bilinearly.  O(cells).  Occlusion is ignored,
    which is right for the near-nadir views of a descent.  Returns
    ``(map, valid)`` with NaN outside the image.
    """
    xs, ys = grid.cell_centres_m()
    X, Y = np.meshgrid(xs, ys)
    Z = np.full(grid.shape, float(ground_z_m))
    if elevation_m is not None:
        Z = np.where(np.isfinite(elevation_m), elevation_m, ground_z_m)
    u, v, front = project_points_to_pixels(np.stack([X, Y, Z], axis=-1), obs)
    H, W = feature.shape
    valid = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    mapx = np.where(valid, u, -10).astype(np.float32)
    mapy = np.where(valid, v, -10).astype(np.float32)
    out = cv2.remap(np.asarray(feature, dtype=np.float32), mapx, mapy, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan).astype(np.float64)
    valid &= np.isfinite(out)
    return np.where(valid, out, np.nan), valid


def ground_sample_distance_m(obs: ImageObservation, ground_z_m: float) -> float:
    """Metres per pixel at the image centre on the plane ``z = ground_z_m`` (NaN if it misses)."""
    p, hit = project_pixels_to_ground(np.array([obs.cx, obs.cx + 1.0]), np.array([obs.cy, obs.cy]),
                                      obs, ground_z_m=ground_z_m)
    if not hit.all():
        return float("nan")
    return float(np.linalg.norm(p[1] - p[0]))


def camera_variance_image(obs: ImageObservation, footprint_radius_m: float, ground_z_m: float = 0.0) -> np.ndarray | None:
    """Eq. (25) per pixel over a lander-footprint-sized window (at the image centre's scale).

    The image is divided by its median first, so the variance is
    dimensionless and independent of exposure.  None for an image with no
    positive median (nothing exposed).
    """
    img = np.asarray(obs.image, dtype=np.float64)
    fin = np.isfinite(img)
    med = robust_median(img) if fin.any() else 0.0
    if not (med > 0):
        return None
    gsd = ground_sample_distance_m(obs, ground_z_m)
    win = 2 * footprint_radius_m / gsd if np.isfinite(gsd) and gsd > 0 else 5
    win = int(np.clip(round(win), 3, 63))
    return intensity_variance(np.where(fin, img / med, 1.0), win)


def camera_variance_map(obs: ImageObservation, grid: GridSpec, footprint_radius_m: float, *,
                        elevation_m: np.ndarray | None = None, ground_z_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Camera roughness feature on the grid: :func:`camera_variance_image` resampled onto it."""
    var = camera_variance_image(obs, footprint_radius_m, ground_z_m)
    if var is None:
        return np.full(grid.shape, np.nan), np.zeros(grid.shape, dtype=bool)
    return image_to_grid(var, obs, grid, elevation_m=elevation_m, ground_z_m=ground_z_m)


# --------------------------------------------------------------------------- blocks
def sun_elevation_rad(sun_dir_scene: np.ndarray) -> float:
    s = np.asarray(sun_dir_scene, dtype=float)
    n = np.linalg.norm(s)
    if not (np.isfinite(n) and n > 0):
        raise ValueError(f"sun_dir_scene must be a non-zero finite 3-vector, got {sun_dir_scene!r}")
    return float(np.arcsin(np.clip(s[2] / n, -1.0, 1.0)))


def detect_blocks_shadow(obs: ImageObservation, sun_dir_scene: np.ndarray, *,
                         ground_z_m: float = 0.0, elevation_m: np.ndarray | None = None,
                         grid: GridSpec | None = None, shadow_frac: float = 0.35,
                         pair_frac: float = 0.4, min_shadow_px: int = 4,
                         max_shadow_elev_deg: float = 60.0, max_size_ratio: float = 2.0) -> tuple[Block, ...]:
    """Rocks / ice blocks from cast shadows paired with sunlit faces (after Huertas et al. 2006).

    1. Shadow pixels: intensity below ``shadow_frac`` x the image median;
       connected components (8-connectivity) of at least ``min_shadow_px``.
    2. Every shadow pixel is projected onto the ground; along the horizontal
       sun azimuth ``s`` and across it ``q``, each component gives its
       sunward edge, its length ``L`` and its width ``Wq``.
    2b. ``L`` is measured on the pixels within 15 % of the width of the
       shadow's mid-line (the sun axis through the block).
    3. Pairing: a block casts its shadow on the anti-sun side and shows a
       sunlit face on the sun side.  The intensity is sampled on the ground
       line from the sunward edge towards the sun over one block diameter;
       the component is kept when the brightest sample exceeds
       ``median (1 + pair_frac (1/sin(e) - 1))``: a Lambertian face turned to
       the sun is at most ``1/sin(e)`` times as bright as flat ground, so the
       test scales with the sun (dark albedo patches have no lit face).
    4. Size: a block is modelled as a hemisphere of radius ``r`` (height
       ``D/2``, Golombek's h ~ 0.5 D).  Its dark area seen from above runs
       from the terminator at ``r sin(e)`` anti-sunward of the centre to the
       cast-shadow tip at ``r / sin(e)``, so ``L = r cos^2(e) / sin(e)`` and
       ``D = 2 L sin(e) / cos^2(e)``; with the threshold the dark dome
       reaches to ``phi_b = asin(shadow_frac sin e) - e`` from the zenith
       (ground ~ median brightness), which gives the exact form used,
       ``L = r (1/sin e + sin phi_b)``.  The width across the sun gives
       ``D = Wq`` independently.  The shadow-length estimate is used below
       ``max_shadow_elev_deg`` sun elevation, the width above it (short
       shadows measure badly).
    5. Centre: ``-r sin(phi_b)`` sunward of the sunward shadow edge, mid-width.
    6. Shape: a block's two size estimates agree; a shadow far wider across
       the sun than its length implies (a ridge or a wall) or far longer (a
       trough) is relief, not a block.  Kept when the ratio of the width and
       shadow-length diameters is within ``1 / max_size_ratio`` ..
       ``max_size_ratio``.

    Returns a tuple of :class:`Block` (empty when the sun is below 2 deg: no
    usable shading).
    """
    img = np.asarray(obs.image, dtype=np.float64)
    e = sun_elevation_rad(sun_dir_scene)
    if e < np.radians(2.0):
        return ()
    fin = np.isfinite(img)
    if not fin.any():
        return ()
    med = robust_median(img)
    if not (med > 0):
        return ()
    shadow = (fin & (img < shadow_frac * med)).astype(np.uint8)
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(shadow, connectivity=8)
    big = stats[:, cv2.CC_STAT_AREA] >= min_shadow_px
    big[0] = False
    if not big.any():
        return ()
    # Compact label ids 0..n-1 for the kept components (a lookup table, no sort).
    lut = np.full(n_lab, -1, dtype=np.int64)
    lut[big] = np.arange(int(big.sum()))
    vv, uu = np.nonzero(big[labels])
    lab = lut[labels[vv, uu]]
    proj = dict(ground_z_m=ground_z_m, elevation_m=elevation_m, grid=grid)
    if elevation_m is None:
        proj = dict(ground_z_m=ground_z_m)
    p, hit = project_pixels_to_ground(uu.astype(float), vv.astype(float), obs, **proj)
    p, lab = p[hit], lab[hit]
    if lab.size == 0:
        return ()
    s_hat = np.array([sun_dir_scene[0], sun_dir_scene[1]], dtype=float)
    s_hat /= max(np.linalg.norm(s_hat), 1e-12)
    q_hat = np.array([-s_hat[1], s_hat[0]])
    s = p[:, :2] @ s_hat
    q = p[:, :2] @ q_hat
    n_comp = int(big.sum())
    present = np.bincount(lab, minlength=n_comp) > 0

    def lab_min(v, lb):
        out = np.full(n_comp, np.inf)
        np.minimum.at(out, lb, v)
        return out

    def lab_max(v, lb):
        out = np.full(n_comp, -np.inf)
        np.maximum.at(out, lb, v)
        return out

    q_min, q_max = lab_min(q, lab), lab_max(q, lab)
    q_min, q_max = np.where(present, q_min, 0.0), np.where(present, q_max, 0.0)
    npx = np.bincount(lab, minlength=n_comp).astype(float)
    z_mean = np.bincount(lab, weights=p[:, 2], minlength=n_comp) / np.maximum(npx, 1)
    gsd = ground_sample_distance_m(obs, float(np.median(z_mean[present])))
    gsd = gsd if np.isfinite(gsd) else 0.0
    width = np.asarray(q_max - q_min) + gsd
    # Length along the sun axis *through the middle* of the shadow: off-axis the
    # dark region reaches further sunward (along the rim), on-axis it matches
    # the model below.
    q_mid = 0.5 * (np.asarray(q_min) + np.asarray(q_max))
    axial = np.abs(q - q_mid[lab]) <= np.maximum(0.15 * width[lab], 0.75 * gsd)
    s_min = lab_min(s[axial], lab[axial])
    s_max = lab_max(s[axial], lab[axial])
    measured = present & np.isfinite(s_min) & np.isfinite(s_max)
    s_min, s_max = np.where(measured, s_min, 0.0), np.where(measured, s_max, 0.0)
    length = s_max - s_min + gsd   # pixel centres to pixel edges
    # Hemisphere under the same threshold: the dome is dark where
    # sin(phi + e) < shadow_frac sin(e) (ground brightness ~ median), i.e. up to
    # phi_b = asin(shadow_frac sin e) - e from the zenith; the cast shadow ends at
    # r / sin(e).  Dark length L = r (1/sin e + sin phi_b).
    phi_b = np.arcsin(np.clip(shadow_frac * np.sin(e), 0.0, 1.0)) - e
    d_shadow = 2.0 * length / (1.0 / np.sin(e) + np.sin(phi_b))
    d_width = width
    diameter = d_shadow if e <= np.radians(max_shadow_elev_deg) else d_width
    r = 0.5 * diameter
    # Pairing test on the ground line sunward of each shadow (components x samples).
    n_samp = 12
    t = np.linspace(0.25, 1.0, n_samp)[None, :] * np.maximum(diameter, 2 * gsd)[:, None]
    s_edge = np.asarray(s_max) + 0.5 * gsd
    xy = (s_edge[:, None] + t)[..., None] * s_hat + q_mid[:, None, None] * q_hat
    zz = np.broadcast_to(np.asarray(z_mean)[:, None], t.shape)
    pu, pv, front = project_points_to_pixels(np.concatenate([xy, zz[..., None]], axis=-1), obs)
    Hh, Ww = img.shape
    inside = front & (pu >= 0) & (pu <= Ww - 1) & (pv >= 0) & (pv <= Hh - 1)
    samp = cv2.remap(np.where(fin, img, 0).astype(np.float32),
                     np.where(inside, pu, -10).astype(np.float32), np.where(inside, pv, -10).astype(np.float32),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # A lit face can be at most 1/sin(e) times as bright as flat ground.
    bright = med * (1.0 + pair_frac * (1.0 / np.sin(e) - 1.0))
    paired = (samp.max(axis=1) > bright) & measured
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = d_width / d_shadow
    paired &= (ratio <= max_size_ratio) & (ratio >= 1.0 / max_size_ratio)
    centre_s = s_edge - r * np.sin(phi_b)
    blocks = []
    for k in np.nonzero(paired)[0]:  # loop over found blocks (few), not pixels
        c_xy = centre_s[k] * s_hat + q_mid[k] * q_hat
        blocks.append(Block(centre_m=np.array([c_xy[0], c_xy[1], z_mean[k]]), diameter_m=float(diameter[k]),
                            diameter_from_shadow_m=float(d_shadow[k]), diameter_from_width_m=float(d_width[k]),
                            height_m=float(0.5 * diameter[k]), n_pixels=int(npx[k]), sensor="camera"))
    return tuple(blocks)
