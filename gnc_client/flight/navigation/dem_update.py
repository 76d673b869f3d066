"""The Lidar-to-DEM position fix as pure functions.

Two steps, as a navigator uses them:

1. :func:`register_cloud` places one Lidar cloud in the scene with the estimated pose and
   registers it on the prior DEM (:func:`~gnc_client.flight.navigation.dem_match.match_cloud`),
   which gives a :class:`DemFixMeasurement`'s fix. The only randomness is the bootstrap's draws of
   the DEM error, from the generator passed in.
2. :func:`dem_fix_update` ``(state, measurement, config) -> (state, report)`` corrects the
   filter with it. With ``dem_fix_bias`` the error that consecutive fixes share is carried as the
   pseudo-landmark :attr:`~gnc_client.flight.navigation.keys.PseudoLandmark.DEM_BIAS`, a 3-D
   first-order Gauss-Markov bias: the measurement says when the bias was last brought forward
   (``bias_last_t_s``) so the function keeps no clock of its own. Only the directions
   :func:`fix_directions` allows enter the update (the report's ``innovation_to_scene``).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from . import ekf_slam as E
from .config import NavigatorConfig
from .keys import PseudoLandmark
from .updates import UpdateReport, _gated


@dataclass(frozen=True)
class DemFixMeasurement:
    """One registered cloud: ``fix`` (a successful ``dem_match.DemFix``), the cloud's extent.

    ``extent_cells``: the smaller side of the cloud's horizontal bounding box, in DEM cells.
    ``bias_last_t_s``: when the bias slot was last brought forward (-inf: never).
    """

    t_s: float
    fix: object
    extent_cells: float
    bias_last_t_s: float = -np.inf


def register_cloud(state: E.NavState, points_sensor_m: np.ndarray, T_body_sensor: np.ndarray, dem,
                   config: NavigatorConfig, rng: np.random.Generator):
    """Register one Lidar cloud (sensor frame, (N, 3)) on ``dem``: ``(fix, extent_cells)``.

    ``fix.ok`` False: no fix (``fix.reason`` says why). The state is read at its own time.
    """
    from .dem_match import match_cloud

    st = state
    Rsb = st.R_scene_body
    T = T_body_sensor
    R_ss = Rsb @ T[:3, :3]
    c = st.position_m + Rsb @ T[:3, 3]
    pts = np.asarray(points_sensor_m, float).reshape(-1, 3) @ R_ss.T + c
    sig = float(np.sqrt(np.max(np.linalg.eigvalsh(st.position_covariance[:2, :2]))))
    tilt_sigma_rad = (max(config.dem_fix_tilt_prior_scale
                          * float(np.sqrt(np.max(np.linalg.eigvalsh(st.attitude_covariance)))),
                          config.dem_fix_tilt_floor_rad)
                      if config.dem_fix_tilt else 0.0)
    fix = match_cloud(pts, st.position_m, dem, sig, n_sigma=config.dem_fix_n_sigma,
                      tilt_sigma_rad=tilt_sigma_rad, bootstrap_draws=config.dem_fix_bootstrap_draws, rng=rng)
    return fix, (cloud_extent_cells(pts, dem.cell_m) if fix.ok else 0.0)


def cloud_extent_cells(points_scene_m: np.ndarray, cell_m: float) -> float:
    """The smaller side of the cloud's horizontal bounding box, in DEM cells of ``cell_m``."""
    on_dem = points_scene_m[np.all(np.isfinite(points_scene_m), axis=1)]
    return float(np.min(np.ptp(on_dem[:, :2], axis=0))) / cell_m if len(on_dem) else 0.0


def dem_fix_update(state: E.NavState, meas: DemFixMeasurement,
                   config: NavigatorConfig) -> tuple[E.NavState, UpdateReport]:
    """Correct with one DEM fix (the state at ``meas.t_s``).

    The report's ``innovation`` and ``innovation_to_scene`` are in the used directions (rows of
    :func:`fix_directions`); with ``dem_fix_bias`` the bias slot is brought to ``meas.t_s`` (added
    on first use) whether or not the fix passes the gate.
    """
    cfg = config
    t_s = meas.t_s
    st = state
    fix = scale_bootstrap(meas.fix, cfg.dem_fix_bootstrap_variance_scale)
    H = np.zeros((3, E.ROBOT_DIM))
    H[:, 0:3] = np.eye(3)
    H[:, 6:9] = fix.J_attitude
    z = np.asarray(fix.offset_m, float)
    H_l = None
    local = fix.covariance if fix.bootstrap_covariance is None else fix.covariance - fix.bootstrap_covariance
    shared = bias_covariance(fix, cfg)
    Q = fix_directions(shared, fix.bootstrap_covariance is not None, st.position_covariance, meas.extent_cells, cfg)
    if cfg.dem_fix_bias:
        # the slot's stationary covariance no wider than the fix is ever used: a 50 m along-axis
        # sigma of an unused direction would stay in the slot for tens of seconds and take the
        # later, usable fixes' innovation
        slot_cov = (cap_to_position(shared, st.position_covariance, cfg)
                    if fix.bootstrap_covariance is not None else shared)
        st, slot = propagate_bias(st, t_s, meas.bias_last_t_s, slot_cov, cfg)
        z = z - st.landmarks_m[slot]
        H_l = {int(slot): np.eye(3)}
        white = np.array([cfg.dem_fix_white_xy_m, cfg.dem_fix_white_xy_m, cfg.dem_fix_white_z_m])
        R = local * cfg.dem_fix_inflation + np.diag(white**2)
    else:
        R = local * cfg.dem_fix_inflation + shared
    z, H, R = Q @ z, Q @ H, Q @ R @ Q.T
    if H_l is not None:
        H_l = {k: Q @ v for k, v in H_l.items()}
    return _gated(st, "dem_fix", z, H, R, cfg.filter.gate_probability, H_l, innovation_to_scene=Q.T)


def scale_bootstrap(fix, scale: float):
    """``fix`` with its bootstrap covariance (and that share of its covariance) times ``scale``."""
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"NavigatorConfig.dem_fix_bootstrap_variance_scale must be finite and > 0, got {scale!r}")
    if fix.bootstrap_covariance is None or scale == 1.0:
        return fix
    boot = scale * np.asarray(fix.bootstrap_covariance, float)
    return replace(fix, covariance=fix.covariance - fix.bootstrap_covariance + boot, bootstrap_covariance=boot)


def with_horizontal_variances(C: np.ndarray, new_variances) -> np.ndarray:
    """A copy of the 3x3 ``C`` whose horizontal block keeps its principal directions ``V`` and takes
    the variances ``new_variances(w, V)`` in place of its own ``w``."""
    C = np.array(C, float)
    w, V = np.linalg.eigh(0.5 * (C[:2, :2] + C[:2, :2].T))
    C[:2, :2] = (V * new_variances(w, V)) @ V.T
    return C


def fix_directions(shared: np.ndarray, bootstrapped: bool, position_covariance: np.ndarray,
                   extent_cells: float, config: NavigatorConfig) -> np.ndarray:
    """The scene directions (rows of unit vectors, height last) along which a fix is used;
    ``shared``: its shared-error covariance (:func:`bias_covariance`), ``bootstrapped``:
    whether that came from a bootstrap (the rule below needs one).

    The height always. The horizontal only over a cloud of at least ``dem_fix_min_extent_cells``,
    and then each principal direction of the fix's shared error only where that error's sigma
    is at most ``dem_fix_max_bias_to_position_sigma`` times the position's sigma along it: a
    fix that knows a direction far worse than the filter adds next to nothing to the position,
    but its bias slot still takes the innovation, and later fixes then split their innovation
    against that junk.
    """
    cfg = config
    rows = []
    if extent_cells >= cfg.dem_fix_min_extent_cells:
        w, V = np.linalg.eigh(np.asarray(shared, float)[:2, :2])
        P = np.asarray(position_covariance, float)[:2, :2]
        for k in range(2):
            u = V[:, k]
            if (not bootstrapped
                    or np.sqrt(w[k]) <= cfg.dem_fix_max_bias_to_position_sigma * np.sqrt(float(u @ P @ u))):
                rows.append([u[0], u[1], 0.0])
    rows.append([0.0, 0.0, 1.0])
    return np.array(rows)


def cap_to_position(C: np.ndarray, position_covariance: np.ndarray, config: NavigatorConfig) -> np.ndarray:
    """``C`` (3x3) with each horizontal principal sigma at most ``dem_fix_max_bias_to_position_sigma``
    times the position's sigma along it."""
    P = np.asarray(position_covariance, float)[:2, :2]
    ratio2 = config.dem_fix_max_bias_to_position_sigma ** 2
    return with_horizontal_variances(C, lambda w, V: np.minimum(w, ratio2 * np.einsum("ik,ij,jk->k", V, P, V)))


def bias_covariance(fix, config: NavigatorConfig) -> np.ndarray:
    """The stationary covariance of the DEM-fix error that consecutive fixes share (3x3).

    With a bootstrap (:mod:`dem_match` "Bootstrap") its spread, the horizontal part floored at
    ``dem_fix_bootstrap_floor_xy_m`` and the height at ``dem_fix_floor_z_m``; without one the
    isotropic floors."""
    cfg = config
    if fix.bootstrap_covariance is None:
        return np.diag(np.array([cfg.dem_fix_floor_xy_m, cfg.dem_fix_floor_xy_m, cfg.dem_fix_floor_z_m]) ** 2)
    C = with_horizontal_variances(fix.bootstrap_covariance,
                                  lambda w, V: np.maximum(w, cfg.dem_fix_bootstrap_floor_xy_m ** 2))
    C[2, 2] = max(C[2, 2], cfg.dem_fix_floor_z_m ** 2)
    return C


def propagate_bias(state: E.NavState, t_s: float, last_t_s: float, stationary: np.ndarray,
                   config: NavigatorConfig) -> tuple[E.NavState, int]:
    """The DEM-fix bias slot brought from ``last_t_s`` to ``t_s`` (Gauss-Markov decay towards
    ``stationary``, its covariance now), added on first use; ``(state, slot)``."""
    st = state
    sig2 = np.asarray(stationary, float)
    slot = st.slot_of(PseudoLandmark.DEM_BIAS)
    if slot < 0:
        st = E.add_landmarks(st, [PseudoLandmark.DEM_BIAS], np.zeros((1, 3)), np.zeros((1, 3, E.ROBOT_DIM)),
                             np.eye(3)[None], sig2[None], t_s)
        return st, st.n_landmarks - 1
    a = float(np.exp(-max(t_s - last_t_s, 0.0) / config.dem_fix_bias_tau_s))
    j = E.ROBOT_DIM + 3 * slot + np.arange(3)
    P = st.covariance.copy()
    P[j, :] *= a
    P[:, j] *= a
    P[np.ix_(j, j)] += (1.0 - a * a) * sig2
    lm = st.landmarks_m.copy()
    lm[slot] *= a
    return replace(st, covariance=P, landmarks_m=lm), slot
