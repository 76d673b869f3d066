"""The interface between the sensor daemon's socket layer and the things that compute.

Contract (what the daemon relies on; the terrain, render and Lidar code implement it)
----------------------------------------------------------------------------------
A backend serves one socket. The daemon calls model() and capture() (heights(),
scene_metadata(), hazard_patch() on the truth socket) of one backend from one and
the same worker thread (one thread per sensor, for the whole life of the daemon,
or of a worker process with `serve --workers N`, each building its own
backends), so an OpenGL context created lazily in the first call stays valid and
backends need no locks of their own. Different sensors run in parallel threads.
prior_map() runs on a thread of its own (so that a slow map never delays
captures), possibly while capture() runs: it must not touch the GL context or
state capture() changes.

SensorBackend (camera, thermal, lidar):
    sensor: str                 "camera" | "thermal" | "lidar"
    model() -> dict             sensor parameters with units, sent in the hello
                                reply. camera/thermal: at least width, height
                                (int px), fx_px, fy_px, cx_px, cy_px (OpenCV
                                pinhole, px). Called once at start-up.
    capture(t_s, position_m, attitude_wxyz, request_id) -> dict
        t_s: float; position_m: float64 (3,) sensor origin in the scene frame;
        attitude_wxyz: float64 (4,) unit quaternion rotating sensor-frame
        (OpenCV optical: x right, y down, z forward) vectors into the scene frame,
        as sent (|q| within 1e-6 of 1). request_id: the request's id, to seed
        noise: derive noise from (scene seed, sensor, request_id) so an
        identical request gives bit-identical output (SPEC.md 9). Never use a
        global RNG or the frame counter for noise.
        Returns the sensor-specific frame fields (SPEC.md 5.4):
            camera/thermal: {"width", "height", "dtype", "data"} with data a
                numpy array (H, W) or (H, W, C) of uint8/uint16/float32 (dtype may
                be left out: it is read off the array); thermal also "unit"
                (e.g. "K") and optionally "scale", "offset";
            lidar: {"points_m": float32 (N, 3) in the sensor frame} (count is
                filled in), flash mode also {"ranges_m": float32 (H, W), NaN
                where no return} (width/height are filled in).
        Extra keys are passed through (plain msgpack data or numpy arrays).
        Numpy float32/uint8/uint16 arrays become little-endian bin; numpy
        scalars become numbers; any other array dtype is an internal error.
        Raise RequestError(POSE_INVALID, "...") when the pose is under the
        terrain or off the map, RequestError(BAD_FIELD, ...) for other bad
        requests. Any other exception becomes an "internal" error reply; the
        daemon stays up.

PriorMapSource (optional, camera only): the orbital reconnaissance products
the lander carries (SPEC.md 5.13); a camera backend without it answers
prior_map with unknown_op. sensor_server/app.py adds it to the real camera
(sensor_server.orbital.orbital_products).
    prior_map(centre_m, extent_m, spacing_m, sun_azimuth_deg, sun_elevation_deg, request_id) -> dict
        centre_m: float64 (2,) scene (x, y); extent_m, spacing_m: float m (> 0,
        at most 4096 cells a side: checked by the protocol); sun angles in
        degrees (elevation in [-90, 90]) of the orbital image; request_id seeds
        the products' noise (scene seed, "prior_map", id).
        Returns keys origin_m [x_min, y_min], spacing_m, image float32 (H, W)
        (radiance, W m^-2 sr^-1), dem_m float32 (H, W), dem_sigma_m float,
        sun_direction_scene unit [x, y, z]; row i, column j is centred at
        origin + ((j + .5) s, (i + .5) s), rows from south to north. Extra keys
        (plain data or float32/uint8/uint16 arrays) pass through, sorted.
        Raise RequestError(POSE_INVALID, ...) for a square off the map,
        BAD_FIELD for a spacing the products cannot have.

TruthBackend (truth socket, scoring only):
    sensor: str = "truth"
    model() -> dict             may be empty; sent in the hello reply.
    heights(xy_m: float64 (N, 2)) -> float64 or float32 (N,) terrain height z_m
                                at scene (x, y), NaN off the map.
    scene_metadata() -> dict    keys: target_m [x,y,z]; plume_sources_m [[x,y,z],..];
                                extent_m [x_min, y_min, x_max, y_max];
                                sun_direction_scene unit [x,y,z] toward the sun;
                                levels [ {name, cell_m, extent_m, ...}, ... ];
                                lander_footprint {...}; extra keys pass through.
    hazard_patch(centre_m: (2,), size_m: float, cell_m: float | None) -> dict
                                keys: origin_m [x_min, y_min], cell_m, mask
                                uint8 (H, W) 1 = hazard, slope_rad float32 (H, W);
                                row i, column j is centred at origin +
                                ((j + .5) cell_m, (i + .5) cell_m). Extra
                                arrays (e.g. roughness_m) pass through.
                                Raise RequestError(POSE_INVALID, ...) for a
                                patch off the map, BAD_FIELD for one too big.
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from protocol.errors import BAD_FIELD, INTERNAL, POSE_INVALID, RequestError

__all__ = [
    "SensorBackend",
    "PriorMapSource",
    "TruthBackend",
    "RequestError",
    "POSE_INVALID",
    "BAD_FIELD",
    "INTERNAL",
    "CAPTURE_SENSORS",
    "ALL_SENSORS",
    "check_backends",
]

CAPTURE_SENSORS = ("camera", "thermal", "lidar")
ALL_SENSORS = CAPTURE_SENSORS + ("truth",)


@runtime_checkable
class SensorBackend(Protocol):
    sensor: str

    def model(self) -> dict[str, Any]: ...

    def capture(self, t_s: float, position_m: np.ndarray, attitude_wxyz: np.ndarray, request_id: int) -> dict[str, Any]: ...


@runtime_checkable
class PriorMapSource(Protocol):
    """Optional on the camera backend: the orbital prior map (module docstring)."""

    def prior_map(self, centre_m: np.ndarray, extent_m: float, spacing_m: float, sun_azimuth_deg: float,
                  sun_elevation_deg: float, request_id: int) -> dict[str, Any]: ...


@runtime_checkable
class TruthBackend(Protocol):
    sensor: str

    def model(self) -> dict[str, Any]: ...

    def heights(self, xy_m: np.ndarray) -> np.ndarray: ...

    def scene_metadata(self) -> dict[str, Any]: ...

    def hazard_patch(self, centre_m: np.ndarray, size_m: float, cell_m: float | None) -> dict[str, Any]: ...


def check_backends(backends: Any) -> dict[str, Any]:
    """Validate a {sensor: backend} mapping at start-up; raise ValueError naming the problem."""
    if not hasattr(backends, "items"):
        raise ValueError(f"backends must be a mapping sensor -> backend, got {type(backends).__name__}")
    out: dict[str, Any] = {}
    for name, backend in backends.items():
        if name not in ALL_SENSORS:
            raise ValueError(f"backends: unknown sensor {name!r}; expected one of {', '.join(ALL_SENSORS)}")
        if getattr(backend, "sensor", None) != name:
            raise ValueError(f"backends[{name!r}].sensor is {getattr(backend, 'sensor', None)!r}, expected {name!r}")
        wanted = TruthBackend if name == "truth" else SensorBackend
        if not isinstance(backend, wanted):
            methods = "model, heights, scene_metadata, hazard_patch" if name == "truth" else "model, capture"
            raise ValueError(f"backends[{name!r}] ({type(backend).__name__}) lacks the {wanted.__name__} methods ({methods})")
        if name == "camera" and hasattr(backend, "prior_map") and not callable(backend.prior_map):
            raise ValueError(f"backends['camera'].prior_map is not callable ({type(backend.prior_map).__name__})")
        out[name] = backend
    if not out:
        raise ValueError("backends: at least one sensor is needed")
    return out
