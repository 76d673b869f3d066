"""Rotation maths, written once: quaternions (wxyz, Hamilton, active) and SO(3).

``q_a_b`` rotates *b* vectors into frame *a* (``v_a = R(q) v_b``); ``q_scene_body`` is the body
attitude. Attitude errors are *global* (scene-frame) rotation vectors, ``R_true = Exp(dtheta)
R_est``. :mod:`scenes.frames` (frames and transforms), :mod:`gnc_client.attitude` (the lander's
kinematics) and :mod:`gnc_client.flight.navigation.geometry` (the filter's) import from here. The
quaternion functions broadcast over leading dimensions; the SO(3) ones take one 3-vector or 3x3.
"""
from __future__ import annotations

import math

import numpy as np

# Below this rotation angle the sin(x)/x series is used: its truncation error
# (x^4/120) is far under double precision there.
_SMALL_ANGLE_RAD = 1e-4


# ---------------------------------------------------------------------------
# Quaternions


def quat_normalize(q_wxyz) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0) or not np.all(np.isfinite(n)):
        raise ValueError(f"quaternion {q!r} has zero or non-finite norm")
    return q / n


def quat_conjugate(q_wxyz) -> np.ndarray:
    q = np.asarray(q_wxyz, dtype=float).copy()
    q[..., 1:] *= -1.0
    return q


def quat_to_matrix(q_wxyz) -> np.ndarray:
    """Rotation matrix of a unit quaternion (normalised first). Broadcasts."""
    q = quat_normalize(q_wxyz)
    if q.ndim == 1:          # one quaternion: the same arithmetic, without the stacking
        w, x, y, z = q
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(R) -> np.ndarray:
    """Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"rotation matrix must be 3x3, got shape {R.shape}")
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def axis_angle_to_quat(axis, angle_rad: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    return np.concatenate([[math.cos(angle_rad / 2)], math.sin(angle_rad / 2) * a])


def quat_multiply(q1_wxyz, q2_wxyz) -> np.ndarray:
    """Hamilton product q1 (x) q2, the Hamilton product.

    Written with plain indexing because the truth step calls it twice per
    step and ``moveaxis``/``stack`` cost more than the arithmetic on 4-vectors.
    """
    a = np.asarray(q1_wxyz, dtype=float)
    b = np.asarray(q2_wxyz, dtype=float)
    w1, x1, y1, z1 = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w2, x2, y2, z2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    out[..., 1] = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    out[..., 2] = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    out[..., 3] = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    return out


def cross3(a, b) -> np.ndarray:
    """a x b over the last axis; np.cross costs ~20 us per call on 3-vectors, this ~3 us."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def quat_rotate(q_wxyz, v) -> np.ndarray:
    """R(q) v for (..., 4) quaternions and (..., 3) vectors."""
    q = np.asarray(q_wxyz, dtype=float)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    # v' = v + 2 w (u x v) + 2 u x (u x v): the unit-quaternion sandwich without a matrix.
    t = 2.0 * cross3(u, v)
    return v + w * t + cross3(u, t)


def quat_from_rotvec(rotvec_rad) -> np.ndarray:
    """Quaternion of a rotation vector (axis times angle, radians)."""
    r = np.asarray(rotvec_rad, dtype=float)
    angle = np.linalg.norm(r, axis=-1, keepdims=True)
    half = 0.5 * angle
    small = angle < _SMALL_ANGLE_RAD
    safe = np.where(small, 1.0, angle)
    # sin(a/2)/a, with its Taylor series near zero.
    k = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / safe)
    return np.concatenate([np.cos(half), k * r], axis=-1)


def quat_to_rotvec(q_wxyz) -> np.ndarray:
    """Rotation vector of the shortest rotation equal to q (angle in [0, pi])."""
    q = np.asarray(q_wxyz, dtype=float)
    q = np.where(q[..., :1] < 0.0, -q, q)  # q and -q are the same rotation
    w = np.clip(q[..., :1], -1.0, 1.0)
    u = q[..., 1:]
    s = np.linalg.norm(u, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 0.5 * _SMALL_ANGLE_RAD
    k = np.where(small, 2.0 / np.where(w == 0, 1.0, w), angle / np.where(small, 1.0, s))
    return k * u


def quat_derivative(q_wxyz, omega_body_rad_per_s) -> np.ndarray:
    """q_dot = 1/2 q (x) [0, omega_body]."""
    q = np.asarray(q_wxyz, dtype=float)
    w = np.asarray(omega_body_rad_per_s, dtype=float)
    zero = np.zeros(w.shape[:-1] + (1,))
    return 0.5 * quat_multiply(q, np.concatenate([zero, w], axis=-1))


def quat_derivative_jacobians(q_wxyz, omega_body_rad_per_s) -> tuple[np.ndarray, np.ndarray]:
    """(d q_dot / d q  (..., 4, 4),  d q_dot / d omega  (..., 4, 3)).

    q_dot is bilinear in q and omega: q_dot = 1/2 Omega(omega) q = 1/2 Xi(q) omega.
    """
    q = np.asarray(q_wxyz, dtype=float)
    om = np.asarray(omega_body_rad_per_s, dtype=float)
    ox, oy, oz = np.moveaxis(om, -1, 0)
    z = np.zeros_like(ox)
    # Right-multiplication matrix of the pure quaternion [0, omega].
    big_omega = np.stack(
        [
            np.stack([z, -ox, -oy, -oz], -1),
            np.stack([ox, z, oz, -oy], -1),
            np.stack([oy, -oz, z, ox], -1),
            np.stack([oz, oy, -ox, z], -1),
        ],
        -2,
    )
    w, x, y, zq = np.moveaxis(q, -1, 0)
    xi = np.stack(
        [
            np.stack([-x, -y, -zq], -1),
            np.stack([w, -zq, y], -1),
            np.stack([zq, w, -x], -1),
            np.stack([-y, x, w], -1),
        ],
        -2,
    )
    return 0.5 * big_omega, 0.5 * xi


def quat_integrate(q_wxyz, omega_body_rad_per_s, dt_s) -> np.ndarray:
    """Exact solution of q_dot = 1/2 q (x) omega after dt for a constant body rate."""
    w = np.asarray(omega_body_rad_per_s, dtype=float)
    dq = quat_from_rotvec(w * np.asarray(dt_s, dtype=float)[..., None])
    q = quat_multiply(q_wxyz, dq)
    # Renormalise so round-off cannot accumulate over a long landing.
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------
# SO(3)


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: ``skew(a) @ b == cross(a, b)``."""
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``phi`` (Rodrigues)."""
    phi = np.asarray(phi, dtype=float)
    angle = float(np.linalg.norm(phi))
    K = skew(phi)
    if angle < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(angle) / angle * K + (1.0 - np.cos(angle)) / angle**2 * K @ K


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of the rotation matrix ``R`` (inverse of :func:`so3_exp`)."""
    R = np.asarray(R, dtype=float)
    cos_a = np.clip((np.trace(R) - 1.0) * 0.5, -1.0, 1.0)
    angle = float(np.arccos(cos_a))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return 0.5 * w
    if np.pi - angle < 1e-4:
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part.
        B = 0.5 * (R + np.eye(3))
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        k = int(np.argmax(axis))
        axis = B[k] / max(axis[k], 1e-12)
        axis /= np.linalg.norm(axis)
        return angle * axis
    return angle / (2.0 * np.sin(angle)) * w


def so3_right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian: ``Exp(phi + d) ~= Exp(phi) @ Exp(Jr(phi) @ d)``."""
    phi = np.asarray(phi, dtype=float)
    angle = float(np.linalg.norm(phi))
    K = skew(phi)
    if angle < 1e-6:
        return np.eye(3) - 0.5 * K + K @ K / 6.0
    return (np.eye(3) - (1.0 - np.cos(angle)) / angle**2 * K
            + (angle - np.sin(angle)) / angle**3 * K @ K)
