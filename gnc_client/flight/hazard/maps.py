"""Map grids for hazard detection, and the :class:`HazardMaps` record.

Frame and indexing (used by every module of ``gnc_client.flight.hazard``):

* All maps live in the **scene frame**: right-handed, ``+z`` up (local
  vertical at the site), ``x``/``y`` horizontal.  Point clouds must already be
  transformed into it with the *navigation* pose (never the truth).
* A map is an array ``m[i, j]`` with row ``i`` along ``+y`` and column ``j``
  along ``+x``.  Cell ``(i, j)`` covers
  ``x in [x0 + j*cell_m, x0 + (j+1)*cell_m)``, ``y in [y0 + i*cell_m, ...)``,
  and its centre is ``(x0 + (j+0.5)*cell_m, y0 + (i+0.5)*cell_m)`` where
  ``(x0, y0) = origin_m`` is the corner of cell ``(0, 0)``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import cv2
import numpy as np


@dataclass(frozen=True)
class GridSpec:
    """A regular grid in the scene frame (see the module docstring)."""

    origin_m: tuple[float, float]
    cell_m: float
    shape: tuple[int, int]  # (ny, nx)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.cell_m) and self.cell_m > 0):
            raise ValueError(f"GridSpec.cell_m must be finite and > 0, got {self.cell_m!r}")
        if len(self.shape) != 2 or min(self.shape) < 1:
            raise ValueError(f"GridSpec.shape must be two positive ints (ny, nx), got {self.shape!r}")
        if len(self.origin_m) != 2 or not np.all(np.isfinite(self.origin_m)):
            raise ValueError(f"GridSpec.origin_m must be two finite floats, got {self.origin_m!r}")

    @staticmethod
    def centred(centre_xy_m, cell_m: float, shape: tuple[int, int]) -> "GridSpec":
        """Grid of ``shape`` cells whose centre is ``centre_xy_m``."""
        cx, cy = float(centre_xy_m[0]), float(centre_xy_m[1])
        ny, nx = int(shape[0]), int(shape[1])
        return GridSpec((cx - 0.5 * nx * cell_m, cy - 0.5 * ny * cell_m), float(cell_m), (ny, nx))

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the covered area."""
        x0, y0 = self.origin_m
        ny, nx = self.shape
        return (x0, x0 + nx * self.cell_m, y0, y0 + ny * self.cell_m)

    def cell_centres_m(self) -> tuple[np.ndarray, np.ndarray]:
        """1-D arrays (x of columns, y of rows) of the cell centres."""
        x0, y0 = self.origin_m
        ny, nx = self.shape
        return (x0 + (np.arange(nx) + 0.5) * self.cell_m, y0 + (np.arange(ny) + 0.5) * self.cell_m)

    def cell_of(self, xy_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, col, inside) of scene points ``xy_m[..., :2]``."""
        xy = np.asarray(xy_m, dtype=float)
        col = np.floor((xy[..., 0] - self.origin_m[0]) / self.cell_m).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin_m[1]) / self.cell_m).astype(np.int64)
        inside = (row >= 0) & (row < self.shape[0]) & (col >= 0) & (col < self.shape[1])
        return row, col, inside

    def centre_of(self, row, col) -> np.ndarray:
        """Scene xy of cell centres ``(row, col)``, shape (..., 2)."""
        x0, y0 = self.origin_m
        return np.stack([x0 + (np.asarray(col) + 0.5) * self.cell_m,
                         y0 + (np.asarray(row) + 0.5) * self.cell_m], axis=-1)


def grid_points(points_scene_m: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """Grid a point cloud (scene frame, shape (N, 3)) into an elevation map.

    Returns ``(elevation_m, count)``: the mean z of the points falling in each
    cell (NaN where none fell) and the per-cell point count.  Non-finite points
    are dropped (lidar misses arrive as NaN).  Mean, not max: the plane fit
    downstream sees rocks as residuals either way, and the mean averages down
    range noise.
    """
    pts = np.asarray(points_scene_m, dtype=float)
    if pts.size == 0:
        pts = pts.reshape(0, 3)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_scene_m must have shape (N, 3), got {pts.shape}")
    ny, nx = grid.shape
    good = np.all(np.isfinite(pts), axis=1)
    pts = pts[good]
    row, col, inside = grid.cell_of(pts[:, :2])
    flat = (row * nx + col)[inside]
    z = pts[inside, 2]
    count = np.bincount(flat, minlength=ny * nx).reshape(ny, nx)
    zsum = np.bincount(flat, weights=z, minlength=ny * nx).reshape(ny, nx)
    with np.errstate(invalid="ignore", divide="ignore"):
        elevation = np.where(count > 0, zsum / np.maximum(count, 1), np.nan)
    return elevation, count


def disk_offsets(radius_cells: float) -> tuple[np.ndarray, np.ndarray]:
    """Integer (di, dj) offsets of the cells whose centres lie within ``radius_cells``."""
    r = int(np.floor(radius_cells))
    di, dj = np.mgrid[-r:r + 1, -r:r + 1]
    keep = di**2 + dj**2 <= radius_cells**2 + 1e-9
    return di[keep], dj[keep]


def disk_kernel(radius_cells: float) -> np.ndarray:
    """0/1 float kernel of side 2*floor(r)+1 marking :func:`disk_offsets`."""
    r = int(np.floor(radius_cells))
    di, dj = np.mgrid[-r:r + 1, -r:r + 1]
    return (di**2 + dj**2 <= radius_cells**2 + 1e-9).astype(np.float64)


def ellipse_kernel(shape_cells2: np.ndarray) -> np.ndarray:
    """0/1 float kernel of the cells ``d = (col, row)`` offsets with ``d^T S^-1 d <= 1`` for the
    2x2 shape matrix ``S`` (cells^2; a disk of radius r is ``r^2 I``)."""
    S = np.asarray(shape_cells2, dtype=float).reshape(2, 2)
    S = 0.5 * (S + S.T)
    half = np.sqrt(np.clip(np.diag(S), 0.0, None))
    rc, rr = int(np.floor(half[0] + 1e-9)), int(np.floor(half[1] + 1e-9))
    di, dj = np.mgrid[-rr:rr + 1, -rc:rc + 1]
    d = np.stack([dj, di], axis=-1).astype(float)
    q = np.einsum("...i,ij,...j->...", d, np.linalg.inv(S), d)
    return (q <= 1.0 + 1e-9).astype(np.float64)


def hazard_margin_safety(safety: np.ndarray, valid: np.ndarray, radius_cells: float,
                         placement_covariance_cells2: np.ndarray | None = None,
                         placement_sigmas: float = 1.0) -> np.ndarray:
    """Each valid cell's safety becomes the lowest valid safety within the keep-out margin (a grey
    erosion), so that thresholding the result flags the hazards grown by the margin. Invalid
    cells stay NaN and are ignored by their neighbours.

    The margin is a disk of ``radius_cells`` (the sensors' own miss distance) or, with
    ``placement_covariance_cells2`` (the 2x2 horizontal covariance of the map's placement, the
    navigation's at the time of the map, in cells^2 on (x, y)), the ellipse
    ``radius^2 I + placement_sigmas^2 C``: along an axis the navigation knows worse, a flag may
    lie further from its hazard, so it keeps the lander further away. A margin under one cell
    returns the map unchanged."""
    s = np.asarray(safety, dtype=float)
    v = np.asarray(valid, dtype=bool) & np.isfinite(s)
    shape = float(radius_cells) ** 2 * np.eye(2)
    if placement_covariance_cells2 is not None:
        C = np.asarray(placement_covariance_cells2, dtype=float).reshape(2, 2)
        if not np.all(np.isfinite(C)):
            raise ValueError(f"hazard_margin_safety: placement_covariance_cells2 must be finite, got {C.tolist()}")
        w, V = np.linalg.eigh(0.5 * (C + C.T))
        shape = shape + placement_sigmas**2 * (V * np.clip(w, 0.0, None)) @ V.T
    if np.max(np.sqrt(np.clip(np.diag(shape), 0.0, None))) < 1.0:
        return np.where(v, s, np.nan)
    kernel = (disk_kernel(radius_cells) if placement_covariance_cells2 is None
              else ellipse_kernel(shape)).astype(np.uint8)
    low = cv2.erode(np.where(v, s, np.inf).astype(np.float32), kernel, borderType=cv2.BORDER_REPLICATE)
    return np.where(v, np.minimum(s, low.astype(float)), np.nan)


@dataclass(frozen=True)
class HazardMaps:
    """Everything one HDA cycle knows about the terrain, on one grid.

    Frame: ``frame`` ("scene", +z up); ``origin_m`` is the corner of cell
    (0, 0); rows along +y, columns along +x (see module docstring).
    Safety maps are crisp fuzzy scores in [0, 1] (1 = safe), NaN where the
    sensor saw nothing; ``*_valid`` masks say where a value is meaningful.
    ``goodness`` is on the paper's 0 (very good) .. 8 (unsafe) scale.
    """

    cell_m: float
    origin_m: tuple[float, float]
    shape: tuple[int, int]
    # lidar
    elevation_m: np.ndarray
    slope_rad: np.ndarray
    roughness_m: np.ndarray
    lidar_valid: np.ndarray
    # camera / thermal features (intensity variance is on the median-normalised image)
    camera_variance: np.ndarray
    thermal_variance: np.ndarray
    rock_density: np.ndarray          # fused: area fraction of the lander footprint covered by blocks
    rock_density_camera: np.ndarray
    rock_density_thermal: np.ndarray
    camera_valid: np.ndarray
    thermal_valid: np.ndarray
    # safety reasoning
    safety_lidar: np.ndarray
    safety_camera: np.ndarray
    safety_thermal: np.ndarray
    safety: np.ndarray                # fused
    safety_valid: np.ndarray
    # landing reasoning
    reach_distance: np.ndarray        # normalised ellipse distance d (0 centre, 1 edge)
    reach_class: np.ndarray           # int8: 0 U, 1 M, 2 R
    science: np.ndarray               # crisp interest in [0, 1]
    science_excluded: np.ndarray      # inside a planetary-protection radius
    goodness: np.ndarray              # 0 very good .. 8 unsafe
    frame: str = "scene"
    blocks: tuple = ()                # detected blocks (camera.Block / thermal.Block)
    info: Mapping[str, float] = field(default_factory=dict)

    @property
    def grid(self) -> GridSpec:
        return GridSpec(self.origin_m, self.cell_m, self.shape)

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        return self.grid.extent_m


def rasterise_disks(centres_xy_m: np.ndarray, radii_m: np.ndarray, grid: GridSpec) -> np.ndarray:
    """Boolean map of the cells whose centre lies inside any of the given disks.

    Each disk is cut into the map rows it covers; on each row it covers one run of columns,
    found in closed form, and the runs are painted with a difference array. The cost is the
    number of (disk, row) pairs, at most disks x rows: a thermal anomaly seen from 1600 m can
    be a disk hundreds of metres across, and a square of candidate cells per disk set by the
    largest radius took 8 s for 170 of them.
    """
    ny, nx = grid.shape
    c = np.asarray(centres_xy_m, dtype=float).reshape(-1, 2) if np.size(centres_xy_m) else np.zeros((0, 2))
    r = np.asarray(radii_m, dtype=float).reshape(-1)
    if c.shape[0] == 0:
        return np.zeros((ny, nx), dtype=bool)
    if r.shape[0] != c.shape[0]:
        raise ValueError(f"rasterise_disks: {c.shape[0]} centres but {r.shape[0]} radii")
    keep = np.all(np.isfinite(c), axis=1) & np.isfinite(r) & (r >= 0)
    c, r = c[keep], r[keep]
    x0, y0 = grid.origin_m
    cm = grid.cell_m
    # rows whose centre y0 + (row + 0.5) cm is within r of the disk's centre
    row_lo = np.maximum(np.ceil((c[:, 1] - r - y0) / cm - 0.5), 0).astype(np.int64)
    row_hi = np.minimum(np.floor((c[:, 1] + r - y0) / cm - 0.5), ny - 1).astype(np.int64)
    n_rows = np.maximum(row_hi - row_lo + 1, 0)
    disk = np.repeat(np.arange(len(r)), n_rows)
    first = np.cumsum(n_rows) - n_rows
    row = row_lo[disk] + (np.arange(disk.size) - first[disk])
    dy = y0 + (row + 0.5) * cm - c[disk, 1]
    half = np.sqrt(np.maximum(r[disk] ** 2 - dy * dy, 0.0))
    col_lo = np.maximum(np.ceil((c[disk, 0] - half - x0) / cm - 0.5), 0).astype(np.int64)
    col_hi = np.minimum(np.floor((c[disk, 0] + half - x0) / cm - 0.5), nx - 1).astype(np.int64)
    run = col_lo <= col_hi
    diff = np.zeros((ny, nx + 1), dtype=np.int32)
    np.add.at(diff, (row[run], col_lo[run]), 1)
    np.add.at(diff, (row[run], col_hi[run] + 1), -1)
    return np.cumsum(diff[:, :nx], axis=1) > 0


def footprint_fraction(mask: np.ndarray, cell_m: float, footprint_radius_m: float) -> np.ndarray:
    """Fraction of each cell's disk footprint that ``mask`` covers (0..1)."""
    import cv2  # local: keeps maps importable without OpenCV for schema-only users

    k = disk_kernel(footprint_radius_m / cell_m)
    k = k / k.sum()
    return cv2.filter2D(mask.astype(np.float32), cv2.CV_32F, k.astype(np.float32),
                        borderType=cv2.BORDER_CONSTANT).astype(np.float64)
