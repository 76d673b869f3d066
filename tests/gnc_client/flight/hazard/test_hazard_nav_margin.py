"""The keep-out margin grows with the navigation sigma along each axis at the time of the map."""
import numpy as np
import pytest

from gnc_client.flight.hazard.maps import ellipse_kernel, hazard_margin_safety


def _one_hazard(n=41):
    s = np.ones((n, n))
    s[n // 2, n // 2] = 0.0                    # one flagged cell in the middle
    return s, np.ones((n, n), bool)


def test_without_a_placement_covariance_the_margin_is_the_disk():
    s, v = _one_hazard()
    out = hazard_margin_safety(s, v, 2.5)
    np.testing.assert_array_equal(out, hazard_margin_safety(s, v, 2.5, np.zeros((2, 2))))
    assert int((out < 0.5).sum()) == 21                      # the radius-2.5 disk: 21 cells


def test_the_margin_grows_along_the_axis_the_navigation_knows_worse():
    s, v = _one_hazard()
    # 6 cells of sigma along y (rows), none along x (columns)
    out = hazard_margin_safety(s, v, 2.0, np.diag([0.0, 36.0]), placement_sigmas=1.0)
    rows, cols = np.nonzero(out < 0.5)
    assert np.ptp(cols) == 4                                  # across: the 2-cell margin either side
    half_rows = int(np.floor(np.sqrt(4.0 + 36.0)))
    assert np.ptp(rows) == 2 * half_rows                      # along y: sqrt(2^2 + 6^2) either side
    # twice the sigmas: a longer keep-out still
    out2 = hazard_margin_safety(s, v, 2.0, np.diag([0.0, 36.0]), placement_sigmas=2.0)
    assert (out2 < 0.5).sum() > (out < 0.5).sum()


def test_a_rotated_covariance_gives_a_rotated_keep_out():
    u = np.array([1.0, 1.0]) / np.sqrt(2.0)
    K = ellipse_kernel(4.0 * np.eye(2) + 49.0 * np.outer(u, u))
    rows, cols = np.nonzero(K)
    c = K.shape[0] // 2
    d = np.stack([cols - K.shape[1] // 2, rows - c], axis=1)
    along = np.abs(d @ u).max()
    across = np.abs(d @ np.array([u[1], -u[0]])).max()
    assert along > 2.5 * across


def test_assess_takes_the_navigation_covariance():
    from gnc_client.flight.hazard import HdaParams

    with pytest.raises(ValueError, match="hazard_margin_nav_sigmas"):
        HdaParams(hazard_margin_nav_sigmas=-1.0)
    with pytest.raises(ValueError, match="finite"):
        hazard_margin_safety(*_one_hazard(), 2.0, np.array([[np.nan, 0.0], [0.0, 1.0]]))


def test_assess_grows_the_keep_out_with_the_navigation_sigma():
    """End to end through assess(): the same blocks, the same camera; an estimate known to 3 m
    along y flags more of the map unsafe than one known to centimetres, and only by widening
    the keep-out along y."""
    import math

    from _hazard_synth import render_blocks

    from gnc_client.flight.hazard import HdaParams, LanderParams, assess
    from gnc_client.flight.hazard.maps import GridSpec

    cam, sun = render_blocks([(6.0, 6.0, 1.2)], 200.0, 25.0, n_px=480, gsd_m=0.1, altitude_m=150.0)
    grid = GridSpec.centred((0.0, 0.0), 0.5, (96, 96))
    lander = LanderParams(footprint_radius_m=2.0, tip_over_slope_rad=math.radians(12.0), clearance_m=0.4)
    common = dict(grid=grid, lander=lander, position_m=[0.0, 0.0, 150.0], velocity_m_per_s=[0.0, 0.0, -3.0],
                  current_target_m=[0.0, 0.0, 0.0], camera=cam, sun_dir_scene=sun, params=HdaParams())
    sure, _ = assess(**common, position_covariance_m2=np.diag([1e-4, 1e-4]))
    unsure, _ = assess(**common, position_covariance_m2=np.diag([1e-4, 9.0]))
    bad_sure = sure.safety_valid & (sure.safety < 0.5)
    bad_unsure = unsure.safety_valid & (unsure.safety < 0.5)
    assert bad_sure.sum() > 0 and bad_unsure.sum() > bad_sure.sum()
    assert np.all(bad_unsure[bad_sure])                        # a superset
    rows_s, cols_s = np.nonzero(bad_sure)
    rows_u, cols_u = np.nonzero(bad_unsure)
    assert np.ptp(rows_u) > np.ptp(rows_s) + 6                 # rows run along y: 3 m = 6 cells either way
    assert np.ptp(cols_u) <= np.ptp(cols_s) + 1
    assert unsure.info["margin_nav_sigma_y_m"] == pytest.approx(3.0)
    with pytest.raises(ValueError, match="position_covariance_m2"):
        assess(**common, position_covariance_m2=np.eye(3))
