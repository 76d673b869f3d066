"""Point-to-plane ICP between consecutive Lidar clouds (the velocity aid).

Written on scipy's cKDTree rather than open3d's ``registration_icp``: open3d 0.20's ICP is not
bit-reproducible (its parallel reductions give a different transform from run to run on the same
clouds, with ``OMP_NUM_THREADS=1`` too), and a run must give the same bytes for the same seed.
The filter needs the rigid transform and its information matrix, which the point-to-plane
normal equations give directly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .geometry import so3_exp


@dataclass(frozen=True)
class IcpResult:
    R: np.ndarray                  # rotation of source in target frame
    t: np.ndarray                  # translation: p_target = R p_source + t
    covariance: np.ndarray         # (6,6) of [rotation vector, translation], residual-scaled
    rms_m: float
    n_pairs: int
    converged: bool


def estimate_normals(points: np.ndarray, tree: cKDTree, k: int = 10) -> np.ndarray:
    """Unit normals by PCA over the k nearest neighbours (batched eigen-decomposition)."""
    k = min(k, len(points))
    _, idx = tree.query(points, k=k)
    nb = points[idx]                                   # (N,k,3)
    c = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", c, c)
    _, vec = np.linalg.eigh(cov)
    return vec[:, :, 0]                                # smallest eigenvalue's vector


def point_to_plane_icp(source: np.ndarray, target: np.ndarray, R0: np.ndarray | None = None,
                       t0: np.ndarray | None = None, iterations: int = 15, max_pair_distance_m: float | None = None,
                       tol: float = 1e-6, settled_step: float = 0.0) -> IcpResult:
    """Align ``source`` (N,3) to ``target`` (M,3).  Degenerate directions (sliding on a plane)
    show up as large entries of the returned covariance, not as an error.

    Nearest-neighbour re-pairing on noisy clouds makes the last steps dither at the 1e-4 level,
    so a run that ends with a step under ``settled_step`` (rad and m) may also count as converged
    (off by default: on the sliding directions of a canyon such a "settled" fit is biased)."""
    src = np.asarray(source, float).reshape(-1, 3)
    tgt = np.asarray(target, float).reshape(-1, 3)
    src = src[np.all(np.isfinite(src), axis=1)]
    tgt = tgt[np.all(np.isfinite(tgt), axis=1)]
    R = np.eye(3) if R0 is None else np.asarray(R0, float).copy()
    t = np.zeros(3) if t0 is None else np.asarray(t0, float).copy()
    big = np.eye(6) * 1e6
    if len(src) < 20 or len(tgt) < 20:
        return IcpResult(R, t, big, float("inf"), 0, False)
    tree = cKDTree(tgt)
    normals = estimate_normals(tgt, tree)
    converged = False
    A = np.zeros((0, 6))
    r = np.zeros(0)
    step = np.inf
    for _ in range(iterations):
        p = src @ R.T + t
        dist, j = tree.query(p)
        gate = max_pair_distance_m if max_pair_distance_m is not None else 3.0 * np.median(dist) + 1e-6
        ok = dist <= gate
        if ok.sum() < 20:
            return IcpResult(R, t, big, float("inf"), int(ok.sum()), False)
        p, q, n = p[ok], tgt[j[ok]], normals[j[ok]]
        r = np.einsum("ij,ij->i", p - q, n)
        # linearised: r + n . (dphi x p + dt) = 0 -> rows [p x n, n]
        A = np.hstack([np.cross(p, n), n])
        JtJ = A.T @ A
        dx = -np.linalg.solve(JtJ + 1e-9 * np.trace(JtJ) * np.eye(6), A.T @ r)
        dR = so3_exp(dx[:3])
        R = dR @ R
        t = dR @ t + dx[3:]
        step = float(np.linalg.norm(dx))
        if step < tol:
            converged = True
            break
    converged = converged or step < settled_step
    sigma2 = float(np.mean(r**2)) if len(r) else float("inf")
    JtJ = A.T @ A
    cov = sigma2 * np.linalg.pinv(JtJ + 1e-12 * max(np.trace(JtJ), 1.0) * np.eye(6))
    # directions the geometry does not constrain: put a large variance instead of the pinv's 0
    w, V = np.linalg.eigh(JtJ)
    weak = w < 1e-6 * max(w.max(), 1e-12)
    if np.any(weak):
        cov = cov + V[:, weak] @ V[:, weak].T * 1e6
    return IcpResult(R, t, cov, float(np.sqrt(sigma2)), int(len(r)), converged)
