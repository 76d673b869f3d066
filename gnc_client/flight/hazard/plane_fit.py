"""Per-cell plane fits over the lander footprint: slope and roughness (paper eqs. 23-24).

Two estimators share one output type, :class:`PlaneFit`:

* :func:`fit_planes_lmeds`, least median of squares (Rousseeuw 1984), the
  paper's estimator.  Robust to up to ~50 % outliers (rocks, lidar spikes).
* :func:`fit_planes_ls`, ordinary least squares from footprint moments
  computed by nine 2-D filters, O(cells) in numpy terms; this is the one the
  landing loop runs every HDA cycle.

Plane model per cell, in local metric offsets (dx, dy) from the cell centre:
``z = a*dx + b*dy + c``; ``c`` is therefore the fitted elevation at the cell
centre.  Slope (eq. 23) is ``acos(1 / sqrt(a^2 + b^2 + 1))``.

Roughness choice (eq. 24 gives the residual ``|d - (a x + b y + c)|``; a
footprint needs one number):

* LMedS: ``max |r|`` over every valid footprint point, measured from the cell's
  own robust plane.  Outliers are *excluded from the fit* but *included in the
  roughness*: a rock is exactly what must not tilt the plane yet must be
  reported.  Holes count like rocks (a footpad over a pit tips the lander too).
  ``roughness="max_positive"`` reports only protrusions above the plane.
* LS (fast): eq. 24 evaluated at every cell against that cell's own footprint
  plane, then the maximum of ``|r|`` over the footprint (a grey dilation).
  This is O(cells); it is not identical to the LMedS definition (the LS plane
  of a rock cell is pulled up by ~h/n), which the comparison tests quantify.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .maps import disk_kernel, disk_offsets


@dataclass(frozen=True)
class PlaneFit:
    """Per-cell plane fit results, all arrays of the map's shape."""

    a: np.ndarray            # dz/dx (x along columns)
    b: np.ndarray            # dz/dy (y along rows)
    c_m: np.ndarray          # fitted elevation at the cell centre
    slope_rad: np.ndarray
    roughness_m: np.ndarray
    valid: np.ndarray        # enough footprint points and a well-posed fit
    n_points: np.ndarray     # valid footprint points per cell


def slope_from_gradient(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Eq. (23): angle between the plane normal and +z."""
    return np.arccos(1.0 / np.sqrt(a * a + b * b + 1.0))


def lmeds_trials(p_success: float, inlier_frac: float) -> int:
    """N = log(1 - P) / log(1 - w^3): trials for P confidence of one all-inlier triple.

    ``w`` is the inlier fraction (the brief's/domain-facts' ``eps``).
    """
    if not (0.0 < p_success < 1.0):
        raise ValueError(f"p_success must be in (0, 1), got {p_success!r}")
    if not (0.0 < inlier_frac <= 1.0):
        raise ValueError(f"inlier_frac must be in (0, 1], got {inlier_frac!r}")
    if inlier_frac == 1.0:
        return 1
    return int(np.ceil(np.log(1.0 - p_success) / np.log(1.0 - inlier_frac**3)))


def _check_inputs(elevation_m: np.ndarray, cell_m: float, footprint_radius_m: float) -> np.ndarray:
    z = np.asarray(elevation_m, dtype=np.float64)
    if z.ndim != 2:
        raise ValueError(f"elevation_m must be 2-D, got shape {z.shape}")
    if not (cell_m > 0):
        raise ValueError(f"cell_m must be > 0, got {cell_m!r}")
    if not (footprint_radius_m >= cell_m):
        raise ValueError(f"footprint_radius_m ({footprint_radius_m!r}) must be >= cell_m ({cell_m!r})")
    return z


def footprint_windows(elevation_m: np.ndarray, radius_cells: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Footprint samples of every cell: ``(Z (ny*nx, K), di (K,), dj (K,))``.

    Built from a strided view of the NaN-padded map, so cells on the border see
    NaN (missing) where the footprint leaves the map.
    """
    di, dj = disk_offsets(radius_cells)
    r = int(np.floor(radius_cells))
    padded = np.pad(elevation_m, r, mode="constant", constant_values=np.nan)
    win = sliding_window_view(padded, (2 * r + 1, 2 * r + 1))
    Z = win[:, :, di + r, dj + r]  # fancy index: one copy (ny, nx, K)
    return Z.reshape(-1, di.size), di, dj


def _finish(a, b, c, rough, valid, n, shape) -> PlaneFit:
    a = np.where(valid, a, np.nan).reshape(shape)
    b = np.where(valid, b, np.nan).reshape(shape)
    c = np.where(valid, c, np.nan).reshape(shape)
    rough = np.where(valid, rough, np.nan).reshape(shape)
    return PlaneFit(a=a, b=b, c_m=c, slope_rad=slope_from_gradient(a, b), roughness_m=rough,
                    valid=valid.reshape(shape), n_points=n.reshape(shape))


def fit_planes_lmeds(elevation_m: np.ndarray, cell_m: float, footprint_radius_m: float,
                     rng: np.random.Generator, *, p_success: float = 0.99,
                     inlier_frac: float = 0.5, refit: bool = True,
                     min_points_frac: float = 0.5, roughness: str = "max_abs",
                     max_trials: int = 200) -> PlaneFit:
    """Least-median-of-squares plane per cell over a disk footprint, all cells at once.

    Each trial draws ONE random non-collinear triple of footprint offsets that
    every cell uses (its own samples at those offsets): the 3x3 system is then
    the same matrix for all cells, so a trial is one matrix product plus one
    partition for the median.  The randomness LMedS needs is across trials for
    a given cell, which this keeps; a cell whose triple hits missing data
    simply skips that trial.  The plane with the smallest median squared
    residual wins; with ``refit`` it is refined by least squares on the
    inliers ``|r| < 2.5 sigma``, ``sigma = 1.4826 (1 + 5/(n - 3)) sqrt(med r^2)``.
    """
    if roughness not in ("max_abs", "max_positive"):
        raise ValueError(f"roughness must be 'max_abs' or 'max_positive', got {roughness!r}")
    z = _check_inputs(elevation_m, cell_m, footprint_radius_m)
    shape = z.shape
    radius_cells = footprint_radius_m / cell_m
    finite = np.isfinite(z)
    z_ref = float(np.mean(z[finite])) if finite.any() else 0.0
    Z, di, dj = footprint_windows(z - z_ref, radius_cells)
    K = di.size
    dx = (dj * cell_m).astype(np.float64)
    dy = (di * cell_m).astype(np.float64)
    A_all = np.stack([dx, dy, np.ones(K)], axis=1)  # (K, 3)

    # The random triples, shared by all cells (non-collinear: |det| is twice
    # the triangle area, in m^2).
    n_trials = min(max_trials, lmeds_trials(p_success, inlier_frac))
    triples, minvs = [], []
    attempts = 0
    while len(triples) < n_trials and attempts < 20 * n_trials:
        attempts += 1
        idx = rng.choice(K, size=3, replace=False)
        M = A_all[idx]
        if abs(np.linalg.det(M)) >= 0.5 * cell_m * cell_m:
            triples.append(idx)
            minvs.append(np.linalg.inv(M))

    C = Z.shape[0]
    coef = np.zeros((C, 3))
    best_med = np.full(C, np.inf)
    n = np.zeros(C, dtype=np.int64)
    rough = np.full(C, np.nan)
    # Chunks of cells keep the (chunk, K) work arrays in cache across all
    # trials.  Products with an inner dimension of 3 are written as broadcasts:
    # a threaded BLAS call on such skinny shapes is slower than numpy's loops
    # (8x on a busy 2-core machine, measured).
    chunk = 4096
    for c0 in range(0, C, chunk):
        sl = slice(c0, min(C, c0 + chunk))
        coef[sl], best_med[sl], n[sl], rough[sl] = _lmeds_chunk(
            Z[sl], dx, dy, triples, minvs, refit=refit, roughness=roughness)
    valid = (n >= max(6, int(np.ceil(min_points_frac * K)))) & np.isfinite(best_med)
    return _finish(coef[:, 0], coef[:, 1], coef[:, 2] + z_ref, rough, valid, n, shape)


def _lmeds_chunk(Z, dx, dy, triples, minvs, *, refit: bool, roughness: str):
    """LMedS over the footprint samples ``Z`` (cells, K) of one chunk of cells."""
    V = np.isfinite(Z)
    n = V.sum(axis=1)
    Zf = np.where(V, Z, 0.0)
    K = Z.shape[1]
    # Missing samples get -1 (first half) or +inf (second half) so the fixed
    # order statistic (K-1)//2 is the median of the *valid* samples of each cell.
    miss = ~V
    any_missing = bool(miss.any())
    if any_missing:
        miss_rank = np.cumsum(miss, axis=1)
        fill32 = np.where(miss_rank <= (miss.sum(axis=1, keepdims=True) // 2), -1.0, np.inf).astype(np.float32)
    kth = (K - 1) // 2
    # The trial loop runs in float32: residuals relative to the map mean are far
    # inside its relative precision at centimetre level; the refit is float64.
    Zf32 = Zf.astype(np.float32)
    dx32 = dx.astype(np.float32)
    dy32 = dy.astype(np.float32)
    best_med = np.full(Z.shape[0], np.inf, dtype=np.float32)
    best = np.zeros((Z.shape[0], 3))
    # Work buffers are allocated once: fresh (cells x K) temporaries cost a
    # page-faulting mmap each, which measured 5 ms of an otherwise 0.1 ms add.
    R2 = np.empty_like(Zf32)
    tmp = np.empty_like(Zf32)
    below = np.empty(Zf32.shape, dtype=bool)
    for idx, Mi in zip(triples, minvs):
        zi = Zf[:, idx]
        cf = zi[:, 0:1] * Mi[:, 0] + zi[:, 1:2] * Mi[:, 1] + zi[:, 2:3] * Mi[:, 2]  # (cells, 3) = Mi @ z
        ok = V[:, idx].all(axis=1)
        c32 = cf.astype(np.float32)
        np.multiply(c32[:, 0:1], dx32, out=R2)
        np.multiply(c32[:, 1:2], dy32, out=tmp)
        np.add(R2, tmp, out=R2)
        np.add(R2, c32[:, 2:3], out=R2)
        np.subtract(Zf32, R2, out=R2)
        np.multiply(R2, R2, out=R2)
        if any_missing:
            np.copyto(R2, fill32, where=miss)
        # median < best  <=>  more than kth residuals below best: a comparison
        # and a count for every cell, the partition only where the plane improves.
        np.less(R2, best_med[:, None], out=below)
        better = ok & (np.count_nonzero(below, axis=1) > kth)
        if better.any():
            rows = np.nonzero(better)[0]
            best_med[rows] = np.partition(R2[rows], kth, axis=1)[:, kth]
            best[rows] = cf[rows]
    best_med = best_med.astype(np.float64)

    def resid(cf):
        return Zf - (cf[:, 0:1] * dx + cf[:, 1:2] * dy + cf[:, 2:3])

    coef = best
    if refit:
        R = resid(coef)
        dof = np.maximum(n - 3, 1)
        sigma = 1.4826 * (1.0 + 5.0 / dof) * np.sqrt(np.maximum(best_med, 0.0))
        W = (V & (np.abs(R) <= 2.5 * sigma[:, None] + 1e-9)).astype(np.float64)
        # Weighted normal equations per cell (the six distinct moments, then rhs).
        Wx, Wy = W * dx, W * dy
        s1, sx, sy = W.sum(1), Wx.sum(1), Wy.sum(1)
        sxx, sxy, syy = (Wx * dx).sum(1), (Wx * dy).sum(1), (Wy * dy).sum(1)
        WZ = W * Zf
        rhs = np.stack([(WZ * dx).sum(1), (WZ * dy).sum(1), WZ.sum(1)], axis=1)
        N = np.stack([np.stack([sxx, sxy, sx], 1), np.stack([sxy, syy, sy], 1), np.stack([sx, sy, s1], 1)], 1)
        det = np.linalg.det(N)
        scale = np.maximum(sxx * syy * s1, 1e-300)
        solvable = (s1 >= 3) & (det > 1e-9 * scale)
        Ns = np.where(solvable[:, None, None], N, np.eye(3))
        ref = np.linalg.solve(Ns, rhs[:, :, None])[:, :, 0]
        coef = np.where(solvable[:, None], ref, coef)
    R = resid(coef)
    if roughness == "max_abs":
        rough = np.max(np.where(V, np.abs(R), -np.inf), axis=1)
    else:
        rough = np.maximum(np.max(np.where(V, R, -np.inf), axis=1), 0.0)
    rough = np.where(n > 0, rough, np.nan)
    return coef, best_med, n, rough


def fit_planes_ls(elevation_m: np.ndarray, cell_m: float, footprint_radius_m: float, *,
                  min_points_frac: float = 0.5) -> PlaneFit:
    """Least-squares plane per cell over the same disk footprint, via moment filters.

    The nine footprint sums (1, dx, dy, dx^2, dx dy, dy^2 of the valid mask;
    z, z dx, z dy of the data) come from float32 ``cv2.filter2D`` correlations with
    fixed kernels, then a closed-form 3x3 solve per cell (Cramer's rule, as
    array arithmetic).  Missing cells (NaN) carry zero weight.
    """
    z = _check_inputs(elevation_m, cell_m, footprint_radius_m)
    shape = z.shape
    radius_cells = footprint_radius_m / cell_m
    w = np.isfinite(z)
    z_ref = float(np.mean(z[w])) if w.any() else 0.0
    wz = np.where(w, z - z_ref, 0.0)
    wf = w.astype(np.float64)
    disk = disk_kernel(radius_cells)
    r = disk.shape[0] // 2
    di, dj = np.mgrid[-r:r + 1, -r:r + 1]
    kx = disk * dj * cell_m
    ky = disk * di * cell_m

    def f(src, ker):
        # float32 correlation is ~30x faster than float64 in OpenCV (SIMD); the
        # data are centred on the map mean, so its rounding (~1e-7 of the map's
        # relief per term) stays far below lidar noise.  The solve is float64.
        return cv2.filter2D(src, cv2.CV_32F, ker.astype(np.float32),
                            borderType=cv2.BORDER_CONSTANT).astype(np.float64)

    wf32 = wf.astype(np.float32)
    wz32 = wz.astype(np.float32)
    S1, Sx, Sy = f(wf32, disk), f(wf32, kx), f(wf32, ky)
    Sxx, Sxy, Syy = f(wf32, kx * dj * cell_m), f(wf32, kx * di * cell_m), f(wf32, ky * di * cell_m)
    Sz, Sxz, Syz = f(wz32, disk), f(wz32, kx), f(wz32, ky)
    # | Sxx Sxy Sx | |a|   |Sxz|
    # | Sxy Syy Sy | |b| = |Syz|
    # | Sx  Sy  S1 | |c|   |Sz |
    m00, m01, m02, m11, m12, m22 = Sxx, Sxy, Sx, Syy, Sy, S1
    c00 = m11 * m22 - m12 * m12
    c01 = m02 * m12 - m01 * m22
    c02 = m01 * m12 - m02 * m11
    c11 = m00 * m22 - m02 * m02
    c12 = m01 * m02 - m00 * m12
    c22 = m00 * m11 - m01 * m01
    det = m00 * c00 + m01 * c01 + m02 * c02
    K = int(disk.sum())
    valid = (S1 >= max(6, int(np.ceil(min_points_frac * K))) - 0.5)
    valid &= np.abs(det) > 1e-9 * (cell_m ** 4) * np.maximum(S1, 1.0) ** 3
    safe_det = np.where(valid, det, 1.0)
    a = (c00 * Sxz + c01 * Syz + c02 * Sz) / safe_det
    b = (c01 * Sxz + c11 * Syz + c12 * Sz) / safe_det
    c = (c02 * Sxz + c12 * Syz + c22 * Sz) / safe_det
    # Eq. (24) at each cell against its own plane (dx = dy = 0 there: plane = c),
    # then the worst value inside the footprint.
    r0 = np.where(valid & w, np.abs(wz - c), 0.0).astype(np.float32)
    rough = cv2.dilate(r0, disk.astype(np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float64)
    return _finish(a.ravel(), b.ravel(), (c + z_ref).ravel(), rough.ravel(), valid.ravel(), S1.round().astype(np.int64).ravel(), shape)
