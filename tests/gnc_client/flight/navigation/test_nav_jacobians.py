"""Every analytic Jacobian of the navigation models against central differences."""
import numpy as np
import pytest

from gnc_client.flight.navigation import ekf_slam as E
from gnc_client.flight.navigation import models as M
from gnc_client.flight.navigation.geometry import quat_to_matrix, so3_exp, so3_log, transform, matrix_to_quat


def num_jac(fun, x0, eps=1e-6):
    f0 = np.atleast_1d(fun(x0))
    J = np.zeros((f0.size, x0.size))
    for i in range(x0.size):
        e = np.zeros_like(x0)
        e[i] = eps
        J[:, i] = (np.atleast_1d(fun(x0 + e)) - np.atleast_1d(fun(x0 - e))) / (2 * eps)
    return J


def perturb(p, R, dx):
    """Robot error (15) applied to position and attitude (global attitude error)."""
    return p + dx[0:3], so3_exp(dx[6:9]) @ R


@pytest.fixture
def geom():
    rng = np.random.default_rng(3)
    p = np.array([10.0, -5.0, 400.0])
    R = so3_exp(np.array([np.pi, 0.0, 0.0]) + 0.1 * rng.normal(size=3))   # roughly looking down
    T_bs = transform(so3_exp(0.05 * rng.normal(size=3)), np.array([0.3, -0.2, 0.5]))
    lm = p + R @ (T_bs[:3, :3] @ np.array([30.0, -20.0, 380.0]) + T_bs[:3, 3])
    intr = M.CameraIntrinsics.from_fov(512, 512, np.radians(40))
    return p, R, T_bs, lm, intr


def test_pinhole_jacobians(geom):
    p, R, T, lm, intr = geom
    uv, H_r, H_l, depth = M.pinhole_model(p, R, lm, T, intr)
    assert depth > 0
    f = lambda dx: M.pinhole_model(*perturb(p, R, dx), lm, T, intr)[0]
    np.testing.assert_allclose(H_r, num_jac(f, np.zeros(15)), rtol=1e-5, atol=1e-6)
    g = lambda dl: M.pinhole_model(p, R, lm + dl, T, intr)[0]
    np.testing.assert_allclose(H_l, num_jac(g, np.zeros(3)), rtol=1e-5, atol=1e-7)
    # the batch version agrees with the single one
    uvb, Hrb, Hlb, zb = M.pinhole_model_batch(p, R, np.stack([lm, lm + 5.0]), T, intr)
    np.testing.assert_allclose(uvb[0], uv)
    np.testing.assert_allclose(Hrb[0], H_r, atol=1e-12)
    np.testing.assert_allclose(Hlb[0], H_l, atol=1e-12)


def test_lidar_point_jacobians(geom):
    p, R, T, lm, _ = geom
    h, H_r, H_l = M.lidar_point_model(p, R, lm, T)
    f = lambda dx: M.lidar_point_model(*perturb(p, R, dx), lm, T)[0]
    np.testing.assert_allclose(H_r, num_jac(f, np.zeros(15)), rtol=1e-6, atol=1e-6)
    g = lambda dl: M.lidar_point_model(p, R, lm + dl, T)[0]
    np.testing.assert_allclose(H_l, num_jac(g, np.zeros(3)), atol=1e-7)


def test_landmark_init_jacobians(geom):
    """G_R and G_w of eqs. (16)-(22), for a 3-D Lidar point and for pixel + range."""
    p, R, T, lm, intr = geom
    y = np.array([30.0, -20.0, 380.0])
    pt, G_R, G_w = M.landmark_from_sensor_point(p, R, T, y)
    np.testing.assert_allclose(pt, lm, atol=1e-9)
    np.testing.assert_allclose(G_R, num_jac(lambda dx: M.landmark_from_sensor_point(*perturb(p, R, dx), T, y)[0],
                                            np.zeros(15)), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(G_w, num_jac(lambda w: M.landmark_from_sensor_point(p, R, T, w)[0], y), atol=1e-7)
    uv, _, _, _ = M.pinhole_model(p, R, lm, T, intr)
    rng_m = float(np.linalg.norm(y))
    w0 = np.array([uv[0], uv[1], rng_m])
    g = lambda w: M.landmark_from_pixel_range(p, R, T, intr, w[:2], w[2])[0]
    pt2, G_R2, G_w2 = M.landmark_from_pixel_range(p, R, T, intr, uv, rng_m)
    np.testing.assert_allclose(pt2, lm, atol=1e-6)      # g is the inverse of h
    np.testing.assert_allclose(G_w2, num_jac(g, w0, eps=1e-4), rtol=1e-5, atol=1e-6)
    gr = lambda dx: M.landmark_from_pixel_range(*perturb(p, R, dx), T, intr, uv, rng_m)[0]
    np.testing.assert_allclose(G_R2, num_jac(gr, np.zeros(15)), rtol=1e-6, atol=1e-6)


def test_altimeter_jacobian(geom):
    p, R, T, _, _ = geom
    zg = 12.0
    r, H, dr_dz = M.altimeter_model(p, R, T, zg)
    assert np.isfinite(r) and r > 0
    f = lambda dx: M.altimeter_model(*perturb(p, R, dx), T, zg)[0]
    np.testing.assert_allclose(H, num_jac(f, np.zeros(15)), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(dr_dz, num_jac(lambda z: M.altimeter_model(p, R, T, z[0])[0], np.array([zg]))[0, 0],
                               rtol=1e-7)
    # the range really is the boresight distance to the plane z = zg
    ps = p + R @ T[:3, 3]
    d = R @ T[:3, :3][:, 2]
    np.testing.assert_allclose((ps + r * d)[2], zg, atol=1e-9)


def test_sensor_velocity_jacobian(geom):
    p, R, T, _, _ = geom
    v = np.array([3.0, -2.0, -15.0])
    h, H = M.sensor_velocity_model(v, R, T)
    np.testing.assert_allclose(h, T[:3, :3].T @ R.T @ v)
    f = lambda dx: M.sensor_velocity_model(v + dx[3:6], so3_exp(dx[6:9]) @ R, T)[0]
    np.testing.assert_allclose(H, num_jac(f, np.zeros(15)), rtol=1e-6, atol=1e-8)


def test_velocity_and_position_models():
    v = np.array([1.0, 2.0, -3.0])
    h, H = M.velocity_model(v)
    np.testing.assert_array_equal(h, v)
    assert H[:, 3:6].tolist() == np.eye(3).tolist() and np.count_nonzero(H) == 3
    h, H = M.horizontal_position_model(np.array([5.0, 6.0, 7.0]))
    np.testing.assert_array_equal(h, [5.0, 6.0])
    assert np.count_nonzero(H) == 2 and H[0, 0] == 1 and H[1, 1] == 1


def test_prediction_jacobians():
    """F_R and F_u of the IMU step against differences of the full nonlinear propagation."""
    rng = np.random.default_rng(1)
    GM = 7.210443e9
    centre = np.array([0.0, 0.0, -251967.0])
    gravity = lambda pos: -GM * (pos - centre) / np.linalg.norm(pos - centre) ** 3
    st = E.initial_state(0.0, [10.0, 20.0, 800.0], [3.0, -1.0, -20.0], matrix_to_quat(so3_exp(rng.normal(size=3))))
    st = E.replace(st, accel_bias_m_per_s2=np.array([1e-3, -2e-3, 5e-4]), gyro_bias_rad_per_s=np.array([1e-4, 2e-4, -3e-4]))
    f_m = np.array([0.2, -0.1, 0.9])
    w_m = np.array([0.3, -0.2, 0.5])
    dt = 0.05
    Om = (1e-3, 2e-3, 5.3e-3)      # exaggerated spin so the Coriolis terms are tested
    F, Fu = E.prediction_jacobians(st, f_m, w_m, dt, gravity, Om)

    def step(dx):
        s = E.inject(st, np.concatenate([dx, np.zeros(0)]))
        p, v, Rn, _, _ = E.propagate_mean(s, f_m, w_m, dt, gravity, Om)
        out = E.replace(s, position_m=p, velocity_m_per_s=v, attitude_wxyz=matrix_to_quat(Rn))
        return out

    ref = step(np.zeros(15))
    Fn = num_jac(lambda dx: E.boxminus(step(dx), ref), np.zeros(15), eps=1e-6)
    np.testing.assert_allclose(F, Fn, rtol=1e-5, atol=1e-7)

    def step_u(du):
        # du[0:6]: white noise added to the measured specific force and rate
        s = E.replace(st, accel_bias_m_per_s2=st.accel_bias_m_per_s2 - du[0:3],
                      gyro_bias_rad_per_s=st.gyro_bias_rad_per_s - du[3:6])
        p, v, Rn, _, _ = E.propagate_mean(s, f_m, w_m, dt, gravity, Om)
        out = E.replace(st, position_m=p, velocity_m_per_s=v, attitude_wxyz=matrix_to_quat(Rn),
                        accel_bias_m_per_s2=st.accel_bias_m_per_s2 + du[6:9],
                        gyro_bias_rad_per_s=st.gyro_bias_rad_per_s + du[9:12])
        return out

    ref_u = step_u(np.zeros(12))
    Fun = num_jac(lambda du: E.boxminus(step_u(du), ref_u), np.zeros(12), eps=1e-6)
    np.testing.assert_allclose(Fu[:, 0:3], Fun[:, 0:3], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(Fu[:, 3:6], Fun[:, 3:6], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(Fu[:, 6:12], Fun[:, 6:12], atol=1e-9)


def test_so3_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        phi = rng.normal(size=3)
        phi *= min(1.0, 3.0 / np.linalg.norm(phi))
        np.testing.assert_allclose(so3_log(so3_exp(phi)), phi, atol=1e-9)
        q = matrix_to_quat(so3_exp(phi))
        np.testing.assert_allclose(quat_to_matrix(q), so3_exp(phi), atol=1e-12)


def test_attitude_model_jacobian(geom):
    """Star tracker: the residual Log(R_meas R_est^T) moves by -H dx for an error-state step dx."""
    p, R, _, _, _ = geom
    R_meas = so3_exp(np.array([2e-4, -1e-4, 3e-4])) @ R
    h, H = M.attitude_model(R)
    np.testing.assert_allclose(h, R)
    # exact where the filter linearises it (prediction = measurement) ...
    f0 = lambda dx: -M.attitude_residual(R, perturb(p, R, dx)[1])
    np.testing.assert_allclose(H, num_jac(f0, np.zeros(15)), atol=1e-8)
    # ... and off it by the BCH term, half the residual (here 2e-4 of 4e-4 rad)
    f = lambda dx: -M.attitude_residual(R_meas, perturb(p, R, dx)[1])
    np.testing.assert_allclose(H, num_jac(f, np.zeros(15)), atol=2.5e-4)
    np.testing.assert_allclose(M.attitude_residual(R_meas, R), [2e-4, -1e-4, 3e-4], atol=1e-12)


def test_lidar_point_noise_on_a_slant_plane_matches_monte_carlo():
    """A keypoint error of sigma_lateral_rad turns the beam; the point then slides along the ground
    plane, not across the beam. Monte-Carlo intersections of turned beams with a plane seen 60 deg
    off its normal agree with the model to 2 % per axis (tolerance in metres below)."""
    rng = np.random.default_rng(11)
    n = np.array([0.0, np.sin(np.radians(60.0)), -np.cos(np.radians(60.0))])   # sensor frame
    x = np.array([0.0, 0.0, 500.0])                                              # boresight point
    d = float(n @ x)
    sig_lat, sig_r = 2.7e-3, 0.05
    k = 200_000
    du = rng.normal(scale=sig_lat, size=(k, 2))
    beams = np.column_stack([du, np.ones(k)])
    beams /= np.linalg.norm(beams, axis=1, keepdims=True)
    hits = beams * (d / (beams @ n))[:, None] + rng.normal(scale=sig_r, size=(k, 1)) * beams
    emp = np.cov((hits - x).T)
    model = M.lidar_point_noise(x, sig_r, sig_lat, normal_s=n)
    sd_emp, sd_model = np.sqrt(np.diag(emp)), np.sqrt(np.diag(model))
    # across the slope 1.35 m, along the beam tan(60) x that = 2.3 m; range noise alone is 0.05 m
    assert sd_model[2] == pytest.approx(np.hypot(np.tan(np.radians(60.0)) * 500 * sig_lat, sig_r), rel=1e-6)
    np.testing.assert_allclose(sd_model, sd_emp, rtol=0.02, atol=0.005)
    assert abs(model[1, 2] - emp[1, 2]) < 0.02 * np.sqrt(emp[1, 1] * emp[2, 2])
    # the old across-the-beam model would put the along-beam spread at the range noise
    assert M.lidar_point_noise(x, sig_r, sig_lat)[2, 2] == pytest.approx(sig_r**2)
    with pytest.raises(ValueError, match="normal_s"):
        M.lidar_point_noise(x, sig_r, sig_lat, normal_s=np.zeros(3))


def test_lidar_point_noise_at_grazing_incidence_is_bounded():
    x = np.array([0.0, 0.0, 100.0])
    grazing = M.lidar_point_noise(x, 0.05, 1e-3, normal_s=np.array([1.0, 0.0, 0.0]))   # beam along the plane
    assert np.all(np.isfinite(grazing))
    assert np.sqrt(grazing[0, 0]) <= 100 * 1e-3 * (1 + 1 / M.MIN_COS_INCIDENCE ** 2) ** 0.5 + 1e-9


def test_lidar_point_noise_batch_equals_the_single_model():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(6, 3)) + np.array([0.0, 0.0, 300.0])
    n = rng.normal(size=(6, 3))
    n[2] = np.nan
    batch = M.lidar_point_noise_batch(x, 0.05, 2e-3, n)
    for k in range(6):
        single = M.lidar_point_noise(x[k], 0.05, 2e-3, None if k == 2 else n[k])
        np.testing.assert_allclose(batch[k], single, rtol=1e-12, atol=1e-15)
