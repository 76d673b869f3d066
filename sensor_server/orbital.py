"""Orbital reconnaissance products: the prior map a lander carries (ortho-image + stereo DEM).

Before separation the orbiter maps the landing region; the lander flies with
those products on board and localises against them (map-relative navigation,
like the Mars 2020 Lander Vision System with its 6 m and 12 m maps). The
protocol serves them with the `prior_map` op on the camera socket
(protocol/SPEC.md 5.13), so navigation never needs the truth socket.

    orbital_products(terrain, scene, centre_m, extent_m, spacing_m, sun_az_deg, sun_el_deg, request_id)
        -> {"origin_m", "spacing_m", "width", "height", "image", "dem_m", "dem_sigma_m",
            "sun_direction_scene", + extras}
    prior_map_model(scene, terrain) -> dict         limits and model constants, for the camera hello

Grid. A square of N x N cells, N = floor(extent_m / spacing_m + 0.5) (1..4096),
centred on centre_m: origin_m = centre_m - N spacing_m / 2; row i, column j is
centred at origin_m + ((j + .5) s, (i + .5) s), rows from south to north. The
whole square must lie on the map (the coarsest terrain level), else
pose_invalid; spacing_m must be at least a quarter of the coarsest level's
spacing (the finest a reconnaissance orbiter is taken to resolve [P]; 1 m for
both shipped scenes), else bad_field.

Area averaging. Each cell is sampled on a k x k grid of sub-points, k =
ceil(spacing / finest level spacing under the square), at most 8 and at most
what keeps k^2 N^2 <= 2^22. The image is the mean *radiance* of the
sub-points (radiance mixing, as an orbiter pixel integrates it; shading the
mean slope would be brighter on rough ground), the DEM their mean height.

Image: radiance in W m^-2 sr^-1 seen from straight above (an orbiter at
~200 km looks down on a few km), from sensor_server.render.radiometry's
reflected_radiance, the same numpy truth the camera's shader implements
(lunar-Lambert w = 0.5, ice lobe on material 1, hemispherical fill light),
with the scene's solar irradiance and fill fraction but the *requested* sun
(orbital imaging happens at another time of day than the landing). Normals
come from central differences of the sub-point heights. Cast shadows: the
sun is hidden from a point p when some terrain point q up-sun on the same
vertical plane rises above the ray, z_q > z_p + d tan(el). On a grid aligned
with the sun's azimuth (u toward the sun, v across) that is
max_{u_q > u_p} (z_q - u_q tan el) > z_p - u_p tan el: a reverse cumulative
maximum along u, which marches every ray to the map edge at once in O(N)
(numpy, no per-pixel loop). The grid reaches (z_max - z_min) / tan(el)
up-sun of the square (nothing farther can cast a shadow into it) and stops
at the map edge (no terrain beyond). Shadow lookups take the node just
down-sun of the point (so every node counted is strictly up-sun) and
interpolate linearly across v. Noise: white Gaussian, sigma =
IMAGE_NOISE_FRACTION * E_sun / pi (SNR 500 on a white flat surface under an
overhead sun [P]), not clipped (a calibrated product).

DEM: the area-averaged heights plus a stationary Gaussian random error of
standard deviation dem_sigma_m = DEM_SIGMA_PER_SPACING * spacing_m (1 m at
4 m posts [P]: stereo height precision of a fraction of the post spacing),
spatially correlated by a Gaussian kernel of DEM_ERROR_KERNEL_CELLS cells:
covariance sigma^2 exp(-r^2 / (4 rho^2)), r in cells, so errors decorrelate
over ~2 rho = 4 cells (the stereo matching window [P]). The kernel is
normalised by its L2 norm, so the expected variance is exactly sigma^2.

Noise comes from scenes.seeding.subsystem_rng(scene.seed, "prior_map",
request_id), DEM error first, then image noise: identical requests give
bit-identical products (SPEC.md 9).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.errors import BAD_FIELD, POSE_INVALID, RequestError
from protocol.messages import PRIOR_MAP_MAX_CELLS
from scenes import dem_error
from scenes.frames import sun_direction_scene
from scenes.seeding import subsystem_rng

from .render.radiometry import LUNAR_LAMBERT_WEIGHT, reflected_radiance

__all__ = [
    "MAX_CELLS",
    "MIN_SPACING_FRACTION",
    "MAX_SUPERSAMPLE",
    "DEM_SIGMA_PER_SPACING",
    "DEM_ERROR_KERNEL_CELLS",
    "IMAGE_NOISE_FRACTION",
    "PriorMapPlan",
    "plan_prior_map",
    "orbital_products",
    "prior_map_model",
    "correlated_error",
    "shadow_mask",
]

MAX_CELLS = PRIOR_MAP_MAX_CELLS  # 4096 cells per side (SPEC.md 8)
MIN_SPACING_FRACTION = 0.25      # [P] spacing_m >= coarsest level spacing / 4
MAX_SUPERSAMPLE = 8              # sub-points per cell side
SUBSAMPLE_BUDGET = 2**22         # k^2 N^2 at most
SHADOW_BUDGET = 2**24            # nodes of the sun-aligned grid; coarsened by 2 until it fits
DEM_SIGMA_PER_SPACING = 0.25     # [P] stereo DEM height sigma / post spacing (1 m at 4 m)
DEM_ERROR_KERNEL_CELLS = 2.0     # [P] sigma of the Gaussian kernel correlating the DEM error, cells
IMAGE_NOISE_FRACTION = 0.002     # [P] image noise sigma / (E_sun / pi)
MATERIAL_ICE = 1                 # terrain contract: 0 snow, 1 ice, 2 ice block
_CHUNK_SUBSAMPLES = 2**20        # sub-points shaded per chunk (bounds the memory)
_SHADOW_EPS_M = 1e-3             # a point exactly on its own shadow surface is lit
_OP = "prior_map"


def _bad(field: str, rule: str, value: Any) -> RequestError:
    return RequestError(BAD_FIELD, f"{_OP}.{field}: {rule}, got {value!r}")


# ---------------------------------------------------------------- terrain sampling
def _level_fields(level):
    n = int(level.height_m.shape[0])
    return float(level.origin_m[0]), float(level.origin_m[1]), float(level.spacing_m), n


def _sample_terrain(terrain, x: np.ndarray, y: np.ndarray, *, layers: bool = True):
    """Heights (and albedo, ice fraction) at scene points: finest level holding each point, bilinear.

    The same rule and formula as NestedTerrain.height_m (layers: albedo bilinear,
    material nearest); works on anything with the contract's levels. NaN outside.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    idx = np.full(x.shape, -1, np.int8)
    for i, lev in enumerate(terrain.levels):
        x0, y0, s, n = _level_fields(lev)
        e = (n - 1) * s
        idx[(x >= x0) & (x <= x0 + e) & (y >= y0) & (y <= y0 + e)] = i
    z = np.full(x.shape, np.nan)
    albedo = np.full(x.shape, np.nan) if layers else None
    ice = np.zeros(x.shape) if layers else None
    for i, lev in enumerate(terrain.levels):
        sel = idx == i
        if not sel.any():
            continue
        x0, y0, s, n = _level_fields(lev)
        fx = (x[sel] - x0) / s
        fy = (y[sel] - y0) / s
        ix = np.clip(np.floor(fx), 0, n - 2).astype(np.int64)
        iy = np.clip(np.floor(fy), 0, n - 2).astype(np.int64)
        tx, ty = fx - ix, fy - iy

        def bilinear(a):
            a = a.astype(np.float64, copy=False)
            return ((a[iy, ix] * (1 - tx) + a[iy, ix + 1] * tx) * (1 - ty)
                    + (a[iy + 1, ix] * (1 - tx) + a[iy + 1, ix + 1] * tx) * ty)

        z[sel] = bilinear(lev.height_m)
        if layers:
            albedo[sel] = bilinear(lev.albedo)
            jx = np.clip(np.rint(fx), 0, n - 1).astype(np.int64)
            jy = np.clip(np.rint(fy), 0, n - 1).astype(np.int64)
            ice[sel] = lev.material[jy, jx] == MATERIAL_ICE
    return z, albedo, ice


def _sample_grid(terrain, xs: np.ndarray, ys: np.ndarray):
    """_sample_terrain on the regular grid xs (columns) x ys (rows), separably.

    Each level covers a rectangle of grid rows and columns; coarse levels are
    written first and finer ones over them (the finest level holding a point
    wins, as in NestedTerrain.height_m). Bilinear = linear in y on whole level
    rows, then linear in x: the same numbers as the pointwise formula, without
    four random gathers per point.
    """
    xs = np.asarray(xs, np.float64)
    ys = np.asarray(ys, np.float64)
    shape = (ys.size, xs.size)
    z = np.full(shape, np.nan)
    albedo = np.full(shape, np.nan)
    ice = np.zeros(shape)
    for lev in terrain.levels:
        x0, y0, s, n = _level_fields(lev)
        e = (n - 1) * s
        cj = np.flatnonzero((xs >= x0) & (xs <= x0 + e))
        ri = np.flatnonzero((ys >= y0) & (ys <= y0 + e))
        if cj.size == 0 or ri.size == 0:
            continue
        fx = (xs[cj] - x0) / s
        fy = (ys[ri] - y0) / s
        ix = np.clip(np.floor(fx), 0, n - 2).astype(np.int64)
        iy = np.clip(np.floor(fy), 0, n - 2).astype(np.int64)
        tx, ty = (fx - ix)[None, :], (fy - iy)[:, None]
        # The window of level columns the grid touches, so the y pass stays small.
        c0, c1 = int(ix.min()), int(ix.max()) + 2
        jx = ix - c0
        block = (slice(ri[0], ri[-1] + 1), slice(cj[0], cj[-1] + 1))

        def bilinear(a):
            a = a[:, c0:c1]
            col = a[iy].astype(np.float64) * (1 - ty) + a[iy + 1].astype(np.float64) * ty
            return col[:, jx] * (1 - tx) + col[:, jx + 1] * tx

        z[block] = bilinear(lev.height_m)
        albedo[block] = bilinear(lev.albedo)
        mx = np.clip(np.rint(fx), 0, n - 1).astype(np.int64)
        my = np.clip(np.rint(fy), 0, n - 1).astype(np.int64)
        ice[block] = lev.material[my][:, mx] == MATERIAL_ICE
    return z, albedo, ice


def _height_range(terrain) -> tuple[float, float]:
    lo = min(float(np.nanmin(lev.height_m)) for lev in terrain.levels)
    hi = max(float(np.nanmax(lev.height_m)) for lev in terrain.levels)
    return lo, hi


# ---------------------------------------------------------------- the grid
@dataclass(frozen=True)
class PriorMapPlan:
    """The validated grid of one request: N x N cells of spacing_m from origin_m, k x k sub-points each."""

    origin_m: tuple[float, float]
    spacing_m: float
    cells: int
    supersample: int

    @property
    def sub_spacing_m(self) -> float:
        return self.spacing_m / self.supersample

    @property
    def bounds_m(self) -> tuple[float, float, float, float]:
        x0, y0 = self.origin_m
        e = self.cells * self.spacing_m
        return (x0, x0 + e, y0, y0 + e)

    def cell_centres_m(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D x (columns) and y (rows, south to north) of the cell centres."""
        c = (np.arange(self.cells) + 0.5) * self.spacing_m
        return self.origin_m[0] + c, self.origin_m[1] + c


def min_spacing_m(terrain) -> float:
    return MIN_SPACING_FRACTION * float(terrain.levels[0].spacing_m)


def _finite(field: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(float(v)):
        raise _bad(field, "must be a finite number", v)
    return float(v)


def plan_prior_map(terrain, centre_m, extent_m: float, spacing_m: float) -> PriorMapPlan:
    """Validate a request's geometry against the terrain (bad_field / pose_invalid) and size its grid."""
    c = np.asarray(centre_m, dtype=np.float64).reshape(-1)
    if c.shape != (2,) or not np.isfinite(c).all():
        raise _bad("centre_m", "must be 2 finite numbers [x, y]", centre_m)
    extent_m = _finite("extent_m", extent_m)
    spacing_m = _finite("spacing_m", spacing_m)
    if not extent_m > 0:
        raise _bad("extent_m", "must be > 0", extent_m)
    smin = min_spacing_m(terrain)
    if not spacing_m >= smin:
        raise _bad("spacing_m", f"must be >= {smin:g} m (a quarter of the coarsest level spacing, "
                   "the finest an orbiter resolves)", spacing_m)
    n = math.floor(extent_m / spacing_m + 0.5)
    if not 1 <= n <= MAX_CELLS:
        raise _bad("extent_m", f"extent_m / spacing_m must round to 1..{MAX_CELLS} cells "
                   f"(spacing_m {spacing_m:g}: {n} cells)", extent_m)
    half = 0.5 * n * spacing_m
    x0, y0 = float(c[0] - half), float(c[1] - half)
    bx0, bx1, by0, by1 = (float(b) for b in terrain.bounds_m)
    if x0 < bx0 or y0 < by0 or x0 + 2 * half > bx1 or y0 + 2 * half > by1:
        raise RequestError(POSE_INVALID, f"{_OP}: the square [{x0:g}, {x0 + 2 * half:g}] x [{y0:g}, {y0 + 2 * half:g}] m "
                           f"(centre_m {tuple(float(v) for v in c)}, {n} cells of {spacing_m:g} m) leaves the map "
                           f"[{bx0:g}, {bx1:g}] x [{by0:g}, {by1:g}] m")
    native = min(float(lev.spacing_m) for lev in terrain.levels
                 if _overlaps(lev, (x0, x0 + 2 * half, y0, y0 + 2 * half)))
    k = max(1, min(MAX_SUPERSAMPLE, math.ceil(spacing_m / native - 1e-9),
                   math.isqrt(SUBSAMPLE_BUDGET // (n * n)) if n * n <= SUBSAMPLE_BUDGET else 1))
    return PriorMapPlan((x0, y0), spacing_m, n, k)


def _overlaps(level, box) -> bool:
    x0, y0, s, n = _level_fields(level)
    e = (n - 1) * s
    return x0 < box[1] and box[0] < x0 + e and y0 < box[3] and box[2] < y0 + e


# ---------------------------------------------------------------- cast shadows
@dataclass(frozen=True)
class _ShadowField:
    """Shadow-surface height S on a sun-aligned grid: the sun is hidden from p when z_p < S(p).

    S at node (i, j) = max over nodes up-sun on line j of z_q - (u_q - u_i) tan(el).
    """

    centre_m: np.ndarray   # (2,) grid origin of the (u, v) coordinates
    to_sun_h: np.ndarray   # (2,) horizontal unit vector toward the sun (u axis)
    across: np.ndarray     # (2,) v axis
    u0: float
    v0: float
    step_m: float
    tan_el: float
    S: np.ndarray          # float32 (nu, nv)

    def lit(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        dx, dy = x - self.centre_m[0], y - self.centre_m[1]
        u = dx * self.to_sun_h[0] + dy * self.to_sun_h[1]
        v = dx * self.across[0] + dy * self.across[1]
        nu, nv = self.S.shape
        fi = (u - self.u0) / self.step_m
        i = np.clip(np.floor(fi), 0, nu - 1).astype(np.int64)
        fj = np.clip((v - self.v0) / self.step_m, 0, nv - 1)
        j = np.clip(np.floor(fj), 0, nv - 2).astype(np.int64)
        t = fj - j
        with np.errstate(invalid="ignore"):  # -inf * 0 where no terrain lies up-sun
            s0, s1 = self.S[i, j].astype(np.float64), self.S[i, j + 1].astype(np.float64)
            S = np.where(t <= 0, s0, np.where(t >= 1, s1, (1 - t) * s0 + t * s1))
        S = S + (u - (self.u0 + i * self.step_m)) * self.tan_el
        return z + _SHADOW_EPS_M >= S


def _shadow_field(terrain, box, to_sun: np.ndarray, step_m: float, z_range: tuple[float, float]) -> _ShadowField:
    x0, x1, y0, y1 = box
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    h = np.array(to_sun[:2], float)
    h /= np.linalg.norm(h)
    p = np.array([h[1], -h[0]])
    corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]]) - c
    u, v = corners @ h, corners @ p
    tan_el = to_sun[2] / math.hypot(to_sun[0], to_sun[1])
    bx0, bx1, by0, by1 = (float(b) for b in terrain.bounds_m)
    diag = math.hypot(bx1 - bx0, by1 - by0)
    reach = min((z_range[1] - z_range[0]) / tan_el, diag)
    u0, u1 = u.min() - 2 * step_m, u.max() + reach + 2 * step_m
    v0, v1 = v.min() - 2 * step_m, v.max() + 2 * step_m
    while True:
        nu = int(math.ceil((u1 - u0) / step_m)) + 1
        nv = int(math.ceil((v1 - v0) / step_m)) + 1
        if nu * nv <= SHADOW_BUDGET:
            break
        step_m *= 2.0
    uu = u0 + np.arange(nu) * step_m
    S = np.empty((nu, nv), np.float32)
    cols = max(1, _CHUNK_SUBSAMPLES // nu)
    for j0 in range(0, nv, cols):   # independent sun lines, in blocks (bounds the memory)
        vv = v0 + np.arange(j0, min(nv, j0 + cols)) * step_m
        X = c[0] + uu[:, None] * h[0] + vv[None, :] * p[0]
        Y = c[1] + uu[:, None] * h[1] + vv[None, :] * p[1]
        z, _, _ = _sample_terrain(terrain, X, Y, layers=False)
        w = np.where(np.isnan(z), -np.inf, z - uu[:, None] * tan_el)
        run = np.maximum.accumulate(w[::-1], axis=0)[::-1]        # max over u_q >= u_i
        m = np.full_like(w, -np.inf)
        m[:-1] = run[1:]                                         # strictly up-sun
        with np.errstate(invalid="ignore"):
            S[:, j0:j0 + vv.size] = m + uu[:, None] * tan_el
    return _ShadowField(c, h, p, float(u0), float(v0), float(step_m), float(tan_el), S)


def shadow_mask(terrain, x_m, y_m, sun_az_deg: float, sun_el_deg: float, step_m: float) -> np.ndarray:
    """True where the terrain hides the sun from the surface point above (x, y) (cast or self shadow).

    The sweep of orbital_products on its own, for tools and tests; step_m is the
    sun-aligned grid spacing.
    """
    x = np.asarray(x_m, np.float64)
    y = np.asarray(y_m, np.float64)
    s = sun_direction_scene(sun_az_deg, sun_el_deg)
    z, _, _ = _sample_terrain(terrain, x, y, layers=False)
    if s[2] <= 0:
        return np.ones(x.shape, bool)
    if math.hypot(s[0], s[1]) < 1e-9:
        return np.zeros(x.shape, bool)
    box = (float(x.min()), float(x.max()), float(y.min()), float(y.max()))
    field = _shadow_field(terrain, box, s, float(step_m), _height_range(terrain))
    return ~field.lit(x, y, z)


# ---------------------------------------------------------------- DEM error
def correlated_error(rng: np.random.Generator, shape: tuple[int, int], sigma: float,
                     kernel_cells: float = DEM_ERROR_KERNEL_CELLS) -> np.ndarray:
    """The DEM's height error (:func:`scenes.dem_error.correlated_error`) with this product's kernel."""
    return dem_error.correlated_error(rng, shape, sigma, kernel_cells)


# ---------------------------------------------------------------- the products
def orbital_products(terrain, scene, centre_m, extent_m: float, spacing_m: float, sun_az_deg: float,
                     sun_el_deg: float, request_id: int, *, noise: bool = True) -> dict[str, Any]:
    """The ortho-image and stereo DEM of one prior_map request (module text).

    terrain: the nested terrain (or a synthetic stand-in with the same levels);
    scene: for the solar irradiance, fill light fraction and seed. Returns
    origin_m (x_min, y_min), spacing_m, width, height, image (H, W) float32
    radiance W m^-2 sr^-1, dem_m (H, W) float32, dem_sigma_m, sun_direction_scene
    and the extras image_unit, image_noise_W_per_m2_sr, dem_error_correlation_m,
    supersample. noise=False leaves both errors out (dem_sigma_m 0; for tests).
    Raises RequestError: bad_field for bad numbers, pose_invalid off the map.
    """
    az = _finite("sun_azimuth_deg", sun_az_deg)
    el = _finite("sun_elevation_deg", sun_el_deg)
    if not -90.0 <= el <= 90.0:
        raise _bad("sun_elevation_deg", "must be in [-90, 90]", sun_el_deg)
    plan = plan_prior_map(terrain, centre_m, extent_m, spacing_m)
    n, k, h = plan.cells, plan.supersample, plan.sub_spacing_m
    ill = scene.illumination
    E = float(ill.solar_irradiance_W_per_m2)
    fill = float(ill.fill_light_fraction)
    to_sun = sun_direction_scene(az, el)
    sun_up = to_sun[2] > 0
    to_viewer = np.array([0.0, 0.0, 1.0])
    bx0, bx1, by0, by1 = (float(b) for b in terrain.bounds_m)

    shadows = None
    if sun_up and math.hypot(to_sun[0], to_sun[1]) > 1e-9:
        shadows = _shadow_field(terrain, plan.bounds_m, to_sun, h, _height_range(terrain))

    image = np.empty((n, n), np.float32)
    dem = np.empty((n, n), np.float32)
    m = n * k
    xs = plan.origin_m[0] + (np.arange(-1, m + 1) + 0.5) * h       # one sub-point of padding for the gradients
    xs = np.clip(xs, bx0, bx1)
    rows = max(1, _CHUNK_SUBSAMPLES // (m * k))                     # output rows per chunk
    for r0 in range(0, n, rows):
        r1 = min(n, r0 + rows)
        ys = plan.origin_m[1] + (np.arange(r0 * k - 1, r1 * k + 1) + 0.5) * h
        ys = np.clip(ys, by0, by1)
        z, albedo, ice = _sample_grid(terrain, xs, ys)
        X, Y = np.meshgrid(xs, ys)
        gx = (z[1:-1, 2:] - z[1:-1, :-2]) / (2 * h)
        gy = (z[2:, 1:-1] - z[:-2, 1:-1]) / (2 * h)
        inv = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)
        nrm = np.stack([-gx * inv, -gy * inv, inv], axis=-1)
        zi, Xi, Yi = z[1:-1, 1:-1], X[1:-1, 1:-1], Y[1:-1, 1:-1]
        if not sun_up:
            lit = 0.0
        elif shadows is None:
            lit = 1.0                                                   # sun at the zenith: no cast shadows
        else:
            lit = shadows.lit(Xi, Yi, zi).astype(np.float64)
        L = reflected_radiance(E, albedo[1:-1, 1:-1], nrm, to_sun, to_viewer,
                               ice_fraction=ice[1:-1, 1:-1], fill_fraction=fill, lit=lit)
        rr = r1 - r0
        image[r0:r1] = L.reshape(rr, k, n, k).mean(axis=(1, 3))
        dem[r0:r1] = zi.reshape(rr, k, n, k).mean(axis=(1, 3))

    dem_sigma = DEM_SIGMA_PER_SPACING * plan.spacing_m if noise else 0.0
    img_sigma = IMAGE_NOISE_FRACTION * E / math.pi if noise else 0.0
    if noise:
        rng = subsystem_rng(int(scene.seed), _OP, int(request_id))
        dem = (dem + correlated_error(rng, (n, n), dem_sigma)).astype(np.float32)
        image = (image + img_sigma * rng.standard_normal((n, n))).astype(np.float32)
    return {
        "origin_m": plan.origin_m,
        "spacing_m": plan.spacing_m,
        "width": n,
        "height": n,
        "image": image,
        "dem_m": dem,
        "dem_sigma_m": float(dem_sigma),
        "sun_direction_scene": tuple(float(v) for v in to_sun),
        "image_unit": "W m-2 sr-1",
        "image_noise_W_per_m2_sr": float(img_sigma),
        "dem_error_correlation_m": float(2.0 * DEM_ERROR_KERNEL_CELLS * plan.spacing_m),
        "supersample": k,
    }


def prior_map_model(scene, terrain) -> dict[str, Any]:
    """What the camera hello model says about prior_map: limits and the model's constants."""
    ill = scene.illumination
    return {
        "max_cells": MAX_CELLS,
        "min_spacing_m": min_spacing_m(terrain),
        "map_bounds_m": [float(b) for b in np.asarray(terrain.bounds_m)[[0, 2, 1, 3]]],  # x_min, y_min, x_max, y_max
        "image_unit": "W m-2 sr-1",
        "image_view": "nadir (orthographic, from orbit)",
        "reflectance_model": f"lunar-Lambert w={LUNAR_LAMBERT_WEIGHT}, ice lobe, fill light (as the camera)",
        "solar_irradiance_W_per_m2": float(ill.solar_irradiance_W_per_m2),
        "fill_light_fraction": float(ill.fill_light_fraction),
        "image_noise_W_per_m2_sr": IMAGE_NOISE_FRACTION * float(ill.solar_irradiance_W_per_m2) / math.pi,
        "dem_sigma_per_spacing": DEM_SIGMA_PER_SPACING,
        "dem_error_correlation_cells": 2.0 * DEM_ERROR_KERNEL_CELLS,
    }
