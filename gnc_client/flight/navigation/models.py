"""Sensor models for the navigation filter: each model is the set (h, H, residual, R).

Every measurement function returns the prediction ``h`` together with its Jacobians with
respect to the *robot error state* (15 columns, see :mod:`gnc_client.flight.navigation.ekf_slam`:
``dp, dv, dtheta, dba, dbg``) and, where a landmark is involved, the landmark position
(3 columns).  Residuals are ``y - h`` for every model here (pixels, metres, m/s: all
Euclidean).  :func:`innovation` turns ``(z, H, P, R)`` into the innovation covariance and the
squared Mahalanobis distance that the filter gates on.

Frames and conventions:

* scene frame: where landmarks live; ``R_scene_body = quat_to_matrix(attitude_wxyz)``.
* ``T_body_sensor`` (4x4): fixed sensor mount, ``p_body = T_body_sensor @ p_sensor``.
* camera/thermal/Lidar sensor frames are OpenCV optical frames: x right, y down, z boresight.
* attitude errors are global: ``R_true = Exp(dtheta) @ R_est`` (scene frame).

Inverse models (landmark initialisation, paper eqs. (16)-(22)) return ``p = g(R, w)`` with
``G_R = dg/dR`` (3x15) and ``G_w = dg/dw``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from .geometry import skew

ROBOT_DIM = 15
P_SL, V_SL, TH_SL, BA_SL, BG_SL = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention, pixel centres at integer coordinates)."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int

    def __post_init__(self) -> None:
        for name in ("fx_px", "fy_px", "width_px", "height_px"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"CameraIntrinsics.{name} must be finite and > 0, got {value!r}")
        for name in ("cx_px", "cy_px"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"CameraIntrinsics.{name} must be finite, got {getattr(self, name)!r}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @staticmethod
    def from_fov(width_px: int, height_px: int, hfov_rad: float) -> "CameraIntrinsics":
        f = 0.5 * width_px / np.tan(0.5 * hfov_rad)
        return CameraIntrinsics(f, f, 0.5 * (width_px - 1), 0.5 * (height_px - 1), width_px, height_px)


@dataclass(frozen=True)
class Innovation:
    """One linearised measurement: residual, Jacobian, noise and the gate statistics."""

    z: np.ndarray            # residual y - h(x)
    H: np.ndarray            # Jacobian wrt the full error state (m, n)
    R: np.ndarray            # measurement noise (m, m)
    S: np.ndarray            # innovation covariance H P H^T + R
    mahalanobis2: float      # z^T S^-1 z

    @property
    def dof(self) -> int:
        return int(self.z.shape[0])


def gate_threshold(dof: int, probability: float = 0.99) -> float:
    """Chi-square gate: squared Mahalanobis distance accepted with the given probability."""
    return float(chi2.ppf(probability, dof))


def innovation(z: np.ndarray, H: np.ndarray, P: np.ndarray, R: np.ndarray) -> Innovation:
    z = np.asarray(z, dtype=float)
    S = H @ P @ H.T + R
    S = 0.5 * (S + S.T)
    try:
        m2 = float(z @ np.linalg.solve(S, z))
    except np.linalg.LinAlgError:
        m2 = float("inf")
    return Innovation(z=z, H=H, R=R, S=S, mahalanobis2=m2)


# ---------------------------------------------------------------------------------------------
# point in sensor frame (shared by camera and Lidar)

def point_in_sensor(position_m, R_scene_body, landmark_m, T_body_sensor):
    """``x_s = R_bs^T (R^T (l - p) - t_bs)`` with Jacobians wrt p, dtheta, l (each 3x3)."""
    R_bs = T_body_sensor[:3, :3]
    t_bs = T_body_sensor[:3, 3]
    d = np.asarray(landmark_m, float) - np.asarray(position_m, float)
    x_b = R_scene_body.T @ d
    x_s = R_bs.T @ (x_b - t_bs)
    A = R_bs.T @ R_scene_body.T
    J_p = -A
    J_th = A @ skew(d)
    J_l = A
    return x_s, J_p, J_th, J_l


def pinhole_project(x_s: np.ndarray, intr: CameraIntrinsics):
    """Pixel ``(u, v)`` of a point in the optical frame, and ``d(u,v)/d x_s`` (2x3)."""
    x, y, z = x_s
    iz = 1.0 / z
    uv = np.array([intr.fx_px * x * iz + intr.cx_px, intr.fy_px * y * iz + intr.cy_px])
    J = np.array([[intr.fx_px * iz, 0.0, -intr.fx_px * x * iz * iz],
                  [0.0, intr.fy_px * iz, -intr.fy_px * y * iz * iz]])
    return uv, J


def pinhole_model(position_m, R_scene_body, landmark_m, T_body_sensor, intr: CameraIntrinsics):
    """Bearing model of a landmark seen by a pinhole camera.

    Returns ``(uv, H_robot (2x15), H_landmark (2x3), depth_m)``; ``depth_m <= 0`` means the
    landmark is behind the camera and the caller must not use it.
    """
    x_s, J_p, J_th, J_l = point_in_sensor(position_m, R_scene_body, landmark_m, T_body_sensor)
    uv, J_uv = pinhole_project(x_s, intr)
    H_r = np.zeros((2, ROBOT_DIM))
    H_r[:, P_SL] = J_uv @ J_p
    H_r[:, TH_SL] = J_uv @ J_th
    return uv, H_r, J_uv @ J_l, float(x_s[2])


def pinhole_model_batch(position_m, R_scene_body, landmarks_m, T_body_sensor, intr: CameraIntrinsics):
    """Vectorised :func:`pinhole_model` over k landmarks: uv (k,2), H_r (k,2,15), H_l (k,2,3), depth (k,)."""
    L = np.asarray(landmarks_m, float).reshape(-1, 3)
    R_bs = T_body_sensor[:3, :3]
    t_bs = T_body_sensor[:3, 3]
    A = R_bs.T @ R_scene_body.T                       # scene -> sensor
    d = L - np.asarray(position_m, float)              # (k,3)
    x_s = d @ A.T - R_bs.T @ t_bs                      # (k,3)
    z = x_s[:, 2]
    safe_z = np.where(np.abs(z) > 1e-9, z, 1e-9)
    iz = 1.0 / safe_z
    uv = np.stack([intr.fx_px * x_s[:, 0] * iz + intr.cx_px, intr.fy_px * x_s[:, 1] * iz + intr.cy_px], axis=1)
    k = L.shape[0]
    J_uv = np.zeros((k, 2, 3))
    J_uv[:, 0, 0] = intr.fx_px * iz
    J_uv[:, 0, 2] = -intr.fx_px * x_s[:, 0] * iz * iz
    J_uv[:, 1, 1] = intr.fy_px * iz
    J_uv[:, 1, 2] = -intr.fy_px * x_s[:, 1] * iz * iz
    J_l = J_uv @ A                                     # (k,2,3)
    # A @ skew(d_i) per landmark: skew(d) @ e = d x e, so A skew(d) = rows of A crossed with d
    Sd = np.zeros((k, 3, 3))
    Sd[:, 0, 1], Sd[:, 0, 2] = -d[:, 2], d[:, 1]
    Sd[:, 1, 0], Sd[:, 1, 2] = d[:, 2], -d[:, 0]
    Sd[:, 2, 0], Sd[:, 2, 1] = -d[:, 1], d[:, 0]
    H_r = np.zeros((k, 2, ROBOT_DIM))
    H_r[:, :, P_SL] = -J_l
    H_r[:, :, TH_SL] = J_l @ Sd
    return uv, H_r, J_l, z


def lidar_point_model(position_m, R_scene_body, landmark_m, T_body_sensor):
    """A landmark measured as a 3-D point in the Lidar frame: ``(x_s, H_robot (3x15), H_l (3x3))``."""
    x_s, J_p, J_th, J_l = point_in_sensor(position_m, R_scene_body, landmark_m, T_body_sensor)
    H_r = np.zeros((3, ROBOT_DIM))
    H_r[:, P_SL] = J_p
    H_r[:, TH_SL] = J_th
    return x_s, H_r, J_l


#: smallest |cos| between a beam and the local surface normal in :func:`lidar_point_noise`: at 75 deg
#: incidence a keypoint error already slides the point 3.9x its lateral size along the beam, and
#: normals estimated from neighbouring beams are not good enough to trust grazing geometry further
MIN_COS_INCIDENCE = 0.26


def lidar_point_noise(x_s: np.ndarray, sigma_range_m: float, sigma_lateral_rad: float,
                      normal_s: np.ndarray | None = None) -> np.ndarray:
    """Noise of a Lidar point: ``sigma_range_m`` along the beam plus the keypoint localisation error
    on the elevation image, ``sigma_lateral_rad`` of beam angle.

    Without ``normal_s`` the angle error moves the point ``range * sigma_lateral_rad`` across the
    beam only. With the local surface normal (sensor frame) it moves the point *along the surface*:
    a beam turned by ``du`` meets the plane at ``r (I - u n^T / (u.n)) du``, so on ground seen at
    incidence ``a`` the point also slides ``tan(a)`` times as far along the beam. On a slant view of
    a slope that term is metres where the range noise is centimetres, and leaving it out made the
    filter's gate reject nearly every Lidar track.
    """
    x = np.asarray(x_s, float).reshape(3)
    r = float(np.linalg.norm(x))
    u = x / max(r, 1e-9)
    s_lat2 = (r * sigma_lateral_rad) ** 2
    if normal_s is None:
        return s_lat2 * np.eye(3) + (sigma_range_m**2 - s_lat2) * np.outer(u, u)
    n = np.asarray(normal_s, float).reshape(3)
    n_norm = float(np.linalg.norm(n))
    if not (np.isfinite(n_norm) and n_norm > 0):
        raise ValueError(f"lidar_point_noise: normal_s must be a finite non-zero vector, got {normal_s!r}")
    n = n / n_norm
    c = float(u @ n)
    c = math.copysign(max(abs(c), MIN_COS_INCIDENCE), c if c != 0 else 1.0)
    A = np.eye(3) - np.outer(u, n) / c       # A u = 0: only the angle error across the beam moves it
    return s_lat2 * (A @ A.T) + sigma_range_m**2 * np.outer(u, u)


def lidar_point_noise_batch(x_s: np.ndarray, sigma_range_m: float, sigma_lateral_rad: float,
                            normals_s: np.ndarray) -> np.ndarray:
    """:func:`lidar_point_noise` for k points at once, (k,3) -> (k,3,3); a NaN normal row: across the beam."""
    x = np.asarray(x_s, float).reshape(-1, 3)
    nrm = np.asarray(normals_s, float).reshape(-1, 3)
    r = np.linalg.norm(x, axis=1)
    u = x / np.maximum(r, 1e-9)[:, None]
    s_lat2 = (r * sigma_lateral_rad) ** 2
    uu = np.einsum("ki,kj->kij", u, u)
    across = s_lat2[:, None, None] * np.eye(3) + (sigma_range_m**2 - s_lat2)[:, None, None] * uu
    has = np.all(np.isfinite(nrm), axis=1) & (np.linalg.norm(np.nan_to_num(nrm), axis=1) > 0)
    n = np.where(has[:, None], np.nan_to_num(nrm), [0.0, 0.0, 1.0])
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    c = np.einsum("ki,ki->k", u, n)
    c = np.copysign(np.maximum(np.abs(c), MIN_COS_INCIDENCE), np.where(c != 0, c, 1.0))
    A = np.eye(3) - np.einsum("ki,kj->kij", u, n) / c[:, None, None]
    along = s_lat2[:, None, None] * np.einsum("kij,klj->kil", A, A) + sigma_range_m**2 * uu
    return np.where(has[:, None, None], along, across)


# ---------------------------------------------------------------------------------------------
# inverse models: landmark initialisation (paper eqs. (16)-(22))

def landmark_from_sensor_point(position_m, R_scene_body, T_body_sensor, y_s):
    """``p = g(R, w) = pos + R (R_bs w + t_bs)`` for a point ``w`` in the sensor frame.

    Returns ``(p, G_R (3x15), G_w (3x3))``.
    """
    R_bs = T_body_sensor[:3, :3]
    t_bs = T_body_sensor[:3, 3]
    x_b = R_bs @ np.asarray(y_s, float) + t_bs
    rel = R_scene_body @ x_b
    p = np.asarray(position_m, float) + rel
    G_R = np.zeros((3, ROBOT_DIM))
    G_R[:, P_SL] = np.eye(3)
    G_R[:, TH_SL] = -skew(rel)           # Exp(dth) R x ~= R x + dth x (R x)
    G_w = R_scene_body @ R_bs
    return p, G_R, G_w


def pixel_range_to_sensor_point(uv, range_m, intr: CameraIntrinsics):
    """Point in the optical frame at distance ``range_m`` (Euclidean, along the ray) through pixel uv.

    Returns ``(x_s, J (3x3) = d x_s / d(u, v, range))``.
    """
    u, v = float(uv[0]), float(uv[1])
    ray = np.array([(u - intr.cx_px) / intr.fx_px, (v - intr.cy_px) / intr.fy_px, 1.0])
    n = float(np.linalg.norm(ray))
    dirv = ray / n
    x_s = range_m * dirv
    # d dir / d ray = (I - dir dir^T) / n ; d ray / d(u, v) = diag(1/fx, 1/fy, 0)[:, :2]
    Dr = (np.eye(3) - np.outer(dirv, dirv)) / n
    Juv = Dr @ np.array([[1.0 / intr.fx_px, 0.0], [0.0, 1.0 / intr.fy_px], [0.0, 0.0]])
    J = np.zeros((3, 3))
    J[:, :2] = range_m * Juv
    J[:, 2] = dirv
    return x_s, J


def landmark_from_pixel_range(position_m, R_scene_body, T_body_sensor, intr: CameraIntrinsics, uv, range_m):
    """Inverse pinhole model with a range: ``w = (u, v, range)`` -> ``(p, G_R (3x15), G_w (3x3))``."""
    x_s, J = pixel_range_to_sensor_point(uv, range_m, intr)
    p, G_R, G_ws = landmark_from_sensor_point(position_m, R_scene_body, T_body_sensor, x_s)
    return p, G_R, G_ws @ J


def augment_covariance(P: np.ndarray, G_R: np.ndarray, G_w: np.ndarray, R_w: np.ndarray) -> np.ndarray:
    """Paper eqs. (21)-(22) for k new landmarks at once.

    ``G_R`` is (k,3,15), ``G_w`` (k,3,m) and ``R_w`` (k,m,m).  The new landmarks share the robot
    error, so their mutual cross-covariances are ``G_Ri P_RR G_Rj^T``.
    """
    k = G_R.shape[0]
    n = P.shape[0]
    GR = G_R.reshape(3 * k, ROBOT_DIM)
    P_pX = GR @ P[:ROBOT_DIM, :]                                   # (3k, n)  eq. (21)
    P_pp = GR @ P[:ROBOT_DIM, :ROBOT_DIM] @ GR.T                   # (3k, 3k) eq. (22) first term
    noise = np.einsum("kim,kmn,kjn->kij", G_w, R_w, G_w)
    for i in range(k):   # k block-diagonal adds; k is at most a frame's new tracks
        P_pp[3 * i:3 * i + 3, 3 * i:3 * i + 3] += noise[i]
    out = np.empty((n + 3 * k, n + 3 * k))
    out[:n, :n] = P
    out[n:, :n] = P_pX
    out[:n, n:] = P_pX.T
    out[n:, n:] = 0.5 * (P_pp + P_pp.T)
    return out


# ---------------------------------------------------------------------------------------------
# Lidar altimeter, velocity aid, absolute position fix

def altimeter_model(position_m, R_scene_body, T_body_sensor, ground_height_m: float):
    """Range along the Lidar boresight to the horizontal plane ``z = ground_height_m``.

    ``r = (z_s - z_g) / (-d_z)`` with ``z_s`` the sensor height and ``d`` the boresight in the
    scene frame.  Returns ``(r, H_robot (1x15), dr/dz_g)``; ``r`` is NaN when the boresight does
    not point down to the plane.  The local ground height comes from the landmarks around the
    boresight footprint (see :mod:`fusion`), so ``dr/dz_g`` lets the filter put the landmark
    columns in H.
    """
    R_bs = T_body_sensor[:3, :3]
    t_bs = T_body_sensor[:3, 3]
    rel = R_scene_body @ t_bs
    z_s = float(position_m[2] + rel[2])
    d = R_scene_body @ R_bs[:, 2]
    dz = float(d[2])
    if dz > -1e-6:
        return float("nan"), np.zeros((1, ROBOT_DIM)), 0.0
    h = z_s - ground_height_m
    r = h / (-dz)
    e_z = np.array([0.0, 0.0, 1.0])
    H = np.zeros((1, ROBOT_DIM))
    H[0, 2] = 1.0 / (-dz)
    # dz_s/dth = e_z . (-[rel]x) ; d(d_z)/dth = e_z . (-[d]x)
    dzs_dth = -(e_z @ skew(rel))
    ddz_dth = -(e_z @ skew(d))
    H[0, TH_SL] = dzs_dth / (-dz) + h / dz**2 * ddz_dth
    return r, H, -1.0 / (-dz)


def velocity_model(velocity_m_per_s):
    """Direct scene-frame velocity measurement: ``h = v``, ``H = [0 I 0 0 0]``."""
    H = np.zeros((3, ROBOT_DIM))
    H[:, V_SL] = np.eye(3)
    return np.asarray(velocity_m_per_s, float).copy(), H


def sensor_velocity_model(velocity_m_per_s, R_scene_body, T_body_sensor):
    """Velocity expressed in a body-fixed sensor frame: ``h = R_bs^T R^T v`` (ICP velocity aid).

    Measuring in the sensor frame keeps the attitude in the model (``H`` has dtheta columns)
    instead of rotating the measurement with the estimated attitude, which would correlate the
    measurement noise with the state.  Returns ``(h (3,), H (3x15))``.
    """
    v = np.asarray(velocity_m_per_s, float)
    A = T_body_sensor[:3, :3].T @ R_scene_body.T
    H = np.zeros((3, ROBOT_DIM))
    H[:, V_SL] = A
    H[:, TH_SL] = A @ skew(v)
    return A @ v, H


def horizontal_position_model(position_m):
    """Absolute horizontal position fix (map-relative localisation): ``h = p_xy``."""
    H = np.zeros((2, ROBOT_DIM))
    H[0, 0] = H[1, 1] = 1.0
    return np.asarray(position_m, float)[:2].copy(), H


def attitude_model(R_scene_body):
    """Absolute attitude (star tracker): ``h = R_scene_body``, ``H = [0 0 I 0 0]``.

    With global attitude errors (``R_true = Exp(dtheta) R_est``) a measurement
    ``R_meas = Exp(n) R_true`` has the residual :func:`attitude_residual` ``~ dtheta + n``.
    Returns ``(h (3x3), H (3x15))``.
    """
    H = np.zeros((3, ROBOT_DIM))
    H[:, TH_SL] = np.eye(3)
    return np.asarray(R_scene_body, float).copy(), H


def attitude_residual(R_measured, R_predicted) -> np.ndarray:
    """``Log(R_measured R_predicted^T)``: the rotation vector (scene frame) from prediction to measurement."""
    from .geometry import so3_log

    return so3_log(np.asarray(R_measured, float) @ np.asarray(R_predicted, float).T)
