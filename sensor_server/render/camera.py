"""Optical camera: pinhole model, OpenGL projection, terrain radiance with baked sun shading, detector.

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

Lighting (radiometry.py has the formulas): sun with cast shadows, fill light
(hemispherical ambient) on every surface, optional lamp beside the lens with
1/r^2 fall-off, sub-metre bump and albedo noise. Everything that depends only on
the ground and the sun (the sun moves less than a degree in a landing) is baked
per terrain vertex when the renderer starts (render/bake.py: sun visibility from
a running maximum along the sun's azimuth, cos(incidence) of the detailed normal,
the detailed albedo), box-averaged per level-of-detail stride like every layer;
the vertex shader (shaders/camera.vert) adds what depends on the view (the
lunar-Lambert emission term, the ice lobe, the lamp) and the fragments only
interpolate. A frame is one pass: no shadow map, no per-fragment noise.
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
from .bake import camera_layers, sun_visibility
from .noise import AUTO_EXPOSURE_TARGET_FRACTION, DetectorModel, auto_exposure_s, expose, request_rng
from .terrain_gpu import DEFAULT_TILE_CELLS, TerrainGPU, frustum_planes, prepare_levels

# Triangle legs 2-4 output pixels (a triangle covers 2-8 px^2). llvmpipe pays per triangle on
# one thread for set-up; at 2.83 px (1-4 px^2) a 1024^2 frame drew twice the triangles for no
# gain in ORB matches (bench_render.py, test_render_orb.py).
DEFAULT_LOD_PIXELS = 4.0
# The optical camera's triangles are half as long: it shades per vertex (the baked sun shading
# and detail), so its texture is no finer than its vertices, and ORB tracking at 800-1000 m
# needs texture at 2 output pixels (bench_orb_tracking.py).
CAMERA_LOD_PIXELS = 2.0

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


def gl_rows_to_image(gl_rows: np.ndarray) -> np.ndarray:
    """GL framebuffer rows (bottom row first) -> image rows (row 0 at the top, OpenCV). The one row flip."""
    return np.ascontiguousarray(np.asarray(gl_rows)[::-1])


def box_downsample(image: np.ndarray, factor: int) -> np.ndarray:
    """Mean over factor x factor blocks (supersampling); float32 out.

    Summed in float32, one strided plane at a time: a few terms of like magnitude lose nothing
    a float32 image keeps, at a tenth of the cost of a float64 reduction.
    """
    k = int(factor)
    img = np.asarray(image, dtype=np.float32)
    if k == 1:
        return img
    h, w = img.shape[0] // k, img.shape[1] // k
    img = img[: h * k, : w * k]
    acc = np.zeros((h, w), np.float32)
    for i in range(k):
        for j in range(k):
            acc += img[i::k, j::k]
    acc *= np.float32(1.0 / (k * k))
    return acc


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
    """One terrain shader compiled without (plain) and with (hole) the finer-level cut-out, and,
    for a fragment shader that has one (``//#has USE_DETAIL``), with its per-fragment detail.

    Only tiles straddling a finer level's square need the per-fragment discard;
    every other tile uses the plain program, which keeps early depth rejection.
    The detail program (hole test included) draws the tiles whose grid is coarser than
    the pixels (terrain_gpu.TileSelection.coarse_grid); without one, the hole program does.
    """

    def __init__(self, ctx: moderngl.Context, vertex: str, fragment: str):
        self.plain = ctx.program(vertex_shader=shader_source(vertex),
                                 fragment_shader=shader_source(fragment, {"USE_HOLE": 0, "USE_DETAIL": 0}))
        self.hole = ctx.program(vertex_shader=shader_source(vertex),
                                fragment_shader=shader_source(fragment, {"USE_HOLE": 1, "USE_DETAIL": 0}))
        self.detail = self.hole
        if "//#has USE_DETAIL" in shader_source(fragment):
            self.detail = ctx.program(vertex_shader=shader_source(vertex),
                                      fragment_shader=shader_source(fragment, {"USE_HOLE": 1, "USE_DETAIL": 1}))

    def __iter__(self):
        return iter((self.plain, self.hole) if self.detail is self.hole else (self.plain, self.hole, self.detail))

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
    near_m: float
    far_m: float
    render_s: float


# ---------------------------------------------------------------------------
# The renderer (one GL context, one thread)


def prepare_camera_levels(terrain, shading: OpticalShading, shadows: bool = True,
                          tile_cells: int = DEFAULT_TILE_CELLS):
    """The camera's levels ready for upload: shading baked (render/bake.py), prefiltered, packed."""
    levels = list(terrain.levels)
    vis = sun_visibility(levels, shading.to_sun) if shadows and shading.sun_up else [None] * len(levels)
    return prepare_levels(terrain, tile_cells, layers=lambda i, lev: camera_layers(lev, shading, vis[i]))


class CameraRenderer:
    """Terrain radiance images for one camera. Create and call on one thread (see context.py).

    ``shadows``: bake the sun's cast shadows (otherwise every facet facing the sun is lit).
    ``fragment``: the fragment shader (shaders/); "trivial.frag" is the benchmark's baseline.
    ``prepared``: the levels from :func:`prepare_camera_levels` with the same terrain, shading,
    shadows and tile_cells (made beforehand on any thread); otherwise they are made here.
    """

    def __init__(self, terrain, intrinsics: CameraIntrinsics, shading: OpticalShading, *, supersample: int = 1,
                 shadows: bool = True, lod_pixels: float = CAMERA_LOD_PIXELS,
                 tile_cells: int = DEFAULT_TILE_CELLS, gl: ThreadBoundContext | None = None,
                 fragment: str = "camera.frag", prepared=None):
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.terrain = terrain
        self.intrinsics = intrinsics
        self.shading = shading
        self.supersample = int(supersample)
        self.shadows = bool(shadows)
        self.lod_pixels = float(lod_pixels)
        t0 = time.perf_counter()
        if prepared is None:
            prepared = prepare_camera_levels(terrain, shading, self.shadows, tile_cells)
        self._own_gl = gl is None               # a context handed in stays its owner's to release
        self.gl = gl or ThreadBoundContext()
        self.ctx = self.gl.ctx
        with self.ctx:
            self._init_gl(tile_cells, fragment, prepared)
        self.bake_s = time.perf_counter() - t0

    def _init_gl(self, tile_cells: int, fragment: str, prepared) -> None:
        ctx, intrinsics = self.ctx, self.intrinsics
        self.gpu = TerrainGPU(ctx, self.terrain, tile_cells, prepared=prepared)
        vertex = "terrain.vert" if fragment == "trivial.frag" else "camera.vert"
        self.prog = make_program(ctx, vertex, fragment)
        rw, rh = intrinsics.width_px * self.supersample, intrinsics.height_px * self.supersample
        self._color = ctx.texture((rw, rh), 1, dtype="f4")
        self._depth = ctx.depth_renderbuffer((rw, rh))
        self.fbo = ctx.framebuffer(color_attachments=[self._color], depth_attachment=self._depth)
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
                            ("u_detail_octaves", s.detail_octaves), ("u_seed", s.seed & 0xFFFFFFFF)]:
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
        sel = self.gpu.select(view.planes_world, view.eye_m, 1.0 / self.intrinsics.fx_px, self.lod_pixels)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        p = self.prog
        p.write("u_vp", mat_bytes(view.proj @ view.view_shift))
        p.set("u_shift", tuple(view.eye_m))
        R = view.R_scene_optical
        p.set("u_lamp_rel", tuple(R @ np.array(self.shading.lamp_offset_optical_m)))
        p.set("u_lamp_dir", tuple(R[:, 2]))
        self.fbo.use()
        ctx.viewport = (0, 0, intr_r.width_px, intr_r.height_px)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        tris = self.gpu.draw(p, sel, texture_unit=0)
        raw = np.frombuffer(self.fbo.read(components=1, dtype="f4"), dtype=np.float32)
        img = gl_rows_to_image(raw.reshape(intr_r.height_px, intr_r.width_px))
        out = box_downsample(img, self.supersample)
        return out, RenderStats(tris, view.near_m, view.far_m, time.perf_counter() - t0)

    def release(self) -> None:
        with self.ctx:
            self.gpu.release()
        if self._own_gl:
            self.gl.release()


# ---------------------------------------------------------------------------
# The daemon's backend


class CameraBackend:
    """Optical camera sensor for the daemon (sensor_server.backends.SensorBackend).

    The GL context is created lazily by the first capture() (or render_radiance())
    on the calling thread; every later call must come from that same thread.
    """

    sensor = "camera"

    def __init__(self, scene, terrain, *, detail: bool = True, lod_pixels: float = CAMERA_LOD_PIXELS,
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
        # The shading bake needs no GL context: done here, when the server builds its backends,
        # so that the first capture only uploads (the context belongs to the capture thread).
        t0 = time.perf_counter()
        self._prepared = prepare_camera_levels(terrain, self.shading, cam.shadows, tile_cells)
        self.bake_s = time.perf_counter() - t0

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
            "supersample": c.supersample, "shadows": c.shadows,
            "shadow_method": "sun visibility baked per terrain vertex at start-up (the sun is fixed in a scene)",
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
                                            shadows=c.shadows, lod_pixels=self._lod_pixels,
                                            tile_cells=self._tile_cells, prepared=self._prepared)
            self._prepared = None      # uploaded: the GL copy is the one kept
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
            "triangles": stats.triangles,
        }

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.release()
            self._renderer = None
