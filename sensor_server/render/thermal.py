"""Thermal camera: band radiance of the terrain's temperature layer.

Same GL path as the optical camera (same terrain upload and level of detail,
shaders/terrain.vert) with a different fragment shader (shaders/thermal.frag).
The temperature layer is turned into emitted radiance emissivity * L_band(T)
per vertex at upload (Planck look-up table radiometry.BandRadianceTable, 4096
nodes over 10-500 K), before the per-stride box prefilter of terrain_gpu.py;
fragments interpolate that radiance and the image is rendered at
``THERMAL_SUPERSAMPLE`` x the detector resolution and box-averaged. So at
every level of detail a fissure narrower than a pixel mixes as radiance, not
as temperature (domain-facts: "Sub-pixel mixing"). Emission is taken as
isotropic (no emission-angle dependence of emissivity); reflected sky (cold
space) is neglected; sky pixels are 0.

Noise: additive Gaussian of the noise-equivalent radiance
NEdL = NETD * dL_band/dT (netd_reference_K), the same everywhere in the
image; the output is float32 radiance in W m^-2 sr^-1. Brightness
temperature: ThermalBackend(..., output="brightness_temperature") returns
kelvin (the inverse table on L / emissivity); model() always carries the
table so a client can invert radiance itself.
"""
from __future__ import annotations

import time
from typing import Any

import moderngl
import numpy as np

from . import radiometry
from .camera import (DEFAULT_LOD_PIXELS, CameraIntrinsics, RenderStats, box_downsample, gl_rows_to_image,
                     make_program, mat_bytes, validate_pose, view_geometry)
from .context import ThreadBoundContext
from .noise import add_netd_noise, request_rng
from .terrain_gpu import DEFAULT_TILE_CELLS, TerrainGPU

THERMAL_SUPERSAMPLE = 4      # [P] 4 x 4 sub-pixel radiance samples
UNIT_RADIANCE = "W m-2 sr-1"
UNIT_TEMPERATURE = "K"


class ThermalRenderer:
    """Band-radiance images for one thermal camera. Create and call on one thread."""

    def __init__(self, terrain, intrinsics: CameraIntrinsics, table: radiometry.BandRadianceTable,
                 emissivity: float, *, supersample: int = THERMAL_SUPERSAMPLE,
                 lod_pixels: float = DEFAULT_LOD_PIXELS, tile_cells: int = DEFAULT_TILE_CELLS,
                 gl: ThreadBoundContext | None = None):
        self.terrain = terrain
        self.intrinsics = intrinsics
        self.supersample = int(supersample)
        self.lod_pixels = float(lod_pixels)
        self.gl = gl or ThreadBoundContext()
        ctx = self.ctx = self.gl.ctx
        with ctx:
            self._init_gl(table, float(emissivity), tile_cells)

    def _init_gl(self, table, eps: float, tile_cells: int) -> None:
        ctx, intrinsics, terrain = self.ctx, self.intrinsics, self.terrain
        self.gpu = TerrainGPU(ctx, terrain, tile_cells, aux=lambda T_K: eps * table.radiance(T_K))
        self.prog = make_program(ctx, "terrain.vert", "thermal.frag")
        rw, rh = intrinsics.width_px * self.supersample, intrinsics.height_px * self.supersample
        self.fbo = ctx.framebuffer(color_attachments=[ctx.texture((rw, rh), 1, dtype="f4")],
                                   depth_attachment=ctx.depth_renderbuffer((rw, rh)))

    def render_radiance(self, T_scene_optical: np.ndarray, clearance_m: float) -> tuple[np.ndarray, RenderStats]:
        self.gl.check_thread("ThermalRenderer")
        with self.ctx:      # several renderers may share a thread: make this context current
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
        self.fbo.use()
        ctx.viewport = (0, 0, intr_r.width_px, intr_r.height_px)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        tris = self.gpu.draw(p, sel, texture_unit=0)
        raw = np.frombuffer(self.fbo.read(components=1, dtype="f4"), dtype=np.float32)
        img = box_downsample(gl_rows_to_image(raw.reshape(intr_r.height_px, intr_r.width_px)), self.supersample)
        return img, RenderStats(tris, 0, view.near_m, view.far_m, time.perf_counter() - t0, 0.0)

    def release(self) -> None:
        with self.ctx:
            self.gpu.release()
        self.gl.release()


class ThermalBackend:
    """Thermal camera sensor for the daemon (sensor_server.backends.SensorBackend).

    output: "radiance" (float32 W m-2 sr-1, the default) or
    "brightness_temperature" (float32 K of a grey body of the configured
    emissivity). The GL context is created lazily on the first capture()'s thread.
    """

    sensor = "thermal"

    def __init__(self, scene, terrain, *, output: str = "radiance", supersample: int = THERMAL_SUPERSAMPLE,
                 lod_pixels: float = DEFAULT_LOD_PIXELS, tile_cells: int = DEFAULT_TILE_CELLS):
        if output not in ("radiance", "brightness_temperature"):
            raise ValueError(f"ThermalBackend output must be 'radiance' or 'brightness_temperature', got {output!r}")
        th = scene.sensors.thermal
        self.scene = scene
        self.terrain = terrain
        self.config = th
        self.output = output
        self.intrinsics = CameraIntrinsics.from_fov(th.width_px, th.height_px, th.fov_deg)
        self.table = radiometry.BandRadianceTable(th.band_min_um, th.band_max_um)
        self.nedl_W_per_m2_sr = radiometry.noise_equivalent_radiance(th.netd_K, th.netd_reference_K,
                                                                     th.band_min_um, th.band_max_um)
        self.supersample = int(supersample)
        self._lod_pixels = lod_pixels
        self._tile_cells = tile_cells
        self._renderer: ThermalRenderer | None = None

    @property
    def unit(self) -> str:
        return UNIT_RADIANCE if self.output == "radiance" else UNIT_TEMPERATURE

    def model(self) -> dict[str, Any]:
        c, i = self.config, self.intrinsics
        T = np.geomspace(20.0, 400.0, 128)
        return {
            "width": i.width_px, "height": i.height_px,
            "fx_px": i.fx_px, "fy_px": i.fy_px, "cx_px": i.cx_px, "cy_px": i.cy_px,
            "fov_deg": c.fov_deg,
            "pixel_convention": "OpenCV: pixel (u, v) centred at integer coordinates, u right, v down, row 0 at the top",
            "dtype": "float32", "unit": self.unit, "output": self.output,
            "band_min_um": c.band_min_um, "band_max_um": c.band_max_um, "emissivity": c.emissivity,
            "netd_K": c.netd_K, "netd_reference_K": c.netd_reference_K,
            "nedl_W_per_m2_sr": self.nedl_W_per_m2_sr,
            "supersample": self.supersample, "rate_hz": c.rate_hz,
            # Inverse look-up for clients: T_b = interp(L / emissivity, radiance, temperature).
            "brightness_temperature_table": {
                "temperature_K": T.tolist(),
                "band_radiance_W_per_m2_sr": radiometry.planck_band_radiance(T, c.band_min_um, c.band_max_um).tolist(),
                "note": "blackbody band radiance; divide a measured radiance by emissivity, then interpolate",
            },
        }

    @property
    def renderer(self) -> ThermalRenderer:
        if self._renderer is None:
            self._renderer = ThermalRenderer(self.terrain, self.intrinsics, self.table, self.config.emissivity,
                                             supersample=self.supersample, lod_pixels=self._lod_pixels,
                                             tile_cells=self._tile_cells)
        return self._renderer

    def render_radiance(self, position_m, attitude_wxyz) -> tuple[np.ndarray, RenderStats]:
        """Noise-free band radiance (H, W) float32, W m^-2 sr^-1."""
        T, clearance = validate_pose(self.terrain, position_m, attitude_wxyz)
        return self.renderer.render_radiance(T, clearance)

    def capture(self, t_s: float, position_m, attitude_wxyz, request_id: int, noiseless: bool = False) -> dict:
        radiance, stats = self.render_radiance(position_m, attitude_wxyz)
        rng = None if noiseless else request_rng(self.scene.seed, "thermal", request_id, t_s, position_m, attitude_wxyz)
        data = add_netd_noise(radiance, self.nedl_W_per_m2_sr, rng, noiseless=noiseless)
        if self.output == "brightness_temperature":
            data = self.table.brightness_temperature_K(data / self.config.emissivity).astype(np.float32)
        return {
            "width": self.intrinsics.width_px, "height": self.intrinsics.height_px,
            "dtype": "float32", "unit": self.unit, "data": data,
            "nedl_W_per_m2_sr": self.nedl_W_per_m2_sr,
        }

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.release()
            self._renderer = None
