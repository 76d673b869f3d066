"""Nested multi-resolution terrain: the whole pipeline and the query object.

Pipeline (paper section 2.1.1, made multi-resolution), for levels coarse -> fine:

1. Base shape b(x, y): the parametric canyon, a DEM (bicubic) or flat, evaluated
   analytically on each level's own grid (so narrow floor ridges are sharp on the
   fine levels instead of aliased from the coarse one).
2. Coarsest level: ground = b + diamond-square detail over all octaves the base
   lacks (all of them for the canyon/flat, those finer than the DEM cells for a
   DEM), then thermal erosion.
3. Each finer level: ground = b + bicubic(parent ground - parent base) + the
   diamond-square octaves between the parent's spacing and its own, then
   erosion; the result is blended into the parent surface over a band of
   BLEND_CELLS parent cells at its border (weight smoothstep from 0 at the border
   to 1 inside), so that at the border it equals the parent's bilinear surface:
   no seam.
4. Ice blocks (random per the size-frequency law, and planted) are merged into
   every level that resolves them, with one base height per block, so a block is
   the same on all levels.
5. Layers (material, albedo, temperature) and ground truth (slope, roughness,
   hazard) on the finest level and the one above it; plume sources on the surface.

Random numbers: subsystem_rng(scene.seed, "terrain.fractal", level_index),
"terrain.canyon", "terrain.blocks", "terrain.albedo": each part draws from its own
stream, so changing the blocks never changes the fractal.
"""
from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy import ndimage

from scenes.schema import SceneError
from scenes.seeding import subsystem_rng

from . import blocks as _blocks
from .canyon import along_axis_m, canyon_features, canyon_height_grid, check_canyon, meander_phase
from .dem import effective_spacing_m, load_dem, sample_dem
from .erosion import thermal_erosion
from .fractal import diamond_square, ds_parameters
from .groundtruth import GroundTruth, ground_truth
from .layers import albedo_layer, material_layer, slope_tan, temperature_layer
from .mesh import grid_mesh

__all__ = ["TerrainLevel", "IceBlock", "NestedTerrain", "build_terrain", "terrain_digest", "BLEND_CELLS"]

BLEND_CELLS = 4   # width of the border blend, in parent cells


@dataclass(frozen=True)
class TerrainLevel:
    name: str
    spacing_m: float
    origin_m: tuple
    height_m: np.ndarray
    albedo: np.ndarray
    material: np.ndarray
    temperature_K: np.ndarray

    @property
    def n(self) -> int:
        return int(self.height_m.shape[0])

    @property
    def extent_m(self) -> float:
        return (self.n - 1) * self.spacing_m

    @property
    def x_m(self) -> np.ndarray:
        return self.origin_m[0] + np.arange(self.n) * self.spacing_m

    @property
    def y_m(self) -> np.ndarray:
        return self.origin_m[1] + np.arange(self.n) * self.spacing_m

    @property
    def bounds_m(self) -> tuple:
        x0, y0 = self.origin_m
        e = self.extent_m
        return (x0, x0 + e, y0, y0 + e)

    def contains(self, x_m, y_m) -> np.ndarray:
        x0, x1, y0, y1 = self.bounds_m
        x = np.asarray(x_m)
        y = np.asarray(y_m)
        return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)

    def _cell(self, x_m, y_m):
        fx = (np.asarray(x_m, dtype=np.float64) - self.origin_m[0]) / self.spacing_m
        fy = (np.asarray(y_m, dtype=np.float64) - self.origin_m[1]) / self.spacing_m
        ix = np.clip(np.floor(fx), 0, self.n - 2).astype(np.int64)
        iy = np.clip(np.floor(fy), 0, self.n - 2).astype(np.int64)
        return ix, iy, fx - ix, fy - iy

    def sample(self, array: np.ndarray, x_m, y_m, nearest: bool = False) -> np.ndarray:
        """Bilinear (or nearest) value of a level array at scene points (clamped to the level)."""
        if nearest:
            ix = np.clip(np.rint((np.asarray(x_m, dtype=np.float64) - self.origin_m[0]) / self.spacing_m), 0, self.n - 1).astype(np.int64)
            iy = np.clip(np.rint((np.asarray(y_m, dtype=np.float64) - self.origin_m[1]) / self.spacing_m), 0, self.n - 1).astype(np.int64)
            return array[iy, ix]
        ix, iy, tx, ty = self._cell(x_m, y_m)
        a = array.astype(np.float64, copy=False) if array.dtype != np.float64 else array
        z00 = a[iy, ix]
        z01 = a[iy, ix + 1]
        z10 = a[iy + 1, ix]
        z11 = a[iy + 1, ix + 1]
        return (z00 * (1 - tx) + z01 * tx) * (1 - ty) + (z10 * (1 - tx) + z11 * tx) * ty

    def gradient(self, x_m, y_m):
        """(dz/dx, dz/dy) of the bilinear height surface."""
        ix, iy, tx, ty = self._cell(x_m, y_m)
        h = self.height_m
        z00 = h[iy, ix].astype(np.float64)
        z01 = h[iy, ix + 1].astype(np.float64)
        z10 = h[iy + 1, ix].astype(np.float64)
        z11 = h[iy + 1, ix + 1].astype(np.float64)
        gx = ((z01 - z00) * (1 - ty) + (z11 - z10) * ty) / self.spacing_m
        gy = ((z10 - z00) * (1 - tx) + (z11 - z01) * tx) / self.spacing_m
        return gx, gy


@dataclass(frozen=True)
class IceBlock:
    position_m: tuple      # (x, y, z) centre of the base on the surface
    diameter_m: float
    height_m: float


@dataclass(frozen=True)
class NestedTerrain:
    levels: tuple
    blocks: tuple
    plume_sources_m: np.ndarray
    ground_truth: tuple
    seed: int
    scene_name: str = ""
    plume_names: tuple = ()
    timings_s: dict = field(default_factory=dict, compare=False)

    # -- queries -----------------------------------------------------------
    @property
    def bounds_m(self) -> tuple:
        return self.levels[0].bounds_m

    @cached_property
    def blocks_array(self) -> np.ndarray:
        """(N, 5) float64: x, y, z_base, diameter, height (built once; do not modify)."""
        if not self.blocks:
            return np.zeros((0, 5))
        return np.array([(*b.position_m, b.diameter_m, b.height_m) for b in self.blocks], dtype=np.float64)

    def level_index(self, x_m, y_m) -> np.ndarray:
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        idx = np.full(np.broadcast(x, y).shape, -1, dtype=np.int64)
        for i, lev in enumerate(self.levels):
            idx[lev.contains(x, y)] = i
        return idx

    def _per_level(self, x_m, y_m, fn, width: int | None = None, dtype=np.float64, fill=np.nan):
        x, y = np.broadcast_arrays(np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64))
        idx = self.level_index(x, y)
        shape = x.shape if width is None else x.shape + (width,)
        out = np.full(shape, fill, dtype=dtype)
        for i, lev in enumerate(self.levels):
            sel = idx == i
            if np.any(sel):
                out[sel] = fn(lev, x[sel], y[sel])
        return out

    def height_m(self, x_m, y_m) -> np.ndarray:
        """Height (scene z) at (x, y): the finest level holding the point, bilinear; NaN outside."""
        return self._per_level(x_m, y_m, lambda L, x, y: L.sample(L.height_m, x, y))

    def normal(self, x_m, y_m) -> np.ndarray:
        """(..., 3) unit upward normals of the bilinear surface; NaN outside."""
        def fn(L, x, y):
            gx, gy = L.gradient(x, y)
            nrm = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
            return nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)
        return self._per_level(x_m, y_m, fn, width=3)

    def layer_at(self, name: str, x_m, y_m) -> np.ndarray:
        """Sample "albedo", "temperature_K" (bilinear) or "material" (nearest) like height_m."""
        if name == "material":
            return self._per_level(x_m, y_m, lambda L, x, y: L.sample(L.material, x, y, nearest=True),
                                   dtype=np.int16, fill=-1)
        if name not in ("albedo", "temperature_K", "height_m"):
            raise ValueError(f"layer_at: unknown layer {name!r} (albedo, temperature_K, material, height_m)")
        return self._per_level(x_m, y_m, lambda L, x, y: L.sample(getattr(L, name), x, y))

    def level_mesh(self, i: int, hole: bool = True, stride: int = 1):
        """(vertices (V, 3) float32, triangles (T, 3) int32) of level i; see mesh.grid_mesh."""
        L = self.levels[i]
        hole_bounds = self.levels[i + 1].bounds_m if hole and i + 1 < len(self.levels) else None
        skirt = 0.5 * self.levels[i - 1].spacing_m if i > 0 else 0.0
        return grid_mesh(L.height_m, L.origin_m, L.spacing_m, stride=stride, hole_bounds=hole_bounds, skirt_m=skirt)

    def ground_truth_for(self, level_name: str) -> GroundTruth:
        for g in self.ground_truth:
            if g.level_name == level_name:
                return g
        raise KeyError(level_name)


# ---------------------------------------------------------------------------
# Building


@dataclass(frozen=True)
class _Geom:
    name: str
    spacing_m: float
    origin_m: tuple
    n: int

    @property
    def x_m(self):
        return self.origin_m[0] + np.arange(self.n) * self.spacing_m

    @property
    def y_m(self):
        return self.origin_m[1] + np.arange(self.n) * self.spacing_m

    @property
    def bounds_m(self):
        e = (self.n - 1) * self.spacing_m
        return (self.origin_m[0], self.origin_m[0] + e, self.origin_m[1], self.origin_m[1] + e)


def _geometries(scene) -> list[_Geom]:
    out = []
    for lev in scene.terrain.levels:
        n = int(round(lev.extent_m / lev.spacing_m)) + 1
        cx, cy = scene.level_centre_m(lev)
        out.append(_Geom(lev.name, float(lev.spacing_m), (cx - lev.extent_m / 2, cy - lev.extent_m / 2), n))
    return out


class _Base:
    """The base shape, evaluable on any grid."""

    def __init__(self, scene, geoms):
        T = scene.terrain
        self.kind = T.base
        self.native_spacing_m = 0.0
        src = scene.source_path or "<scene>"
        if self.kind == "canyon":
            check_canyon(T.canyon, src)
            self.canyon = T.canyon
            half = (geoms[-2] if len(geoms) > 1 else geoms[-1])
            half_range = (half.n - 1) * half.spacing_m / 2
            centre = float(along_axis_m(T.canyon, *scene.target.position_m))
            self.features = canyon_features(T.canyon, subsystem_rng(scene.seed, "terrain.canyon"), centre, half_range,
                                            meander_phase(scene.seed))
        elif self.kind == "dem":
            self.dem = load_dem(T.dem.path, T.dem.spacing_m, scene.source_dir)
            self.dem_cfg = T.dem
            g0 = geoms[0]
            self.centre_m = (g0.origin_m[0] + (g0.n - 1) * g0.spacing_m / 2, g0.origin_m[1] + (g0.n - 1) * g0.spacing_m / 2)
            self.native_spacing_m = effective_spacing_m(self.dem, T.dem.extent_m)

    def on_grid(self, g: _Geom) -> np.ndarray:
        X = g.x_m[None, :]
        Y = g.y_m[:, None]
        if self.kind == "canyon":
            return canyon_height_grid(self.canyon, self.features, g.x_m, g.y_m, g.spacing_m)
        elif self.kind == "dem":
            z = sample_dem(self.dem, X, Y, self.centre_m, self.dem_cfg.relief_m, self.dem_cfg.extent_m)
        else:
            z = np.zeros((g.n, g.n))
        return np.ascontiguousarray(np.broadcast_to(z, (g.n, g.n)), dtype=np.float32)


def _parent_window(parent: _Geom, child: _Geom, margin: int):
    ratio = int(round(parent.spacing_m / child.spacing_m))
    ox = int(round((child.origin_m[0] - parent.origin_m[0]) / parent.spacing_m))
    oy = int(round((child.origin_m[1] - parent.origin_m[1]) / parent.spacing_m))
    m = (child.n - 1) // ratio
    mg = min(margin, ox, oy, parent.n - 1 - (ox + m), parent.n - 1 - (oy + m))
    return ratio, ox, oy, m, max(mg, 0)


def _upsample(parent_arr: np.ndarray, parent: _Geom, child: _Geom, order: int) -> np.ndarray:
    """Interpolate a parent array onto the child grid (order 3: cubic spline, 1: bilinear)."""
    ratio, ox, oy, m, mg = _parent_window(parent, child, 4)
    win = parent_arr[oy - mg:oy + m + mg + 1, ox - mg:ox + m + mg + 1].astype(np.float32)
    out_n = (win.shape[0] - 1) * ratio + 1
    up = ndimage.zoom(win, out_n / win.shape[0], order=order, mode="mirror", grid_mode=False, prefilter=True)
    if up.shape[0] != out_n:
        raise RuntimeError(f"upsample produced {up.shape}, expected {out_n}")
    s = mg * ratio
    return np.ascontiguousarray(up[s:s + child.n, s:s + child.n])


def _border_weight(g: _Geom, band_m: float) -> np.ndarray:
    """Smoothstep from 0 at the level border to 1 at band_m inside (separable, outer product)."""
    k = np.arange(g.n) * g.spacing_m
    d = np.minimum(k, k[-1] - k)
    t = np.clip(d / band_m, 0.0, 1.0)
    w1 = (t * t * (3 - 2 * t)).astype(np.float32)
    return np.minimum(w1[None, :], w1[:, None])


def _pow2_floor(x: float) -> int:
    return 1 << max(0, int(math.floor(math.log2(max(x, 1.0)) + 1e-9)))


def _select_blocks(scene, geoms: list[_Geom], pop: np.ndarray, planted: np.ndarray):
    """Decide which blocks survive and on which levels they are drawn.

    Returns (blocks (N, 4) x, y, D, H; draw (N, L) bool; finest containing level (N,))."""
    allb = np.concatenate([pop, planted]) if len(planted) else pop
    is_planted = np.concatenate([np.zeros(len(pop), bool), np.ones(len(planted), bool)])
    N, L = len(allb), len(geoms)
    if N == 0:
        return np.zeros((0, 4)), np.zeros((0, L), bool), np.zeros(0, np.int64)
    x, y, D = allb[:, 0], allb[:, 1], allb[:, 2]
    R = 0.5 * D
    inside = np.zeros((N, L), bool)
    straddle = np.zeros(N, bool)
    straddle_level = np.full(N, -1)
    for i, g in enumerate(geoms):
        x0, x1, y0, y1 = g.bounds_m
        if i == 0:
            inside[:, 0] = (x - R >= x0) & (x + R <= x1) & (y - R >= y0) & (y + R <= y1)
            continue
        mgn = R + 2.0 * geoms[i - 1].spacing_m
        fully_in = (x - mgn >= x0) & (x + mgn <= x1) & (y - mgn >= y0) & (y + mgn <= y1)
        fully_out = (x + mgn < x0) | (x - mgn > x1) | (y + mgn < y0) | (y - mgn > y1)
        inside[:, i] = fully_in
        s = ~fully_in & ~fully_out
        straddle_level[s & (straddle_level < 0)] = i
        straddle |= s
    bad = np.flatnonzero(straddle & is_planted)
    if len(bad):
        j = int(bad[0]) - len(pop)
        lev = geoms[int(straddle_level[bad[0]])].name
        raise SceneError(f"{scene.source_path}: key 'terrain.blocks.planted[{j}]': the block (with a margin of two "
                         f"coarse cells) must not straddle the border of level {lev!r}, got position "
                         f"{tuple(planted[j, :2])} diameter {planted[j, 2]}")
    spacing = np.array([g.spacing_m for g in geoms])
    resolved = D[:, None] >= _blocks.RESOLVE_CELLS * spacing[None, :]
    finest = np.where(inside.any(axis=1), L - 1 - np.argmax(inside[:, ::-1], axis=1), -1)
    draw = inside & resolved
    # planted blocks show on their finest level even when not resolved there
    pl = np.flatnonzero(is_planted & (finest >= 0))
    draw[pl, finest[pl]] = True
    keep = ~straddle & draw.any(axis=1)
    if np.any(is_planted & (finest < 0)):
        j = int(np.flatnonzero(is_planted & (finest < 0))[0]) - len(pop)
        raise SceneError(f"{scene.source_path}: key 'terrain.blocks.planted[{j}]': the block must lie inside "
                         f"the coarsest level, got position {tuple(planted[j, :2])}")
    return allb[keep], draw[keep], finest[keep]


def build_terrain(scene, progress: bool = False) -> NestedTerrain:
    """Build the nested terrain of a scene (deterministic in scene and seed)."""
    T = scene.terrain
    geoms = _geometries(scene)
    timings: dict[str, float] = {}
    bar = None
    if progress:
        from tqdm import tqdm
        steps = len(geoms) * (3 + T.erosion_iterations) + 1 + min(2, len(geoms))
        bar = tqdm(total=steps, desc="terrain", unit="step", leave=False, file=None, dynamic_ncols=True)

    def tick(k=1, label=None):
        if bar is not None:
            if label:
                bar.set_postfix_str(label, refresh=False)
            bar.update(k)

    t_all = time.perf_counter()
    t0 = time.perf_counter()
    base = _Base(scene, geoms)
    timings["base_setup"] = time.perf_counter() - t0
    # diamond-square's own exponent and amplitude that give the scene's fBm law
    H, sigma = ds_parameters(T.hurst, T.fractal_sigma_m, T.fractal_reference_length_m, geoms[0].spacing_m)
    talus = math.radians(T.erosion_talus_deg)
    grounds: list[np.ndarray] = []
    bases: list[np.ndarray] = []
    for i, g in enumerate(geoms):
        t0 = time.perf_counter()
        b = base.on_grid(g)
        rng = subsystem_rng(scene.seed, "terrain.fractal", i)
        if i == 0:
            stride = g.n - 1
            if base.kind == "dem":
                stride = min(g.n - 1, _pow2_floor(base.native_spacing_m / g.spacing_m))
            detail = diamond_square(g.n, g.spacing_m, rng, H, sigma, T.fractal_reference_length_m,
                                    seed_stride=stride, min_step_m=T.detail_spacing_m)
            z = b + detail
        else:
            p = geoms[i - 1]
            ratio = int(round(p.spacing_m / g.spacing_m))
            residual = _upsample(grounds[i - 1] - bases[i - 1], p, g, order=3)
            detail = diamond_square(g.n, g.spacing_m, rng, H, sigma, T.fractal_reference_length_m,
                                    seed_stride=ratio, min_step_m=T.detail_spacing_m)
            z = b + residual
            z += detail
        del detail
        tick(1, f"{g.name}: fractal")
        z = thermal_erosion(z, T.erosion_iterations, g.spacing_m, talus, T.erosion_rate,
                            progress=(lambda k: tick(1)) if bar is not None else None)
        if i > 0:
            p = geoms[i - 1]
            ref = _upsample(grounds[i - 1], p, g, order=1)
            w = _border_weight(g, BLEND_CELLS * p.spacing_m)
            z -= ref
            z *= w
            z += ref
            del ref, w
        grounds.append(z.astype(np.float32, copy=False))
        bases.append(b)
        tick(1, f"{g.name}: blend")
        timings[f"ground_{g.name}"] = time.perf_counter() - t0
    bases.clear()

    # -- blocks ------------------------------------------------------------
    t0 = time.perf_counter()
    B = T.blocks
    pop = _blocks.sample_block_population(B, scene.target.position_m, subsystem_rng(scene.seed, "terrain.blocks"))
    planted = np.array([(*pb.position_m, pb.diameter_m, B.height_ratio * pb.diameter_m) for pb in B.planted],
                       dtype=np.float64).reshape(-1, 4)
    sel, draw, finest = _select_blocks(scene, geoms, pop, planted)
    zb = np.zeros(len(sel))
    for i, g in enumerate(geoms):
        m = finest == i
        if np.any(m):
            tmp = TerrainLevel(g.name, g.spacing_m, g.origin_m, grounds[i], grounds[i], grounds[i], grounds[i])
            zb[m] = tmp.sample(grounds[i], sel[m, 0], sel[m, 1])
    blocks5 = np.column_stack([sel[:, 0], sel[:, 1], zb, sel[:, 2], sel[:, 3]]) if len(sel) else np.zeros((0, 5))
    timings["blocks_select"] = time.perf_counter() - t0
    tick(1, "blocks")

    # -- layers ------------------------------------------------------------
    key = int(subsystem_rng(scene.seed, "terrain.albedo").integers(0, 2**63 - 1))
    temperature_key = int(subsystem_rng(scene.seed, "terrain.temperature").integers(0, 2**63 - 1))
    levels = []
    for i, g in enumerate(geoms):
        t0 = time.perf_counter()
        h, mask = _blocks.draw_blocks(grounds[i], g.origin_m, g.spacing_m, blocks5[draw[:, i]])
        grounds[i] = None
        sl = slope_tan(h, g.spacing_m)
        mat = material_layer(sl, mask, T.materials.ice_slope_deg)
        del sl, mask
        alb = albedo_layer(mat, g.x_m, g.y_m, g.spacing_m, T.materials, key)
        temp = temperature_layer(scene, g.x_m, g.y_m, height_m=h, spacing_m=g.spacing_m, albedo=alb,
                                 noise_key=temperature_key)
        levels.append(TerrainLevel(g.name, g.spacing_m, tuple(float(v) for v in g.origin_m), h, alb, mat, temp))
        timings[f"layers_{g.name}"] = time.perf_counter() - t0
        tick(1, f"{g.name}: layers")

    blocks_t = tuple(IceBlock((float(b[0]), float(b[1]), float(b[2])), float(b[3]), float(b[4])) for b in blocks5)
    tmp = NestedTerrain(tuple(levels), blocks_t, np.zeros((0, 3)), (), int(scene.seed))
    if scene.plumes:
        pxy = np.array([p.position_m for p in scene.plumes], dtype=np.float64)
        pz = tmp.height_m(pxy[:, 0], pxy[:, 1])
        plumes = np.column_stack([pxy, pz])
    else:
        plumes = np.zeros((0, 3))

    # -- ground truth --------------------------------------------------------
    t0 = time.perf_counter()
    gts = []
    for L in levels[-2:] if len(levels) > 1 else levels:
        gts.append(ground_truth(L.name, L.height_m, L.spacing_m, scene.lander))
        tick(1, f"{L.name}: ground truth")
    timings["ground_truth"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_all
    if bar is not None:
        bar.close()
    return NestedTerrain(tuple(levels), blocks_t, plumes, tuple(gts), int(scene.seed), scene.scene.name,
                         tuple(p.name for p in scene.plumes), timings)


def terrain_digest(t: NestedTerrain) -> str:
    """sha256 (hex) over every array and number of the terrain (determinism checks)."""
    h = hashlib.sha256()

    def put(label: str, a) -> None:
        a = np.ascontiguousarray(a)
        h.update(f"{label}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())

    h.update(f"seed={t.seed}".encode())
    for L in t.levels:
        h.update(f"level={L.name}|{L.spacing_m!r}|{L.origin_m!r}".encode())
        put("height", L.height_m)
        put("albedo", L.albedo)
        put("material", L.material)
        put("temperature", L.temperature_K)
    put("blocks", t.blocks_array)
    put("plumes", np.asarray(t.plume_sources_m, dtype=np.float64))
    for g in t.ground_truth:
        h.update(f"gt={g.level_name}".encode())
        put("slope", g.slope_rad)
        put("roughness", g.roughness_m)
        put("hazard", g.hazard_mask)
    return h.hexdigest()
