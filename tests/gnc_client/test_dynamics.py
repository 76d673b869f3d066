"""Truth dynamics against analytic solutions, conservation laws and an inertial-frame integration."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from gnc_client.attitude import attitude_from_axis_and_heading, quat_rotate, quat_to_matrix
from gnc_client.dynamics import (
    G0_M_PER_S2,
    DynamicsParams,
    GravityModel,
    ThrustCommand,
    TruthDynamics,
    TruthState,
    VehicleParams,
    T_scene_sensor,
    gravitational_acceleration_m_per_s2,
    gravity_gradient_per_s2,
    jacobi_constant_m2_per_s2,
    mean_thrust_over_step_N,
    rk4_step,
    translational_derivative,
    translational_jacobian,
)
from scenes.bodies import ENCELADUS
from scenes.frames import SiteFrame, T_body_sensor

SITE = SiteFrame(ENCELADUS, -82.36, 331.76)  # the Goguen point on Baghdad Sulcus


def _vehicle(**kw):
    base = dict(dry_mass_kg=400.0, wet_mass_kg=1000.0, isp_s=300.0, thrust_min_N=0.0, thrust_max_N=2000.0)
    base.update(kw)
    return VehicleParams(**base)


def _coast(state, params, dt, n):
    for _ in range(n):
        state = rk4_step(state, np.zeros(3), dt, params)
    return state


def test_enceladus_surface_gravity_and_inverse_square():
    g = GravityModel.from_site(SITE)
    g0 = np.linalg.norm(gravitational_acceleration_m_per_s2(np.zeros(3), g))
    assert abs(g0 - 0.1136) < 1e-4
    # Straight down, toward the centre.
    np.testing.assert_allclose(gravitational_acceleration_m_per_s2(np.zeros(3), g) / g0, [0, 0, -1], atol=1e-15)
    h = np.array([1.0, 1e3, 1e4, 1e5])
    r = np.column_stack([np.zeros(4), np.zeros(4), h])
    gh = np.linalg.norm(gravitational_acceleration_m_per_s2(r, g), axis=1)
    R = ENCELADUS.mean_radius_m
    np.testing.assert_allclose(gh / g0, (R / (R + h)) ** 2, rtol=1e-12)
    # Off-axis points still pull toward the centre, not "down" in the scene.
    p = np.array([5e4, 0.0, 0.0])
    a = gravitational_acceleration_m_per_s2(p, g)
    c = SITE.centre_of_body_scene_m
    np.testing.assert_allclose(a / np.linalg.norm(a), (c - p) / np.linalg.norm(c - p), atol=1e-15)


def test_flat_free_fall_is_exact_over_60_s():
    g = np.array([0.01, -0.02, -0.1136])
    params = DynamicsParams(_vehicle(), GravityModel.flat(g))
    r0, v0 = np.array([10.0, -5.0, 500.0]), np.array([1.5, 0.3, -4.0])
    s = TruthState.upright(0.0, r0, v0, 900.0)
    s = _coast(s, params, 0.1, 600)
    t = s.t_s
    assert abs(t - 60.0) < 1e-9
    np.testing.assert_allclose(s.position_m, r0 + v0 * t + 0.5 * g * t**2, atol=1e-6, rtol=0)
    np.testing.assert_allclose(s.velocity_m_per_s, v0 + g * t, atol=1e-9, rtol=0)
    assert s.mass_kg == 900.0


def _fast_spin_gravity():
    # A 50x faster spin than Enceladus' makes the frame terms big enough to test at all.
    w = 50 * SITE.rotation_rate_scene_rad_per_s
    return GravityModel(ENCELADUS.gm_m3_per_s2, SITE.centre_of_body_scene_m, w)


def test_jacobi_integral_is_conserved_in_the_rotating_frame():
    g = _fast_spin_gravity()
    params = DynamicsParams(_vehicle(), g)
    s = TruthState.upright(0.0, [200.0, -100.0, 3000.0], [15.0, -8.0, 20.0], 900.0)
    j0 = jacobi_constant_m2_per_s2(s.position_m, s.velocity_m_per_s, g)
    js = []
    for _ in range(30):
        s = _coast(s, params, 0.5, 20)
        js.append(jacobi_constant_m2_per_s2(s.position_m, s.velocity_m_per_s, g))
    # |J| ~ 2.9e4 m^2/s^2; RK4 at 0.5 s keeps it to ~1e-10 of that over 300 s.
    assert np.max(np.abs(np.array(js) - j0)) < 1e-7


def test_rotating_frame_trajectory_matches_inertial_two_body():
    """Coriolis and centrifugal signs: map the scene-frame coast to an inertial frame and compare."""
    g = _fast_spin_gravity()
    params = DynamicsParams(_vehicle(), g)
    c, w = g.centre_of_body_scene_m, g.rotation_rate_scene_rad_per_s
    r0, v0 = np.array([300.0, 200.0, 2000.0]), np.array([10.0, -20.0, 5.0])
    s = _coast(TruthState.upright(0.0, r0, v0, 900.0), params, 0.25, 1200)  # 300 s
    gm = ENCELADUS.gm_m3_per_s2

    def f(t, y):
        return np.concatenate([y[3:], -gm * y[:3] / np.linalg.norm(y[:3]) ** 3])

    # Inertial frame = scene axes frozen at t = 0, origin at the centre.
    y0 = np.concatenate([r0 - c, v0 + np.cross(w, r0 - c)])
    sol = solve_ivp(f, (0.0, 300.0), y0, method="DOP853", rtol=1e-13, atol=1e-9)
    R_in_scene = Rotation.from_rotvec(w * 300.0).as_matrix()  # the scene axes after 300 s
    r_scene = R_in_scene.T @ sol.y[:3, -1] + c
    v_scene = R_in_scene.T @ (sol.y[3:, -1] - np.cross(w, sol.y[:3, -1]))
    np.testing.assert_allclose(s.position_m, r_scene, atol=1e-5)
    np.testing.assert_allclose(s.velocity_m_per_s, v_scene, atol=1e-7)
    # The same with the frame terms switched off misses by metres: the test has teeth.
    bad = _coast(TruthState.upright(0.0, r0, v0, 900.0),
                 DynamicsParams(_vehicle(), GravityModel(gm, c, np.zeros(3))), 0.25, 1200)
    assert np.linalg.norm(bad.position_m - r_scene) > 1.0


@pytest.mark.parametrize("cant_deg", [0.0, 27.0])
def test_rocket_equation_in_free_space(cant_deg):
    veh = _vehicle(cant_deg=cant_deg, throttle_time_constant_s=0.3)
    params = DynamicsParams(veh, GravityModel.free_space())
    thrust = 1500.0
    q = attitude_from_axis_and_heading([0.0, 0.6, 0.8])
    s = TruthState(0.0, np.zeros(3), np.zeros(3), q, np.zeros(3), 1000.0, thrust)  # already at full thrust
    cmd = thrust * quat_rotate(q, [0.0, 0.0, 1.0])
    for _ in range(1000):
        s = rk4_step(s, cmd, 0.1, params)
    ve = veh.isp_s * G0_M_PER_S2 * math.cos(math.radians(cant_deg))
    m1 = 1000.0 - thrust * 100.0 / ve
    assert abs(s.mass_kg - m1) < 1e-9
    dv = np.linalg.norm(s.velocity_m_per_s)
    assert abs(dv / (ve * math.log(1000.0 / m1)) - 1.0) < 1e-6
    np.testing.assert_allclose(s.velocity_m_per_s / dv, [0.0, 0.6, 0.8], atol=1e-12)


def test_throttle_lag_step_response():
    tau = 0.5
    veh = _vehicle(thrust_min_N=100.0, throttle_time_constant_s=tau)
    params = DynamicsParams(veh, GravityModel.free_space())
    s = TruthState.upright(0.0, np.zeros(3), np.zeros(3), 1000.0, thrust_N=100.0)
    dt = 0.01
    out = [s]
    for _ in range(300):
        out.append(rk4_step(out[-1], [0.0, 0.0, 500.0], dt, params))
    T = np.array([o.thrust_N for o in out])
    t = np.array([o.t_s for o in out])
    k = int(round(tau / dt))
    assert abs((T[k] - 100.0) / 400.0 - (1.0 - math.exp(-1.0))) < 1e-9  # 63.2% at one time constant
    assert np.all(np.diff(T) > 0)
    # The mass follows the integral of the lagged thrust, not of the command.
    burnt = 500.0 * t - 400.0 * tau * (1.0 - np.exp(-t / tau))
    m = np.array([o.mass_kg for o in out])
    np.testing.assert_allclose(m, 1000.0 - burnt * veh.mass_flow_per_thrust_kg_per_N_s, atol=1e-9)



@pytest.mark.parametrize("n_parts", [1, 10])
def test_mean_thrust_over_a_step_gives_the_truth_delta_v(n_parts):
    """An integrating accelerometer's samples over one step add up to the truth's delta-v.

    Free space, upright, a throttle step from 100 N to 900 N with a 0.1 s lag over a 0.1 s step:
    the thrust at the step's end is 605.7 N, its mean 416 N; sampling the end value put 0.02 m/s
    per throttle change into the navigation."""
    veh = _vehicle(thrust_min_N=100.0, throttle_time_constant_s=0.1)
    params = DynamicsParams(veh, GravityModel.free_space())
    s0 = TruthState.upright(0.0, np.zeros(3), np.zeros(3), 1000.0, thrust_N=100.0)
    dt = 0.1
    s1 = rk4_step(s0, [0.0, 0.0, 900.0], dt, params)
    means = mean_thrust_over_step_N(s0, [0.0, 0.0, 900.0], dt, veh, n_parts)
    assert means.shape == (n_parts,) and np.all(np.diff(means) > 0)
    # the truth's RK4 is Simpson's rule on the exponential lag here: 2e-5 m/s off the exact mean
    dv_imu = float(np.mean(means)) * dt / (0.5 * (s0.mass_kg + s1.mass_kg))
    assert abs(dv_imu - s1.velocity_m_per_s[2]) < 5e-5
    assert abs(s1.thrust_N * dt / s1.mass_kg - s1.velocity_m_per_s[2]) > 0.015  # the end value is wrong
    # the engine off, or an empty tank: no thrust; no lag: the target throughout
    assert np.all(mean_thrust_over_step_N(s0, np.zeros(3), dt, veh, n_parts) == 0.0)
    assert np.all(mean_thrust_over_step_N(s0, [0, 0, 900.0], dt, veh, n_parts, engine_on=False) == 0.0)
    dry = TruthState.upright(0.0, np.zeros(3), np.zeros(3), veh.dry_mass_kg, thrust_N=300.0)
    assert np.all(mean_thrust_over_step_N(dry, [0, 0, 900.0], dt, veh, n_parts) == 0.0)
    np.testing.assert_allclose(mean_thrust_over_step_N(s0, [0, 0, 900.0], dt, _vehicle(thrust_min_N=100.0), n_parts),
                               900.0)
    with pytest.raises(ValueError, match="n_parts"):
        mean_thrust_over_step_N(s0, [0, 0, 900.0], dt, veh, 0)

def test_engine_bounds_off_state_and_relight():
    veh = _vehicle(thrust_min_N=100.0, thrust_max_N=800.0)
    params = DynamicsParams(veh, GravityModel.free_space())
    s = TruthState.upright(0.0, np.zeros(3), np.zeros(3), 1000.0)
    assert rk4_step(s, [0, 0, 5000.0], 0.1, params).thrust_N == 800.0
    assert rk4_step(s, [0, 0, 10.0], 0.1, params).thrust_N == 100.0
    on = rk4_step(s, [0, 0, 300.0], 0.1, params)
    off = rk4_step(on, np.zeros(3), 0.1, params)
    assert off.thrust_N == 0.0 and off.mass_kg == on.mass_kg
    # engine_on=False with a direction: no thrust, no flow.
    held = rk4_step(on, [0, 0, 300.0], 0.1, params, engine_on=False)
    assert held.thrust_N == 0.0 and held.mass_kg == on.mass_kg
    # With a lag the engine relights at its minimum, then rises.
    lag = DynamicsParams(_vehicle(thrust_min_N=100.0, throttle_time_constant_s=1.0), GravityModel.free_space())
    r = rk4_step(off, [0, 0, 600.0], 1e-6, lag)
    assert 100.0 <= r.thrust_N < 100.01
    # An empty tank shuts the engine.
    dry = TruthState.upright(0.0, np.zeros(3), np.zeros(3), veh.dry_mass_kg, thrust_N=300.0)
    assert rk4_step(dry, [0, 0, 300.0], 0.1, params).thrust_N == 0.0


@pytest.mark.parametrize("accel_max", [math.inf, 4.0])
def test_attitude_controller_respects_rate_limit_and_converges(accel_max):
    veh = _vehicle(thrust_min_N=50.0, attitude_rate_max_deg_per_s=10.0, attitude_accel_max_deg_per_s2=accel_max)
    params = DynamicsParams(veh, GravityModel.free_space())
    s = TruthState.upright(0.0, np.zeros(3), np.zeros(3), 1000.0, thrust_N=100.0)
    target = np.array([math.sin(math.radians(60)), 0.3, math.cos(math.radians(60))])
    target /= np.linalg.norm(target)
    dt = 0.05
    rates, angles, omegas = [], [], [s.angular_velocity_rad_per_s]
    for _ in range(400):
        s = rk4_step(s, 100.0 * target, dt, params)
        omegas.append(s.angular_velocity_rad_per_s)
        rates.append(np.linalg.norm(s.angular_velocity_rad_per_s))
        angles.append(math.degrees(math.acos(np.clip(quat_rotate(s.attitude_wxyz, [0, 0, 1.0]) @ target, -1, 1))))
    assert max(rates) <= math.radians(10.0) * (1 + 1e-12)
    assert max(rates) > math.radians(9.9)  # it does slew at the limit
    if math.isfinite(accel_max):
        d = np.linalg.norm(np.diff(np.array(omegas), axis=0), axis=1) / dt
        assert d.max() <= math.radians(accel_max) * (1 + 1e-9)
    # ~62 deg at 10 deg/s takes ~6.2 s; converged well inside 20 s, and no overshoot.
    t = dt * np.arange(1, 401)
    assert np.all(np.array(angles)[t > 12.0] < 1e-3)
    assert np.all(np.diff(angles) <= 1e-5)  # acos near 0 resolves only ~1e-6 deg
    # Roll reference: body x leans toward scene +x (the heading), at right angles to the thrust axis.
    R = quat_to_matrix(s.attitude_wxyz)
    assert R[0, 0] > 0.4 and abs(R[:, 0] @ target) < 1e-6


def test_thrust_acts_along_true_axis_with_misalignment():
    mis = 2.0
    veh = _vehicle(misalignment_deg=mis, misalignment_azimuth_deg=90.0)
    params = DynamicsParams(veh, GravityModel.free_space())
    s = TruthState.upright(0.0, np.zeros(3), np.zeros(3), 1000.0, thrust_N=500.0)
    # Command a 45 deg tilt: the first step still pushes (almost) along the old, vertical axis.
    cmd = 500.0 * np.array([math.sqrt(0.5), 0.0, math.sqrt(0.5)])
    s1 = rk4_step(s, cmd, 1e-3, params)
    d = s1.velocity_m_per_s / np.linalg.norm(s1.velocity_m_per_s)
    expect = np.array([0.0, math.sin(math.radians(mis)), math.cos(math.radians(mis))])
    assert np.linalg.norm(d - expect) < 1e-3
    # Once the attitude has settled, thrust is off the command by the misalignment.
    for _ in range(400):
        s = rk4_step(s, cmd, 0.05, params)
    v0 = s.velocity_m_per_s
    s2 = rk4_step(s, cmd, 1e-3, params)
    dv = s2.velocity_m_per_s - v0
    ang = math.degrees(math.acos(dv @ cmd / np.linalg.norm(dv) / np.linalg.norm(cmd)))
    assert abs(ang - mis) < 1e-6


def test_jacobians_against_central_differences():
    g = _fast_spin_gravity()
    k = 1.0 / (300.0 * G0_M_PER_S2)
    rng = np.random.default_rng(7)
    for _ in range(5):
        r = rng.uniform(-2e3, 2e3, 3) + [0, 0, 3e3]
        v = rng.uniform(-20, 20, 3)
        m = rng.uniform(500, 1000)
        T = rng.uniform(-300, 300, 3) + [0, 0, 800]
        x = np.concatenate([r, v, [m]])

        def f(x, T=T):
            rd, vd, md = translational_derivative(x[:3], x[3:6], x[6], T, g, k)
            return np.concatenate([rd, vd, [md]])

        F, G = translational_jacobian(r, v, m, T, g, k)
        hx = np.array([1.0, 1.0, 1.0, 1e-3, 1e-3, 1e-3, 1e-2])
        num_F = np.column_stack([(f(x + h * e) - f(x - h * e)) / (2 * h) for h, e in zip(hx, np.eye(7))])
        num_G = np.column_stack([(f(x, T + 1e-3 * e) - f(x, T - 1e-3 * e)) / 2e-3 for e in np.eye(3)])
        np.testing.assert_allclose(F, num_F, rtol=1e-6, atol=1e-12)
        np.testing.assert_allclose(G, num_G, rtol=1e-6, atol=1e-12)
        num_grad = np.column_stack([
            (gravitational_acceleration_m_per_s2(r + e, g) - gravitational_acceleration_m_per_s2(r - e, g)) / 2
            for e in np.eye(3)])
        np.testing.assert_allclose(gravity_gradient_per_s2(r, g), num_grad, rtol=1e-7, atol=1e-15)


def test_truth_dynamics_class_agrees_with_pure_step():
    veh = _vehicle(thrust_min_N=50.0, throttle_time_constant_s=0.2, misalignment_deg=0.5)
    params = DynamicsParams(veh, GravityModel.from_site(SITE))
    s0 = TruthState.upright(0.0, [10.0, 20.0, 300.0], [1.0, 0.0, -5.0], 900.0, thrust_N=120.0)
    commands = [np.array([5.0, 0.0, 120.0]), ThrustCommand(np.array([0.0, 10.0, 150.0])),
                ThrustCommand(np.array([0.0, 0.0, 100.0]), engine_on=False), np.zeros(3),
                np.array([-20.0, 5.0, 300.0])] * 10
    dyn = TruthDynamics(params)
    with pytest.raises(RuntimeError):
        dyn.step(commands[0], 0.1)
    dyn.reset(s0)
    s = s0
    for c in commands:
        thrust = getattr(c, "thrust_scene_N", c)
        s = rk4_step(s, thrust, 0.1, params, engine_on=getattr(c, "engine_on", None))
        d = dyn.step(c, 0.1)
        for name in ("position_m", "velocity_m_per_s", "attitude_wxyz", "angular_velocity_rad_per_s"):
            np.testing.assert_array_equal(getattr(d, name), getattr(s, name))
        assert (d.t_s, d.mass_kg, d.thrust_N) == (s.t_s, s.mass_kg, s.thrust_N)


def test_sensor_pose_follows_true_attitude():
    q = attitude_from_axis_and_heading([0.2, -0.1, 1.0])
    s = TruthState(0.0, [1.0, 2.0, 100.0], np.zeros(3), q, np.zeros(3), 900.0)
    T_bs = T_body_sensor([0.5, 0.0, -1.0])  # nadir camera half a metre forward, a metre below the CoM
    T = T_scene_sensor(s, T_bs)
    R = quat_to_matrix(q)
    np.testing.assert_allclose(T[:3, 3], s.position_m + R @ [0.5, 0.0, -1.0], atol=1e-12)
    # The optical boresight (+z optical) is the lander's -z.
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1.0], -R[:, 2], atol=1e-12)


def test_bad_parameters_are_rejected_with_names():
    with pytest.raises(ValueError, match="wet_mass_kg"):
        _vehicle(wet_mass_kg=100.0)
    with pytest.raises(ValueError, match="thrust_min_N"):
        _vehicle(thrust_min_N=3000.0)
    with pytest.raises(ValueError, match="cant_deg"):
        _vehicle(cant_deg=90.0)
    with pytest.raises(ValueError, match="attitude_wxyz"):
        TruthState(0.0, np.zeros(3), np.zeros(3), [1.0, 0.1, 0.0, 0.0], np.zeros(3), 900.0)
    with pytest.raises(ValueError, match="position_m"):
        TruthState(0.0, [0.0, np.nan, 0.0], np.zeros(3), [1.0, 0, 0, 0], np.zeros(3), 900.0)
    with pytest.raises(ValueError, match="dt_s"):
        rk4_step(TruthState.upright(0, np.zeros(3), np.zeros(3), 900.0), np.zeros(3), 0.0,
                 DynamicsParams(_vehicle(), GravityModel.free_space()))


def test_sensor_motion_matches_a_numerical_derivative_of_the_sensor_pose():
    from scipy.spatial.transform import Rotation

    from gnc_client.dynamics import T_scene_sensor, TruthState, sensor_motion
    from scenes.frames import T_body_sensor, matrix_to_quat

    R0 = Rotation.from_rotvec([0.2, -0.1, 0.4]).as_matrix()
    w_body = np.array([0.05, -0.2, 0.1])
    v = np.array([3.0, -1.0, -8.0])
    T_bs = T_body_sensor([0.5, -0.2, -0.5], 20.0, 0.0)
    st = TruthState(0.0, np.array([1.0, 2.0, 300.0]), v, matrix_to_quat(R0), w_body, 1000.0, 0.0)
    dt = 1e-6
    R1 = R0 @ Rotation.from_rotvec(w_body * dt).as_matrix()     # body rate, body axes
    st1 = TruthState(dt, st.position_m + v * dt, v, matrix_to_quat(R1), w_body, 1000.0, 0.0)
    T0, T1 = T_scene_sensor(st, T_bs), T_scene_sensor(st1, T_bs)
    m = sensor_motion(st, T_bs)
    np.testing.assert_allclose(m["velocity_m_per_s"], (T1[:3, 3] - T0[:3, 3]) / dt, atol=1e-5)
    # sensor-frame rate: R_s0^T R_s1 = exp([w_s] dt)
    w_num = Rotation.from_matrix(T0[:3, :3].T @ T1[:3, :3]).as_rotvec() / dt
    np.testing.assert_allclose(m["angular_rate_rad_per_s"], w_num, atol=1e-6)
