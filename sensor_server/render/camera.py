"""Optical camera: pinhole model, OpenGL projection, shadow-mapped terrain radiance, detector.

Pixel convention (OpenCV): pixel (u, v) is centred at integer coordinates,
u to the right, v down, row 0 at the top of the image; pixel u covers
[u - 0.5, u + 0.5]. A point (x, y, z) in the optical frame (x right, y down,
z along the boresight) lands at u = fx x / z + cx, v = fy y / z + cy. From the
horizontal field of view: fx = fy = (w / 2) / tan(fov / 2), cx = w / 2 - 0.5,
cy = h / 2 - 0.5 (the principal point is the image centre).

GL side: :func:`gl_projection_matrix` maps the GL camera frame (from
scenes.frames.gl_view_matrix, the one place the optical -> GL flip is
written) to clip space so that NDC x = -1 is the left edge of pixel 0
(u = -0.5) and NDC y = +1 the top edge of row 0 (v = -0.5). GL stores the
framebuffer bottom row first; :func:`gl_rows_to_image` turns it around, once.

Supersampling by N renders N w x N h pixels with fx' = N fx and
cx' = N (cx + 0.5) - 0.5, and averages N x N blocks (:func:`box_downsample`).

Lighting (radiometry.py has the formulas): sun with cast shadows from a
shadow map, fill light (hemispherical ambient) on every surface, optional
lamp beside the lens with 1/r^2 fall-off, procedural sub-metre bump and
albedo noise faded below the pixel footprint. The sun's shadow map is an
orthographic light view fitted around the camera's footprint on the terrain
(rays through an 11 x 11 grid of pixels, intersected with the height field),
so its texels go where the camera looks; a slope-scaled depth bias and 3 x 3
PCF keep lit slopes free of acne. Casters are drawn at the highest point of
each coarse vertex's window, and tiles under every receiver's sun ray are
culled (terrain_gpu.keep_shadow_casters), so that low-sun shadows keep their
length and place.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from importlib import resources
from typing import Any

import moderngl
import numpy as np

from protocol.errors import BAD_FIELD, POSE_INVALID, RequestError
from scenes.frames import gl_view_matrix, pose_to_transform

from . import radiometry
from .context import ThreadBoundContext
from .noise import AUTO_EXPOSURE_TARGET_FRACTION, DetectorModel, auto_exposure_s, expose, request_rng
from .raycast import HeightSampler, intersect_heightfield
from .terrain_gpu import DEFAULT_TILE_CELLS, TerrainGPU, frustum_planes, keep_shadow_casters

# Triangle legs 2-4 output pixels (a triangle covers 2-8 px^2). llvmpipe pays per triangle on
# one thread for set-up; at 2.83 px (1-4 px^2) a 1024^2 frame drew twice the triangles for no
# gain in ORB matches (bench_render.py, test_render_orb.py).
DEFAULT_LOD_PIXELS = 4.0
# Shadow casters at up to one stride coarser than the receivers, each coarse vertex at its
# window's highest point (terrain_gpu.max_prefilter). Under a 12 deg sun a shadow is 4.7x as
# long as its caster is high: box-averaged casters two strides coarser shortened them by a
# quarter and put shadow edges metres toward the sun (test_low_sun_shadow_has_the_analytic_...),
# which biased map-relative navigation fixes by ~7 m across the canyon (now 0.0 +- 1.1 m on 23
# true-pose frames). Factor 1 cost 0.44 s at 300 m (bench_render.py); 2 overshot the shadows.
SHADOW_LOD_FACTOR = 1.5
# Receivers lie between the footprint's sample points: casters are kept down to this much below
# the lowest sample's sun ray (keep_shadow_casters).
SHADOW_RECEIVER_MARGIN_M = 20.0
# Shadow texels of 1.5 output pixels where the nearest quarter of the footprint lies: the PCF
# filter spans 3 x 3 texels, so finer texels only sharpen a penumbra the noise hides anyway.
SHADOW_TEXEL_PIXELS = 1.5


# ---------------------------------------------------------------------------
# Pinhole model and GL matrices


@dataclass(frozen=True)
class CameraIntrinsics:
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @classmethod
    def from_fov(cls, width_px: int, height_px: int, fov_deg: float) -> "CameraIntrinsics":
        if not (0 < fov_deg < 180):
            raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg}")
        fx = (width_px / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        return cls(int(width_px), int(height_px), fx, fx, width_px / 2.0 - 0.5, height_px / 2.0 - 0.5)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    def scaled(self, factor: int) -> "CameraIntrinsics":
        """The intrinsics of the same camera rendered at factor x the resolution."""
        k = int(factor)
        return CameraIntrinsics(self.width_px * k, self.height_px * k, self.fx_px * k, self.fy_px * k,
                                (self.cx_px + 0.5) * k - 0.5, (self.cy_px + 0.5) * k - 0.5)

    def project(self, points_optical: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points_optical, dtype=float))
        return np.stack([self.fx_px * p[:, 0] / p[:, 2] + self.cx_px, self.fy_px * p[:, 1] / p[:, 2] + self.cy_px], -1)

    def rays_optical(self, u_px, v_px) -> np.ndarray:
        """Unit ray directions (optical frame) through pixel positions."""
        u, v = np.broadcast_arrays(np.asarray(u_px, float), np.asarray(v_px, float))
        d = np.stack([(u - self.cx_px) / self.fx_px, (v - self.cy_px) / self.fy_px, np.ones_like(u)], -1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


def gl_projection_matrix(intr: CameraIntrinsics, near_m: float, far_m: float) -> np.ndarray:
    """Clip-from-GL-camera matrix reproducing the pinhole model exactly (see the module text)."""
    if not (0 < near_m < far_m):
        raise ValueError(f"need 0 < near_m < far_m, got {near_m}, {far_m}")
    w, h = intr.width_px, intr.height_px
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * intr.fx_px / w
    P[0, 2] = 1.0 - 2.0 * (intr.cx_px + 0.5) / w
    P[1, 1] = 2.0 * intr.fy_px / h
    P[1, 2] = 2.0 * (intr.cy_px + 0.5) / h - 1.0
    P[2, 2] = -(far_m + near_m) / (far_m - near_m)
    P[2, 3] = -2.0 * far_m * near_m / (far_m - near_m)
    P[3, 2] = -1.0
    return P


def gl_ortho_matrix(left, right, bottom, top, near, far) -> np.ndarray:
    M = np.eye(4)
    M[0, 0] = 2.0 / (right - left)
    M[1, 1] = 2.0 / (top - bottom)
    M[2, 2] = -2.0 / (far - near)
    M[0, 3] = -(right + left) / (right - left)
    M[1, 3] = -(top + bottom) / (top - bottom)
    M[2, 3] = -(far + near) / (far - near)
    return M


def gl_rows_to_image(gl_rows: np.ndarray) -> np.ndarray:
    """GL framebuffer rows (bottom row first) -> image rows (row 0 at the top, OpenCV). The one row flip."""
    return np.ascontiguousarray(np.asarray(gl_rows)[::-1])


def box_downsample(image: np.ndarray, factor: int) -> np.ndarray:
    """Mean over factor x factor blocks (supersampling); float32 out."""
    k = int(factor)
    if k == 1:
        return np.asarray(image, dtype=np.float32)
    h, w = image.shape[0] // k, image.shape[1] // k
    return image[: h * k, : w * k].reshape(h, k, w, k).mean(axis=(1, 3), dtype=np.float64).astype(np.float32)


def mat_bytes(M: np.ndarray) -> bytes:
    """A 4x4 numpy matrix as GLSL (column-major) float32 bytes."""
    return np.ascontiguousarray(np.asarray(M, dtype=np.float64).T, dtype=np.float32).tobytes()


# ---------------------------------------------------------------------------
# Shaders


def shader_source(name: str, defines: dict[str, int] | None = None) -> str:
    """A GLSL file from shaders/, '//#include "x.glsl"' lines replaced by that file, defines after #version."""
    text = resources.files(__package__).joinpath("shaders", name).read_text(encoding="utf-8")
    out = []
    for line in text.splitlines():
        s = line.strip()
        if s.startswith('//#include "') and s.endswith('"'):
            out.append(shader_source(s[len('//#include "'):-1]))
        else:
            out.append(line)
            if s.startswith("#version") and defines:
                out += [f"#define {k} {int(v)}" for k, v in defines.items()]
    return "\n".join(out) + "\n"


class ProgramPair:
    """One terrain shader compiled twice: without (plain) and with (hole) the finer-level cut-out.

    Only tiles straddling a finer level's square need the per-fragment discard;
    every other tile uses the plain program, which keeps early depth rejection.
    """

    def __init__(self, ctx: moderngl.Context, vertex: str, fragment: str):
        self.plain = ctx.program(vertex_shader=shader_source(vertex),
                                 fragment_shader=shader_source(fragment, {"USE_HOLE": 0}))
        self.hole = ctx.program(vertex_shader=shader_source(vertex),
                                fragment_shader=shader_source(fragment, {"USE_HOLE": 1}))

    def __iter__(self):
        return iter((self.plain, self.hole))

    def __contains__(self, name: str) -> bool:
        return name in self.plain or name in self.hole

    def set(self, name: str, value) -> None:
        for p in self:
            if name in p:
                p[name].value = value

    def write(self, name: str, data: bytes) -> None:
        for p in self:
            if name in p:
                p[name].write(data)


def make_program(ctx: moderngl.Context, vertex: str, fragment: str) -> ProgramPair:
    return ProgramPair(ctx, vertex, fragment)


# ---------------------------------------------------------------------------
# Pose checks and view set-up


def validate_pose(terrain, position_m, attitude_wxyz) -> tuple[np.ndarray, float]:
    """(T_scene_optical, clearance above the terrain in m), or RequestError(POSE_INVALID) under it / off the map."""
    p = np.asarray(position_m, dtype=float).reshape(-1)
    q = np.asarray(attitude_wxyz, dtype=float).reshape(-1)
    if p.size != 3 or q.size != 4 or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise RequestError(BAD_FIELD, f"pose must be finite position_m (3,) and attitude_wxyz (4,), got {p}, {q}")
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise RequestError(BAD_FIELD, f"attitude_wxyz must be a unit quaternion, |q| = {np.linalg.norm(q):.6f}")
    h = float(np.asarray(terrain.height_m(np.array([p[0]]), np.array([p[1]]))).reshape(-1)[0])
    if not np.isfinite(h):
        raise RequestError(POSE_INVALID, f"position_m {p.tolist()} is off the map (terrain bounds {tuple(terrain.bounds_m)})")
    if p[2] <= h:
        raise RequestError(POSE_INVALID, f"position_m {p.tolist()} is under the terrain (surface at z = {h:.3f} m)")
    return pose_to_transform(p, q), p[2] - h


@dataclass(frozen=True)
class ViewGeometry:
    eye_m: np.ndarray
    R_scene_optical: np.ndarray
    view_shift: np.ndarray      # GL-camera-from-(scene - eye)
    proj: np.ndarray
    near_m: float
    far_m: float
    planes_world: np.ndarray    # (6, 4) frustum planes in the scene frame


def view_geometry(T_scene_optical: np.ndarray, clearance_m: float, intr_render: CameraIntrinsics,
                  bounds_box_m: np.ndarray) -> ViewGeometry:
    eye = T_scene_optical[:3, 3].copy()
    V = gl_view_matrix(T_scene_optical)
    corners = np.array([[x, y, z] for x in bounds_box_m[0:2] for y in bounds_box_m[2:4] for z in bounds_box_m[4:6]])
    far = float(np.max(np.linalg.norm(corners - eye, axis=1))) * 1.02 + 1.0
    # Near plane from the clearance: a 24-bit depth buffer keeps mm precision at 1 km this way.
    near = float(np.clip(0.05 * clearance_m, 0.05, 10.0))
    P = gl_projection_matrix(intr_render, near, far)
    V_shift = V.copy()
    V_shift[:3, 3] = 0.0
    return ViewGeometry(eye, T_scene_optical[:3, :3].copy(), V_shift, P, near, far, frustum_planes(P @ V))


@dataclass(frozen=True)
class LightBox:
    vp_shift: np.ndarray        # light clip-from-(scene - eye)
    planes_world: np.ndarray
    texel_m: float
    depth_range_m: float
    size_px: int                # texels a side actually used (<= the shadow map's size)


def camera_footprint_m(height_fn, view: ViewGeometry, intr: CameraIntrinsics, grid: int = 11) -> np.ndarray:
    """Scene points where a grid x grid set of pixel rays meets the terrain (misses dropped).

    Geometric steps and 10 bisections: ~0.2 % of range, plenty for fitting the light box.
    """
    u = np.linspace(-0.5, intr.width_px - 0.5, grid)
    v = np.linspace(-0.5, intr.height_px - 0.5, grid)
    U, Vv = np.meshgrid(u, v)
    d = intr.rays_optical(U.ravel(), Vv.ravel()) @ view.R_scene_optical.T
    t = intersect_heightfield(height_fn, view.eye_m, d, view.far_m, t_min_m=view.near_m, n_steps=96,
                              refine=10)
    ok = np.isfinite(t)
    return view.eye_m + d[ok] * t[ok, None]


def fit_light_box(to_sun: np.ndarray, footprint_m: np.ndarray, eye_m: np.ndarray, bounds_box_m: np.ndarray,
                  shadow_map_px: int, texel_target_m: float = 0.0) -> LightBox:
    """Orthographic sun view whose x-y window covers the footprint; depth spans the possible occluders.

    The map uses only as many texels a side as give texel_target_m (a camera
    pixel's footprint), at most shadow_map_px: finer texels than the pixels
    only cost fill rate.
    """
    z = np.asarray(to_sun, float) / np.linalg.norm(to_sun)
    ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])           # light-from-scene rotation; the light looks along -z (away from the sun)
    V = np.eye(4)
    V[:3, :3] = R
    fp = (footprint_m - eye_m) @ R.T
    lo, hi = fp[:, :2].min(0), fp[:, :2].max(0)
    pad = 0.03 * (hi - lo).max() + 1.0
    lo, hi = lo - pad, hi + pad
    # Depth: nothing behind the footprint (away from the sun) can shadow it, and toward the sun
    # only terrain below the top of the map: a light ray from a footprint point climbs above
    # z_max after (z_max - z) / s_z metres. The terrain's bounding box caps both.
    corners = np.array([[a, b, c] for a in bounds_box_m[0:2] for b in bounds_box_m[2:4] for c in bounds_box_m[4:6]])
    cz = (corners - eye_m) @ R.T
    z_top = cz[:, 2].max()
    if z[2] > 1e-3:
        z_top = min(z_top, float(np.max(fp[:, 2] + (bounds_box_m[5] - footprint_m[:, 2]) / z[2])))
    near, far = -z_top - 1.0, -fp[:, 2].min() + 1.0 + pad
    P = gl_ortho_matrix(lo[0], hi[0], lo[1], hi[1], near, far)
    vp = P @ V
    T_shift = np.eye(4)
    T_shift[:3, 3] = -eye_m
    window = float((hi - lo).max())
    size = shadow_map_px
    if texel_target_m > 0:
        size = int(np.clip(math.ceil(window / texel_target_m / 64.0) * 64, 256, shadow_map_px))
    return LightBox(vp, frustum_planes(vp @ T_shift), window / size, float(far - near), size)


# ---------------------------------------------------------------------------
# Shading parameters


@dataclass(frozen=True)
class OpticalShading:
    to_sun: tuple[float, float, float]
    solar_irradiance_W_per_m2: float
    fill_light_fraction: float
    illuminator_W: float = 0.0
    illuminator_beam_deg: float = 60.0
    lamp_offset_optical_m: tuple[float, float, float] = (0.2, 0.0, 0.0)   # [P] 20 cm right of the lens
    lunar_lambert_weight: float = radiometry.LUNAR_LAMBERT_WEIGHT
    ice_specular_weight: float = radiometry.ICE_SPECULAR_WEIGHT
    ice_specular_exponent: float = radiometry.ICE_SPECULAR_EXPONENT
    detail: bool = True
    detail_slope: float = 0.12          # [P] bump slope per octave
    detail_albedo: float = 0.05         # [P] relative albedo noise per octave
    detail_wavelength_m: float = 4.0    # [P] longest octave; halves per octave
    detail_octaves: int = 8             # down to 3 cm
    seed: int = 0

    @property
    def sun_up(self) -> bool:
        return self.to_sun[2] > 0.0

    @property
    def lamp_intensity_W_per_sr(self) -> float:
        half = math.radians(self.illuminator_beam_deg) / 2.0
        return self.illuminator_W / (2.0 * math.pi * (1.0 - math.cos(half)))

    @classmethod
    def from_scene(cls, scene, detail: bool = True) -> "OpticalShading":
        ill = scene.illumination
        cam = scene.sensors.camera
        s = np.asarray(scene.sun_direction_scene, float)
        return cls(tuple(float(v) for v in s / np.linalg.norm(s)), float(ill.solar_irradiance_W_per_m2),
                   float(ill.fill_light_fraction), float(cam.illuminator_W), float(cam.illuminator_beam_deg),
                   detail=detail, seed=int(scene.seed))


@dataclass(frozen=True)
class RenderStats:
    triangles: int
    shadow_triangles: int
    near_m: float
    far_m: float
    render_s: float
    shadow_texel_m: float
    shadow_px: int = 0


# ---------------------------------------------------------------------------
# The renderer (one GL context, one thread)


class CameraRenderer:
    """Terrain radiance images for one camera. Create and call on one thread (see context.py)."""

    def __init__(self, terrain, intrinsics: CameraIntrinsics, shading: OpticalShading, *, supersample: int = 1,
                 shadows: bool = True, shadow_map_px: int = 2048, lod_pixels: float = DEFAULT_LOD_PIXELS,
                 tile_cells: int = DEFAULT_TILE_CELLS, gl: ThreadBoundContext | None = None):
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.terrain = terrain
        self.intrinsics = intrinsics
        self.shading = shading
        self.supersample = int(supersample)
        self.shadows = bool(shadows)
        self.shadow_map_px = int(shadow_map_px)
        self.lod_pixels = float(lod_pixels)
        self.heights = HeightSampler(terrain.levels)
        self.gl = gl or ThreadBoundContext()
        self.ctx = self.gl.ctx
        with self.ctx:
            self._init_gl(tile_cells)

    def _init_gl(self, tile_cells: int) -> None:
        ctx, intrinsics = self.ctx, self.intrinsics
        self.gpu = TerrainGPU(ctx, self.terrain, tile_cells)
        self.prog = make_program(ctx, "terrain.vert", "camera.frag")
        self.prog_shadow = make_program(ctx, "terrain.vert", "shadow.frag")
        rw, rh = intrinsics.width_px * self.supersample, intrinsics.height_px * self.supersample
        self._color = ctx.texture((rw, rh), 1, dtype="f4")
        self._depth = ctx.depth_renderbuffer((rw, rh))
        self.fbo = ctx.framebuffer(color_attachments=[self._color], depth_attachment=self._depth)
        S = self.shadow_map_px if self.shadows else 1
        self.shadow_tex = ctx.depth_texture((S, S))
        self.shadow_tex.compare_func = "<="
        self.shadow_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.shadow_tex.repeat_x = self.shadow_tex.repeat_y = False
        self.shadow_fbo = ctx.framebuffer(depth_attachment=self.shadow_tex)
        self._set_static_uniforms()

    def _set_static_uniforms(self):
        s = self.shading
        p = self.prog
        for name, value in [("u_to_sun", s.to_sun), ("u_E_sun", s.solar_irradiance_W_per_m2 if s.sun_up else 0.0),
                            ("u_E_fill", s.fill_light_fraction * s.solar_irradiance_W_per_m2),
                            ("u_ll_weight", s.lunar_lambert_weight), ("u_spec_k", s.ice_specular_weight),
                            ("u_spec_p", s.ice_specular_exponent), ("u_lamp_I", s.lamp_intensity_W_per_sr),
                            ("u_lamp_cos_half", math.cos(math.radians(s.illuminator_beam_deg) / 2.0)),
                            ("u_detail", 1.0 if s.detail else 0.0), ("u_detail_slope", s.detail_slope),
                            ("u_detail_albedo", s.detail_albedo), ("u_detail_wavelength_m", s.detail_wavelength_m),
                            ("u_detail_octaves", s.detail_octaves), ("u_seed", s.seed & 0xFFFFFFFF),
                            ("u_shadow", 1)]:
            p.set(name, value)

    def render_radiance(self, T_scene_optical: np.ndarray, clearance_m: float) -> tuple[np.ndarray, RenderStats]:
        """Noise-free radiance image (H, W) float32 in W m^-2 sr^-1, row 0 at the top."""
        self.gl.check_thread("CameraRenderer")
        # Several renderers may share a thread (tests, tools): make this one's context current.
        with self.ctx:
            return self._render(T_scene_optical, clearance_m)

    def _render(self, T_scene_optical: np.ndarray, clearance_m: float) -> tuple[np.ndarray, RenderStats]:
        t0 = time.perf_counter()
        ctx = self.ctx
        intr_r = self.intrinsics.scaled(self.supersample)
        view = view_geometry(np.asarray(T_scene_optical, float), clearance_m, intr_r, self.gpu.bounds_box_m)
        rad_per_px = 1.0 / self.intrinsics.fx_px
        sel = self.gpu.select(view.planes_world, view.eye_m, rad_per_px, self.lod_pixels)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        use_shadow = self.shadows and self.shading.sun_up
        shadow_tris, texel = 0, 0.0
        if use_shadow:
            fp = camera_footprint_m(self.heights, view, self.intrinsics)
            if len(fp) == 0:
                use_shadow = False
            else:
                d25 = float(np.percentile(np.linalg.norm(fp - view.eye_m, axis=1), 25))
                box = fit_light_box(np.array(self.shading.to_sun), fp, view.eye_m, self.gpu.bounds_box_m,
                                    self.shadow_map_px, texel_target_m=SHADOW_TEXEL_PIXELS * d25 * rad_per_px)
                sel_sh = self.gpu.select(box.planes_world, view.eye_m, rad_per_px,
                                         self.lod_pixels * SHADOW_LOD_FACTOR)
                sel_sh = keep_shadow_casters(self.gpu.tiles, sel_sh, np.array(self.shading.to_sun), fp,
                                             margin_m=SHADOW_RECEIVER_MARGIN_M)
                self.shadow_fbo.use()
                S = box.size_px
                ctx.viewport = (0, 0, S, S)
                self.shadow_fbo.clear(depth=1.0, viewport=(0, 0, S, S))
                ps = self.prog_shadow
                ps.write("u_vp", mat_bytes(box.vp_shift))
                ps.set("u_shift", tuple(view.eye_m))
                ps.set("u_caster_heights", 1)
                shadow_tris = self.gpu.draw(ps, sel_sh)
                texel = box.texel_m
                p = self.prog
                p.write("u_light_vp", mat_bytes(box.vp_shift))
                p.set("u_shadow_texel", (1.0 / self.shadow_map_px, 1.0 / self.shadow_map_px))
                p.set("u_shadow_uv_scale", S / self.shadow_map_px)
                p.set("u_shadow_texel_m", box.texel_m)
                p.set("u_light_depth_m", box.depth_range_m)
        p = self.prog
        p.set("u_use_shadow", 1 if use_shadow else 0)
        p.write("u_vp", mat_bytes(view.proj @ view.view_shift))
        p.set("u_shift", tuple(view.eye_m))
        R = view.R_scene_optical
        p.set("u_lamp_pos", tuple(view.eye_m + R @ np.array(self.shading.lamp_offset_optical_m)))
        p.set("u_lamp_dir", tuple(R[:, 2]))
        self.shadow_tex.use(location=1)
        self.fbo.use()
        ctx.viewport = (0, 0, intr_r.width_px, intr_r.height_px)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        tris = self.gpu.draw(p, sel, texture_unit=0)
        raw = np.frombuffer(self.fbo.read(components=1, dtype="f4"), dtype=np.float32)
        img = gl_rows_to_image(raw.reshape(intr_r.height_px, intr_r.width_px))
        out = box_downsample(img, self.supersample)
        stats = RenderStats(tris, shadow_tris, view.near_m, view.far_m, time.perf_counter() - t0, texel,
                            box.size_px if use_shadow else 0)
        return out, stats

    def release(self) -> None:
        with self.ctx:
            self.gpu.release()
        self.gl.release()


# ---------------------------------------------------------------------------
# The daemon's backend


class CameraBackend:
    """Optical camera sensor for the daemon (sensor_server.backends.SensorBackend).

    The GL context is created lazily by the first capture() (or render_radiance())
    on the calling thread; every later call must come from that same thread.
    """

    sensor = "camera"

    def __init__(self, scene, terrain, *, detail: bool = True, lod_pixels: float = DEFAULT_LOD_PIXELS,
                 tile_cells: int = DEFAULT_TILE_CELLS):
        cam = scene.sensors.camera
        self.scene = scene
        self.terrain = terrain
        self.config = cam
        self.intrinsics = CameraIntrinsics.from_fov(cam.width_px, cam.height_px, cam.fov_deg)
        self.detector = DetectorModel(cam.full_well_e, cam.read_noise_e, cam.dark_current_e_per_s, cam.bits)
        self.shading = OpticalShading.from_scene(scene, detail=detail)
        self.exposure_min_s = 1e-6
        self.exposure_max_s = float(min(1.0 / cam.rate_hz, 10.0))
        self.aperture_eff_m = radiometry.effective_aperture_m(cam.aperture_m, self.intrinsics.fx_px * cam.pixel_pitch_m)
        self.electrons_per_radiance = float(radiometry.radiance_to_electron_rate(
            1.0, self.aperture_eff_m, self.intrinsics.fx_px, cam.quantum_efficiency))
        self._lod_pixels = lod_pixels
        self._tile_cells = tile_cells
        self._renderer: CameraRenderer | None = None

    def model(self) -> dict[str, Any]:
        c, i, d = self.config, self.intrinsics, self.detector
        return {
            "width": i.width_px, "height": i.height_px,
            "fx_px": i.fx_px, "fy_px": i.fy_px, "cx_px": i.cx_px, "cy_px": i.cy_px,
            "fov_deg": c.fov_deg,
            "pixel_convention": "OpenCV: pixel (u, v) centred at integer coordinates, u right, v down, row 0 at the top",
            "frame": "optical (x right, y down, z boresight)",
            "dtype": d.dtype.name, "bits": d.bits,
            "full_well_e": d.full_well_e, "read_noise_e": d.read_noise_e,
            "dark_current_e_per_s": d.dark_current_e_per_s, "gain_e_per_DN": d.gain_e_per_DN,
            "quantum_efficiency": c.quantum_efficiency, "aperture_m": c.aperture_m,
            "effective_aperture_m": self.aperture_eff_m,
            "pixel_pitch_m": c.pixel_pitch_m, "focal_length_m": i.fx_px * c.pixel_pitch_m,
            "electrons_per_s_per_W_m2_sr": self.electrons_per_radiance,
            "photon_wavelength_m": radiometry.OPTICAL_WAVELENGTH_M,
            "exposure_s": c.exposure_s, "auto_exposure": c.auto_exposure,
            "auto_exposure_target_fraction": AUTO_EXPOSURE_TARGET_FRACTION,
            "exposure_min_s": self.exposure_min_s, "exposure_max_s": self.exposure_max_s,
            "supersample": c.supersample, "shadows": c.shadows, "shadow_map_px": c.shadow_map_px,
            "illuminator_W": c.illuminator_W, "illuminator_beam_deg": c.illuminator_beam_deg,
            "solar_irradiance_W_per_m2": self.shading.solar_irradiance_W_per_m2,
            "fill_light_fraction": self.shading.fill_light_fraction,
            "reflectance_model": (f"lunar-Lambert w={self.shading.lunar_lambert_weight} "
                                  f"(L = E A/pi [w 2mu0/(mu0+mu) + (1-w) mu0]); ice: + Blinn-Phong "
                                  f"k_s={self.shading.ice_specular_weight} p={self.shading.ice_specular_exponent}"),
            "rate_hz": c.rate_hz,
        }

    @property
    def renderer(self) -> CameraRenderer:
        if self._renderer is None:
            c = self.config
            self._renderer = CameraRenderer(self.terrain, self.intrinsics, self.shading, supersample=c.supersample,
                                            shadows=c.shadows, shadow_map_px=c.shadow_map_px,
                                            lod_pixels=self._lod_pixels, tile_cells=self._tile_cells)
        return self._renderer

    def render_radiance(self, position_m, attitude_wxyz) -> tuple[np.ndarray, RenderStats]:
        """Noise-free radiance (H, W) float32, W m^-2 sr^-1 (truth for tests and tools)."""
        T, clearance = validate_pose(self.terrain, position_m, attitude_wxyz)
        return self.renderer.render_radiance(T, clearance)

    def capture(self, t_s: float, position_m, attitude_wxyz, request_id: int, noiseless: bool = False) -> dict:
        radiance, stats = self.render_radiance(position_m, attitude_wxyz)
        rate = radiance.astype(np.float64) * self.electrons_per_radiance
        c = self.config
        if c.auto_exposure:
            exposure = auto_exposure_s(rate + self.detector.dark_current_e_per_s, self.detector.full_well_e,
                                       self.exposure_min_s, self.exposure_max_s)
        else:
            exposure = float(c.exposure_s)
        rng = None if noiseless else request_rng(self.scene.seed, "camera", request_id, t_s, position_m, attitude_wxyz)
        dn = expose(rate, exposure, self.detector, rng, noiseless=noiseless)
        return {
            "width": self.intrinsics.width_px, "height": self.intrinsics.height_px,
            "dtype": dn.dtype.name, "data": dn,
            "exposure_s": exposure, "gain_e_per_DN": self.detector.gain_e_per_DN,
            "triangles": stats.triangles + stats.shadow_triangles,
        }

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.release()
            self._renderer = None
