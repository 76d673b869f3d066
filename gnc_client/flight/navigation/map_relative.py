"""Map-relative localisation against an orbital prior map (beyond the paper; after Mars 2020 LVS).

The descent image is projected to the ground with the current pose estimate (ortho-rectified on
the map's grid), then located in the map by normalised cross-correlation
(``cv2.matchTemplate`` with ``TM_CCOEFF_NORMED``) over a search window sized from the position
covariance.  The offset of the correlation peak from where the estimate put the patch is the
horizontal position error: ``fix = p_est_xy + offset``.  Sub-pixel peak by a parabola fit; the
fix's covariance comes from the peak's curvature (floored at ``min_sigma_cells`` of a cell),
widened by every competing peak of the correlation surface (:func:`competing_peaks`: where the
lander would be if another offset were the match, weighed by its likelihood), so an ambiguous
fix is never applied with the sigma of its best peak. Fixes with a weak peak (low NCC), or whose
other peaks hold much of the likelihood, are refused.

Both images are band-pass filtered (difference of Gaussians) before the correlation: the map was
made at a different illumination and the low frequencies (shading gradients) differ most.

``OrbitalMap`` geometry is north-up like a GeoTIFF: pixel (row, col) has its centre at
``x = x0_m + col * cell_m``, ``y = y0_m - row * cell_m`` in the scene frame.  The ground under
the image is ``ground_height_m`` (a plane) or ``dem_m`` sampled on the map grid when given.

**Relighting** (:func:`relit_map`).  The map was imaged from orbit under another sun, and under
a low descent sun the cast shadows and the slope shading differ so much that descent images
hardly correlate with the raw map.  The map is therefore relit on board
with the descent sun (known from the ephemeris): albedo = map image / (shading under the map's sun
+ fill), times the shading under the descent sun, both with cast shadows traced on the map's DEM.

**Template** (:func:`template_cells`).  While braking the lander tilts up to 45 deg and the camera
looks up to 65 deg off nadir, so the whole footprint runs to the horizon.  Only map cells whose
line of sight is within ``max_off_nadir_rad`` of the vertical (and inside the image, with their
DEM height) are used: the template is the largest axis-aligned square of such cells (a chessboard
distance transform), capped at ``max_half_cells``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .features import to_uint8
from .geometry import skew
from .models import CameraIntrinsics


@dataclass(frozen=True)
class OrbitalMap:
    image: np.ndarray            # (H, W) ortho-image (any dtype) or shaded DEM
    x0_m: float
    y0_m: float
    cell_m: float
    dem_m: np.ndarray | None = None   # optional heights on the same grid

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.ndim != 2 or min(img.shape) < 8:
            raise ValueError(f"OrbitalMap.image must be 2-D and at least 8x8, got shape {img.shape}")
        if not (np.isfinite(self.cell_m) and self.cell_m > 0):
            raise ValueError(f"OrbitalMap.cell_m must be finite and > 0, got {self.cell_m!r}")
        if self.dem_m is not None and np.asarray(self.dem_m).shape != img.shape:
            raise ValueError(f"OrbitalMap.dem_m shape {np.asarray(self.dem_m).shape} != image shape {img.shape}")

    def xy_of(self, row, col):
        return self.x0_m + np.asarray(col) * self.cell_m, self.y0_m - np.asarray(row) * self.cell_m

    def rowcol_of(self, x, y):
        return (self.y0_m - np.asarray(y)) / self.cell_m, (np.asarray(x) - self.x0_m) / self.cell_m


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float).reshape(3)
    n = float(np.linalg.norm(v))
    if not (np.isfinite(n) and n > 0):
        raise ValueError(f"sun direction must be a finite non-zero 3-vector, got {v!r}")
    return v / n


def cast_shadow_lit(dem_m: np.ndarray, cell_m: float, to_sun_scene) -> np.ndarray:
    """1 where a north-up DEM cell sees the sun over the DEM, 0 in cast shadow (horizon march).

    ``to_sun_scene`` is the unit vector toward the sun (ENU).  Each step samples the DEM one cell
    further toward the sun (bilinear) and compares it with the ray's height; the march stops once
    the ray is above the highest point of the DEM.
    """
    z = np.asarray(dem_m, np.float32)
    s = _unit(to_sun_scene)
    if s[2] <= 0:
        return np.zeros(z.shape, np.float32)
    horiz = float(np.hypot(s[0], s[1]))
    if horiz < 1e-9:
        return np.ones(z.shape, np.float32)
    # one cell per step along the sun azimuth, in (col, row) = (east, south)
    dc, dr = s[0] / horiz, -s[1] / horiz
    rise_per_step = cell_m * s[2] / horiz
    rows, cols = np.indices(z.shape, dtype=np.float32)
    horizon = np.full(z.shape, -np.inf, np.float32)
    relief = float(np.nanmax(z) - np.nanmin(z))
    steps = int(np.ceil(relief / max(rise_per_step, 1e-6))) + 1
    steps = min(steps, int(np.hypot(*z.shape)) + 1)
    for k in range(1, steps + 1):
        ahead = cv2.remap(z, cols + np.float32(k * dc), rows + np.float32(k * dr), cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)
        np.maximum(horizon, ahead - np.float32(k * rise_per_step), out=horizon)
    return (z >= horizon).astype(np.float32)


def _shading(dem_m: np.ndarray, cell_m: float, to_sun_scene, lunar_lambert_w: float) -> np.ndarray:
    """Lunar-Lambert shading factor (no albedo) seen from the zenith, with cast shadows."""
    z = np.asarray(dem_m, np.float64)
    s = _unit(to_sun_scene)
    d_drow, d_dcol = np.gradient(z, cell_m)
    gx, gy = d_dcol, -d_drow                     # rows run south
    inv = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
    mu0 = np.clip((-gx * s[0] - gy * s[1] + s[2]) * inv, 0.0, None)
    mu = inv
    w = lunar_lambert_w
    shade = w * 2.0 * mu0 / np.maximum(mu0 + mu, 1e-9) + (1.0 - w) * mu0
    return shade * cast_shadow_lit(dem_m, cell_m, s)


def relit_map(omap: OrbitalMap, map_sun_scene, descent_sun_scene, fill_fraction: float = 0.01,
              lunar_lambert_w: float = 0.5) -> OrbitalMap:
    """The orbital map as it would look under the descent sun (module text).

    Needs ``omap.dem_m``.  Where the map's own sun left the ground too dark to read its albedo
    (shading + fill under a tenth of the median), the median albedo is used.
    """
    if omap.dem_m is None:
        raise ValueError("relit_map needs an OrbitalMap with dem_m")
    if not (np.isfinite(fill_fraction) and fill_fraction >= 0):
        raise ValueError(f"fill_fraction must be finite and >= 0, got {fill_fraction!r}")
    img = np.asarray(omap.image, np.float64)
    shade_map = _shading(omap.dem_m, omap.cell_m, map_sun_scene, lunar_lambert_w) + fill_fraction
    shade_new = _shading(omap.dem_m, omap.cell_m, descent_sun_scene, lunar_lambert_w) + fill_fraction
    readable = shade_map > 0.1 * float(np.median(shade_map))
    albedo = np.where(readable, img / np.maximum(shade_map, 1e-12), np.nan)
    albedo = np.where(np.isfinite(albedo), albedo, np.nanmedian(albedo))
    lo, hi = np.percentile(albedo, [1, 99])
    albedo = np.clip(albedo, lo, hi)
    return OrbitalMap((albedo * shade_new).astype(np.float32), omap.x0_m, omap.y0_m, omap.cell_m, omap.dem_m)


def template_cells(intr: CameraIntrinsics, T_scene_camera: np.ndarray, omap: OrbitalMap, ground_height_m: float,
                   margin_cells: int, max_off_nadir_rad: float = np.radians(60.0), max_half_cells: int = 96,
                   max_grid: int = 256) -> tuple[np.ndarray, np.ndarray] | str:
    """Rows and columns (1-D ranges) of the template square, or the reason there is none (module text)."""
    T = np.asarray(T_scene_camera, float)
    c = T[:3, 3]
    height = float(c[2] - ground_height_m)
    if not height > 0:
        return "camera is below the ground plane"
    H, W = np.asarray(omap.image).shape
    radius_cells = height * np.tan(max_off_nadir_rad) / omap.cell_m + 2.0
    r_c, c_c = omap.rowcol_of(c[0], c[1])
    lo_r = max(int(np.floor(r_c - radius_cells)), margin_cells)
    hi_r = min(int(np.ceil(r_c + radius_cells)), H - 1 - margin_cells)
    lo_c = max(int(np.floor(c_c - radius_cells)), margin_cells)
    hi_c = min(int(np.ceil(c_c + radius_cells)), W - 1 - margin_cells)
    if hi_r - lo_r < 8 or hi_c - lo_c < 8:
        return "search window leaves the orbital map"
    stride = max(1, int(np.ceil(max(hi_r - lo_r, hi_c - lo_c) / max_grid)))
    rr, cc = np.meshgrid(np.arange(lo_r, hi_r + 1, stride), np.arange(lo_c, hi_c + 1, stride), indexing="ij")
    x, y = omap.xy_of(rr, cc)
    z = np.asarray(omap.dem_m, float)[rr, cc] if omap.dem_m is not None else np.full(x.shape, float(ground_height_m))
    d = np.stack([x - c[0], y - c[1], z - c[2]], -1)
    pc = d @ T[:3, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx_px * pc[..., 0] / pc[..., 2] + intr.cx_px
        v = intr.fy_px * pc[..., 1] / pc[..., 2] + intr.cy_px
        off_nadir = np.arctan2(np.hypot(d[..., 0], d[..., 1]), -d[..., 2])
    ok = ((pc[..., 2] > 0) & (u >= 0) & (u <= intr.width_px - 1) & (v >= 0) & (v <= intr.height_px - 1)
          & (off_nadir <= max_off_nadir_rad))
    if not ok.any():
        return f"no map cell within {np.degrees(max_off_nadir_rad):.0f} deg of nadir is in the image"
    padded = np.pad(ok.astype(np.uint8), 1)
    dist = cv2.distanceTransform(padded, cv2.DIST_C, 3)[1:-1, 1:-1]
    i, j = np.unravel_index(int(np.argmax(dist)), dist.shape)
    half = min(int(dist[i, j] - 1) * stride, max_half_cells)
    if half < 4:
        return f"footprint only {2 * half + 1}x{2 * half + 1} map cells"
    r0, c0 = int(rr[i, j]), int(cc[i, j])
    return np.arange(r0 - half, r0 + half + 1), np.arange(c0 - half, c0 + half + 1)


@dataclass(frozen=True)
class MapFix:
    ok: bool
    position_xy_m: np.ndarray      # absolute horizontal position of the body
    covariance_xy: np.ndarray      # 2x2
    offset_m: np.ndarray           # fix - estimate
    peak_ncc: float
    second_peak_ncc: float
    reason: str = ""
    # d(fix) / d(dtheta), 2x3, for a global attitude error R_true = Exp(dtheta) R_est: the
    # estimate projects the image along rotated rays, so an attitude error reads as a position
    # offset of about range x dtheta (17 m per degree at 1000 m)
    J_attitude: np.ndarray | None = None


def _bandpass(img: np.ndarray, sigma_small: float = 0.8, sigma_large: float = 6.0) -> np.ndarray:
    f = img.astype(np.float32)
    return cv2.GaussianBlur(f, (0, 0), sigma_small) - cv2.GaussianBlur(f, (0, 0), sigma_large)


def project_to_map_grid(image: np.ndarray, intr: CameraIntrinsics, T_scene_camera: np.ndarray, omap: OrbitalMap,
                        rows: np.ndarray, cols: np.ndarray, ground_height_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Ortho-rectify the descent image on map cells ``rows`` x ``cols`` (1-D index ranges).

    Returns ``(patch float32, valid mask)``.  The image is first low-passed to the map
    resolution so the resampling does not alias.
    """
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    x, y = omap.xy_of(rr, cc)
    if omap.dem_m is not None:
        z = np.asarray(omap.dem_m, float)[np.clip(rr, 0, omap.dem_m.shape[0] - 1), np.clip(cc, 0, omap.dem_m.shape[1] - 1)]
    else:
        z = np.full(x.shape, float(ground_height_m))
    P = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    R = T_scene_camera[:3, :3]
    t = T_scene_camera[:3, 3]
    pc = (P - t) @ R
    zc = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx_px * pc[:, 0] / zc + intr.cx_px
        v = intr.fy_px * pc[:, 1] / zc + intr.cy_px
    img = to_uint8(image).astype(np.float32)
    # ground sample distance of the image at the patch centre -> blur to the map cell
    depth = float(np.median(zc[zc > 0])) if np.any(zc > 0) else 1.0
    gsd = depth / intr.fx_px
    ratio = omap.cell_m / max(gsd, 1e-9)
    if ratio > 1.5:
        img = cv2.GaussianBlur(img, (0, 0), 0.5 * ratio)
    mapx = u.reshape(rr.shape).astype(np.float32)
    mapy = v.reshape(rr.shape).astype(np.float32)
    valid = (zc.reshape(rr.shape) > 0) & (mapx >= 0) & (mapx <= intr.width_px - 1) & (mapy >= 0) & (mapy <= intr.height_px - 1)
    mapx[~valid] = -1
    mapy[~valid] = -1
    patch = cv2.remap(img, mapx, mapy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return patch, valid


def localise(image: np.ndarray, intr: CameraIntrinsics, T_scene_camera: np.ndarray, T_scene_body: np.ndarray,
             omap: OrbitalMap, sigma_xy_m: float, ground_height_m: float = 0.0, n_sigma: float = 3.0,
             min_ncc: float = 0.3, min_peak_ratio: float = 1.15, min_sigma_cells: float = 0.3,
             attitude_sigma_rad: float = 0.0, max_off_nadir_rad: float = np.radians(60.0),
             max_half_cells: int = 96, min_margin_cells: int = 10, lobe_radius_cells: int = 6,
             max_competing_probability: float = 0.3) -> MapFix:
    """Absolute horizontal fix of the body from one descent image (see module docstring).

    ``T_scene_camera`` / ``T_scene_body`` are the *estimated* poses; ``sigma_xy_m`` the current
    horizontal position sigma, which sets the search radius to ``n_sigma`` sigmas (at least 3 cells).
    An attitude error tilts the footprint: ``attitude_sigma_rad`` adds ``(height * sigma)^2``.
    ``max_competing_probability``: the fix is refused when the other peaks of the correlation hold
    more than this share of its likelihood (:func:`competing_peaks`); below it they widen the fix.
    """
    T_sc = np.asarray(T_scene_camera, float)
    body_xy = np.asarray(T_scene_body, float)[:2, 3]
    nan2 = np.full(2, np.nan)
    fail = lambda why: MapFix(False, nan2, np.full((2, 2), np.nan), nan2, float("nan"), float("nan"), why)
    margin = int(np.ceil(max(min_margin_cells, n_sigma * sigma_xy_m / omap.cell_m)))
    cells = template_cells(intr, T_sc, omap, ground_height_m, margin, max_off_nadir_rad, max_half_cells)
    if isinstance(cells, str):
        return fail(cells)
    rows, cols = cells
    R0, R1 = rows[0] - margin, rows[-1] + margin
    C0, C1 = cols[0] - margin, cols[-1] + margin
    patch, valid = project_to_map_grid(image, intr, T_sc, omap, rows, cols, ground_height_m)
    if valid.mean() < 0.9:
        return fail(f"only {valid.mean():.0%} of the template is inside the image")
    search = _bandpass(to_uint8(np.asarray(omap.image)[R0:R1 + 1, C0:C1 + 1]).astype(np.float32))
    tmpl = _bandpass(patch)
    ncc = cv2.matchTemplate(search, tmpl, cv2.TM_CCOEFF_NORMED)
    _, peak, _, (pc, pr) = cv2.minMaxLoc(ncc)
    # second peak outside the main lobe
    if peak < min_ncc:
        return fail(f"peak NCC {peak:.2f} below {min_ncc}")
    # Along a canyon or a shadow edge the peak is a ridge: well placed across it, weak along it.
    # A quadratic fit of the peak gives the full 2x2 information (cells: col, row), so a ridge
    # gives a fix that constrains only its strong direction instead of being refused as ambiguous.
    d_cr, cov_cr = _fit_peak(ncc, pr, pc, peak, min_sigma_cells, float(margin))
    # a second peak is an ambiguity only when it is more than 3 sigma away along that information
    masked = ncc.copy()
    cv2.circle(masked, (pc, pr), lobe_radius_cells, -1.0, -1)
    _, second, _, (sc, sr) = cv2.minMaxLoc(masked)
    second = float(second)
    step = np.array([sc - pc, sr - pr], float)
    if second > 0 and peak / second < min_peak_ratio and step @ np.linalg.solve(cov_cr, step) > 9.0:
        return fail(f"ambiguous peak: {peak:.2f} vs {second:.2f}")
    # every competing peak, however near, widens the fix by where it would put the lander
    spread_cr, p_other, second_local = competing_peaks(ncc, pr, pc)
    if p_other > max_competing_probability:
        return fail(f"ambiguous peak: {p_other:.0%} of the likelihood on other peaks "
                    f"(peak {peak:.2f}, next {second_local:.2f})")
    # the larger of the peak's own covariance and the surface's spread, along every direction
    w_d, V_d = np.linalg.eigh(spread_cr - cov_cr)
    cov_cr = cov_cr + (V_d * np.maximum(w_d, 0.0)) @ V_d.T
    if np.isfinite(second_local):
        second = max(second, second_local)
    off_c = pc + d_cr[0] - margin
    off_r = pr + d_cr[1] - margin
    # the terrain the camera sees lies (off_r, off_c) cells from where the estimate put it:
    # the camera is displaced by the same amount
    offset = np.array([off_c * omap.cell_m, -off_r * omap.cell_m])
    J = np.diag([omap.cell_m, -omap.cell_m])             # (col, row) cells -> (x, y) metres
    cov = J @ cov_cr @ J.T + np.eye(2) * (float(T_sc[2, 3] - ground_height_m) * attitude_sigma_rad) ** 2
    rc, cc = rows[len(rows) // 2], cols[len(cols) // 2]
    gx, gy = omap.xy_of(rc, cc)
    gz = float(np.asarray(omap.dem_m)[rc, cc]) if omap.dem_m is not None else float(ground_height_m)
    J_att = fix_attitude_jacobian(T_sc[:3, 3], np.array([float(gx), float(gy), gz]))
    return MapFix(True, body_xy + offset, cov, offset, float(peak), second, J_attitude=J_att)


def fix_attitude_jacobian(camera_m: np.ndarray, ground_m: np.ndarray) -> np.ndarray:
    """2x3 ``d(fix_xy) / d(dtheta)`` for the ray from the camera to the template centre.

    The true ray of a pixel is ``d + dtheta x d``; its ground point on the plane through
    ``ground_m`` moves by ``s (I - d e_z^T / d_z) (dtheta x d)`` (``s`` the range), and the matcher
    reports that move as the position offset.
    """
    v = np.asarray(ground_m, float) - np.asarray(camera_m, float)
    s = float(np.linalg.norm(v))
    d = v / s
    if abs(d[2]) < 1e-6:
        return np.zeros((2, 3))
    P = np.eye(3) - np.outer(d, [0.0, 0.0, 1.0]) / d[2]
    return (s * P @ (-skew(d)))[:2]


def competing_peaks(ncc: np.ndarray, pr: int, pc: int, min_samples: float = 4.0,
                    core_log_likelihood: float = -3.0) -> tuple[np.ndarray, float, float]:
    """How the whole correlation surface spreads the fix: ``(spread, p_other, best_other)``.

    Each offset is weighed by its likelihood of being the true match. That likelihood is the
    Fisher transform's: ``z = atanh(NCC)`` scatters by ``1 / sqrt(n - 3)`` for ``n`` independent
    samples, so an offset ``z_j`` against the best peak's ``z_p`` weighs
    ``exp(-(n - 3) z_p (z_p - z_j))``. ``n`` is read off the surface itself, as the inverse of the
    robust variance of the NCC away from the best peak (cells under half its height): terrain
    that looks alike at many offsets raises that variance and so weighs its competing peaks more.
    ``spread`` (2x2, cells^2, (col, row)) is the weighted second moment of the offsets about the
    best peak: where the lander would be if another offset were the true one, a twin peak next
    to the best one included. ``p_other``: the likelihood's share outside the best peak's core
    (the connected cells within ``core_log_likelihood`` of it); ``best_other``: the highest NCC
    outside the core.
    """
    ncc = np.asarray(ncc, np.float64)
    peak = float(ncc[pr, pc])
    background = ncc[ncc < 0.5 * peak]
    if not (peak > 0) or background.size < 16:
        return np.zeros((2, 2)), 0.0, float("nan")
    mad = float(np.median(np.abs(background - np.median(background))))
    n_eff = max(1.0 / max((1.4826 * mad) ** 2, 1e-12), min_samples)
    z = np.arctanh(np.clip(ncc, -0.999, 0.999))
    z_p = float(z[pr, pc])
    logw = np.maximum(-max(n_eff - 3.0, 0.0) * z_p * (z_p - z), -60.0)
    logw = np.minimum(logw, 0.0)        # nothing weighs more than the best peak (sub-cell ripple)
    w = np.exp(logw)
    _, labels = cv2.connectedComponents((logw > core_log_likelihood).astype(np.uint8), connectivity=8)
    core = labels == labels[pr, pc]
    rows, cols = np.indices(ncc.shape)
    dc, dr = (cols - pc).astype(float), (rows - pr).astype(float)
    total = float(w.sum())
    spread = np.array([[np.sum(w * dc * dc), np.sum(w * dc * dr)],
                       [np.sum(w * dc * dr), np.sum(w * dr * dr)]]) / total
    p_other = float(w[~core].sum()) / total
    best_other = float(ncc[~core].max()) if (~core).any() else float("nan")
    return spread, p_other, best_other


def _fit_peak(ncc: np.ndarray, pr: int, pc: int, peak: float, min_sigma_cells: float, max_sigma_cells: float,
              radius: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Sub-cell peak offset (col, row) and its 2x2 covariance in cells^2 from a quadratic fit.

    NCC ~ peak - 1/2 d^T K d near the peak; the covariance is (1 - peak) K^-1 with its
    eigenvalues kept within [min_sigma_cells^2, max_sigma_cells^2] (a flat direction carries
    no information: it gets the search radius).
    """
    r0, r1 = max(pr - radius, 0), min(pr + radius, ncc.shape[0] - 1)
    c0, c1 = max(pc - radius, 0), min(pc + radius, ncc.shape[1] - 1)
    rr, cc = np.mgrid[r0:r1 + 1, c0:c1 + 1]
    dx, dy = (cc - pc).ravel().astype(float), (rr - pr).ravel().astype(float)
    A = np.stack([np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy], 1)
    if A.shape[0] < 6 or np.linalg.matrix_rank(A) < 6:
        return np.zeros(2), np.eye(2) * max_sigma_cells**2
    coef = np.linalg.lstsq(A, ncc[r0:r1 + 1, c0:c1 + 1].ravel().astype(float), rcond=None)[0]
    K = -np.array([[2 * coef[3], coef[4]], [coef[4], 2 * coef[5]]])
    w, V = np.linalg.eigh(0.5 * (K + K.T))
    var = np.clip((1.0 - peak) / np.maximum(w, 1e-9), min_sigma_cells**2, max_sigma_cells**2)
    cov = (V * var) @ V.T
    strong = w > 1e-9
    d = np.zeros(2)
    if strong.any():
        # Newton step within the strong directions only, at most one cell
        g = coef[1:3]
        d = V[:, strong] @ ((V[:, strong].T @ g) / w[strong])
        d = np.clip(d, -1.0, 1.0)
    return d, cov
