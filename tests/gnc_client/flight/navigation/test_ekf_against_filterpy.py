"""The EKF's correction and NEES against filterpy, an outside authority, on a linear case.

A position and velocity measurement is linear in the error state, so the filter's Joseph-form
update must give what filterpy's linear KalmanFilter gives for the same prior, H, R and z: the
same correction (read back with boxminus, the error-state difference) and the same posterior
covariance. The NEES must equal filterpy.stats.NEES on the same errors."""
from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from filterpy.stats import NEES

from gnc_client.flight.navigation.ekf_slam import boxminus, initial_state, kalman_update, nees

ROBOT_DIM = 15


def random_prior(rng: np.random.Generator):
    state = initial_state(12.0, [10.0, -20.0, 1500.0], [1.0, 0.5, -30.0], [1.0, 0.0, 0.0, 0.0])
    # a full, well-conditioned covariance with the filter's scales (metres, m/s, radians, biases)
    scales = np.array([3, 3, 3, 0.2, 0.2, 0.2, 0.01, 0.01, 0.01, 1e-3, 1e-3, 1e-3, 1e-4, 1e-4, 1e-4])
    A = rng.normal(size=(ROBOT_DIM, ROBOT_DIM))
    C = A @ A.T / ROBOT_DIM + 0.5 * np.eye(ROBOT_DIM)
    P = C * np.outer(scales, scales)
    from dataclasses import replace
    return replace(state, covariance=P)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_position_and_velocity_update_matches_filterpy(seed):
    rng = np.random.default_rng(seed)
    prior = random_prior(rng)
    H = np.zeros((6, ROBOT_DIM))
    H[:, :6] = np.eye(6)
    R = np.diag([1.0, 1.5, 0.5, 0.05, 0.05, 0.02]) ** 2
    truth = np.concatenate([prior.position_m, prior.velocity_m_per_s]) + rng.normal(size=6) * [2, 2, 2, 0.1, 0.1, 0.1]
    z = truth - np.concatenate([prior.position_m, prior.velocity_m_per_s])   # innovation on a zero error state

    post = kalman_update(prior, z, H, R)

    kf = KalmanFilter(dim_x=ROBOT_DIM, dim_z=6)
    kf.x = np.zeros(ROBOT_DIM)            # the error state about the prior's mean
    kf.P = prior.covariance.copy()
    kf.H, kf.R = H, R
    kf.update(z)
    # correction: within 1 um and 1 nrad (float64 rounding of different but equal formulas)
    dx = boxminus(post, prior)
    np.testing.assert_allclose(dx[:6], kf.x[:6], atol=1e-6)
    np.testing.assert_allclose(dx[6:9], kf.x[6:9], atol=1e-9)
    np.testing.assert_allclose(dx[9:], kf.x[9:], atol=1e-10)
    # posterior covariance: relative to each element's scale
    scale = np.sqrt(np.outer(np.diag(kf.P), np.diag(kf.P)))
    np.testing.assert_allclose(post.covariance / scale, kf.P / scale, atol=1e-9)


def test_nees_matches_filterpy_stats():
    rng = np.random.default_rng(7)
    prior = random_prior(rng)
    err = rng.normal(size=6) * [2, 2, 2, 0.1, 0.1, 0.1]
    ours = nees(prior, position_m=prior.position_m + err[:3], velocity_m_per_s=prior.velocity_m_per_s + err[3:])
    theirs = NEES(np.array([err]), np.zeros((1, 6)), [prior.covariance[:6, :6]])[0]
    assert ours == pytest.approx(theirs, rel=1e-12)
