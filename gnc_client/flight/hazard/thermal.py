"""Thermal-camera hazard features: roughness (local variance) and blocks (thermal anomalies).

Paper 2.3.1: obstacle and roughness features come from thermal images "using
the same methods as in optical images".  Roughness is eq. (25) on the thermal
image (units^2 of the image: K^2 for a temperature image).  There is no
shadow geometry at 75 K, so blocks are found as *anomalies*: pixels warmer or
colder than the local background by more than ``k_sigma`` robust standard
deviations (MAD), grouped into connected components; a component's diameter
is that of the disk with its ground area.
"""
from __future__ import annotations

import cv2
import numpy as np

from .camera import Block, ImageObservation, ground_sample_distance_m, image_to_grid, intensity_variance, \
    project_pixels_to_ground, robust_median
from .maps import GridSpec


def thermal_variance_map(obs: ImageObservation, grid: GridSpec, footprint_radius_m: float, *,
                         elevation_m: np.ndarray | None = None, ground_z_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Thermal roughness on the grid: local variance over a footprint-sized window (image units^2)."""
    img = np.asarray(obs.image, dtype=np.float64)
    fin = np.isfinite(img)
    if not fin.any():
        return np.full(grid.shape, np.nan), np.zeros(grid.shape, dtype=bool)
    gsd = ground_sample_distance_m(obs, ground_z_m)
    win = 2 * footprint_radius_m / gsd if np.isfinite(gsd) and gsd > 0 else 5
    win = int(np.clip(round(win), 3, 63))
    var = intensity_variance(np.where(fin, img, robust_median(img)), win)
    return image_to_grid(var, obs, grid, elevation_m=elevation_m, ground_z_m=ground_z_m)


def detect_blocks_thermal(obs: ImageObservation, *, ground_z_m: float = 0.0, background_m: float = 15.0,
                          k_sigma: float = 5.0, min_px: int = 4) -> tuple[Block, ...]:
    """Warm/cold anomalies against a box-filtered background, as blocks on the ground plane.

    The background window is ``background_m`` on the ground (several times
    the largest block expected, so a block does not hide in its own
    background); the background is re-estimated once without the anomalies
    found (normalised convolution).
    """
    img = np.asarray(obs.image, dtype=np.float64)
    fin = np.isfinite(img)
    if fin.sum() < 16:
        return ()
    filled = np.where(fin, img, robust_median(img))
    gsd = ground_sample_distance_m(obs, ground_z_m)
    if not (np.isfinite(gsd) and gsd > 0):
        return ()
    win = int(np.clip(round(background_m / gsd), 15, 2 * max(img.shape) + 1))
    k = (win, win)

    def residual(weight):
        # Normalised convolution: the background from the pixels with weight 1 only,
        # so a block does not raise its own background (and ring itself with a
        # false cold halo).
        num = cv2.blur(filled * weight, k, borderType=cv2.BORDER_REFLECT)
        den = cv2.blur(weight, k, borderType=cv2.BORDER_REFLECT)
        bg = np.where(den > 1e-6, num / np.maximum(den, 1e-6), filled)
        return filled - bg

    def sigma_of(res, use):
        r = np.where(use, res, np.nan)
        m = robust_median(r)
        s = 1.4826 * robust_median(np.abs(r - m))
        return s if s > 0 else float(np.nanstd(r))

    w = fin.astype(np.float64)
    res = residual(w)
    sigma = sigma_of(res, fin)
    if not (sigma > 0):
        return ()
    for _ in range(1):  # re-estimate the background once without the anomalies found (2 passes suffice)
        w = (fin & (np.abs(res) <= k_sigma * sigma)).astype(np.float64)
        res = residual(w)
        sigma = sigma_of(res, w > 0)
        if not (sigma > 0):
            return ()
    # Warm and cold anomalies are labelled separately (a warm block with a cold
    # shadow-side is two features, not one big one).
    warm = (fin & (res > k_sigma * sigma)).astype(np.uint8)
    cold = (fin & (res < -k_sigma * sigma)).astype(np.uint8)
    nw, lw, sw, cw = cv2.connectedComponentsWithStats(warm, connectivity=8)
    nc, lc, sc, cc = cv2.connectedComponentsWithStats(cold, connectivity=8)
    stats = np.concatenate([sw[1:], sc[1:]])
    cent = np.concatenate([cw[1:], cc[1:]])
    sign = np.concatenate([np.ones(nw - 1), -np.ones(nc - 1)])
    keep = np.nonzero(stats[:, cv2.CC_STAT_AREA] >= min_px)[0]
    if keep.size == 0:
        return ()
    c_uv = cent[keep]
    p, hit = project_pixels_to_ground(c_uv[:, 0], c_uv[:, 1], obs, ground_z_m=ground_z_m)
    area = stats[keep, cv2.CC_STAT_AREA] * gsd * gsd
    diam = 2.0 * np.sqrt(area / np.pi)
    sign = sign[keep]
    out = []
    for k in np.nonzero(hit)[0]:  # loop over found blocks (few)
        out.append(Block(centre_m=p[k], diameter_m=float(diam[k]), diameter_from_shadow_m=float("nan"),
                         diameter_from_width_m=float(diam[k]), height_m=float(0.5 * diam[k]),
                         n_pixels=int(stats[keep[k], cv2.CC_STAT_AREA]),
                         sensor="thermal_warm" if sign[k] > 0 else "thermal_cold"))
    return tuple(out)
