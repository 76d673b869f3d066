"""The nested terrain on the GPU, with per-tile level of detail.

Layout
------
Each level becomes one RGBA32UI texture atlas of packed vertex layers
(:func:`pack_layers`): height_m, shadow-caster height_m, albedo, ice fraction (material == 1)
and an auxiliary channel (temperature_K for the optical camera, emitted band
radiance for the thermal camera), read with a single texelFetch per vertex
(llvmpipe shades vertices on one thread, so vertex work is what LOD saves);
there are no vertex buffers. The atlas holds the full-resolution grid and, beside
it, one prefiltered grid per stride s = 2, 4, ...: the layers box-averaged
over s x s vertices centred on every s-th vertex, so that a coarse tile shows
the mean albedo, ice fraction and *radiance* of what it covers instead of
point samples that alias (a hot fissure narrower than s cells would flicker
in and out of a thermal image otherwise). A vertex is named by its index in
the level's (n x n) vertex grid, ``iy * n + ix``, and the vertex shader
(shaders/terrain.vert) fetches its layers from the grid of its stride. The
packed normal (numpy, neighbours at +-1 in that grid) is kept in the texel, but
the fragment shaders shade with face normals from screen derivatives, which
saves three interpolants per triangle. The level is cut into square
tiles of ``tile_cells`` cells. For every stride s = 1, 2, 4, ... tile_cells
one *index pattern* is precomputed: the triangles of a tile at stride s, as
offsets from the tile's first vertex, plus a skirt (a vertical curtain
hanging from the tile border, which hides the T-junction cracks between tiles
of different strides). A frame draws a level with one glMultiDrawElementsIndirect
call: one command per visible tile, whose firstIndex picks the stride pattern
and whose baseVertex is the tile's first vertex (in OpenGL, gl_VertexID
includes baseVertex, so the shader sees the global vertex index).

Index bits: [0, 27) vertex index in the level grid (n^2 < 2^27 for n <= 8193),
[27, 30) log2(stride), bit 30 set for skirt vertices (lowered by
``skirt_drop_per_stride * stride * spacing_m``).

Nesting: the region covered by the next finer level is cut out of a coarser
level: tiles wholly inside it are never drawn, and fragments inside it are
discarded (uniform ``u_hole``). The hole is the finer level's square shrunk by
one coarse cell, so the two levels overlap by a cell and no crack can open at
the seam even where their heights differ slightly.

Level of detail: for each tile, the stride is the largest power of two with
stride * spacing_m <= lod_pixels * d / fx, d the distance from the eye to the
tile's bounding box, so that a triangle spans about lod_pixels output pixels.
Tiles outside the view frustum (or the shadow map's light box) are culled.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import moderngl
import numpy as np

INDEX_BITS = 27
STRIDE_SHIFT = 27
SKIRT_BIT = 30
DEFAULT_TILE_CELLS = 64
SKIRT_DROP_PER_STRIDE = 2.0   # skirts hang 2 * stride * spacing below the border: beyond any crack
NO_HOLE = (1.0, -1.0, 1.0, -1.0)  # empty rectangle (xmin > xmax): nothing discarded


def tile_index_pattern(tile_cells: int, stride: int, n: int) -> np.ndarray:
    """uint32 triangle list of one tile at one stride, as offsets from the tile's first vertex.

    Triangles wind counter-clockwise seen from above (x east, y north, z up).
    """
    k = tile_cells // stride
    if k < 1 or tile_cells % stride:
        raise ValueError(f"stride {stride} must divide tile_cells {tile_cells}")
    flags = int(round(math.log2(stride))) << STRIDE_SHIFT
    lx, ly = np.meshgrid(np.arange(k), np.arange(k))
    lx, ly = lx.ravel(), ly.ravel()

    def vid(x, y):
        return x * stride + y * stride * n

    a, b, c, d = vid(lx, ly), vid(lx + 1, ly), vid(lx, ly + 1), vid(lx + 1, ly + 1)
    tris = [np.stack([a, b, d], -1), np.stack([a, d, c], -1)]
    # Skirts: walk the border counter-clockwise; each segment p->q gets a quad down to p', q'.
    r = np.arange(k)
    border = [
        (vid(r, 0), vid(r + 1, 0)),            # south edge, west -> east
        (vid(k, r), vid(k, r + 1)),            # east edge, south -> north
        (vid(r + 1, k), vid(r, k)),            # north edge, east -> west
        (vid(0, r + 1), vid(0, r)),            # west edge, north -> south
    ]
    skirt = 1 << SKIRT_BIT
    for p, q in border:
        tris.append(np.stack([p, q | skirt, q], -1))
        tris.append(np.stack([p, p | skirt, q | skirt], -1))
    out = np.concatenate(tris).astype(np.int64) | flags
    return out.astype(np.uint32).ravel()


@dataclass(frozen=True)
class LevelTiles:
    """Tile bookkeeping of one level (numpy only, no GL)."""

    n: int
    spacing_m: float
    origin_m: tuple[float, float]
    tile_cells: int
    aabb_m: np.ndarray          # (N, 6) xmin, xmax, ymin, ymax, zmin, zmax (without skirts)
    base_vertex: np.ndarray     # (N,) int64 first vertex of each tile
    drawable: np.ndarray        # (N,) bool: False for tiles inside the finer level's hole
    hole_m: tuple[float, float, float, float]
    pattern_first: np.ndarray   # (S,) first index of each stride's pattern in the level's index buffer
    pattern_count: np.ndarray   # (S,) index count of each stride's pattern
    tris_per_stride: np.ndarray  # (S,) triangles of one tile at each stride

    @property
    def max_stride_log2(self) -> int:
        return len(self.pattern_first) - 1


def _choose_tile_cells(n: int, tile_cells: int) -> int:
    # At most tile_cells, and small levels still get ~16 tiles a side for culling.
    cells = n - 1
    t = min(tile_cells, max(16, cells // 16), cells)
    while cells % t:
        t //= 2
    return max(t, 1)


def build_level_tiles(level, hole_m, tile_cells: int = DEFAULT_TILE_CELLS) -> tuple[LevelTiles, np.ndarray]:
    """LevelTiles plus the concatenated index buffer (uint32) of one level."""
    h = np.asarray(level.height_m, dtype=np.float32)
    n = h.shape[0]
    if h.shape != (n, n) or n < 3:
        raise ValueError(f"terrain level {level.name!r}: height_m must be square (n, n) with n >= 3, got {h.shape}")
    if n * n >= (1 << INDEX_BITS):
        raise ValueError(f"terrain level {level.name!r}: {n}x{n} vertices exceed the renderer's 2^27 limit")
    T = _choose_tile_cells(n, tile_cells)
    m = (n - 1) // T
    sp = float(level.spacing_m)
    ox, oy = float(level.origin_m[0]), float(level.origin_m[1])
    # Per-tile height range over the tile's (T+1)^2 vertices (tiles share their border rows).
    def block_reduce(a, red):
        cols = red(red(a[:, :-1].reshape(n, m, T), axis=-1), a[:, T::T])          # (n, m)
        return red(red(cols[:-1].reshape(m, T, m), axis=1), cols[T::T])            # (m, m)

    zmax = block_reduce(h, lambda x, y=None, axis=None: np.max(x, axis=axis) if y is None else np.maximum(x, y))
    zmin = block_reduce(h, lambda x, y=None, axis=None: np.min(x, axis=axis) if y is None else np.minimum(x, y))
    ty, tx = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    x0 = ox + tx * T * sp
    y0 = oy + ty * T * sp
    aabb = np.stack([x0, x0 + T * sp, y0, y0 + T * sp, zmin, zmax], -1).reshape(-1, 6).astype(np.float64)
    base = (ty * T * n + tx * T).ravel().astype(np.int64)
    hx0, hx1, hy0, hy1 = hole_m
    inside = (aabb[:, 0] >= hx0) & (aabb[:, 1] <= hx1) & (aabb[:, 2] >= hy0) & (aabb[:, 3] <= hy1)
    patterns, firsts, counts, tris = [], [], [], []
    first = 0
    s = 1
    while s <= T:
        p = tile_index_pattern(T, s, n)
        patterns.append(p)
        firsts.append(first)
        counts.append(p.size)
        tris.append(p.size // 3)
        first += p.size
        s *= 2
    tiles = LevelTiles(n=n, spacing_m=sp, origin_m=(ox, oy), tile_cells=T, aabb_m=aabb, base_vertex=base,
                       drawable=~inside, hole_m=tuple(float(v) for v in hole_m),
                       pattern_first=np.array(firsts, np.int64), pattern_count=np.array(counts, np.int64),
                       tris_per_stride=np.array(tris, np.int64))
    return tiles, np.concatenate(patterns)


def level_holes(levels) -> list[tuple[float, float, float, float]]:
    """For each level, the finer level's square shrunk by one cell of this level (NO_HOLE for the finest)."""
    out = []
    for i, lev in enumerate(levels):
        if i + 1 == len(levels):
            out.append(NO_HOLE)
            continue
        fine = levels[i + 1]
        fx0 = float(fine.origin_m[0])
        fy0 = float(fine.origin_m[1])
        ext = (np.asarray(fine.height_m).shape[0] - 1) * float(fine.spacing_m)
        d = float(lev.spacing_m)
        out.append((fx0 + d, fx0 + ext - d, fy0 + d, fy0 + ext - d))
    return out


# ---------------------------------------------------------------------------
# Culling and level of detail (pure numpy)


def frustum_planes(M_clip_world: np.ndarray) -> np.ndarray:
    """(6, 4) inward planes a x + b y + c z + d >= 0 of a clip-from-world matrix (Gribb & Hartmann)."""
    M = np.asarray(M_clip_world, dtype=float)
    planes = np.stack([M[3] + M[0], M[3] - M[0], M[3] + M[1], M[3] - M[1], M[3] + M[2], M[3] - M[2]])
    return planes / np.linalg.norm(planes[:, :3], axis=1, keepdims=True)


def aabb_in_planes(aabb: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """True for boxes not wholly outside any plane (conservative frustum test)."""
    a = planes[:, 0][None, :]
    b = planes[:, 1][None, :]
    c = planes[:, 2][None, :]
    px = np.where(a > 0, aabb[:, 1:2], aabb[:, 0:1])
    py = np.where(b > 0, aabb[:, 3:4], aabb[:, 2:3])
    pz = np.where(c > 0, aabb[:, 5:6], aabb[:, 4:5])
    return np.all(a * px + b * py + c * pz + planes[:, 3][None, :] >= 0, axis=1)


def aabb_distance_m(aabb: np.ndarray, eye_m: np.ndarray) -> np.ndarray:
    e = np.asarray(eye_m, dtype=float)
    lo = aabb[:, [0, 2, 4]]
    hi = aabb[:, [1, 3, 5]]
    d = np.maximum(np.maximum(lo - e, 0.0), e - hi)
    return np.linalg.norm(d, axis=1)


def lod_stride_log2(distance_m: np.ndarray, spacing_m: float, rad_per_px: float, lod_pixels: float,
                    max_log2: int) -> np.ndarray:
    """log2 of the largest stride with stride * spacing <= lod_pixels * distance * rad_per_px."""
    target = lod_pixels * np.maximum(distance_m, 1e-6) * rad_per_px / spacing_m
    s = np.floor(np.log2(np.maximum(target, 1.0)))
    return np.clip(s, 0, max_log2).astype(np.int64)


@dataclass(frozen=True)
class TileSelection:
    """Per level: selected tile ids and their log2 strides."""

    tiles: tuple[np.ndarray, ...]
    stride_log2: tuple[np.ndarray, ...]

    def triangles(self, levels: list[LevelTiles]) -> int:
        return int(sum(lt.tris_per_stride[s].sum() for lt, s in zip(levels, self.stride_log2)))


def select_tiles(levels: list[LevelTiles], planes: np.ndarray, eye_m: np.ndarray, rad_per_px: float,
                 lod_pixels: float) -> TileSelection:
    tiles, strides = [], []
    for lt in levels:
        ids = np.nonzero(lt.drawable)[0]
        box = lt.aabb_m[ids]
        sl = lod_stride_log2(aabb_distance_m(box, eye_m), lt.spacing_m, rad_per_px, lod_pixels, lt.max_stride_log2)
        # Cull with the box grown by the skirt the chosen stride hangs below the tile.
        box = box.copy()
        box[:, 4] -= SKIRT_DROP_PER_STRIDE * lt.spacing_m * (1 << sl)
        keep = aabb_in_planes(box, planes)
        # Front to back, so that early depth tests reject hidden fragments.
        order = np.argsort(aabb_distance_m(lt.aabb_m[ids[keep]], eye_m), kind="stable")
        tiles.append(ids[keep][order])
        strides.append(sl[keep][order])
    return TileSelection(tuple(tiles), tuple(strides))


def keep_shadow_casters(levels: list[LevelTiles], selection: TileSelection, to_sun: np.ndarray,
                        receivers_m: np.ndarray, margin_m: float) -> TileSelection:
    """Drop the tiles of a shadow-pass selection that cannot shadow any receiver point.

    Along a sun ray ``q(p) = p_z - s_z (s . p)`` is constant (s the unit vector toward the sun),
    and terrain at ``t`` blocks the ray from a receiver ``f`` only if ``q(t) >= q(f)``: a tile whose
    highest ``q`` (a linear function: the max is at a corner of its box) is below every receiver's
    ``q`` lies under all their sun rays.  ``margin_m`` covers receivers between the sample points.
    Under a low sun the light box reaches a kilometre toward the sun, and most of it is such terrain.
    """
    s = np.asarray(to_sun, float) / np.linalg.norm(to_sun)
    w = np.array([0.0, 0.0, 1.0]) - s[2] * s                   # q(p) = w . p
    q_min = float(np.min(np.asarray(receivers_m, float) @ w)) - margin_m
    tiles, strides = [], []
    for lt, ids, sl in zip(levels, selection.tiles, selection.stride_log2):
        b = lt.aabb_m[ids]
        # max of w . p over the box: per axis, the bound that w's sign picks
        q_max = sum(np.where(w[k] >= 0, b[:, 2 * k + 1], b[:, 2 * k]) * w[k] for k in range(3))
        keep = q_max >= q_min
        tiles.append(ids[keep])
        strides.append(sl[keep])
    return TileSelection(tuple(tiles), tuple(strides))


def indirect_commands(lt: LevelTiles, ids: np.ndarray, stride_log2: np.ndarray) -> np.ndarray:
    """(k, 5) uint32 DrawElementsIndirectCommand rows: count, instances, firstIndex, baseVertex, baseInstance."""
    cmd = np.zeros((ids.size, 5), dtype=np.uint32)
    cmd[:, 0] = lt.pattern_count[stride_log2]
    cmd[:, 1] = 1
    cmd[:, 2] = lt.pattern_first[stride_log2]
    cmd[:, 3] = lt.base_vertex[ids]
    return cmd


# ---------------------------------------------------------------------------
# GL side


def terrain_bounds_box_m(levels) -> np.ndarray:
    """(xmin, xmax, ymin, ymax, zmin, zmax) over all levels."""
    lo = np.array([np.inf] * 3)
    hi = -lo
    for lev in levels:
        h = np.asarray(lev.height_m)
        n = h.shape[0]
        ext = (n - 1) * float(lev.spacing_m)
        ox, oy = float(lev.origin_m[0]), float(lev.origin_m[1])
        lo = np.minimum(lo, [ox, oy, float(np.nanmin(h))])
        hi = np.maximum(hi, [ox + ext, oy + ext, float(np.nanmax(h))])
    return np.array([lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]])


def box_prefilter(a: np.ndarray, stride: int) -> np.ndarray:
    """Mean of an (n, n, C) grid over [i s - s/2, i s + s/2]^2 (clipped to the grid) at every s-th vertex."""
    n = a.shape[0]
    idx = np.arange(0, n, stride)
    lo = np.clip(idx - stride // 2, 0, n - 1)
    hi = np.clip(idx + stride // 2, 0, n - 1)
    cnt = (hi - lo + 1).astype(np.float64)
    out = a.astype(np.float64)
    for axis in (0, 1):
        cs = np.cumsum(out, axis=axis)
        cs = np.concatenate([np.zeros_like(np.take(cs, [0], axis=axis)), cs], axis=axis)
        sums = np.take(cs, hi + 1, axis=axis) - np.take(cs, lo, axis=axis)
        shape = [1, 1, 1]
        shape[axis] = -1
        out = sums / cnt.reshape(shape)
    return out.astype(np.float32)


def max_prefilter(h: np.ndarray, stride: int) -> np.ndarray:
    """Max of an (n, n) grid over the same windows as :func:`box_prefilter` (shadow-caster heights)."""
    from scipy.ndimage import maximum_filter1d

    size = 2 * (stride // 2) + 1
    out = np.asarray(h, np.float32)
    for axis in (0, 1):
        out = maximum_filter1d(out, size, axis=axis, mode="nearest")
    return np.ascontiguousarray(out[::stride, ::stride])


def pack_layers(layers: np.ndarray, caster_height_m: np.ndarray | None = None) -> np.ndarray:
    """(m, m, 4) float layers -> (m, m, 4) uint32 texels read by terrain.vert with one texelFetch.

    x: height_m (float32 bits); y: shadow-caster height_m (float32 bits: the max over the
    prefilter window, so that a coarse caster keeps its crests and its shadow its length; the
    height itself at stride 1); z: albedo / 2 and ice fraction (packUnorm2x16; albedo up to 2);
    w: aux (float32 bits).
    """
    out = np.empty(layers.shape, dtype=np.uint32)
    out[..., 0] = np.ascontiguousarray(layers[..., 0], dtype=np.float32).view(np.uint32)
    caster = layers[..., 0] if caster_height_m is None else caster_height_m
    out[..., 1] = np.ascontiguousarray(caster, dtype=np.float32).view(np.uint32)
    a = np.rint(np.clip(layers[..., 1] / 2.0, 0.0, 1.0) * 65535.0).astype(np.uint32)
    ice = np.rint(np.clip(layers[..., 2], 0.0, 1.0) * 65535.0).astype(np.uint32)
    out[..., 2] = a | (ice << 16)
    out[..., 3] = np.ascontiguousarray(layers[..., 3], dtype=np.float32).view(np.uint32)
    return out


def layer_atlas(layers: np.ndarray, max_stride_log2: int) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """The (H, W, 4) uint32 atlas: full grid at (0, 0), prefiltered stride-2^k grids side by side below it."""
    n = layers.shape[0]
    grids = [box_prefilter(layers, 1 << k) for k in range(1, max_stride_log2 + 1)]
    width = max(n, sum(g.shape[1] for g in grids))
    height = n + (grids[0].shape[0] if grids else 0)
    atlas = np.zeros((height, width, layers.shape[2]), dtype=np.uint32)
    atlas[:n, :n] = pack_layers(layers)
    offsets = [(0, 0)]
    x = 0
    for k, g in enumerate(grids, start=1):
        atlas[n:n + g.shape[0], x:x + g.shape[1]] = pack_layers(g, max_prefilter(layers[..., 0], 1 << k))
        offsets.append((x, n))
        x += g.shape[1]
    return atlas, offsets


def level_layers(level, aux=None) -> np.ndarray:
    """(n, n, 4) float32: height_m, albedo, ice fraction, aux (temperature_K, or aux(temperature_K))."""
    t = np.asarray(level.temperature_K, np.float32)
    return np.stack([np.asarray(level.height_m, np.float32), np.asarray(level.albedo, np.float32),
                     (np.asarray(level.material) == 1).astype(np.float32),
                     (t if aux is None else np.asarray(aux(t), np.float32))], -1)


class TerrainGPU:
    """All levels of a NestedTerrain uploaded into one GL context (see the module text).

    ``aux``: optional function mapping temperature_K arrays to the fourth layer
    (the thermal camera passes emissivity * L_band(T)) before prefiltering.
    """

    def __init__(self, ctx: moderngl.Context, terrain, tile_cells: int = DEFAULT_TILE_CELLS, aux=None):
        self.ctx = ctx
        levels = list(terrain.levels)
        if not levels:
            raise ValueError("terrain has no levels")
        self.bounds_box_m = terrain_bounds_box_m(levels)
        self.tiles: list[LevelTiles] = []
        self._textures = []
        self._ibos = []
        self._vaos: dict[tuple[int, int], moderngl.VertexArray] = {}
        self._indirect = None
        self._atlas_offsets = []
        for lev, hole in zip(levels, level_holes(levels)):
            lt, idx = build_level_tiles(lev, hole, tile_cells)
            atlas, offsets = layer_atlas(level_layers(lev, aux), lt.max_stride_log2)
            self._atlas_offsets.append(np.array(offsets + [(0, 0)] * (8 - len(offsets)), dtype=np.int32))
            tex = ctx.texture((atlas.shape[1], atlas.shape[0]), 4, data=np.ascontiguousarray(atlas).tobytes(),
                              dtype="u4")
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            tex.repeat_x = tex.repeat_y = False
            self._textures.append(tex)
            self._ibos.append(ctx.buffer(idx.tobytes()))
            self.tiles.append(lt)

    def select(self, planes: np.ndarray, eye_m: np.ndarray, rad_per_px: float, lod_pixels: float) -> TileSelection:
        return select_tiles(self.tiles, planes, eye_m, rad_per_px, lod_pixels)

    def draw(self, programs, selection: TileSelection, texture_unit: int = 0) -> int:
        """Draw the selected tiles, finest level first, with a camera.ProgramPair; returns the triangle count.

        Tiles that straddle the finer level's square use ``programs.hole`` (per-fragment
        discard), all others ``programs.plain``.
        """
        triangles = 0
        for i in reversed(range(len(self.tiles))):
            lt, ids, sl = self.tiles[i], selection.tiles[i], selection.stride_log2[i]
            if ids.size == 0:
                continue
            hx0, hx1, hy0, hy1 = lt.hole_m
            b = lt.aabb_m[ids]
            straddle = (b[:, 0] < hx1) & (b[:, 1] > hx0) & (b[:, 2] < hy1) & (b[:, 3] > hy0)
            for program, sub in ((programs.plain, ~straddle), (programs.hole, straddle)):
                if sub.any():
                    triangles += self._draw_level(program, i, ids[sub], sl[sub], texture_unit)
        return triangles

    def _draw_level(self, program: moderngl.Program, i: int, ids: np.ndarray, sl: np.ndarray,
                    texture_unit: int) -> int:
        lt = self.tiles[i]
        cmd = indirect_commands(lt, ids, sl)
        data = cmd.tobytes()
        if self._indirect is None or self._indirect.size < len(data):
            if self._indirect is not None:
                self._indirect.release()
            self._indirect = self.ctx.buffer(reserve=max(len(data), 20 * 4096), dynamic=True)
        self._indirect.write(data)
        key = (id(program), i)
        vao = self._vaos.get(key)
        if vao is None:
            vao = self.ctx.vertex_array(program, [], index_buffer=self._ibos[i], index_element_size=4)
            self._vaos[key] = vao
        self._textures[i].use(location=texture_unit)
        _set(program, "u_layers", texture_unit)
        _set(program, "u_n", lt.n)
        _set(program, "u_origin", lt.origin_m)
        _set(program, "u_spacing", lt.spacing_m)
        _set(program, "u_skirt_drop_m", SKIRT_DROP_PER_STRIDE * lt.spacing_m)
        _set(program, "u_hole", lt.hole_m)
        if "u_atlas" in program:
            program["u_atlas"].write(self._atlas_offsets[i].tobytes())
        vao.render_indirect(self._indirect, mode=moderngl.TRIANGLES, count=ids.size)
        return int(lt.tris_per_stride[sl].sum())

    def release(self) -> None:
        for v in self._vaos.values():
            v.release()
        for t in self._textures:
            t.release()
        for b in self._ibos:
            b.release()
        if self._indirect is not None:
            self._indirect.release()


def _set(program: moderngl.Program, name: str, value) -> None:
    # Uniforms the GLSL compiler optimised away are absent; skipping them is intended.
    if name in program:
        program[name].value = value
