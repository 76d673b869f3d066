"""Is the sun above the terrain horizon?  Cast shadows of distant terrain on the hazard map.

The camera's hazard features (eq. 25 variance, Huertas-style shadow blocks)
need direct sunlight.  A site on a canyon floor under a low sun can lie in
the shadow of a wall hundreds of metres away: then the image shows only the
fill light on the albedo pattern, the variance says nothing about relief and
no block casts a shadow.  The camera must then say "not assessed" rather
than "smooth" (the Lidar carries the map alone).

The horizon comes from an elevation model the lander carries (the orbital
DEM of the prior map, scene frame, cell-centred like :class:`GridSpec`).
For each sample point the terrain is marched towards the sun's azimuth and
the horizon elevation is ``max_d atan((h(d) - h0) / d)``.  Marching starts
at ``min_distance_m``: below it the DEM error (``dem_sigma_m``) would
dominate the angle, and near relief (blocks, metre ridges) is the camera's
own job.  A point is *sunlit* when the sun's elevation exceeds the horizon
by more than the DEM error seen from where the horizon was found,
``atan(2 dem_sigma_m / d_horizon)``; it is *shadowed* when the sun is that
much below; in between it is *uncertain* (treated as not sunlit).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import _bilinear, sun_elevation_rad
from .maps import GridSpec


@dataclass(frozen=True)
class SunVisibility:
    """Terrain horizon towards the sun over a grid (angles in radians, from the horizontal)."""

    horizon_rad: np.ndarray           # (ny, nx) elevation of the terrain horizon at the sun's azimuth
    horizon_distance_m: np.ndarray    # (ny, nx) where that horizon lies (inf: none found, open sky)
    margin_rad: np.ndarray            # (ny, nx) DEM error seen from the horizon distance
    sun_elevation_rad: float

    @property
    def sunlit(self) -> np.ndarray:
        """Cells where the sun is above the horizon by more than the margin."""
        return (self.sun_elevation_rad > 0.0) & (self.sun_elevation_rad > self.horizon_rad + self.margin_rad)

    @property
    def shadowed(self) -> np.ndarray:
        """Cells where the sun is below the horizon by more than the margin."""
        return (self.sun_elevation_rad <= 0.0) | (self.sun_elevation_rad < self.horizon_rad - self.margin_rad)

    def summary(self) -> str:
        """One line for the run's event log."""
        lit = float(self.sunlit.mean())
        h = np.degrees(np.nanmedian(self.horizon_rad))
        return (f"sun {np.degrees(self.sun_elevation_rad):.1f} deg, terrain horizon towards it median {h:.1f} deg: "
                f"{100 * lit:.0f} % of the map sunlit")


def terrain_horizon_rad(xy_m: np.ndarray, dem_m: np.ndarray, dem_grid: GridSpec, azimuth_unit_xy,
                        *, min_distance_m: float, max_distance_m: float | None = None,
                        step_m: float | None = None, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Horizon elevation (rad) and its distance (m) seen from points ``xy_m`` (N, 2) along a horizontal direction.

    The DEM is sampled bilinearly every ``step_m`` (default: its spacing)
    from ``min_distance_m`` to ``max_distance_m`` (default: across the whole
    DEM); samples off the DEM or on missing (NaN) cells are ignored.  A
    point off the DEM gets NaN.  Vectorised over points x steps in chunks.
    """
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    dem = np.asarray(dem_m, dtype=float)
    if dem.shape != dem_grid.shape:
        raise ValueError(f"terrain_horizon_rad: dem shape {dem.shape} does not match its grid {dem_grid.shape}")
    s = np.asarray(azimuth_unit_xy, dtype=float).reshape(2)
    n = float(np.linalg.norm(s))
    if not (np.isfinite(n) and n > 0):
        raise ValueError(f"terrain_horizon_rad: azimuth_unit_xy must be a non-zero 2-vector, got {azimuth_unit_xy!r}")
    s = s / n
    if not (np.isfinite(min_distance_m) and min_distance_m > 0):
        raise ValueError(f"terrain_horizon_rad: min_distance_m must be > 0, got {min_distance_m!r}")
    x0, x1, y0, y1 = dem_grid.extent_m
    if max_distance_m is None:
        max_distance_m = float(np.hypot(x1 - x0, y1 - y0))
    step = float(step_m or dem_grid.cell_m)
    d = np.arange(float(min_distance_m), float(max_distance_m) + 0.5 * step, step)
    fin = np.isfinite(dem)
    filled = np.where(fin, dem, 0.0)
    # Cell-centre bounds: bilinear samples between the outer centres only.
    lo_x, hi_x = x0 + 0.5 * dem_grid.cell_m, x1 - 0.5 * dem_grid.cell_m
    lo_y, hi_y = y0 + 0.5 * dem_grid.cell_m, y1 - 0.5 * dem_grid.cell_m

    def on_dem(px, py):
        inside = (px >= lo_x) & (px <= hi_x) & (py >= lo_y) & (py <= hi_y)
        h = _bilinear(filled, dem_grid, px, py)
        ok = inside & (_bilinear(fin.astype(float), dem_grid, px, py) > 0.999)
        return np.where(ok, h, np.nan)

    h0_all = on_dem(xy[:, 0], xy[:, 1])
    horizon = np.full(len(xy), np.nan)
    dist = np.full(len(xy), np.inf)
    for a in range(0, len(xy), chunk):
        p = xy[a:a + chunk]
        h0 = h0_all[a:a + chunk]
        px = p[:, 0:1] + d[None, :] * s[0]
        py = p[:, 1:2] + d[None, :] * s[1]
        tan_el = (on_dem(px, py) - h0[:, None]) / d[None, :]
        any_fin = np.isfinite(tan_el).any(axis=1)
        k = np.argmax(np.where(np.isfinite(tan_el), tan_el, -np.inf), axis=1)
        best = tan_el[np.arange(len(p)), k]
        # No sample on the DEM: the horizon is the plane through the point (open sky ahead).
        horizon[a:a + chunk] = np.where(any_fin, np.arctan(np.where(any_fin, best, 0.0)), -np.pi / 2)
        dist[a:a + chunk] = np.where(any_fin, d[k], np.inf)
    horizon = np.where(np.isfinite(h0_all), horizon, np.nan)
    return horizon, dist


def sun_visibility(grid: GridSpec, dem_m: np.ndarray, dem_grid: GridSpec, sun_dir_scene, *,
                   dem_sigma_m: float = 0.0, min_distance_m: float | None = None,
                   max_distance_m: float | None = None) -> SunVisibility:
    """Where on ``grid`` the sun stands above the terrain horizon of the DEM.

    The horizon is computed at the DEM's resolution over the grid (plus one
    DEM cell all round) and resampled bilinearly onto the grid, so the cost
    does not depend on the hazard map's cell size.  ``min_distance_m``
    defaults to four DEM cells.  A sun below 0 deg gives no sunlit cell.
    Cells off the DEM get a NaN horizon and are neither sunlit nor shadowed.
    """
    if not (np.isfinite(dem_sigma_m) and dem_sigma_m >= 0):
        raise ValueError(f"sun_visibility: dem_sigma_m must be finite and >= 0, got {dem_sigma_m!r}")
    sun = np.asarray(sun_dir_scene, dtype=float).reshape(3)
    e = sun_elevation_rad(sun)
    h = float(np.hypot(sun[0], sun[1]))
    azimuth = sun[:2] / h if h > 1e-12 else np.array([1.0, 0.0])
    if min_distance_m is None:
        min_distance_m = 4.0 * dem_grid.cell_m
    x0, x1, y0, y1 = grid.extent_m
    c = dem_grid.cell_m
    xs = np.arange(x0 - c, x1 + 1.5 * c, c)
    ys = np.arange(y0 - c, y1 + 1.5 * c, c)
    X, Y = np.meshgrid(xs, ys)
    hor, dist = terrain_horizon_rad(np.column_stack([X.ravel(), Y.ravel()]), dem_m, dem_grid, azimuth,
                                    min_distance_m=min_distance_m, max_distance_m=max_distance_m)
    hor, dist = hor.reshape(X.shape), dist.reshape(X.shape)
    with np.errstate(divide="ignore"):
        margin = np.arctan(2.0 * dem_sigma_m / dist)
    # Resample onto the hazard grid: sample grid corner (xs[0], ys[0]) is a "cell centre" of
    # a grid whose origin is half a sample further out.
    coarse = GridSpec((xs[0] - 0.5 * c, ys[0] - 0.5 * c), c, X.shape)
    gx, gy = grid.cell_centres_m()
    GX, GY = np.meshgrid(gx, gy)
    fine_h = _bilinear(np.nan_to_num(hor, nan=np.pi / 2), coarse, GX, GY)
    off = _bilinear(np.isnan(hor).astype(float), coarse, GX, GY) > 0.0
    fine_h = np.where(off, np.nan, fine_h)
    fine_d = _bilinear(np.where(np.isfinite(dist), dist, 1e12), coarse, GX, GY)
    fine_m = _bilinear(margin, coarse, GX, GY)
    return SunVisibility(horizon_rad=fine_h, horizon_distance_m=np.where(fine_d >= 1e11, np.inf, fine_d),
                         margin_rad=fine_m, sun_elevation_rad=e)
