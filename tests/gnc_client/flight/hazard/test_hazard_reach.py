"""Reachability ellipse and science interest; the ellipse against real G-FOLD solves."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gnc_client.flight.hazard.maps import GridSpec
from gnc_client.flight.hazard.reachability import (M, R, U, ReachParams, classify, fall_time_s, gfold_agreement,
                                            reach_distance, reach_ellipse, reachability_map)
from gnc_client.flight.hazard.science import science_map

ROOT = Path(__file__).resolve().parents[4]


def test_fall_time_solves_the_kinematics():
    g = 0.1136
    for h, w in [(500.0, 10.0), (100.0, 0.0), (80.0, -3.0)]:
        t = fall_time_s(h, w, g)
        assert w * t + 0.5 * g * t * t == pytest.approx(h, rel=1e-12)
    assert fall_time_s(0.0, 5.0, g) == 0.0


def test_ellipse_centre_axes_and_classes():
    p = np.array([10.0, -5.0, 300.0])
    v = np.array([3.0, 4.0, -6.0])
    prm = ReachParams(a_max_along_m_per_s2=0.4, a_max_cross_m_per_s2=0.2, shrink=0.5)
    ell = reach_ellipse(p, v, 0.0, prm)
    tb = fall_time_s(300.0, 6.0, prm.gravity_m_per_s2)
    np.testing.assert_allclose(ell.centre_m, p[:2] + v[:2] * tb)
    np.testing.assert_allclose(ell.along_hat, [0.6, 0.8])
    assert ell.semi_along_m == pytest.approx(0.5 * 0.5 * 0.4 * tb * tb)
    assert ell.semi_cross_m == pytest.approx(0.5 * 0.5 * 0.2 * tb * tb)
    edge_along = ell.centre_m + ell.along_hat * ell.semi_along_m
    edge_cross = ell.centre_m + np.array([-0.8, 0.6]) * ell.semi_cross_m
    assert reach_distance(edge_along, ell) == pytest.approx(1.0)
    assert reach_distance(edge_cross, ell) == pytest.approx(1.0)
    assert classify(np.array([0.0, 0.59, 0.6, 0.99, 1.0, np.nan])).tolist() == [R, R, M, M, U, U]
    grid = GridSpec.centred(ell.centre_m, 5.0, (64, 64))
    d, cls, _ = reachability_map(grid, p, v, 0.0, prm)
    assert d.min() < 0.05 and set(np.unique(cls)) == {U, M, R}  # centre cell within half a cell
    with pytest.raises(ValueError, match="shrink"):
        ReachParams(shrink=0.0)


def test_science_interest_and_exclusion():
    grid = GridSpec.centred((0.0, 0.0), 2.0, (200, 200))
    interest, excluded, dist = science_map(grid, [[0.0, 0.0], [150.0, 0.0]], exclusion_radius_m=[25.0, 10.0],
                                           science_radius_m=100.0)
    xs, ys = grid.cell_centres_m()
    X, Y = np.meshgrid(xs, ys)
    r0 = np.hypot(X, Y)
    assert np.all(excluded[r0 < 24.0]) and not np.any(excluded[(r0 > 26.0) & (np.hypot(X - 150, Y) > 11.0)])
    assert np.all(interest[excluded] == 0.0)
    ring = (r0 > 26.0) & (r0 < 30.0)
    assert np.all(interest[ring] > 0.95)                     # just outside the ring: H
    far = np.hypot(X - 150, Y) > 150.0
    far &= r0 > 150.0
    assert np.all(interest[far] == 0.0)                      # far from every vent: N
    # Interest never rises with distance along a ray from the vent.
    row = interest[100, 40:87][::-1]  # from the vent at the origin towards -x
    assert np.all(np.diff(row) <= 1e-12)
    z, e, _ = science_map(grid, np.zeros((0, 2)), exclusion_radius_m=25.0)
    assert z.max() == 0.0 and not e.any()


@pytest.fixture(scope="module")
def enceladus_problem():
    from gnc_client.flight.guidance import load_problem

    return load_problem(ROOT / "scenes" / "guidance" / "enceladus_terminal_descent.toml")


def test_reachable_sites_are_gfold_feasible(enceladus_problem):
    """Every site the (shrunk) ellipse calls R is reachable by a real G-FOLD solve (N = 30)."""
    prob = enceladus_problem
    pos = np.array([0.0, 0.0, 300.0])
    vel = np.array([4.0, 2.0, -6.0])
    mass = 1150.0
    prm = ReachParams.from_lander(prob.thrust_max_N, mass, np.radians(prob.pointing_max_deg),
                                  gravity_m_per_s2=-prob.gravity_m_per_s2[2])
    ell = reach_ellipse(pos, vel, 0.0, prm)
    cross = np.array([-ell.along_hat[1], ell.along_hat[0]])
    # Centre, and the R boundary (d = 0.55) along and across track on both sides.
    sites = [ell.centre_m]
    for sgn in (+1, -1):
        sites.append(ell.centre_m + sgn * 0.55 * ell.semi_along_m * ell.along_hat)
        sites.append(ell.centre_m + sgn * 0.55 * ell.semi_cross_m * cross)
    rep = gfold_agreement(prob, pos, vel, mass, np.array(sites), prm, intervals=30)
    assert rep.n_reachable == 5 and np.all(rep.reach_class == R)
    assert rep.reachable_feasible_rate == 1.0, rep.statuses
