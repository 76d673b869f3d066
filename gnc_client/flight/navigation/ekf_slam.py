"""EKF-SLAM after Sola (paper Sec. 2.2, eqs. (1)-(22)), as pure functions over a frozen state.

State (nominal) ``X = [R, M]``: lander position, velocity, attitude quaternion, accelerometer
and gyro biases (the robot ``R``) and landmark positions ``M`` (3-D, scene frame).

Error state (what the covariance describes), 15 + 3N entries::

    0:3   dp      position error, scene frame, m
    3:6   dv      velocity error, scene frame, m/s
    6:9   dtheta  attitude error, global: R_true = Exp(dtheta) @ R_est (scene frame, rad)
    9:12  dba     accelerometer bias error, body frame, m/s^2
    12:15 dbg     gyro bias error, body frame, rad/s
    15+3i landmark i position error, scene frame, m

The attitude is multiplicative (error-state EKF): the quaternion never enters the covariance,
so the 4-vs-3 dof problem and the unit-norm constraint disappear; after each correction the
error is injected (``R <- Exp(dtheta) R``) and reset to zero.  The reset Jacobian
``I - [dtheta/2]x`` is taken as identity (first order, as usual).

Numerics: Joseph-form update, symmetric covariance after every step, chi-square Mahalanobis
gating per observation (2 dof at 99 % for pixels), non-finite input dropped with a
:class:`NavigationWarning`.  :class:`EkfSlam` is a thin stateful wrapper that calls the
functions.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from . import models as M
from .geometry import matrix_to_quat, quat_to_matrix, skew, so3_exp, so3_log, so3_right_jacobian
from .keys import PseudoLandmark, is_pseudo_landmark

ROBOT_DIM = M.ROBOT_DIM
GravityFn = Callable[[np.ndarray], np.ndarray]


class NavigationWarning(UserWarning):
    """Degenerate navigation input (NaN, no usable measurements, sensor loss)."""


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities (white noise and bias random walk)."""

    accel_noise_m_per_s2_sqrt_hz: float = 1e-3
    gyro_noise_rad_per_s_sqrt_hz: float = 1e-4
    accel_bias_rw_m_per_s3_sqrt_hz: float = 1e-5
    gyro_bias_rw_rad_per_s2_sqrt_hz: float = 1e-6

    def __post_init__(self) -> None:
        for k, v in self.__dict__.items():
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"ImuNoise.{k} must be finite and >= 0, got {v!r}")


@dataclass(frozen=True)
class FilterConfig:
    imu_noise: ImuNoise = field(default_factory=ImuNoise)
    gate_probability: float = 0.99
    max_landmarks: int = 100
    landmark_timeout_s: float = 1.5
    # Spin of the scene frame (body-fixed site frame) in scene axes: adds Coriolis to the
    # prediction and removes the frame rate from the gyro.  The gravity callable is taken as
    # the full effective gravity (gravitation + centrifugal) in the scene frame.
    omega_scene_rad_per_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gravity_gradient_step_m: float = 1.0

    def __post_init__(self) -> None:
        if not (0.0 < self.gate_probability < 1.0):
            raise ValueError(f"FilterConfig.gate_probability must be in (0, 1), got {self.gate_probability!r}")
        if int(self.max_landmarks) < 0:
            raise ValueError(f"FilterConfig.max_landmarks must be >= 0, got {self.max_landmarks!r}")
        if not self.landmark_timeout_s > 0:
            raise ValueError(f"FilterConfig.landmark_timeout_s must be > 0, got {self.landmark_timeout_s!r}")


@dataclass(frozen=True)
class NavState:
    t_s: float
    position_m: np.ndarray
    velocity_m_per_s: np.ndarray
    attitude_wxyz: np.ndarray
    accel_bias_m_per_s2: np.ndarray
    gyro_bias_rad_per_s: np.ndarray
    landmarks_m: np.ndarray          # (N, 3)
    landmark_ids: np.ndarray         # (N,) int64: sensor track ids, or keys.PseudoLandmark values
    landmark_last_seen_s: np.ndarray  # (N,)
    landmark_hits: np.ndarray        # (N,) number of accepted observations
    covariance: np.ndarray           # (15 + 3N, 15 + 3N)

    @property
    def n_landmarks(self) -> int:
        return int(self.landmark_ids.shape[0])

    @property
    def R_scene_body(self) -> np.ndarray:
        return quat_to_matrix(self.attitude_wxyz)

    def landmark_index(self, ids: Sequence[int]) -> np.ndarray:
        """Slot of each id in the map, -1 where the id is not mapped."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if self.n_landmarks == 0:
            return np.full(ids.shape, -1, dtype=np.int64)
        order = np.argsort(self.landmark_ids)
        sorted_ids = self.landmark_ids[order]
        pos = np.clip(np.searchsorted(sorted_ids, ids), 0, len(sorted_ids) - 1)
        found = sorted_ids[pos] == ids
        return np.where(found, order[pos], -1)

    def slot_of(self, key: int | PseudoLandmark) -> int:
        """The map slot of one id or :class:`~gnc_client.flight.navigation.keys.PseudoLandmark`, -1 if absent."""
        return int(self.landmark_index([key])[0])

    def has(self, key: int | PseudoLandmark) -> bool:
        """Whether the map holds ``key``."""
        return self.slot_of(key) >= 0

    @property
    def pseudo_landmark_mask(self) -> np.ndarray:
        """(N,) bool: which map slots are pseudo-landmarks (filter states, no terrain feature)."""
        return is_pseudo_landmark(self.landmark_ids)

    # covariance blocks -------------------------------------------------------------------
    @property
    def position_covariance(self) -> np.ndarray:
        return self.covariance[0:3, 0:3].copy()

    @property
    def velocity_covariance(self) -> np.ndarray:
        return self.covariance[3:6, 3:6].copy()

    @property
    def attitude_covariance(self) -> np.ndarray:
        return self.covariance[6:9, 6:9].copy()

    @property
    def robot_covariance(self) -> np.ndarray:
        return self.covariance[:ROBOT_DIM, :ROBOT_DIM].copy()


@dataclass(frozen=True)
class UpdateReport:
    """What a correction did: accepted/rejected observation ids and their NIS."""

    kind: str
    accepted_ids: np.ndarray
    rejected_ids: np.ndarray        # failed the Mahalanobis gate
    invalid_ids: np.ndarray         # non-finite input, behind the sensor, unknown id
    nis: np.ndarray                 # squared Mahalanobis of every gated observation (accepted + rejected)
    # the innovation covariance of a robot-only measurement (observe_robot), before the update
    innovation_covariance: np.ndarray | None = None

    @property
    def n_accepted(self) -> int:
        return int(self.accepted_ids.shape[0])


# ---------------------------------------------------------------------------------------------
# construction

def initial_state(t_s: float, position_m, velocity_m_per_s, attitude_wxyz, *,
                  sigma_position_m=1.0, sigma_velocity_m_per_s=0.1, sigma_attitude_rad=0.01,
                  sigma_accel_bias_m_per_s2=1e-3, sigma_gyro_bias_rad_per_s=1e-4) -> NavState:
    """State with no landmarks and a diagonal covariance (scalars or 3-vectors for the sigmas)."""
    vals = dict(position_m=position_m, velocity_m_per_s=velocity_m_per_s, attitude_wxyz=attitude_wxyz)
    for k, v in vals.items():
        a = np.asarray(v, float)
        if a.shape != ((4,) if k == "attitude_wxyz" else (3,)) or not np.all(np.isfinite(a)):
            raise ValueError(f"initial_state: {k} must be a finite {'4' if k == 'attitude_wxyz' else '3'}-vector, got {v!r}")
    q = np.asarray(attitude_wxyz, float)
    if np.linalg.norm(q) < 1e-9:
        raise ValueError(f"initial_state: attitude_wxyz must be non-zero, got {attitude_wxyz!r}")
    sig = np.concatenate([np.broadcast_to(np.asarray(s, float), (3,)) for s in (
        sigma_position_m, sigma_velocity_m_per_s, sigma_attitude_rad,
        sigma_accel_bias_m_per_s2, sigma_gyro_bias_rad_per_s)])
    if not np.all(np.isfinite(sig)) or np.any(sig <= 0):
        raise ValueError(f"initial_state: sigmas must be finite and > 0, got {sig!r}")
    return NavState(
        t_s=float(t_s), position_m=np.asarray(position_m, float).copy(),
        velocity_m_per_s=np.asarray(velocity_m_per_s, float).copy(), attitude_wxyz=q / np.linalg.norm(q),
        accel_bias_m_per_s2=np.zeros(3), gyro_bias_rad_per_s=np.zeros(3),
        landmarks_m=np.zeros((0, 3)), landmark_ids=np.zeros(0, np.int64),
        landmark_last_seen_s=np.zeros(0), landmark_hits=np.zeros(0, np.int64),
        covariance=np.diag(sig**2))


# ---------------------------------------------------------------------------------------------
# prediction (paper eqs. (3)-(7))

def _gravity_gradient(gravity: GravityFn, p: np.ndarray, step: float) -> np.ndarray:
    G = np.empty((3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = step
        G[:, j] = (np.asarray(gravity(p + e), float) - np.asarray(gravity(p - e), float)) / (2 * step)
    return G


def propagate_mean(state: NavState, specific_force_body_m_per_s2, angular_rate_body_rad_per_s,
                   dt_s: float, gravity: GravityFn, omega_scene=(0.0, 0.0, 0.0)):
    """``R+ = f(R, u)`` (eq. (4)): one IMU step, constant specific force and rate over ``dt_s``.

    Returns ``(p+, v+, R+, a_scene, omega_body_corrected)``.
    """
    Rsb = state.R_scene_body
    f = np.asarray(specific_force_body_m_per_s2, float) - state.accel_bias_m_per_s2
    w = np.asarray(angular_rate_body_rad_per_s, float) - state.gyro_bias_rad_per_s
    Om = np.asarray(omega_scene, float)
    # gyro measures the inertial rate; the scene frame itself turns at Om
    a = Rsb @ f + np.asarray(gravity(state.position_m), float) - 2.0 * np.cross(Om, state.velocity_m_per_s)
    p = state.position_m + state.velocity_m_per_s * dt_s + 0.5 * a * dt_s**2
    v = state.velocity_m_per_s + a * dt_s
    R = so3_exp(-Om * dt_s) @ Rsb @ so3_exp(w * dt_s)
    return p, v, R, a, w


def prediction_jacobians(state: NavState, specific_force_body_m_per_s2, angular_rate_body_rad_per_s,
                         dt_s: float, gravity: GravityFn, omega_scene=(0.0, 0.0, 0.0),
                         gravity_gradient_step_m: float = 1.0):
    """``F_R`` (15x15) and ``F_u`` (15x12; noise order accel, gyro, accel-bias walk, gyro-bias walk)."""
    Rsb = state.R_scene_body
    f = np.asarray(specific_force_body_m_per_s2, float) - state.accel_bias_m_per_s2
    w = np.asarray(angular_rate_body_rad_per_s, float) - state.gyro_bias_rad_per_s
    Om = np.asarray(omega_scene, float)
    G = _gravity_gradient(gravity, state.position_m, gravity_gradient_step_m)
    R_next = so3_exp(-Om * dt_s) @ Rsb @ so3_exp(w * dt_s)
    dt2 = 0.5 * dt_s**2
    # partials of the scene acceleration a = R f + g(p) - 2 Om x v
    da_dp = G
    da_dv = -2.0 * skew(Om)
    da_dth = -skew(Rsb @ f)
    da_dba = -Rsb
    F = np.eye(ROBOT_DIM)
    F[0:3, 0:3] += dt2 * da_dp
    F[0:3, 3:6] = np.eye(3) * dt_s + dt2 * da_dv
    F[0:3, 6:9] = dt2 * da_dth
    F[0:3, 9:12] = dt2 * da_dba
    F[3:6, 0:3] = dt_s * da_dp
    F[3:6, 3:6] += dt_s * da_dv
    F[3:6, 6:9] = dt_s * da_dth
    F[3:6, 9:12] = dt_s * da_dba
    F[6:9, 6:9] = so3_exp(-Om * dt_s)
    F[6:9, 12:15] = -R_next @ so3_right_jacobian(w * dt_s) * dt_s
    Fu = np.zeros((ROBOT_DIM, 12))
    Fu[:9, 0:3] = -F[:9, 9:12]       # white noise added to the measured specific force = minus a bias error
    Fu[:9, 3:6] = -F[:9, 12:15]      # same for the gyro
    Fu[9:12, 6:9] = np.eye(3)
    Fu[12:15, 9:12] = np.eye(3)
    return F, Fu


def imu_noise_covariance(noise: ImuNoise, dt_s: float) -> np.ndarray:
    """Discrete ``U`` for one IMU sample of length ``dt_s`` (white noise sigma^2/dt, walks sigma^2 dt)."""
    d = np.concatenate([
        np.full(3, noise.accel_noise_m_per_s2_sqrt_hz**2 / dt_s),
        np.full(3, noise.gyro_noise_rad_per_s_sqrt_hz**2 / dt_s),
        np.full(3, noise.accel_bias_rw_m_per_s3_sqrt_hz**2 * dt_s),
        np.full(3, noise.gyro_bias_rw_rad_per_s2_sqrt_hz**2 * dt_s)])
    return np.diag(d)


def predict(state: NavState, specific_force_body_m_per_s2, angular_rate_body_rad_per_s, dt_s: float,
            gravity: GravityFn, config: FilterConfig = FilterConfig()) -> NavState:
    """EKF prediction (eqs. (4)-(7)): only the robot rows/columns of P change.

    A non-positive ``dt_s`` or a wrong shape raises ValueError.  A non-finite IMU sample is
    replaced by "no specific force, no rotation" (free fall) with the noise inflated 10^4 x in
    variance, and a :class:`NavigationWarning` is issued: the covariance grows, the state stays
    finite.  (The fusion front end substitutes the last good sample instead.)
    """
    f = np.asarray(specific_force_body_m_per_s2, float)
    w = np.asarray(angular_rate_body_rad_per_s, float)
    if not (np.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"predict: dt_s must be finite and > 0, got {dt_s!r}")
    if f.shape != (3,) or w.shape != (3,):
        raise ValueError(f"predict: IMU vectors must have shape (3,), got {f.shape} and {w.shape}")
    bad = not (np.all(np.isfinite(f)) and np.all(np.isfinite(w)))
    if bad:
        warnings.warn(f"IMU sample at t={state.t_s + dt_s:.3f} s is not finite ({f}, {w}); "
                      "propagating in free fall with inflated noise", NavigationWarning, stacklevel=2)
        f = state.accel_bias_m_per_s2.copy()
        w = state.gyro_bias_rad_per_s.copy()
    p, v, R, F, Q = _imu_step(state, f, w, dt_s, gravity, config, bad)
    return replace(state, t_s=state.t_s + dt_s, position_m=p, velocity_m_per_s=v,
                   attitude_wxyz=matrix_to_quat(R), covariance=_apply_robot_transition(state.covariance, F, Q))


def _imu_step(state, f, w, dt_s, gravity, config, inflate=False):
    Om = config.omega_scene_rad_per_s
    p, v, R, _, _ = propagate_mean(state, f, w, dt_s, gravity, Om)
    F, Fu = prediction_jacobians(state, f, w, dt_s, gravity, Om, config.gravity_gradient_step_m)
    U = imu_noise_covariance(config.imu_noise, dt_s)
    if inflate:
        U = U * 1e4
    return p, v, R, F, Fu @ U @ Fu.T


def _apply_robot_transition(P: np.ndarray, Phi: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Eqs. (5)-(7): only the robot rows/columns change; the map block is copied untouched."""
    Pn = P.copy()
    PRR = Phi @ P[:ROBOT_DIM, :ROBOT_DIM] @ Phi.T + Q                                  # eq. (5)
    Pn[:ROBOT_DIM, :ROBOT_DIM] = 0.5 * (PRR + PRR.T)
    Pn[:ROBOT_DIM, ROBOT_DIM:] = Phi @ P[:ROBOT_DIM, ROBOT_DIM:]                       # eq. (6)
    Pn[ROBOT_DIM:, :ROBOT_DIM] = Pn[:ROBOT_DIM, ROBOT_DIM:].T                          # eq. (7): P_MM kept
    return Pn


def predict_many(state: NavState, samples, gravity: GravityFn, config: FilterConfig = FilterConfig()) -> NavState:
    """Several IMU steps ``[(specific_force, rate, dt_s), ...]`` with one covariance update.

    The mean is propagated sample by sample; the robot transitions are chained
    (``Phi = F_k ... F_1``, ``Q <- F Q F^T + F_u U F_u^T``) so that the landmark cross-covariance
    ``P_RM`` (15 x 3N) is touched once per batch instead of once per IMU sample.  The result equals
    :func:`predict` applied sample by sample.
    """
    Phi = np.eye(ROBOT_DIM)
    Q = np.zeros((ROBOT_DIM, ROBOT_DIM))
    st = state
    for f, w, dt_s in samples:
        f = np.asarray(f, float)
        w = np.asarray(w, float)
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"predict_many: dt_s must be finite and > 0, got {dt_s!r}")
        bad = not (np.all(np.isfinite(f)) and np.all(np.isfinite(w)))
        if bad:
            warnings.warn(f"IMU sample at t={st.t_s + dt_s:.3f} s is not finite; propagating in free fall "
                          "with inflated noise", NavigationWarning, stacklevel=2)
            f, w = st.accel_bias_m_per_s2.copy(), st.gyro_bias_rad_per_s.copy()
        p, v, R, F, Qk = _imu_step(st, f, w, dt_s, gravity, config, bad)
        Phi = F @ Phi
        Q = F @ Q @ F.T + Qk
        st = replace(st, t_s=st.t_s + dt_s, position_m=p, velocity_m_per_s=v, attitude_wxyz=matrix_to_quat(R))
    if st is state:
        return state
    return replace(st, covariance=_apply_robot_transition(state.covariance, Phi, Q))


# ---------------------------------------------------------------------------------------------
# correction (eqs. (9)-(14), Joseph form)

def inject(state: NavState, dx: np.ndarray) -> NavState:
    """Add an error-state correction to the nominal state (boxplus)."""
    R = so3_exp(dx[6:9]) @ state.R_scene_body
    lm = state.landmarks_m + dx[ROBOT_DIM:].reshape(-1, 3) if state.n_landmarks else state.landmarks_m
    return replace(state, position_m=state.position_m + dx[0:3],
                   velocity_m_per_s=state.velocity_m_per_s + dx[3:6],
                   attitude_wxyz=matrix_to_quat(R),
                   accel_bias_m_per_s2=state.accel_bias_m_per_s2 + dx[9:12],
                   gyro_bias_rad_per_s=state.gyro_bias_rad_per_s + dx[12:15],
                   landmarks_m=lm)


def boxminus(a: NavState, b: NavState) -> np.ndarray:
    """Error state ``a - b`` (robot part, 15) with the global attitude convention."""
    return np.concatenate([a.position_m - b.position_m, a.velocity_m_per_s - b.velocity_m_per_s,
                           so3_log(a.R_scene_body @ b.R_scene_body.T),
                           a.accel_bias_m_per_s2 - b.accel_bias_m_per_s2,
                           a.gyro_bias_rad_per_s - b.gyro_bias_rad_per_s])


def _joseph(state: NavState, z: np.ndarray, HP: np.ndarray, HPHt: np.ndarray, R: np.ndarray) -> NavState:
    """Joseph-form correction from ``HP = H P`` and ``H P H^T`` (so sparse H never goes dense).

    ``P+ = (I - K H) P (I - K H)^T + K R K^T`` expanded as ``P - K HP - (K HP)^T + K S K^T``: the
    same matrix for any gain ``K`` (the Joseph property), at ``2 n^2 m`` instead of ``2 n^3``.
    """
    P = state.covariance
    S = HPHt + R
    S = 0.5 * (S + S.T)
    try:
        K = np.linalg.solve(S, HP).T             # eq. (12): K = P H^T S^-1
    except np.linalg.LinAlgError:
        warnings.warn("innovation covariance singular; correction skipped", NavigationWarning, stacklevel=3)
        return state
    dx = K @ z                                   # eq. (13)
    KHP = K @ HP
    Pn = P - KHP - KHP.T + (K @ S) @ K.T
    Pn = 0.5 * (Pn + Pn.T)
    out = inject(state, dx)
    return replace(out, covariance=Pn)


def kalman_update(state: NavState, z: np.ndarray, H: np.ndarray, R: np.ndarray) -> NavState:
    """One stacked EKF correction, eqs. (10)-(14), in Joseph form (dense ``H``, m x n)."""
    HP = H @ state.covariance
    return _joseph(state, np.asarray(z, float), HP, HP @ H.T, R)


def _expand_H(H_r: np.ndarray, H_l: np.ndarray | None, slots: np.ndarray | None, n: int) -> np.ndarray:
    """Dense (k*m, n) Jacobian from per-observation robot (k,m,15) and landmark (k,m,3) blocks."""
    k, m, _ = H_r.shape
    H = np.zeros((k, m, n))
    H[:, :, :ROBOT_DIM] = H_r
    if H_l is not None:
        cols = ROBOT_DIM + 3 * slots[:, None] + np.arange(3)[None, :]      # (k,3)
        H[np.arange(k)[:, None, None], np.arange(m)[None, :, None], cols[:, None, :]] = H_l
    return H.reshape(k * m, n)


def _gated_update(state: NavState, kind: str, ids: np.ndarray, slots: np.ndarray, z: np.ndarray,
                  H_r: np.ndarray, H_l: np.ndarray, R: np.ndarray, t_s: float, gate_probability: float,
                  invalid: list) -> tuple[NavState, UpdateReport]:
    """Gate each observation on its own innovation covariance, then one stacked Joseph update."""
    n = state.covariance.shape[0]
    k, m = z.shape
    P = state.covariance
    if k:
        idx = np.concatenate([np.broadcast_to(np.arange(ROBOT_DIM), (k, ROBOT_DIM)),
                              ROBOT_DIM + 3 * slots[:, None] + np.arange(3)[None, :]], axis=1)   # (k,18)
        Pk = P[idx[:, :, None], idx[:, None, :]]                                                 # (k,18,18)
        Hk = np.concatenate([H_r, H_l], axis=2)                                                  # (k,m,18)
        S = Hk @ Pk @ np.transpose(Hk, (0, 2, 1)) + R
        nis = np.einsum("ki,ki->k", z, np.linalg.solve(S, z[:, :, None])[:, :, 0])
    else:
        nis = np.zeros(0)
    ok = nis <= M.gate_threshold(m, gate_probability)
    inv = np.asarray(invalid, dtype=np.int64)
    report = UpdateReport(kind, ids[ok], ids[~ok], inv, nis)
    if not np.any(ok):
        return state, report
    # H P and H P H^T from the blocks: each row touches the robot and one landmark only
    Hr, Hl, sl = H_r[ok], H_l[ok], slots[ok]
    kk = Hr.shape[0]
    cols = ROBOT_DIM + 3 * sl[:, None] + np.arange(3)[None, :]               # (kk,3)
    HP = (Hr.reshape(kk * m, ROBOT_DIM) @ P[:ROBOT_DIM, :]
          + np.einsum("kij,kjn->kin", Hl, P[cols, :]).reshape(kk * m, n))
    HPr = HP[:, :ROBOT_DIM] @ Hr.reshape(kk * m, ROBOT_DIM).T
    HPl = np.einsum("akj,kij->aki", HP[:, cols], Hl).reshape(kk * m, kk * m)
    Rd = np.zeros((m * kk,) * 2)
    for i, Ri in enumerate(R[ok]):
        Rd[m * i:m * i + m, m * i:m * i + m] = Ri
    out = _joseph(state, z[ok].reshape(-1), HP, HPr + HPl, Rd)
    seen = out.landmark_last_seen_s.copy()
    hits = out.landmark_hits.copy()
    seen[slots[ok]] = t_s
    hits[slots[ok]] += 1
    return replace(out, landmark_last_seen_s=seen, landmark_hits=hits), report


def _finite_rows(ids, *arrays):
    good = np.ones(len(ids), bool)
    for a in arrays:
        if len(ids):
            good &= np.all(np.isfinite(a.reshape(len(ids), -1)), axis=1)
    return good


def observe_pinhole(state: NavState, ids, uv_px, intrinsics: M.CameraIntrinsics, T_body_sensor: np.ndarray,
                    sigma_px: float = 1.0, gate_probability: float = 0.99) -> tuple[NavState, UpdateReport]:
    """Correct with pixel observations ``uv_px`` (k,2) of mapped landmarks ``ids`` (bearing model)."""
    ids = np.asarray(ids, np.int64).reshape(-1)
    uv = np.asarray(uv_px, float).reshape(-1, 2)
    if uv.shape[0] != ids.shape[0]:
        raise ValueError(f"observe_pinhole: {ids.shape[0]} ids but {uv.shape[0]} pixel rows")
    slots = state.landmark_index(ids)
    finite = _finite_rows(ids, uv)
    if not np.all(finite):
        warnings.warn(f"{int((~finite).sum())} non-finite pixel observations dropped at t={state.t_s:.3f} s",
                      NavigationWarning, stacklevel=2)
    use = finite & (slots >= 0)
    h, H_r, H_l, depth = M.pinhole_model_batch(state.position_m, state.R_scene_body,
                                              state.landmarks_m[slots[use]], T_body_sensor, intrinsics)
    front = depth > 1e-3
    invalid = list(ids[~use]) + list(ids[use][~front])
    sel = np.flatnonzero(use)[front]
    z = uv[sel] - h[front]
    R = np.broadcast_to(np.eye(2) * sigma_px**2, (len(sel), 2, 2)).copy()
    return _gated_update(state, "pinhole", ids[sel], slots[sel], z, H_r[front], H_l[front], R,
                         state.t_s, gate_probability, invalid)


def observe_points(state: NavState, ids, points_sensor_m, T_body_sensor: np.ndarray, sigma_range_m: float = 0.1,
                   sigma_lateral_rad: float = 2e-3, gate_probability: float = 0.99,
                   normals_sensor=None) -> tuple[NavState, UpdateReport]:
    """Correct with 3-D Lidar points (k,3, sensor frame) of mapped landmarks ``ids``.

    ``normals_sensor`` (k,3): the local surface normal at each point, for the along-surface
    noise of :func:`models.lidar_point_noise`; None: lateral noise across the beam only.
    """
    ids = np.asarray(ids, np.int64).reshape(-1)
    y = np.asarray(points_sensor_m, float).reshape(-1, 3)
    if y.shape[0] != ids.shape[0]:
        raise ValueError(f"observe_points: {ids.shape[0]} ids but {y.shape[0]} point rows")
    normals = None if normals_sensor is None else np.asarray(normals_sensor, float).reshape(-1, 3)
    if normals is not None and normals.shape[0] != ids.shape[0]:
        raise ValueError(f"observe_points: {ids.shape[0]} ids but {normals.shape[0]} normal rows")
    slots = state.landmark_index(ids)
    finite = _finite_rows(ids, y)
    if not np.all(finite):
        warnings.warn(f"{int((~finite).sum())} non-finite Lidar points dropped at t={state.t_s:.3f} s",
                      NavigationWarning, stacklevel=2)
    use = np.flatnonzero(finite & (slots >= 0))
    Rsb = state.R_scene_body
    zs, Hr, Hl, Rs = [], [], [], []
    for i in use:   # 3x3 blocks; k is the number of tracked Lidar features (tens)
        h, H_r, H_l = M.lidar_point_model(state.position_m, Rsb, state.landmarks_m[slots[i]], T_body_sensor)
        zs.append(y[i] - h)
        Hr.append(H_r)
        Hl.append(H_l)
        Rs.append(M.lidar_point_noise(y[i], sigma_range_m, sigma_lateral_rad,
                                      None if normals is None else normals[i]))
    invalid = list(ids[~(finite & (slots >= 0))])
    if not len(use):
        return state, UpdateReport("lidar_point", ids[:0], ids[:0], np.asarray(invalid, np.int64), np.zeros(0))
    return _gated_update(state, "lidar_point", ids[use], slots[use], np.array(zs), np.array(Hr), np.array(Hl),
                         np.array(Rs), state.t_s, gate_probability, invalid)


def observe_robot(state: NavState, kind: str, z: np.ndarray, H_r: np.ndarray, R: np.ndarray,
                  gate_probability: float = 0.99, H_landmarks: dict | None = None) -> tuple[NavState, UpdateReport]:
    """Gated correction with a robot-only measurement (altimeter, velocity aid, position fix).

    ``H_landmarks`` optionally maps landmark slot -> (m,3) Jacobian block (the altimeter's
    dependence on the landmarks that define the local ground height).
    """
    z = np.asarray(z, float).reshape(-1)
    m = z.shape[0]
    empty = np.zeros(0, np.int64)
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(H_r)) and np.all(np.isfinite(R))):
        warnings.warn(f"{kind}: non-finite measurement at t={state.t_s:.3f} s dropped", NavigationWarning,
                      stacklevel=2)
        return state, UpdateReport(kind, empty, empty, np.array([-1]), np.zeros(0))
    n = state.covariance.shape[0]
    H = np.zeros((m, n))
    H[:, :ROBOT_DIM] = H_r
    for slot, block in (H_landmarks or {}).items():
        H[:, ROBOT_DIM + 3 * slot:ROBOT_DIM + 3 * slot + 3] = block
    inn = M.innovation(z, H, state.covariance, R)
    if inn.mahalanobis2 > M.gate_threshold(m, gate_probability):
        return state, UpdateReport(kind, empty, np.array([-1]), empty, np.array([inn.mahalanobis2]), inn.S)
    return kalman_update(state, z, H, R), UpdateReport(kind, np.array([-1]), empty, empty,
                                                       np.array([inn.mahalanobis2]), inn.S)


# ---------------------------------------------------------------------------------------------
# map management (eqs. (15)-(22))

def add_landmarks(state: NavState, ids, positions_m, G_R, G_w, R_w, t_s: float | None = None) -> NavState:
    """Stack k new landmarks (eq. (22)).  ``G_R`` (k,3,15), ``G_w`` (k,3,m), ``R_w`` (k,m,m)."""
    ids = np.asarray(ids, np.int64).reshape(-1)
    k = ids.shape[0]
    if k == 0:
        return state
    pos = np.asarray(positions_m, float).reshape(k, 3)
    if np.any(state.landmark_index(ids) >= 0) or len(np.unique(ids)) != k:
        raise ValueError(f"add_landmarks: ids already mapped or repeated: {ids.tolist()}")
    if not np.all(np.isfinite(pos)):
        raise ValueError("add_landmarks: landmark positions must be finite")
    P = M.augment_covariance(state.covariance, np.asarray(G_R, float).reshape(k, 3, ROBOT_DIM),
                             np.asarray(G_w, float), np.asarray(R_w, float))
    t = state.t_s if t_s is None else float(t_s)
    return replace(state, landmarks_m=np.vstack([state.landmarks_m, pos]),
                   landmark_ids=np.concatenate([state.landmark_ids, ids]),
                   landmark_last_seen_s=np.concatenate([state.landmark_last_seen_s, np.full(k, t)]),
                   landmark_hits=np.concatenate([state.landmark_hits, np.zeros(k, np.int64)]),
                   covariance=P)


def remove_landmarks(state: NavState, ids) -> NavState:
    """Delete landmarks (marginalisation in covariance form = drop rows/columns)."""
    slots = state.landmark_index(ids)
    slots = slots[slots >= 0]
    if not len(slots):
        return state
    keep = np.ones(state.n_landmarks, bool)
    keep[slots] = False
    keep_idx = np.concatenate([np.arange(ROBOT_DIM), ROBOT_DIM + (3 * np.flatnonzero(keep)[:, None]
                                                                   + np.arange(3)).reshape(-1)])
    return replace(state, landmarks_m=state.landmarks_m[keep], landmark_ids=state.landmark_ids[keep],
                   landmark_last_seen_s=state.landmark_last_seen_s[keep], landmark_hits=state.landmark_hits[keep],
                   covariance=state.covariance[np.ix_(keep_idx, keep_idx)])


def prune_landmarks(state: NavState, t_s: float, timeout_s: float) -> tuple[NavState, np.ndarray]:
    """Delete the landmarks not seen for longer than ``timeout_s``; returns (state, deleted ids)."""
    lost = state.landmark_ids[(t_s - state.landmark_last_seen_s) > timeout_s]
    return remove_landmarks(state, lost), lost


def free_slots(state: NavState, max_landmarks: int) -> int:
    return max(0, int(max_landmarks) - state.n_landmarks)


# ---------------------------------------------------------------------------------------------
# consistency

def nees(state: NavState, position_m=None, velocity_m_per_s=None, attitude_wxyz=None) -> float:
    """Normalised estimation error squared of the blocks whose truth is given (3 dof each)."""
    err, idx = [], []
    if position_m is not None:
        err.append(np.asarray(position_m, float) - state.position_m)
        idx.append(np.arange(0, 3))
    if velocity_m_per_s is not None:
        err.append(np.asarray(velocity_m_per_s, float) - state.velocity_m_per_s)
        idx.append(np.arange(3, 6))
    if attitude_wxyz is not None:
        err.append(so3_log(quat_to_matrix(attitude_wxyz) @ state.R_scene_body.T))
        idx.append(np.arange(6, 9))
    if not err:
        raise ValueError("nees: give at least one of position_m, velocity_m_per_s, attitude_wxyz")
    e = np.concatenate(err)
    i = np.concatenate(idx)
    return float(e @ np.linalg.solve(state.covariance[np.ix_(i, i)], e))


# ---------------------------------------------------------------------------------------------
# thin class

class EkfSlam:
    """Stateful wrapper: holds a :class:`NavState` and calls the pure functions above."""

    def __init__(self, state: NavState, gravity: GravityFn, config: FilterConfig = FilterConfig()):
        self.state = state
        self.gravity = gravity
        self.config = config

    def predict(self, specific_force_body_m_per_s2, angular_rate_body_rad_per_s, dt_s: float) -> NavState:
        self.state = predict(self.state, specific_force_body_m_per_s2, angular_rate_body_rad_per_s, dt_s,
                             self.gravity, self.config)
        return self.state

    def observe_pinhole(self, ids, uv_px, intrinsics, T_body_sensor, sigma_px=1.0) -> UpdateReport:
        self.state, rep = observe_pinhole(self.state, ids, uv_px, intrinsics, T_body_sensor, sigma_px,
                                          self.config.gate_probability)
        return rep

    def observe_points(self, ids, points_sensor_m, T_body_sensor, sigma_range_m=0.1, sigma_lateral_rad=2e-3,
                       normals_sensor=None):
        self.state, rep = observe_points(self.state, ids, points_sensor_m, T_body_sensor, sigma_range_m,
                                         sigma_lateral_rad, self.config.gate_probability, normals_sensor)
        return rep

    def observe_robot(self, kind, z, H_r, R, H_landmarks=None) -> UpdateReport:
        self.state, rep = observe_robot(self.state, kind, z, H_r, R, self.config.gate_probability, H_landmarks)
        return rep

    def add_landmarks(self, ids, positions_m, G_R, G_w, R_w) -> NavState:
        self.state = add_landmarks(self.state, ids, positions_m, G_R, G_w, R_w)
        return self.state

    def prune(self, t_s: float) -> np.ndarray:
        self.state, lost = prune_landmarks(self.state, t_s, self.config.landmark_timeout_s)
        return lost

    def nees(self, **truth) -> float:
        return nees(self.state, **truth)
