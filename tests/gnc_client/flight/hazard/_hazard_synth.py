"""Synthetic scenes for the hazard tests: planes, outliers, and a shaded block field.

The block renderer is independent of the detector: analytic hemispheres on
a flat plane, Lambertian shading from analytic normals, and cast shadows by
an analytic ray-sphere test from every sample towards the sun, 2x2
supersampled.
"""
from __future__ import annotations

import numpy as np

from gnc_client.flight.hazard.camera import ImageObservation


def nadir_camera(n_px: int, gsd_m: float, altitude_m: float, centre_xy=(0.0, 0.0)) -> ImageObservation:
    """A camera looking straight down (OpenCV frame: x right = scene +x, y down = scene -y)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [centre_xy[0], centre_xy[1], altitude_m]
    f = altitude_m / gsd_m
    c = (n_px - 1) / 2.0
    return ImageObservation(image=np.zeros((n_px, n_px)), fx=f, fy=f, cx=c, cy=c, T_scene_sensor=T)


def hemisphere_heights(x, y, blocks):
    h = np.zeros(np.broadcast(x, y).shape)
    for bx, by, r in blocks:  # few blocks: loop over blocks, arrays over samples
        d2 = (x - bx) ** 2 + (y - by) ** 2
        h = np.maximum(h, np.sqrt(np.maximum(r * r - d2, 0.0)))
    return h


def render_blocks(blocks, sun_az_deg: float, sun_el_deg: float, *, n_px=256, gsd_m=0.1,
                  altitude_m=100.0, albedo=0.8, ambient=0.01, dark_patches=(), noise=0.0, rng=None):
    """Image of hemispheres (x, y, radius) on the plane z = 0, seen by a nadir camera."""
    cam = nadir_camera(n_px, gsd_m, altitude_m)
    az, el = np.radians(sun_az_deg), np.radians(sun_el_deg)
    sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    ss = 2
    sub = (np.arange(n_px * ss) + 0.5) / ss - 0.5
    u, v = np.meshgrid(sub, sub)
    x = (u - cam.cx) * gsd_m
    y = -(v - cam.cy) * gsd_m
    h = hemisphere_heights(x, y, blocks)
    nx = np.zeros_like(h)
    ny = np.zeros_like(h)
    nz = np.ones_like(h)
    for bx, by, r in blocks:
        on = (h > 0) & (((x - bx) ** 2 + (y - by) ** 2) < r * r) & (np.abs(h - np.sqrt(np.maximum(r * r - (x - bx) ** 2 - (y - by) ** 2, 0))) < 1e-12)
        nx = np.where(on, (x - bx) / r, nx)
        ny = np.where(on, (y - by) / r, ny)
        nz = np.where(on, h / r, nz)
    lam = np.maximum(nx * sun[0] + ny * sun[1] + nz * sun[2], 0.0)
    # Cast shadows: a sample is dark when its ray towards the sun meets a
    # sphere (analytic ray-sphere test, blocks sit on z = 0, the ray rises so
    # only the upper halves matter).  Samples on a dome skip their own sphere:
    # self-shadowing is already lam = max(n . s, 0).
    lit = np.ones_like(h, dtype=bool)
    P = np.stack([x, y, h], axis=-1)
    for bx, by, r in blocks:
        oc = P - np.array([bx, by, 0.0])
        b = oc @ sun
        c = (oc * oc).sum(-1) - r * r
        disc = b * b - c
        t_far = -b + np.sqrt(np.maximum(disc, 0.0))
        own = c < 1e-9  # on or inside this sphere
        lit &= ~((disc > 0) & (t_far > 1e-9) & ~own)
    img = albedo * lam * lit + ambient
    for px, py, pr in dark_patches:  # albedo patches: dark, but flat (no lit face)
        img = np.where((x - px) ** 2 + (y - py) ** 2 < pr * pr, 0.2 * img, img)
    img = img.reshape(n_px, ss, n_px, ss).mean(axis=(1, 3))
    if noise > 0:
        img = img + rng.normal(0.0, noise, img.shape)
    return ImageObservation(image=img, fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, T_scene_sensor=cam.T_scene_sensor), sun
