"""The landing site held relative to the terrain: a pseudo-landmark correlated with the pose.

The HDA map is placed with the navigation pose, so a site chosen on it truly lies at its map
position less the navigation error of that moment. These tests check that the anchored site
moves with the pose under updates exactly as a point fixed to the body would (first order), that
it ignores the drift after the map, and that absolute fixes bring it onto the true site.
"""
from __future__ import annotations

import numpy as np
import pytest

from gnc_client.flight.navigation import ekf_slam as E
from gnc_client.flight.navigation.geometry import quat_to_matrix, so3_log
from gnc_client.flight.navigation.keys import PseudoLandmark

from . import synthetic as S

IMU_DT = 0.02
_QUIET = np.random.default_rng(0)    # noise-free IMU samples (sigma 0) still take a generator


def _fly(nav, traj, t0, t1):
    t = t0
    while t < t1 - 1e-9:
        f, w = traj.imu(t, _QUIET, dt=IMU_DT)
        t += IMU_DT
        nav.imu(t, f, w)
    return t


def _map_placed_site(nav, traj, t, true_site_m):
    """Where a map made now puts the terrain point ``true_site_m``: moved by the navigation error."""
    return np.asarray(true_site_m, float) + (nav.estimate().position_m - traj.position(t))


def test_an_update_moves_the_site_as_a_point_fixed_to_the_pose():
    rng = np.random.default_rng(5)
    traj = S.Trajectory()
    nav, _, _ = S.make_navigator(traj, rng)
    t = _fly(nav, traj, 0.0, 1.0)
    site = traj.position(t) + np.array([60.0, -35.0, -590.0])
    nav.anchor_site(t, site)
    np.testing.assert_allclose(nav.site_m(), site, atol=1e-9)
    before = nav.state
    nav.position_fix(t, traj.position(t)[:2], np.eye(2) * 0.04)
    after = nav.state
    dp = after.position_m - before.position_m
    dth = so3_log(quat_to_matrix(after.attitude_wxyz) @ quat_to_matrix(before.attitude_wxyz).T)
    ds = nav.site_m() - site
    assert np.linalg.norm(dp[:2]) > 1.0                       # the fix did correct the position
    # s = p + R r: a correction (dp, dth) moves the site by dp + dth x (s - p), to first order
    # (the lever-arm term is 0.3 mm here: the tolerance would catch a site tied to the position only)
    np.testing.assert_allclose(ds, dp + np.cross(dth, site - before.position_m), atol=2e-6)


def test_prediction_leaves_the_site_and_grows_its_relative_uncertainty():
    rng = np.random.default_rng(4)
    traj = S.Trajectory()
    nav, _, _ = S.make_navigator(traj, rng)
    t = _fly(nav, traj, 0.0, 0.5)
    site = traj.position(t) + np.array([10.0, 5.0, -600.0])
    nav.anchor_site(t, site, placement_sigma_m=0.2)
    rel0 = nav.site_relative_covariance()
    # at the map's instant the lander knows the site to the placement noise and the attitude's lever arm
    assert np.sqrt(rel0[0, 0]) < 0.2 + 600.0 * 0.005 * 1.5
    t = _fly(nav, traj, t, 4.0)
    np.testing.assert_allclose(nav.site_m(), site, atol=1e-9)
    rel1 = nav.site_relative_covariance()
    assert np.trace(rel1[:2, :2]) > np.trace(rel0[:2, :2])


# seeds whose initial error (P0: 5 m) passes the fixes' 99 % gate; seed 3 draws 16 m
@pytest.mark.parametrize("seed", [1, 2, 4, 5, 8])
def test_absolute_fixes_bring_the_site_onto_the_true_ground(seed):
    """A map made with a 5 m navigation error places the site 5 m off; fixes later move it back."""
    rng = np.random.default_rng(seed)
    traj = S.Trajectory()
    nav, _, _ = S.make_navigator(traj, rng)
    t = _fly(nav, traj, 0.0, 1.0)
    true_site = traj.position(t) + np.array([40.0, 20.0, -600.0])
    placed = _map_placed_site(nav, traj, t, true_site)
    nav.anchor_site(t, placed, placement_sigma_m=0.15)
    for _ in range(10):
        t = _fly(nav, traj, t, t + 0.5)
        xy = traj.position(t)[:2] + rng.normal(scale=0.1, size=2)
        nav.position_fix(t, xy, np.eye(2) * 0.01)
    placed_off = np.linalg.norm((placed - true_site)[:2])
    site_off = np.linalg.norm((nav.site_m() - true_site)[:2])
    nav_off = np.linalg.norm((nav.estimate().position_m - traj.position(t))[:2])
    assert placed_off > 1.0 and nav_off < 0.5
    # only the drift in the 0.5 s before the first fix is the lander's, not the terrain's
    assert site_off < min(0.3, 0.1 * placed_off + 0.05), (placed_off, site_off)


def test_the_site_is_no_terrain_feature_and_outlives_the_track_timeout():
    rng = np.random.default_rng(5)
    traj = S.Trajectory()
    nav, _, _ = S.make_navigator(traj, rng)
    nav.anchor_site(0.0, traj.position(0.0) + np.array([0.0, 0.0, -600.0]))
    assert PseudoLandmark.SITE not in nav.estimate().landmark_ids
    t = _fly(nav, traj, 0.0, 3.0 * nav.config.filter.landmark_timeout_s)
    nav._prune(t)
    assert nav.site_m() is not None
    # it takes none of the terrain features' room under the landmark cap
    cap = nav.config.filter.max_landmarks
    assert E.free_slots(nav.state, nav._map_cap()) == cap - int(np.sum(nav.state.landmark_ids != PseudoLandmark.SITE))
    # a new site replaces the old one: one slot
    nav.anchor_site(t, traj.position(t) + np.array([5.0, 0.0, -590.0]))
    assert int(np.sum(nav.state.landmark_ids == PseudoLandmark.SITE)) == 1
    nav.release_site()
    assert nav.site_m() is None and nav.site_relative_covariance() is None


@pytest.mark.parametrize("kwargs, match", [
    ({"site_m": [1.0, 2.0]}, "site_m"),
    ({"site_m": [1.0, np.nan, 0.0]}, "site_m"),
    ({"site_m": [1.0, 2.0, 0.0], "placement_sigma_m": -1.0}, "placement_sigma_m"),
    ({"site_m": [1.0, 2.0, 0.0], "t_s": np.inf}, "t_s"),
])
def test_bad_site_is_refused_by_name(kwargs, match):
    rng = np.random.default_rng(6)
    nav, _, _ = S.make_navigator(S.Trajectory(), rng)
    args = {"t_s": 0.0, "placement_sigma_m": 0.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        nav.anchor_site(**args)
    assert nav.site_m() is None


def test_the_site_leaves_the_lander_estimate_alone():
    """The site is never observed, so holding it changes no robot estimate (to rounding)."""
    traj = S.Trajectory()
    navs = [S.make_navigator(traj, np.random.default_rng(9))[0] for _ in range(2)]
    t = [_fly(nav, traj, 0.0, 1.0) for nav in navs][0]
    navs[0].anchor_site(t, traj.position(t) + np.array([30.0, -10.0, -600.0]), placement_sigma_m=0.15)
    fixes = np.random.default_rng(10)
    for _ in range(8):
        xy = traj.position(t + 0.5)[:2] + fixes.normal(scale=1.0, size=2)
        for nav in navs:
            _fly(nav, traj, t, t + 0.5)
            nav.position_fix(t + 0.5, xy, np.eye(2))
        t += 0.5
    a, b = (nav.estimate() for nav in navs)
    np.testing.assert_allclose(a.position_m, b.position_m, atol=1e-6)
    np.testing.assert_allclose(a.velocity_m_per_s, b.velocity_m_per_s, atol=1e-8)
    np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-6, atol=1e-10)
