"""Off-screen rendering of the optical and thermal cameras (moderngl over EGL).

Backends for the sensor daemon (sensor_server.backends.SensorBackend):

    CameraBackend(scene, terrain, *, detail=True, lod_pixels=4.0, tile_cells=64)
    ThermalBackend(scene, terrain, *, output="radiance", supersample=4, ...)

Both build their GL context lazily in the first capture() (the daemon's
worker thread) and must then be called from that thread only. ``terrain`` is
a sensor_server.terrain.NestedTerrain (or anything with the same levels and
height_m). Modules: context (EGL), terrain_gpu (upload, tiles, LOD), camera,
thermal, radiometry (Planck, lunar-Lambert, radiance -> electrons), noise
(detector), raycast, synthetic (analytic terrains for tests).
"""
from .camera import (CameraBackend, CameraIntrinsics, CameraRenderer, OpticalShading, RenderStats,
                     gl_projection_matrix, gl_rows_to_image)
from .context import create_egl_context
from .thermal import ThermalBackend, ThermalRenderer

__all__ = [
    "CameraBackend",
    "ThermalBackend",
    "CameraIntrinsics",
    "CameraRenderer",
    "ThermalRenderer",
    "OpticalShading",
    "RenderStats",
    "gl_projection_matrix",
    "gl_rows_to_image",
    "create_egl_context",
]
