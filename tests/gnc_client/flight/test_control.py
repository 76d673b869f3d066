"""Controller: closed-loop landings in the truth dynamics, thrust limits, reference and re-planning."""
import dataclasses
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gnc_client.attitude import attitude_from_axis_and_heading, quat_rotate
from gnc_client.flight.control import (
    Controller,
    ControllerParams,
    ReferenceTrajectory,
    ReplanPolicy,
    control_command,
    feedback_acceleration_m_per_s2,
    limit_thrust_N,
    limit_tilt_N,
    replan_due,
    terminal_descent_fraction,
    terminal_divert_limits,
    terminal_gate_point_m,
)
from gnc_client.dynamics import DynamicsParams, GravityModel, TruthDynamics, TruthState, VehicleParams
from scenes.bodies import ENCELADUS
from scenes.frames import SiteFrame

REPO = Path(__file__).resolve().parents[3]
SITE = SiteFrame(ENCELADUS, -82.36, 331.76)
G_ENC = ENCELADUS.surface_gravity_m_per_s2
VEHICLE = VehicleParams(dry_mass_kg=600.0, wet_mass_kg=1000.0, isp_s=300.0, thrust_min_N=40.0, thrust_max_N=1000.0,
                        throttle_time_constant_s=0.2, misalignment_deg=0.3, attitude_rate_max_deg_per_s=10.0,
                        attitude_accel_max_deg_per_s2=5.0)


def straight_line_reference(p0, pf, tf_s=120.0, v0_m_per_s=8.0, n=240, mass_kg=950.0):
    """A cubic s(tau) along the line p0 -> pf: speed v0 at the start, at rest at the end."""
    p0, pf = np.asarray(p0, float), np.asarray(pf, float)
    L = np.linalg.norm(pf - p0)
    u = (pf - p0) / L
    c1 = v0_m_per_s * tf_s / L
    c2, c3 = 3.0 - 2.0 * c1, c1 - 2.0
    t = np.linspace(0.0, tf_s, n + 1)
    # Average of s'' over each interval (s'' is linear): exact velocity at every node.
    tau_mid = 0.5 * (t[:-1] + t[1:]) / tf_s
    acc = (L / tf_s**2 * (2 * c2 + 6 * c3 * tau_mid))[:, None] * u
    return ReferenceTrajectory.from_accelerations(t, p0, v0_m_per_s * u, acc, mass_kg)


def fly(reference, truth_gravity, controller_gravity, target, start_offset_m=(0, 0, 0), start_dv=(0, 0, 0),
        params=ControllerParams(), use_axis=False, dt=0.05, t_max=400.0, vehicle=VEHICLE):
    ctl = Controller(params, vehicle, controller_gravity, reference, target)
    p0 = reference.position_m[0] + np.asarray(start_offset_m, float)
    v0 = reference.velocity_m_per_s[0] + np.asarray(start_dv, float)
    m0 = float(reference.mass_kg[0])
    c0 = control_command(reference.start_t_s, p0, v0, m0, reference, params, vehicle, controller_gravity, target)
    q0 = attitude_from_axis_and_heading(c0.thrust_scene_N, vehicle.heading_scene)
    s = TruthState(reference.start_t_s, p0, v0, q0, np.zeros(3), m0, float(np.linalg.norm(c0.thrust_scene_N)))
    dyn = TruthDynamics(DynamicsParams(vehicle, truth_gravity), s)
    log = []
    while s.position_m[2] > target[2] and s.t_s < t_max:
        axis = quat_rotate(s.attitude_wxyz, vehicle.thrust_axis_body) if use_axis else None
        c = ctl.command(s.t_s, s.position_m, s.velocity_m_per_s, s.mass_kg, axis)
        log.append((s.t_s, c.phase, s.position_m, reference.sample(s.t_s)[0], s.velocity_m_per_s, c.engine_on))
        s = dyn.step(c, dt)
    return s, log


def _track_error(log, after_s=-1.0):
    return max(np.linalg.norm(p - r) for t, ph, p, r, v, on in log if ph == "track" and t > after_s)


def test_closed_loop_straight_line_descent_flat_gravity():
    target = np.zeros(3)
    ref = straight_line_reference([60.0, -40.0, 500.0], target)
    flat = GravityModel.flat(G_ENC)
    s, log = fly(ref, flat, flat, target)
    assert s.position_m[2] <= 0.0 and s.t_s < 200.0  # it landed
    assert _track_error(log) < 0.5
    assert np.linalg.norm(s.velocity_m_per_s) < 1.0
    assert np.linalg.norm(s.position_m[:2] - target[:2]) < 0.5
    # Below the gate the descent settles to the terminal speed.
    vz_end = [v[2] for t, ph, p, r, v, on in log if ph == "terminal" and p[2] < 5.0]
    np.testing.assert_allclose(vz_end, -ControllerParams().terminal_descent_speed_m_per_s, atol=0.02)
    phases = [ph for t, ph, *_ in log]
    assert phases[0] == "track" and phases[-1] == "terminal"
    assert "track" not in phases[phases.index("terminal"):]  # the phase latches


def test_plan_with_flat_gravity_flown_in_inverse_square_rotating_truth():
    # The truth has inverse-square gravity, Coriolis and centrifugal terms; the
    # controller's model is the plan's flat world. The feedback absorbs the difference.
    target = np.array([15.0, 5.0, -2.0])
    ref = straight_line_reference([60.0, -40.0, 500.0], target)
    s, log = fly(ref, GravityModel.from_site(SITE), GravityModel.flat(G_ENC), target, use_axis=True)
    assert _track_error(log) < 0.5
    assert np.linalg.norm(s.velocity_m_per_s) < 1.0
    assert np.linalg.norm(s.position_m[:2] - target[:2]) < 0.5


def test_recovers_from_a_bad_start_without_losing_control():
    target = np.zeros(3)
    ref = straight_line_reference([60.0, -40.0, 500.0], target)
    g = GravityModel.from_site(SITE)
    s, log = fly(ref, g, g, target, start_offset_m=(3.0, -2.0, 1.0), start_dv=(0.5, 0.3, -0.5))
    # The saturated cascade closes a 3.7 m, 0.8 m/s error within a minute, then tracks.
    assert _track_error(log, after_s=60.0) < 0.5
    assert np.linalg.norm(s.velocity_m_per_s) < 1.0
    assert np.linalg.norm(s.position_m[:2]) < 0.5


def test_flies_a_real_gfold_plan_to_the_terminal_gate_and_lands():
    from gnc_client.flight.guidance.gfold import solve_gfold
    from gnc_client.flight.guidance.problem import load_problem

    cp = ControllerParams(pointing_cone_deg=45.0)
    target = np.array([20.0, -10.0, 3.0])
    gate = terminal_gate_point_m(target, cp)
    base = load_problem(REPO / "scenes/guidance/enceladus_terminal_descent.toml")
    p0 = np.array(base.position_m) + target
    # Plan inside the engine's range (10 % margins), to rest at the gate, as a flight plan would.
    problem = dataclasses.replace(base, position_m=tuple(p0 - gate), thrust_min_N=110.0, thrust_max_N=800.0,
                                  pointing_max_deg=40.0, intervals=40)
    result = solve_gfold(problem)
    assert result.status == "optimal", result.message
    ref = ReferenceTrajectory.from_guidance(result, 0.0, gate)
    vehicle = dataclasses.replace(VEHICLE, dry_mass_kg=base.dry_mass_kg, wet_mass_kg=base.wet_mass_kg,
                                  thrust_min_N=base.thrust_min_N, thrust_max_N=base.thrust_max_N,
                                  isp_s=300.0)
    g = GravityModel.from_site(SITE)
    s, log = fly(ref, g, g, target, params=cp, use_axis=True, vehicle=vehicle)
    assert _track_error(log) < 0.5
    assert np.linalg.norm(s.velocity_m_per_s) < 1.0
    assert np.linalg.norm(s.position_m[:2] - target[:2]) < 0.5
    # The truth burns about what the plan said (plus the slow terminal descent).
    plan_fuel = result.mass_kg[0] - result.mass_kg[-1]
    assert plan_fuel < base.wet_mass_kg - s.mass_kg < plan_fuel + 3.0


def test_cutoff_altitude_shuts_the_engine():
    target = np.zeros(3)
    ref = straight_line_reference([0.0, 0.0, 100.0], target, tf_s=40.0, v0_m_per_s=4.0, n=80)
    flat = GravityModel.flat(G_ENC)
    s, log = fly(ref, flat, flat, target, params=ControllerParams(cutoff_altitude_m=2.0))
    offs = [(p[2], ph) for t, ph, p, r, v, on in log if not on]
    assert offs and all(z <= 2.0 and ph == "cutoff" for z, ph in offs)
    # Free fall from 2 m at 0.75 m/s in 0.11 m/s^2: sqrt(0.75^2 + 2 g 2) = 1.03 m/s.
    assert abs(np.linalg.norm(s.velocity_m_per_s) - math.sqrt(0.75**2 + 2 * G_ENC * 2.0)) < 0.02


def test_the_scene_cutoff_shuts_the_engine_at_the_terminal_gate_and_keeps_it_shut():
    """[guidance] cutoff_altitude_m = terminal_gate_altitude_m: the paper's TG cut-off. The engine
    is off from the first command at or below the gate, stays off when the estimate jumps back
    above it, and the lander falls freely: touchdown at sqrt(v^2 + 2 g h)."""
    import warnings

    from scenes.schema import load_scene

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = load_scene(REPO / "scenes/test_small.toml")
    assert ControllerParams.from_scene(scene).cutoff_altitude_m == 0.0      # powered to the ground
    gate_m = 10.0
    scene = dataclasses.replace(scene, guidance=dataclasses.replace(
        scene.guidance, terminal_gate_altitude_m=gate_m, cutoff_altitude_m=gate_m))
    params = ControllerParams.from_scene(scene)
    assert params.cutoff_altitude_m == params.terminal_gate_altitude_m == gate_m
    target = np.zeros(3)
    ref = straight_line_reference([0.0, 0.0, 100.0], [0.0, 0.0, gate_m], tf_s=60.0, v0_m_per_s=2.0, n=120)
    flat = GravityModel.flat(G_ENC)
    ctl = Controller(params, VEHICLE, flat, ref, target)
    p0, v0, m0 = ref.position_m[0], ref.velocity_m_per_s[0], float(ref.mass_kg[0])
    c0 = control_command(0.0, p0, v0, m0, ref, params, VEHICLE, flat, target)
    q0 = attitude_from_axis_and_heading(c0.thrust_scene_N, VEHICLE.heading_scene)
    s = TruthState(0.0, p0, v0, q0, np.zeros(3), m0, float(np.linalg.norm(c0.thrust_scene_N)))
    dyn = TruthDynamics(DynamicsParams(VEHICLE, flat), s)
    cut = None
    while s.position_m[2] > 0.0 and s.t_s < 200.0:
        # after the cut the estimate is thrown 3 m up: a latched cut-off does not relight
        seen_m = s.position_m + (np.array([0.0, 0.0, 3.0]) if cut is not None else 0.0)
        c = ctl.command(s.t_s, seen_m, s.velocity_m_per_s, s.mass_kg)
        if cut is None and not c.engine_on:
            cut = (s.position_m.copy(), s.velocity_m_per_s.copy())
        if cut is not None:
            assert not c.engine_on and c.phase == "cutoff" and not np.any(c.thrust_scene_N)
        else:
            assert s.position_m[2] > gate_m
        s = dyn.step(c, 0.05)
    assert cut is not None and gate_m - 0.2 < cut[0][2] <= gate_m
    expected = math.sqrt(float(cut[1] @ cut[1]) + 2.0 * G_ENC * cut[0][2])
    assert abs(np.linalg.norm(s.velocity_m_per_s) - expected) < 0.03


def _cone_edge(T, cone_deg):
    h = T[:2] / np.linalg.norm(T[:2])
    c = math.radians(cone_deg)
    return np.array([math.sin(c) * h[0], math.sin(c) * h[1], math.cos(c)])


def test_thrust_limits_cone_and_magnitude():
    rng = np.random.default_rng(21)
    veh = dataclasses.replace(VEHICLE, thrust_min_N=50.0, thrust_max_N=800.0)
    for cone in (30.0, 90.0, 150.0):
        for T in rng.normal(0.0, 600.0, (500, 3)):
            out = limit_thrust_N(T, veh, cone)
            n = np.linalg.norm(out)
            assert 50.0 - 1e-9 <= n <= 800.0 + 1e-9
            assert math.degrees(math.acos(np.clip(out[2] / n, -1, 1))) <= cone + 1e-9
            inside = math.degrees(math.acos(np.clip(T[2] / np.linalg.norm(T), -1, 1))) <= cone
            if inside and 50.0 <= np.linalg.norm(T) <= 800.0:
                np.testing.assert_allclose(out, T, rtol=1e-14)
            elif not inside and T @ _cone_edge(T, cone) > 0:
                # The closest point of the cone lies on its edge, at the request's azimuth.
                assert abs(math.degrees(math.acos(np.clip(out[2] / n, -1, 1))) - cone) < 1e-9
                assert abs(out[0] * T[1] - out[1] * T[0]) < 1e-9 * n * np.linalg.norm(T)
                assert out[:2] @ T[:2] > 0
    np.testing.assert_allclose(limit_thrust_N([0.0, 0.0, -300.0], veh, 90.0), [0.0, 0.0, 50.0])
    # Tilt limit keeps the vertical part, raised to the floor.
    np.testing.assert_allclose(limit_tilt_N([100.0, 0.0, 100.0], 20.0), [100 * math.tan(math.radians(20)), 0, 100])
    out = limit_tilt_N([10.0, 0.0, -5.0], 20.0, vertical_floor_N=40.0)
    np.testing.assert_allclose(out, [10.0, 0.0, 40.0])


def test_feedback_is_pd_inside_its_limits_and_saturates_outside():
    p = ControllerParams(natural_frequency_rad_per_s=0.3, damping_ratio=1.0)
    e, de = np.array([0.1, -0.05, 0.02]), np.array([0.01, 0.0, -0.01])
    np.testing.assert_allclose(feedback_acceleration_m_per_s2(e, de, p), 0.09 * e + 0.6 * de, rtol=1e-14)
    big = feedback_acceleration_m_per_s2([100.0, 0.0, 0.0], [0.0, 0.0, 0.0], p)
    assert abs(np.linalg.norm(big) - p.feedback_accel_max_m_per_s2) < 1e-15
    # Horizontally the norm saturates; along the thrust axis the (larger) vertical limit clips.
    diag = feedback_acceleration_m_per_s2([100.0, 100.0, -100.0], [3.0, 3.0, -3.0], p)
    assert abs(np.linalg.norm(diag[:2]) - p.feedback_accel_max_m_per_s2) < 1e-15
    assert diag[2] == -p.feedback_vertical_accel_max_m_per_s2
    up = feedback_acceleration_m_per_s2([0.0, 0.0, 0.2], [0.0, 0.0, 0.1], p)
    np.testing.assert_allclose(up, [0.0, 0.0, 0.09 * 0.2 + 0.6 * 0.1], rtol=1e-14)


def test_reference_from_guidance_attribute_names():
    # A constant-acceleration arc in the guidance's own frame (origin at the target, t from 0).
    a = np.array([0.05, -0.02, 0.08])
    t = np.linspace(0.0, 20.0, 11)
    v0, p0 = np.array([1.0, 0.5, -3.0]), np.array([-10.0, 4.0, 60.0])
    res = SimpleNamespace(ok=True, status="optimal", t_s=t, position_m=p0 + np.outer(t, v0) + 0.5 * np.outer(t**2, a),
                          velocity_m_per_s=v0 + np.outer(t, a), thrust_N=np.tile(a * 900.0, (10, 1)),
                          mass_kg=np.linspace(900.0, 890.0, 11))
    target = np.array([100.0, 200.0, -5.0])
    ref = ReferenceTrajectory.from_guidance(res, 50.0, target)
    np.testing.assert_allclose(ref.acceleration_m_per_s2, np.tile(a, (10, 1)), atol=1e-14)
    tq = 50.0 + 13.7
    p, v, acc, m = ref.sample(tq)
    np.testing.assert_allclose(p, target + p0 + v0 * 13.7 + 0.5 * a * 13.7**2, atol=1e-10)
    np.testing.assert_allclose(v, v0 + a * 13.7, atol=1e-12)
    assert abs(m - (900.0 - 13.7 / 2.0)) < 1e-9
    # After the end it holds the final node.
    p_end, v_end, a_end, _ = ref.sample(1e3)
    np.testing.assert_array_equal(p_end, ref.position_m[-1])
    assert not np.any(a_end)
    with pytest.raises(ValueError, match="status"):
        ReferenceTrajectory.from_guidance(SimpleNamespace(ok=False, status="infeasible"), 0.0)


def test_reference_validation():
    t = np.array([0.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="t_s"):
        ReferenceTrajectory(t, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((2, 3)), np.ones(3))
    with pytest.raises(ValueError, match="acceleration_m_per_s2"):
        ReferenceTrajectory(np.arange(3.0), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), np.ones(3))
    with pytest.raises(ValueError, match="mass_kg"):
        ReferenceTrajectory(np.arange(3.0), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(3))
    with pytest.raises(ValueError, match="cutoff_altitude_m"):
        ControllerParams(cutoff_altitude_m=20.0, terminal_gate_altitude_m=15.0)


def test_replan_due_and_policy():
    assert replan_due(0.0, None, 10.0, False)
    assert not replan_due(5.0, 0.0, 10.0, False)
    assert replan_due(5.0, 0.0, 10.0, True)
    # 100 ticks of 0.1 s add up to 9.99999999999998 s: still due.
    assert replan_due(sum([0.1] * 100), 0.0, 10.0, False)
    pol = ReplanPolicy(period_s=10.0, min_altitude_m=15.0)
    assert pol.due(12.0, 0.0, altitude_m=100.0)
    assert not pol.due(12.0, 0.0, target_changed=True, altitude_m=10.0)  # no plans below the gate
    with pytest.raises(ValueError, match="period_s"):
        ReplanPolicy(period_s=0.0)


def test_parameters_from_the_default_scene():
    import warnings

    from gnc_client.imu import ImuParams
    from scenes.schema import load_scene

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = load_scene(REPO / "scenes/baghdad_sulcus.toml")
    cp = ControllerParams.from_scene(scene)
    assert cp.terminal_gate_altitude_m == scene.guidance.terminal_gate_altitude_m
    assert cp.terminal_descent_speed_m_per_s == scene.guidance.terminal_descent_speed_m_per_s
    assert cp.pointing_cone_deg == scene.lander.pointing_max_deg
    veh = VehicleParams.from_lander(scene.lander, attitude_accel_max_deg_per_s2=5.0)
    assert (veh.dry_mass_kg, veh.thrust_max_N, veh.cant_deg) == (
        scene.lander.dry_mass_kg, scene.lander.thrust_max_N, scene.lander.cant_deg)
    assert veh.attitude_accel_max_deg_per_s2 == 5.0
    imu = ImuParams.from_scene(scene.sensors.imu)
    assert imu.gyro_noise_density_rad_per_s_per_sqrt_hz == scene.sensors.imu.gyro_noise_density_rad_per_s_per_sqrt_hz
    assert ReplanPolicy(scene.guidance.replan_period_s, cp.terminal_gate_altitude_m).period_s > 0


def _fly_with_a_jump_at_the_gate(params, jump_m=(8.0, 0.0, 0.0)):
    """Descend to the gate, then the estimate jumps ``jump_m`` (a map fix); returns
    the truth at touchdown and the horizontal speeds flown in the terminal phase."""
    target = np.zeros(3)
    ref = straight_line_reference([0.0, 0.0, 100.0], [0.0, 0.0, 15.0], tf_s=60.0, v0_m_per_s=2.0, n=120)
    flat = GravityModel.flat(G_ENC)
    ctl = Controller(params, VEHICLE, flat, ref, target)
    p0, v0, m0 = ref.position_m[0], ref.velocity_m_per_s[0], float(ref.mass_kg[0])
    c0 = control_command(0.0, p0, v0, m0, ref, params, VEHICLE, flat, target)
    q0 = attitude_from_axis_and_heading(c0.thrust_scene_N, VEHICLE.heading_scene)
    s = TruthState(0.0, p0, v0, q0, np.zeros(3), m0, float(np.linalg.norm(c0.thrust_scene_N)))
    dyn = TruthDynamics(DynamicsParams(VEHICLE, flat), s)
    h_speeds = []
    while s.position_m[2] > 0.0 and s.t_s < 200.0:
        seen_m = s.position_m + (np.asarray(jump_m) if ctl.phase == "terminal" else 0.0)
        axis = quat_rotate(s.attitude_wxyz, VEHICLE.thrust_axis_body)
        c = ctl.command(s.t_s, seen_m, s.velocity_m_per_s, s.mass_kg, axis)
        if c.phase == "terminal":
            h_speeds.append(float(np.hypot(*s.velocity_m_per_s[:2])))
        s = dyn.step(c, 0.05)
    return s, h_speeds


def test_a_late_navigation_jump_does_not_make_the_lander_touch_down_sliding():
    # The controller now believes the target is 8 m away. It hovers, walks there (the
    # divert's speed cap falls with the distance) and descends only once it is within
    # the hold radius and slow: it touches down under the 0.5 m/s requirement.
    params = ControllerParams()
    s, h_speeds = _fly_with_a_jump_at_the_gate(params)
    assert s.position_m[2] <= 0.0
    assert max(h_speeds) < params.terminal_divert_speed_max_m_per_s + 0.05
    assert np.hypot(*s.velocity_m_per_s[:2]) < 0.5 * params.terminal_horizontal_speed_max_m_per_s
    # it landed where it believes the target is (8 m back), not where the jump found it
    assert s.position_m[0] == pytest.approx(-8.0, abs=params.terminal_hold_radius_m)
    # Without the hover (a hold radius so wide it never hovers) and with the track phase's
    # 2 m/s limit the same jump is flown down at more than the touchdown cap.
    _, loose_speeds = _fly_with_a_jump_at_the_gate(
        dataclasses.replace(params, terminal_horizontal_speed_max_m_per_s=2.0, terminal_hold_radius_m=1e6))
    assert max(loose_speeds) > params.terminal_horizontal_speed_max_m_per_s + 0.05


def test_terminal_speed_limit_comes_from_the_scene_requirement():
    from scenes.schema import load_scene
    scene = load_scene(REPO / "scenes/baghdad_sulcus.toml")
    cp = ControllerParams.from_scene(scene)
    assert cp.terminal_horizontal_speed_max_m_per_s == pytest.approx(
        0.5 * scene.requirements.touchdown_horizontal_speed_max_m_per_s)


def test_terminal_descent_fraction_hovers_a_sliding_lander():
    p = ControllerParams()
    lim = p.terminal_horizontal_speed_max_m_per_s
    assert terminal_descent_fraction([lim, 0.0, -1.0], p) == 1.0
    assert terminal_descent_fraction([0.0, 1.5 * lim, 0.0], p) == pytest.approx(0.5)
    assert terminal_descent_fraction([2.0 * lim, 0.0, 0.0], p) == 0.0
    assert terminal_descent_fraction([3.0, 4.0, 0.0], p) == 0.0
    # and one that is off the target
    r = p.terminal_hold_radius_m
    assert terminal_descent_fraction([0.0, 0.0, 0.0], p, [r, 0.0, 5.0]) == 1.0
    assert terminal_descent_fraction([0.0, 0.0, 0.0], p, [0.0, 1.5 * r, 0.0]) == pytest.approx(0.5)
    assert terminal_descent_fraction([0.0, 0.0, 0.0], p, [30.0, -20.0, 0.0]) == 0.0


def test_terminal_horizontal_hold_ignores_the_plans_height():
    # Campaign seed 992313089: a late re-plan left a 477 s plan whose height was far from the
    # lander's; in the terminal phase that height error took the 3-D speed cap of the cascade,
    # and the lander hovered 9 m off the target creeping at 0.02 m/s until the time limit.
    params = ControllerParams()
    gravity = GravityModel.flat(G_ENC)
    mass_kg = 900.0
    position_m = np.array([10.0, 0.0, 12.0])          # below the 15 m gate, 10 m east of the target
    velocity_m_per_s = np.zeros(3)
    commands = []
    for plan_height_m in (12.0, 312.0, -200.0):
        ref = ReferenceTrajectory.from_accelerations([0.0, 10.0], [10.0, 0.0, plan_height_m], np.zeros(3),
                                                     np.zeros((1, 3)), mass_kg)
        cmd = control_command(5.0, position_m, velocity_m_per_s, mass_kg, ref, params, VEHICLE, gravity,
                              target_m=np.zeros(3), terminal=True)
        assert cmd.phase == "terminal"
        commands.append(cmd.thrust_scene_N)
    for thrust_N in commands[1:]:
        np.testing.assert_allclose(thrust_N, commands[0], rtol=0.0, atol=1e-9)
    # 10 m off and at rest it hovers and diverts with the full divert authority, towards the target
    a_h = commands[0][:2] / mass_kg
    assert a_h[0] == pytest.approx(-params.terminal_divert_accel_max_m_per_s2, rel=1e-6)
    assert a_h[1] == pytest.approx(0.0, abs=1e-12)


def test_terminal_divert_limits_grow_only_while_hovering():
    p = ControllerParams()
    near = terminal_divert_limits(1.0, p, [30.0, 0.0, 0.0])
    assert near == pytest.approx((p.terminal_horizontal_speed_max_m_per_s, p.feedback_accel_max_m_per_s2,
                                  p.terminal_tilt_max_deg))
    far = terminal_divert_limits(0.0, p, [30.0, 0.0, 0.0])
    assert far == pytest.approx((p.terminal_divert_speed_max_m_per_s, p.terminal_divert_accel_max_m_per_s2,
                                 p.terminal_divert_tilt_max_deg))
    # hovering next to the target the speed cap is the near one: it arrives slowly
    assert terminal_divert_limits(0.0, p, [p.terminal_hold_radius_m, 0.0, 0.0])[0] == pytest.approx(
        p.terminal_horizontal_speed_max_m_per_s)
    with pytest.raises(ValueError, match="terminal_divert_tilt_max_deg"):
        ControllerParams(terminal_divert_tilt_max_deg=10.0)


# The default scene's lander: its minimum thrust (110 N) is under its weight (150 N), so a
# descent at full speed sits on the thrust floor, where the tilt limit leaves ~0.03 m/s^2 sideways.
SCENE_VEHICLE = dataclasses.replace(VEHICLE, dry_mass_kg=1100.0, wet_mass_kg=1350.0, thrust_min_N=110.0,
                                    thrust_max_N=1200.0, misalignment_deg=0.0)


def _arrive_at_the_gate(params, start_offset_m=(0.0, 0.0, 0.0), start_dv=(0.0, 0.0, 0.0)):
    target = np.zeros(3)
    ref = straight_line_reference([0.0, 0.0, 15.5], [0.0, 0.0, 15.0], tf_s=2.0, v0_m_per_s=0.5, n=8,
                                  mass_kg=1300.0)
    flat = GravityModel.flat(G_ENC)
    return fly(ref, flat, flat, target, start_offset_m=start_offset_m, start_dv=start_dv, params=params,
               use_axis=True, t_max=400.0, vehicle=SCENE_VEHICLE)


def test_reaching_the_gate_sliding_at_2_m_per_s_still_lands_on_the_target_slowly():
    # A late retarget left the lander at the gate sliding (1.7 m/s on the default scene,
    # campaign seed 11981190, which then landed 55 m away). It hovers, kills the slide with the
    # divert's authority, flies back and descends.
    params = ControllerParams()
    s, log = _arrive_at_the_gate(params, start_dv=(0.0, -2.0, 0.0))
    assert s.position_m[2] <= 0.0
    assert np.hypot(*s.velocity_m_per_s[:2]) < 0.5 * params.terminal_horizontal_speed_max_m_per_s
    assert abs(s.velocity_m_per_s[2]) < 1.0
    assert np.hypot(*s.position_m[:2]) < params.terminal_hold_radius_m
    assert 1300.0 - s.mass_kg < 8.0            # kg: a minute or two of hover
    # the attitude loop stays calm: never above the divert tilt (plus the slew's overshoot)
    assert max(np.hypot(*v[:2]) for *_, v, on in log) < 2.05
    # with the old terminal phase (no hover for distance, near-target authority) it slides away
    old = dataclasses.replace(params, terminal_hold_radius_m=1e6, terminal_divert_accel_max_m_per_s2=0.05,
                              terminal_divert_tilt_max_deg=params.terminal_tilt_max_deg)
    s2, _ = _arrive_at_the_gate(old, start_dv=(0.0, -2.0, 0.0))
    assert np.hypot(*s2.position_m[:2]) > 25.0


def test_arriving_at_the_gate_30_m_off_diverts_back_before_descending():
    params = ControllerParams()
    s, log = _arrive_at_the_gate(params, start_offset_m=(30.0, -20.0, 0.0))
    assert np.hypot(*s.position_m[:2]) < params.terminal_hold_radius_m
    assert np.hypot(*s.velocity_m_per_s[:2]) < 0.5 * params.terminal_horizontal_speed_max_m_per_s
    # it hovered while far: below 10 m it was always within twice the hold radius
    assert all(np.hypot(*p[:2]) < 2.0 * params.terminal_hold_radius_m + 0.5 for t, ph, p, r, v, on in log
               if p[2] < 10.0)
