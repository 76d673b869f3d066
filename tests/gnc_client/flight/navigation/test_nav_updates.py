"""The pure absolute updates (updates.py, dem_update.py) against the navigator that wraps them.

Each pure update must give the navigator method's state bit for bit on the same inputs, must
leave its input state untouched, and (for the robot-only updates) must equal the Kalman update
written directly with the measurement model of models.py.
"""
from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest

from gnc_client.flight.navigation import dem_update as DU
from gnc_client.flight.navigation import ekf_slam as E
from gnc_client.flight.navigation import fusion as FU
from gnc_client.flight.navigation import models as M
from gnc_client.flight.navigation import updates as U
from gnc_client.flight.navigation.dem_match import DemGrid
from gnc_client.flight.navigation.geometry import matrix_to_quat, quat_to_matrix, so3_exp
from gnc_client.flight.navigation.keys import PseudoLandmark

from . import synthetic as S
from .test_nav_dem_match import _cloud, _terrain


@pytest.fixture(scope="module")
def flown():
    """A navigator after a few seconds of the synthetic descent: a real map and a full covariance."""
    r = S.run(seed=3, duration_s=3.0, imu_dt=0.04, lidar_mode="frame")
    return r["nav"]


def _fresh(nav, state=None, **cfg) -> FU.TerrainRelativeNavigator:
    config = nav.config if not cfg else FU.NavigatorConfig(filter=nav.config.filter, **cfg)
    return FU.TerrainRelativeNavigator(nav.state if state is None else state, S.gravity, list(nav.cameras.values()),
                                       nav.lidar, config)


def _snapshot(st: E.NavState) -> dict[str, bytes]:
    return {f.name: np.asarray(getattr(st, f.name)).tobytes() for f in fields(E.NavState)}


def assert_same_state(a: E.NavState, b: E.NavState) -> None:
    for f in fields(E.NavState):
        x, y = np.asarray(getattr(a, f.name)), np.asarray(getattr(b, f.name))
        assert x.shape == y.shape and x.dtype == y.dtype, f.name
        assert x.tobytes() == y.tobytes(), f"{f.name} differs"


def assert_same_report(a: E.UpdateReport, b: E.UpdateReport) -> None:
    assert a.kind == b.kind
    for name in ("accepted_ids", "rejected_ids", "invalid_ids", "nis"):
        assert np.asarray(getattr(a, name)).tobytes() == np.asarray(getattr(b, name)).tobytes(), name


def _check_pure(fn, state, *args):
    """Run the pure ``fn`` and check that the input state is left as it was."""
    before = _snapshot(state)
    out = fn(state, *args)
    assert _snapshot(state) == before, f"{fn.__name__} mutated its input state"
    return out


def _moved(a: E.NavState, b: E.NavState) -> bool:
    return not np.array_equal(a.covariance, b.covariance)


# -- attitude -------------------------------------------------------------------------------------
def test_attitude_fix_pure_equals_the_navigator_and_the_direct_update(flown):
    nav = _fresh(flown)
    st, t = nav.state, nav.state.t_s
    q = matrix_to_quat(so3_exp(np.array([2e-4, -1e-4, 3e-4])) @ st.R_scene_body)
    R = np.eye(3) * (1e-4) ** 2
    st1, rep = _check_pure(U.attitude_fix_update, st, U.AttitudeFix(t, q, R), nav.config)
    assert rep.n_accepted == 1 and _moved(st, st1)
    rep_nav = nav.attitude_fix(t, q, R)
    assert_same_state(nav.state, st1)
    assert_same_report(rep_nav, rep)
    h, H = M.attitude_model(st.R_scene_body)
    z = M.attitude_residual(quat_to_matrix(q / np.linalg.norm(q)), h)
    st2, _ = E.observe_robot(st, "attitude", z, H, R, nav.config.filter.gate_probability)
    assert_same_state(st2, st1)
    np.testing.assert_array_equal(rep.innovation, z)


def test_a_rejected_attitude_leaves_the_state_and_logs_an_event(flown):
    nav = _fresh(flown)
    st, t = nav.state, nav.state.t_s
    q = matrix_to_quat(so3_exp(np.array([0.2, 0.0, 0.0])) @ st.R_scene_body)     # 11 deg off
    st1, rep = U.attitude_fix_update(st, U.AttitudeFix(t, q, np.eye(3) * 1e-8), nav.config)
    assert rep.n_accepted == 0 and st1 is st
    nav.attitude_fix(t, q, np.eye(3) * 1e-8)
    assert_same_state(nav.state, st)
    assert [e["kind"] for e in nav.events] == ["rejected"]


# -- position fix ---------------------------------------------------------------------------------
@pytest.mark.parametrize("with_attitude", [False, True])
def test_position_fix_pure_equals_the_navigator_and_the_direct_update(flown, with_attitude):
    nav = _fresh(flown)
    st, t = nav.state, nav.state.t_s
    xy = st.position_m[:2] + np.array([1.5, -0.8])
    C = np.diag([4.0, 9.0])
    J = np.array([[0.0, 300.0, 0.0], [-300.0, 0.0, 0.0]]) if with_attitude else None
    st1, rep = _check_pure(U.position_fix_update, st, U.PositionFix(t, xy, C, J), nav.config)
    assert rep.n_accepted == 1 and _moved(st, st1)
    assert_same_report(nav.position_fix(t, xy, C, J), rep)
    assert_same_state(nav.state, st1)
    h, H = M.horizontal_position_model(st.position_m)
    if J is not None:
        H[:, 6:9] = J
    st2, _ = E.observe_robot(st, "position_fix", xy - h, H, C, nav.config.filter.gate_probability)
    assert_same_state(st2, st1)


# -- velocity -------------------------------------------------------------------------------------
def test_scene_velocity_aid_pure_equals_the_navigator_and_the_direct_update(flown):
    nav = _fresh(flown)
    st, t = nav.state, nav.state.t_s
    v = st.velocity_m_per_s + np.array([0.05, -0.03, 0.02])
    C = np.eye(3) * 0.01
    st1, rep = _check_pure(U.velocity_update, st, U.VelocityAid(t, v, C), nav.config)
    assert rep.n_accepted == 1 and _moved(st, st1)
    assert_same_report(nav.velocity_aid(t, v, C), rep)
    assert_same_state(nav.state, st1)
    h, H = M.velocity_model(st.velocity_m_per_s)
    st2, _ = E.observe_robot(st, "velocity", v - h, H, C, nav.config.filter.gate_probability)
    assert_same_state(st2, st1)


def test_sensor_frame_velocity_aid_equals_the_direct_update(flown):
    st = flown.state
    T = flown.lidar.T_body_sensor
    R_ss = st.R_scene_body @ T[:3, :3]
    v_sensor = R_ss.T @ st.velocity_m_per_s + np.array([0.02, 0.01, -0.03])
    C = np.eye(3) * 4e-4
    st1, rep = _check_pure(U.velocity_update, st, U.VelocityAid(st.t_s, v_sensor, C, T), flown.config)
    assert rep.n_accepted == 1 and _moved(st, st1)
    h, H = M.sensor_velocity_model(st.velocity_m_per_s, st.R_scene_body, T)
    st2, _ = E.observe_robot(st, "velocity", v_sensor - h, H, C, flown.config.filter.gate_probability)
    assert_same_state(st2, st1)
    np.testing.assert_array_equal(rep.innovation_to_scene, R_ss)


# -- altimeter ------------------------------------------------------------------------------------
def _plane(x, y):
    return 0.01 * x - 0.02 * y


@pytest.mark.parametrize("with_dem", [False, True])
def test_altimeter_pure_equals_the_navigator(flown, with_dem):
    nav = _fresh(flown)
    if with_dem:
        nav.terrain_height_fn, nav.terrain_height_sigma_m = _plane, 1.5
    st, t, lid = nav.state, nav.state.t_s, nav.lidar
    Rsb = st.R_scene_body
    c = st.position_m + Rsb @ lid.T_body_sensor[:3, 3]
    d = Rsb @ lid.T_body_sensor[:3, 2]
    ground = _plane(*c[:2]) if with_dem else float(np.median(st.landmarks_m[~st.pseudo_landmark_mask, 2]))
    range_m = float((c[2] - ground) / -d[2]) + 0.7
    cfg = U.AltimeterConfig.of(nav.config, nav.terrain_height_fn, nav.terrain_height_sigma_m)
    meas = U.AltimeterRange(t, range_m, lid.T_body_sensor, lid.altimeter_sigma_m)
    st1, rep = _check_pure(U.altimeter_update, st, meas, cfg)
    assert not rep.declined and len(rep.nis) == 1
    assert_same_report(nav.altimeter(t, range_m), rep)
    assert_same_state(nav.state, st1)


def test_altimeter_without_ground_reference_is_declined_and_logged(flown):
    st = E.initial_state(flown.state.t_s, flown.state.position_m, flown.state.velocity_m_per_s,
                         flown.state.attitude_wxyz)
    nav = _fresh(flown, state=st)
    cfg = U.AltimeterConfig.of(nav.config)
    st1, rep = U.altimeter_update(st, U.AltimeterRange(st.t_s, 300.0, nav.lidar.T_body_sensor, 0.3), cfg)
    assert rep.declined and "empty map" in rep.reason and st1 is st
    assert nav.altimeter(st.t_s, 300.0) is None
    assert nav.events[-1]["reason"] == rep.reason and nav.events[-1]["sensor"] == "lidar.altimeter"
    assert nav.reports == []


# -- Lidar-to-DEM fix -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dem():
    cell = 4.0
    xs = -1000.0 + cell * np.arange(501)
    X, Y = np.meshgrid(xs, xs)
    return DemGrid(_terrain(X, Y), xs[0], xs[0], cell, sigma_m=0.5, correlation_m=16.0)


@pytest.mark.parametrize("bias, draws", [(True, 0), (False, 0), (True, 3)])
def test_dem_fix_pure_equals_the_navigator_over_two_fixes(dem, bias, draws):
    rng = np.random.default_rng(4)
    R = S.nadir_attitude(0.0)
    c_true = np.array([120.0, -80.0, 600.0])
    st0 = E.initial_state(0.0, c_true + np.array([9.0, -7.0, 3.0]), [0, 0, 0], matrix_to_quat(R),
                          sigma_position_m=15.0, sigma_attitude_rad=1e-4)
    clouds = [(_cloud(rng, centre=c_true[:2], noise_m=0.05) - c_true) @ R for _ in range(2)]
    cfg = FU.NavigatorConfig(dem_fix_bias=bias, dem_fix_bootstrap_draws=draws)
    lid = FU.LidarMount("lidar", np.eye(4), np.radians(20))
    nav = FU.TerrainRelativeNavigator(st0, S.gravity, [], lidar=lid, config=cfg)
    nav.dem, nav.dem_rng = dem, np.random.default_rng(11)
    pure_rng = np.random.default_rng(11)
    st, bias_t = st0, -np.inf
    for t, pts in zip((0.0, 2.0), clouds):
        if t > st.t_s:       # the navigator brings its state to the cloud's time with the IMU held (none yet)
            st = E.predict(st, np.zeros(3), np.zeros(3), t - st.t_s, S.gravity, cfg.filter)
        fix, extent = _check_pure(DU.register_cloud, st, pts, lid.T_body_sensor, dem, cfg, pure_rng)
        assert fix.ok and extent > cfg.dem_fix_min_extent_cells
        st1, rep = _check_pure(DU.dem_fix_update, st, DU.DemFixMeasurement(t, fix, extent, bias_t), cfg)
        assert_same_report(nav.dem_fix(t, pts), rep)
        assert_same_state(nav.state, st1)
        assert rep.n_accepted == 1 and _moved(st, st1)
        assert st1.has(PseudoLandmark.DEM_BIAS) == bias
        st, bias_t = st1, (t if bias else bias_t)
    assert nav.dem_fixes == 2


def test_dem_bias_decays_between_fixes_as_a_gauss_markov_process():
    cfg = FU.NavigatorConfig(dem_fix_bias_tau_s=10.0)
    st = E.initial_state(0.0, [0.0, 0.0, 500.0], np.zeros(3), [1.0, 0.0, 0.0, 0.0])
    sig2 = np.diag([16.0, 16.0, 0.64])
    st, slot = DU.propagate_bias(st, 0.0, -np.inf, sig2, cfg)
    lm = st.landmarks_m.copy()
    lm[slot] = [2.0, -1.0, 0.5]
    P = st.covariance.copy()
    j = E.ROBOT_DIM + 3 * slot + np.arange(3)
    P[np.ix_(j, j)] = np.diag([1.0, 1.0, 0.1])
    st = replace(st, landmarks_m=lm, covariance=P)
    st2, slot2 = _check_pure(DU.propagate_bias, st, 5.0, 0.0, sig2, cfg)
    a = np.exp(-0.5)
    assert slot2 == slot
    np.testing.assert_allclose(st2.landmarks_m[slot], a * lm[slot])
    np.testing.assert_allclose(st2.covariance[np.ix_(j, j)], a * a * np.diag([1.0, 1.0, 0.1]) + (1 - a * a) * sig2)


# -- the landing site -----------------------------------------------------------------------------
def test_site_anchor_pure_equals_the_navigator(flown):
    nav = _fresh(flown)
    st, t = nav.state, nav.state.t_s
    site = st.position_m + np.array([30.0, -20.0, -400.0])
    st1, rep = _check_pure(U.anchor_site_update, st, U.SiteAnchor(t, site, 0.5))
    assert rep.accepted_ids.tolist() == [int(PseudoLandmark.SITE)]
    nav.anchor_site(t, site, 0.5)
    assert_same_state(nav.state, st1)
    np.testing.assert_array_equal(nav.site_m(), U.site_of(st1))
    np.testing.assert_array_equal(nav.site_relative_covariance(), U.site_relative_covariance(st1))
    # anchoring again replaces the site; releasing removes it
    st2, _ = _check_pure(U.anchor_site_update, st1, U.SiteAnchor(t, site + 1.0, 0.0))
    assert int(np.sum(st2.landmark_ids == PseudoLandmark.SITE)) == 1
    st3 = _check_pure(U.release_site, st2)
    assert not st3.has(PseudoLandmark.SITE) and U.site_of(st3) is None
    nav.release_site()
    assert not nav.state.has(PseudoLandmark.SITE)


@pytest.mark.parametrize("bad", [dict(site_m=[0.0, np.nan, 1.0]), dict(site_m=[1.0, 2.0]),
                                 dict(placement_sigma_m=-1.0), dict(t_s=np.inf)])
def test_a_bad_site_anchor_is_refused_with_the_field_named(bad):
    kw = dict(t_s=0.0, site_m=[0.0, 0.0, 0.0], placement_sigma_m=0.0)
    kw.update(bad)
    with pytest.raises(ValueError, match="anchor_site: " + next(iter(bad))):
        U.SiteAnchor(**kw)
