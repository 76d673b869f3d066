"""Lidar: ray casting on the terrain mesh with open3d's RaycastingScene (Embree).

Paper 2.1.3: point clouds are made "by ray-tracing each of the Lidar beams to
the point where they intersect the DEM surface, and then by introducing some
appropriate level of randomness ... to simulate measurement noise". Here:

Geometry
    All nested terrain levels go into ONE RaycastingScene, each level with the
    square of the next finer level cut out (NestedTerrain.level_mesh(i,
    hole=True)), so a ray meets the finest surface available where it lands.
    The two finest levels (where the ground truth and the landing site live)
    go in at full resolution. Coarser levels are decimated by
    COARSE_LEVEL_STRIDE = 2: on the default scene the regional level (4 m
    cells) becomes 8 m facets. Its ring starts >= 1 km (horizontally) from
    the scene centre; at the ranges it is seen from (>= 1 km) the beams are
    >= 2.7 m apart (20 deg / 128 beams = 2.7 mrad) and >= 1 m wide (1 mrad),
    so the Lidar samples it no finer than the 8 m facets anyway, and the
    height difference of the facets (a few cm of fractal detail) is below the
    range noise. Measured on the default scene (2 shared cores): 18.25 M
    triangles instead of 24.1 M, BVH build 15-27 s, +1.5 GiB resident
    (~84 B per triangle), so the decimation saves ~0.5 GiB and ~5 s. The BVH
    is built once, in the constructor (a first cast forces Embree's lazy
    build), never in a request.

Beams (the model() reply says the same, for clients that rebuild directions)
    Sensor frame: OpenCV optical (x right, y down, z along the boresight).
    flash: an H x W grid; beam (u, v) (column u, row v, integers) points along
        normalize(((u - cx) / f, (v - cy) / f, 1)) with cx = (W - 1) / 2,
        cy = (H - 1) / 2 and f = (W / 2) / tan(fov / 2): fov_rad is the
        horizontal field of view of the pixel edges, as for the cameras.
    scan: a boustrophedon raster of H lines of W beams swept in scan_period_s.
        Beam (column i, line j) points along normalize((tan a_i, tan b_j, 1))
        with a_i = (i - (W - 1) / 2) * step, b_j = (j - (H - 1) / 2) * step
        and step = fov / W (equal angular steps on both axes). Line j is swept
        left to right when j is even, right to left when odd; the beam fired
        k-th is fired at t_s + k * scan_period_s / (W * H), and the frame
        carries those offsets as "time_offset_s" (H x W float32, s after t_s).
        Motion during the scan: a capture may carry the sensor's scene-frame
        "velocity_m_per_s" v and its sensor-frame "angular_rate_rad_per_s" w
        (both optional, zero when left out). Beam k is then fired from the
        pose of its own time t_k = time_offset_s[k]: position p + v t_k and
        attitude R exp([w]x t_k) (constant rates over the scan, R the
        request's sensor-to-scene rotation), and its point is reported in
        the sensor frame of that time, as a real scanner reports it: a client
        de-skews with time_offset_s and its own motion estimate. Flash frames
        are instantaneous and ignore both fields.
    Divergence: each beam is `subrays` rays in the beam's cone of full angle
        beam_divergence_rad: with 1 sub-ray the axis alone; with S >= 2 rays
        on a ring at the cone's half angle / sqrt(2) (the rms radius of a
        uniformly lit disc, so the ring has the footprint's second moment) at
        azimuths 2 pi k / S, measured from the beam's sensor-frame x'-axis
        (x' = normalize(y_sensor x d), y' = d x x'). The beam's range is the
        nearest (return_mode "nearest") or the mean ("mean") of the sub-ray
        ranges that hit; the point is reported along the beam's AXIS at that
        range (a Lidar measures a range, and knows only its nominal direction).

Noise (scenes.seeding.subsystem_rng(scene seed, "lidar", request_id)), all
beams drawn in one go in row-major order: first H*W standard normals (range
noise, sigma range_sigma_m, along the ray), then H*W uniforms (dropout: a beam
is lost when u < dropout_probability). A return is reported when the noisy
range lies in [range_min_m, range_max_m]; otherwise the beam is NaN. The
same request (id) gives bit-identical bytes.

Frame fields: "ranges_m" (H x W float32, NaN where no return; for scan mode
in the spatial layout above), "points_m" (count x 3 float32, the valid
returns in row-major (v, u) order, sensor frame), "count"; scan mode adds
"time_offset_s" (H x W float32).
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from protocol.errors import BAD_FIELD, POSE_INVALID, RequestError
from scenes.frames import quat_to_matrix
from scenes.seeding import subsystem_rng

__all__ = [
    "COARSE_LEVEL_STRIDE",
    "LidarModel",
    "lidar_model_from_scene",
    "beam_directions",
    "beam_time_offsets_s",
    "subray_directions",
    "combine_returns",
    "apply_noise",
    "TerrainRayCaster",
    "default_strides",
    "check_pose_above_terrain",
    "LidarBackend",
]

#: Decimation of levels coarser than the two finest (see the module docstring).
COARSE_LEVEL_STRIDE = 2
MODES = ("flash", "scan")
RETURN_MODES = ("nearest", "mean")


@dataclass(frozen=True)
class LidarModel:
    """The Lidar's parameters, SI units; to_wire() is the hello reply's model."""

    mode: str
    width: int
    height: int
    fov_rad: float
    range_sigma_m: float
    range_min_m: float
    range_max_m: float
    beam_divergence_rad: float
    subrays: int
    dropout_probability: float
    return_mode: str
    scan_period_s: float
    rate_hz: float

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"LidarModel.mode: must be one of {MODES}, got {self.mode!r}")
        if self.return_mode not in RETURN_MODES:
            raise ValueError(f"LidarModel.return_mode: must be one of {RETURN_MODES}, got {self.return_mode!r}")
        for name in ("width", "height", "subrays"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"LidarModel.{name}: must be >= 1, got {getattr(self, name)!r}")
        if not 0.0 < self.fov_rad < math.pi:
            raise ValueError(f"LidarModel.fov_rad: must be in (0, pi), got {self.fov_rad!r}")
        if not 0.0 <= self.range_min_m < self.range_max_m:
            raise ValueError(f"LidarModel: need 0 <= range_min_m < range_max_m, got {self.range_min_m}, {self.range_max_m}")
        if not 0.0 <= self.dropout_probability <= 1.0:
            raise ValueError(f"LidarModel.dropout_probability: must be in [0, 1], got {self.dropout_probability!r}")
        if self.range_sigma_m < 0 or self.beam_divergence_rad < 0:
            raise ValueError("LidarModel: range_sigma_m and beam_divergence_rad must be >= 0, got "
                             f"{self.range_sigma_m}, {self.beam_divergence_rad}")

    # Pinhole of the flash grid (see the module docstring).
    @property
    def f_px(self) -> float:
        return (self.width / 2.0) / math.tan(self.fov_rad / 2.0)

    @property
    def cx_px(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy_px(self) -> float:
        return (self.height - 1) / 2.0

    @property
    def angle_step_rad(self) -> float:
        return self.fov_rad / self.width

    @property
    def beams(self) -> int:
        return self.width * self.height

    def to_wire(self) -> dict[str, Any]:
        d: dict[str, Any] = {k: (float(v) if isinstance(v, float) else v) for k, v in asdict(self).items()}
        d.update(
            frame="optical (x right, y down, z boresight)",
            rays_per_frame=self.beams * self.subrays,
            subray_pattern=("axis only" if self.subrays == 1 else
                            "ring at beam_divergence_rad / (2 sqrt 2) from the axis, azimuths 2 pi k / subrays "
                            "from x' = normalize(y_sensor x d)"),
            noise_seed="subsystem_rng(scene seed, 'lidar', request id): H*W normals, then H*W uniforms",
            motion_during_scan=("flash: instantaneous; scan: beam k fired from p + v t_k, R exp([w]x t_k) with the "
                                "capture's velocity_m_per_s (scene) and angular_rate_rad_per_s (sensor frame), "
                                "points in the sensor frame of t_k"),
        )
        if self.mode == "flash":
            d.update(
                f_px=self.f_px, cx_px=self.cx_px, cy_px=self.cy_px,
                directions="beam (u, v) = normalize(((u - cx_px) / f_px, (v - cy_px) / f_px, 1)), "
                           "u = column 0..width-1, v = row 0..height-1",
            )
        else:
            d.update(
                angle_step_rad=self.angle_step_rad,
                beam_dt_s=self.scan_period_s / self.beams,
                directions="beam (i, j) = normalize((tan a, tan b, 1)), a = (i - (width-1)/2) angle_step_rad, "
                           "b = (j - (height-1)/2) angle_step_rad; line j swept left to right when j is even, "
                           "right to left when odd; k-th beam fired at t_s + k beam_dt_s",
            )
        return d


def lidar_model_from_scene(cfg) -> LidarModel:
    """scene.sensors.lidar (degrees, mrad in the file) -> LidarModel (SI)."""
    return LidarModel(
        mode=cfg.mode,
        width=int(cfg.width_px),
        height=int(cfg.height_px),
        fov_rad=math.radians(cfg.fov_deg),
        range_sigma_m=float(cfg.range_sigma_m),
        range_min_m=float(cfg.range_min_m),
        range_max_m=float(cfg.range_max_m),
        beam_divergence_rad=float(cfg.beam_divergence_mrad) * 1e-3,
        subrays=int(cfg.subrays),
        dropout_probability=float(cfg.dropout_probability),
        return_mode=cfg.return_mode,
        scan_period_s=float(cfg.scan_period_s),
        rate_hz=float(cfg.rate_hz),
    )


# ---------------------------------------------------------------- beam geometry (pure)
def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def beam_directions(m: LidarModel) -> np.ndarray:
    """(H, W, 3) float64 unit beam axes in the sensor frame (module docstring)."""
    if m.mode == "flash":
        u = (np.arange(m.width) - m.cx_px) / m.f_px
        v = (np.arange(m.height) - m.cy_px) / m.f_px
    else:
        u = np.tan((np.arange(m.width) - (m.width - 1) / 2.0) * m.angle_step_rad)
        v = np.tan((np.arange(m.height) - (m.height - 1) / 2.0) * m.angle_step_rad)
    uu, vv = np.meshgrid(u, v)
    return _normalize(np.stack([uu, vv, np.ones_like(uu)], axis=-1))


def beam_time_offsets_s(m: LidarModel) -> np.ndarray:
    """(H, W) float64 firing time of each beam after t_s (zeros for flash)."""
    if m.mode == "flash":
        return np.zeros((m.height, m.width))
    i = np.arange(m.width)
    j = np.arange(m.height)[:, None]
    seq = np.where(j % 2 == 0, i[None, :], m.width - 1 - i[None, :])
    return (j * m.width + seq) * (m.scan_period_s / m.beams)


def subray_directions(axes: np.ndarray, subrays: int, divergence_rad: float) -> np.ndarray:
    """(N, 3) unit beam axes -> (N, S, 3) unit sub-ray directions (module docstring)."""
    axes = np.asarray(axes, dtype=np.float64)
    if subrays == 1 or divergence_rad == 0.0:
        return np.repeat(axes[:, None, :], subrays, axis=1)
    # x' = y_sensor x d is never degenerate for beams within +-85 deg of the boresight.
    x_ax = _normalize(np.cross(np.array([0.0, 1.0, 0.0]), axes))
    y_ax = np.cross(axes, x_ax)
    radius = math.tan(divergence_rad / 2.0) / math.sqrt(2.0)
    phi = 2.0 * math.pi * np.arange(subrays) / subrays
    off = radius * (np.cos(phi)[None, :, None] * x_ax[:, None, :] + np.sin(phi)[None, :, None] * y_ax[:, None, :])
    return _normalize(axes[:, None, :] + off)


def rotate_by_rotvec(vectors: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """Rotate each row of ``vectors`` (N, 3) by the rotation vector in the same row of ``rotvec``
    (N, 3; axis times angle in rad), Rodrigues' formula: exp([rotvec]x) @ vector."""
    v = np.asarray(vectors, dtype=np.float64)
    r = np.asarray(rotvec, dtype=np.float64)
    theta = np.linalg.norm(r, axis=1, keepdims=True)
    small = theta < 1e-12
    k = np.where(small, 0.0, r / np.where(small, 1.0, theta))
    c, s = np.cos(theta), np.sin(theta)
    return v * c + np.cross(k, v) * s + k * np.sum(k * v, axis=1, keepdims=True) * (1.0 - c)


def combine_returns(t_sub_m: np.ndarray, return_mode: str) -> np.ndarray:
    """(N, S) sub-ray ranges (inf: no hit) -> (N,) beam range (inf where no sub-ray hit)."""
    hit = np.isfinite(t_sub_m)
    if return_mode == "nearest":
        return t_sub_m.min(axis=1)
    n = hit.sum(axis=1)
    total = np.where(hit, t_sub_m, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, total / np.maximum(n, 1), np.inf)


def apply_noise(range_true_m: np.ndarray, m: LidarModel, rng: np.random.Generator) -> np.ndarray:
    """(N,) true ranges (inf: no hit) -> measured ranges, NaN where no return.

    Draw order is fixed (N normals, then N uniforms) whatever the parameters,
    so the stream is the same for every request id.
    """
    n = range_true_m.shape[0]
    noise = rng.standard_normal(n)
    lost = rng.random(n) < m.dropout_probability
    measured = range_true_m + m.range_sigma_m * noise
    ok = np.isfinite(range_true_m) & ~lost & (measured >= m.range_min_m) & (measured <= m.range_max_m)
    return np.where(ok, measured, np.nan)


# ---------------------------------------------------------------- the mesh and the BVH
def default_strides(n_levels: int) -> tuple[int, ...]:
    """Full resolution for the two finest levels, COARSE_LEVEL_STRIDE for the rest."""
    return tuple(COARSE_LEVEL_STRIDE if i < n_levels - 2 else 1 for i in range(n_levels))


class TerrainRayCaster:
    """One RaycastingScene over a list of triangle meshes; the BVH is built at construction."""

    def __init__(self, meshes: list[tuple[np.ndarray, np.ndarray]]):
        import open3d as o3d  # deferred: open3d takes ~0.5 s to import

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.triangles = 0
        t0 = time.perf_counter()
        for i, (v, t) in enumerate(meshes):
            v = np.ascontiguousarray(v, dtype=np.float32)
            t = np.ascontiguousarray(t, dtype=np.uint32)
            if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3:
                raise ValueError(f"mesh {i}: vertices must be (V, 3) and triangles (T, 3), got {v.shape}, {t.shape}")
            if len(t) == 0:
                continue
            if t.max() >= len(v):
                raise ValueError(f"mesh {i}: triangle index {int(t.max())} >= vertex count {len(v)}")
            self.scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(t))
            self.triangles += len(t)
        if self.triangles == 0:
            raise ValueError("TerrainRayCaster: no triangles")
        # Embree builds the BVH lazily at the first query: force it here, out of the request path.
        self.cast(np.zeros((1, 3)), np.array([[0.0, 0.0, -1.0]]))
        self.build_s = time.perf_counter() - t0

    @classmethod
    def from_terrain(cls, terrain, strides: tuple[int, ...] | None = None) -> "TerrainRayCaster":
        n = len(terrain.levels)
        strides = default_strides(n) if strides is None else tuple(int(s) for s in strides)
        if len(strides) != n or min(strides) < 1:
            raise ValueError(f"strides: need {n} integers >= 1 (one per level), got {strides}")
        meshes = [terrain.level_mesh(i, hole=i < n - 1, stride=strides[i]) for i in range(n)]
        caster = cls(meshes)
        caster.strides = strides
        return caster

    def cast(self, origins_m: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distance along each unit direction to the first hit (inf: none). float64 (N,)."""
        rays = np.empty((len(directions), 6), dtype=np.float32)
        rays[:, :3] = origins_m
        rays[:, 3:] = directions
        out = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        return out["t_hit"].numpy().astype(np.float64)


# ---------------------------------------------------------------- the backend
def check_pose_above_terrain(terrain, position_m: np.ndarray, sensor: str) -> float:
    """Terrain height under the sensor; RequestError(POSE_INVALID) when off the map or under the surface."""
    p = np.asarray(position_m, dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise RequestError(BAD_FIELD, f"{sensor} capture: position_m must be 3 finite numbers, got {p.tolist()}")
    z = float(np.asarray(terrain.height_m(p[:1], p[1:2]), dtype=np.float64).reshape(-1)[0])
    if not math.isfinite(z):
        xmin, xmax, ymin, ymax = terrain.bounds_m
        raise RequestError(POSE_INVALID, f"{sensor} capture: position_m ({p[0]:.3f}, {p[1]:.3f}) m is off the map "
                           f"(x in [{xmin}, {xmax}], y in [{ymin}, {ymax}] m)")
    if p[2] < z:
        raise RequestError(POSE_INVALID, f"{sensor} capture: position_m z = {p[2]:.3f} m is under the terrain "
                           f"(surface at {z:.3f} m at ({p[0]:.3f}, {p[1]:.3f}))")
    return z


class LidarBackend:
    """The Lidar socket's backend (sensor_server.backends.SensorBackend)."""

    sensor = "lidar"
    models_motion = True    # the daemon passes a capture's velocity and angular rate (scan mode)

    def __init__(self, scene, terrain, *, model: LidarModel | None = None, caster: TerrainRayCaster | None = None,
                 strides: tuple[int, ...] | None = None):
        self.terrain = terrain
        self.seed = int(scene.seed)
        self.lidar = model if model is not None else lidar_model_from_scene(scene.sensors.lidar)
        self.caster = caster if caster is not None else TerrainRayCaster.from_terrain(terrain, strides)
        m = self.lidar
        self._axes = beam_directions(m).reshape(-1, 3)
        self._sub = subray_directions(self._axes, m.subrays, m.beam_divergence_rad).reshape(-1, 3)
        self._t_off = beam_time_offsets_s(m).astype(np.float32)

    def model(self) -> dict[str, Any]:
        d = self.lidar.to_wire()
        d["enabled"] = True
        d["bvh_triangles"] = int(self.caster.triangles)
        return d

    def subray_directions_scene(self, attitude_wxyz) -> np.ndarray:
        """(H*W*S, 3) unit sub-ray directions in the scene frame for this attitude (beam-major order)."""
        return self._sub @ quat_to_matrix(np.asarray(attitude_wxyz, dtype=np.float64)).T

    def ranges(self, position_m: np.ndarray, attitude_wxyz: np.ndarray, request_id: int,
               velocity_m_per_s=None, angular_rate_rad_per_s=None) -> np.ndarray:
        """(H, W) float64 measured ranges, NaN where no return (the raw, in-process call)."""
        m = self.lidar
        check_pose_above_terrain(self.terrain, position_m, "lidar")
        origins, dirs_scene = self.rays_scene(position_m, attitude_wxyz, velocity_m_per_s, angular_rate_rad_per_s)
        t_sub = self.caster.cast(origins, dirs_scene)
        # The unit direction is in float32 on the ray: renormalising is not needed at 1e-7.
        r_true = combine_returns(t_sub.reshape(m.beams, m.subrays), m.return_mode)
        rng = subsystem_rng(self.seed, "lidar", int(request_id))
        return apply_noise(r_true, m, rng).reshape(m.height, m.width)

    def rays_scene(self, position_m, attitude_wxyz, velocity_m_per_s=None, angular_rate_rad_per_s=None):
        """Sub-ray origins ((1, 3), or (H*W*S, 3) for a moving scan) and unit directions (H*W*S, 3), scene frame."""
        p = np.asarray(position_m, dtype=np.float64)
        moving = self.lidar.mode == "scan" and (
            (velocity_m_per_s is not None and np.any(np.asarray(velocity_m_per_s) != 0.0))
            or (angular_rate_rad_per_s is not None and np.any(np.asarray(angular_rate_rad_per_s) != 0.0)))
        if not moving:
            return p[None, :], self.subray_directions_scene(attitude_wxyz)
        S = self.lidar.subrays
        t_k = np.repeat(self._t_off.reshape(-1).astype(np.float64), S)             # (H*W*S,)
        v = np.zeros(3) if velocity_m_per_s is None else np.asarray(velocity_m_per_s, dtype=np.float64)
        w = np.zeros(3) if angular_rate_rad_per_s is None else np.asarray(angular_rate_rad_per_s, dtype=np.float64)
        origins = p[None, :] + t_k[:, None] * v[None, :]
        # R_k = R exp([w]x t_k): rotate each sub-ray in the sensor frame first (Rodrigues), then to the scene.
        rotvec = t_k[:, None] * w[None, :]
        d = rotate_by_rotvec(self._sub, rotvec)
        return origins, d @ quat_to_matrix(np.asarray(attitude_wxyz, dtype=np.float64)).T

    def capture(self, t_s: float, position_m, attitude_wxyz, request_id: int, velocity_m_per_s=None,
                angular_rate_rad_per_s=None) -> dict[str, Any]:
        r = self.ranges(np.asarray(position_m, dtype=np.float64), np.asarray(attitude_wxyz, dtype=np.float64),
                        request_id, velocity_m_per_s, angular_rate_rad_per_s)
        flat = r.reshape(-1)
        valid = np.isfinite(flat)
        points = (self._axes[valid] * flat[valid, None]).astype(np.float32)
        out: dict[str, Any] = {
            "ranges_m": r.astype(np.float32),
            "points_m": points,
            "count": int(valid.sum()),
            "width": self.lidar.width,
            "height": self.lidar.height,
            "mode": self.lidar.mode,
        }
        if self.lidar.mode == "scan":
            out["time_offset_s"] = self._t_off
        return out
