"""Sun shading baked per terrain vertex: cast shadows, face normals and sub-metre detail (numpy).

The sun moves less than a degree during a landing, so whatever depends only on
the ground and the sun is computed once per terrain level at start-up instead
of in a shadow pass and per-fragment noise every frame:

* Cast shadows (:func:`sun_visibility`): the height of the sun's shadow
  surface above every vertex, ``S(p) = max over points q toward the sun of
  h(q) - |q - p|_h tan(elevation)``, found with one reverse running maximum per
  line along the sun's azimuth (:func:`numpy.maximum.accumulate`). With
  ``u = p . d`` (d the horizontal unit vector toward the sun) and
  ``g(q) = h(q) - u(q) tan(el)``, ``S(p) = max_{u(q) > u(p)} g(q) + u(p) tan(el)``.
  Each level samples the terrain (finest level at every point) on a grid
  rotated to the sun azimuth, at its own spacing, over its square and a strip
  toward the sun; casters beyond that strip come from the next coarser level's
  running maximum, looked up at the strip's far edge. A vertex is lit by the
  margin h - S, ramped over half a cell's drop of the shadow surface so that a
  shadow edge is anti-aliased over one cell instead of stepping.
* Normals from central differences of the level grid.
* Detail: world-anchored 2-D value noise (albedo and bump slope per octave,
  octaves rotated against each other), kept down to wavelengths of two grid
  cells and faded out at one (the grid cannot carry finer detail; sampled at the
  vertices it is fixed to the ground, so it cannot flicker).

:func:`camera_layers` returns the (n, n, 8) float32 layers the camera's vertex
shader (shaders/camera.vert) shades from: height, albedo (with the detail), ice
fraction, lit * cos(incidence) and cos(incidence) of the detailed normal, and the
geometric normal; terrain_gpu box-averages them per stride like every layer.
"""
from __future__ import annotations

import math

import numpy as np
from .raycast import HeightSampler

#: Fraction of a level's extent sampled at the level's own spacing toward the sun beyond its
#: square; casters farther away come from the coarser level (their shadow edges then carry
#: that level's height error times 1 / tan(elevation)).
STRIP_FRACTION = 0.5
#: Sun-visibility ramp: the margin h - S over which a vertex goes from shadowed to lit, in
#: units of the shadow surface's drop over one cell (spacing * tan(elevation)).
RAMP_CELLS = 1.0
_ROWS_PER_CHUNK = 256


def _sun_frame(to_sun):
    s = np.asarray(to_sun, float)
    s = s / np.linalg.norm(s)
    h = math.hypot(s[0], s[1])
    if h < 1e-9:                       # sun at the zenith: no cast shadows
        return None
    d = np.array([s[0], s[1]]) / h
    e = np.array([-d[1], d[0]])
    return d, e, s[2] / h              # toward the sun (horizontal), across, tan(elevation)


class _RunningMax:
    """C(u, v) = max over samples with u' >= u on line v of g = h - u tan(el), on a rotated grid."""

    def __init__(self, u0, v0, du, C, beyond):
        self.u0, self.v0, self.du, self.C, self.beyond = u0, v0, du, C, beyond

    def at(self, u, v):
        """C at (u, v): the nearest line, linear along it; the coarser level's C beyond the grid.

        The nearest line, not an interpolation across lines: a line that grazes a wall beside
        the vertex must not lend it the wall's shadow (the lateral error is half a cell).
        """
        nv, nu = self.C.shape
        fu = (np.asarray(u, float) - self.u0) / self.du
        jv = np.clip(np.rint((np.asarray(v, float) - self.v0) / self.du), 0, nv - 1).astype(np.int64)
        k = np.clip(np.floor(fu), 0, nu - 2).astype(np.int64)
        t = np.clip(fu - k, 0.0, 1.0)
        a, b = self.C[jv, k], self.C[jv, k + 1]
        with np.errstate(invalid="ignore"):
            # Past the last sample toward the sun (b = -inf), the nearer of the two.
            out = np.where(np.isfinite(b), a + (b - a) * t, np.where(t < 0.5, a, -np.inf))
        out = np.where(fu > nu - 1, -np.inf, out)
        if self.beyond is not None:
            out = np.maximum(out, self.beyond(np.maximum(u, self.u0 + (nu - 1) * self.du), v))
        return out


def sun_shadow_height(levels, to_sun, strip_fraction: float = STRIP_FRACTION) -> list[np.ndarray]:
    """Per level, (n, n) float32: the height of the sun's shadow surface above each vertex (-inf: none)."""
    frame = _sun_frame(to_sun)
    out = []
    if frame is None:
        return [np.full(np.asarray(lev.height_m).shape, -np.inf, np.float32) for lev in levels]
    d, e, tan_el = frame
    heights = HeightSampler(levels)
    parent = None
    for i, lev in enumerate(levels):
        h = np.asarray(lev.height_m, np.float32)
        n = h.shape[0]
        sp = float(lev.spacing_m)
        ox, oy = float(lev.origin_m[0]), float(lev.origin_m[1])
        ext = (n - 1) * sp
        corners = np.array([[ox, oy], [ox + ext, oy], [ox, oy + ext], [ox + ext, oy + ext]])
        cu, cv = corners @ d, corners @ e
        strip = np.inf if i == 0 else strip_fraction * ext
        u_hi = cu.max() + min(strip, 4.0 * ext)
        if i == 0:
            u_hi = cu.max()
        u0, v0 = cu.min() - sp, cv.min() - sp
        nu = int(math.ceil((u_hi - u0) / sp)) + 2
        nv = int(math.ceil((cv.max() + sp - v0) / sp)) + 1
        uu = u0 + sp * np.arange(nu)
        C = np.empty((nv, nu), np.float32)
        for a in range(0, nv, _ROWS_PER_CHUNK):
            vv = v0 + sp * np.arange(a, min(a + _ROWS_PER_CHUNK, nv))
            U, V = np.meshgrid(uu, vv)
            x = U * d[0] + V * e[0]
            y = U * d[1] + V * e[1]
            g = heights(x, y) - U * tan_el
            g = np.where(np.isfinite(g), g, -np.inf)
            C[a:a + len(vv)] = np.maximum.accumulate(g[:, ::-1], axis=1)[:, ::-1]
        rm = _RunningMax(u0, v0, sp, C, parent.at if parent is not None else None)
        # Vertex grid in the rotated frame; casters strictly toward the sun: C one cell up-sun.
        X, Y = np.meshgrid(ox + sp * np.arange(n), oy + sp * np.arange(n))
        U, V = X * d[0] + Y * d[1], X * e[0] + Y * e[1]
        S = rm.at(U + sp, V) + U * tan_el
        out.append(S.astype(np.float32))
        parent = rm
    return out


def sun_visibility(levels, to_sun, ramp_cells: float = RAMP_CELLS) -> list[np.ndarray]:
    """Per level, (n, n) float32 in [0, 1]: 1 where the sun's ray from the vertex is clear."""
    frame = _sun_frame(to_sun)
    S = sun_shadow_height(levels, to_sun)
    out = []
    for lev, s in zip(levels, S):
        h = np.asarray(lev.height_m, np.float32)
        if frame is None:
            out.append(np.ones_like(h))
            continue
        ramp = max(ramp_cells * float(lev.spacing_m) * frame[2], 1e-6)
        out.append(np.clip(0.5 + (h - s) / ramp, 0.0, 1.0).astype(np.float32))
    return out


def grid_normals(level) -> np.ndarray:
    """(n, n, 3) float32 unit normals from central differences (one-sided at the border)."""
    h = np.asarray(level.height_m, np.float64)
    sp = float(level.spacing_m)
    gy, gx = np.gradient(h, sp)
    n = np.stack([-gx, -gy, np.ones_like(h)], -1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def _hash01(ix, iy, seed: int, octave: int) -> np.ndarray:
    """Deterministic lattice values in [-1, 1] from integer coordinates (a 32-bit integer mix)."""
    m = np.uint64(0xFFFFFFFF)
    h = (np.uint64(seed & 0xFFFFFFFF) * np.uint64(0x9E3779B9) + np.uint64(octave) * np.uint64(0x632BE5AB)) & m
    h = h ^ ((ix.astype(np.int64).astype(np.uint64) * np.uint64(0x85EBCA6B)) & m)
    h = ((h ^ (h >> np.uint64(15))) * np.uint64(0x2C1B3C6D)) & m
    h = h ^ ((iy.astype(np.int64).astype(np.uint64) * np.uint64(0xC2B2AE35)) & m)
    h = ((h ^ (h >> np.uint64(12))) * np.uint64(0x297A2D39)) & m
    h = ((h ^ (h >> np.uint64(15))) * np.uint64(0x165667B1)) & m
    h = h ^ (h >> np.uint64(16))
    return ((h >> np.uint64(8)).astype(np.float64) * (2.0 / 16777215.0) - 1.0)


def value_noise_2d(x, y, seed: int, octave: int):
    """2-D value noise (quintic fade) and its gradient at (x, y) in lattice units: (v, dv/dx, dv/dy)."""
    fx, fy = np.floor(x), np.floor(y)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    tx, ty = x - fx, y - fy
    ux = tx * tx * tx * (tx * (tx * 6 - 15) + 10)
    uy = ty * ty * ty * (ty * (ty * 6 - 15) + 10)
    dux = 30 * tx * tx * (tx * (tx - 2) + 1)
    duy = 30 * ty * ty * (ty * (ty - 2) + 1)
    # Lattice values on the (small) box of lattice points the samples touch, then gathered.
    x0, y0 = ix.min(), iy.min()
    gx, gy = np.meshgrid(np.arange(x0, ix.max() + 2), np.arange(y0, iy.max() + 2))
    L = _hash01(gx, gy, seed, octave)
    jx, jy = ix - x0, iy - y0
    a, b = L[jy, jx], L[jy, jx + 1]
    c, dd = L[jy + 1, jx], L[jy + 1, jx + 1]
    k1, k2, k4 = b - a, c - a, a - b - c + dd
    v = a + k1 * ux + k2 * uy + k4 * ux * uy
    return v, dux * (k1 + k4 * uy), duy * (k2 + k4 * ux)


def detail_fields(level, shading) -> tuple[np.ndarray, np.ndarray]:
    """(albedo noise an (n, n), bump slope (n, n, 2)) of the octaves the level's grid carries."""
    h = np.asarray(level.height_m)
    n = h.shape[0]
    sp = float(level.spacing_m)
    an = np.zeros((n, n))
    grad = np.zeros((n, n, 2))
    if not shading.detail:
        return an, grad
    X, Y = np.meshgrid(float(level.origin_m[0]) + sp * np.arange(n), float(level.origin_m[1]) + sp * np.arange(n))
    lam = float(shading.detail_wavelength_m)
    for k in range(int(shading.detail_octaves)):
        fade = min(max(lam / sp - 1.0, 0.0), 1.0)           # full at 2 cells per wavelength, none at 1
        if fade <= 0.0:
            break
        a = 0.6435 * (k + 1)                                 # each octave turned by ~37 deg (3-4-5 angle)
        ca, sa = math.cos(a), math.sin(a)
        xr, yr = (ca * X - sa * Y) / lam, (sa * X + ca * Y) / lam
        v, dx, dy = value_noise_2d(xr, yr, int(shading.seed), k)
        # Slope in world x, y: the rotation's transpose applied to the lattice gradient.
        grad[..., 0] += fade * shading.detail_slope * (ca * dx + sa * dy)
        grad[..., 1] += fade * shading.detail_slope * (-sa * dx + ca * dy)
        an += fade * v
        lam *= 0.5
    return an, grad


def camera_layers(level, shading, visibility: np.ndarray | None) -> np.ndarray:
    """(n, n, 8) float32: height_m, albedo, ice fraction, lit * mu0, mu0 (both of the detailed
    normal), geometric normal x, y, z (terrain_gpu.pack_layers' order)."""
    h = np.asarray(level.height_m, np.float32)
    ice = (np.asarray(level.material) == 1).astype(np.float32)
    n_geo = grid_normals(level)
    an, grad = detail_fields(level, shading)
    albedo = np.asarray(level.albedo, np.float64) * np.maximum(1.0 + shading.detail_albedo * an, 0.0)
    g = grad * (1.0 - 0.6 * ice)[..., None]
    nd = n_geo.astype(np.float64).copy()
    nd[..., 0] -= g[..., 0]
    nd[..., 1] -= g[..., 1]
    nd /= np.linalg.norm(nd, axis=-1, keepdims=True)
    s = np.asarray(shading.to_sun, float)
    mu0 = np.maximum(nd @ s, 0.0)
    lit = np.ones_like(h) if visibility is None else visibility
    # Self-shadowed facets (geometric normal away from the sun) get no sun, whatever the bump.
    mu0 = np.where(n_geo @ s > 0.0, mu0, 0.0)
    return np.stack([h, albedo.astype(np.float32), ice, (lit * mu0).astype(np.float32), mu0.astype(np.float32),
                     n_geo[..., 0], n_geo[..., 1], n_geo[..., 2]], -1).astype(np.float32)
