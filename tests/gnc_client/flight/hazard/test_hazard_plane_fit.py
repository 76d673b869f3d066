"""Lidar gridding and per-cell plane fits (paper eqs. 23-24): exact planes, outliers, rocks, holes."""
from __future__ import annotations

import numpy as np
import pytest

from gnc_client.flight.hazard.maps import GridSpec, disk_kernel, grid_points
from gnc_client.flight.hazard.plane_fit import fit_planes_lmeds, fit_planes_ls, lmeds_trials

CELL = 0.5
FOOT = 2.0  # footprint radius, 4 cells: 49 cells per footprint
INNER = (slice(6, -6), slice(6, -6))


def _plane(n=64, slope_deg=8.5, azimuth_deg=30.0, offset=3.0):
    g = np.tan(np.radians(slope_deg))
    a, b = g * np.cos(np.radians(azimuth_deg)), g * np.sin(np.radians(azimuth_deg))
    i, j = np.mgrid[0:n, 0:n]
    return a * j * CELL + b * i * CELL + offset, slope_deg


@pytest.mark.parametrize("slope_deg", [0.0, 3.0, 8.5, 25.0])
def test_slope_of_tilted_plane_exact(slope_deg):
    z, s = _plane(slope_deg=slope_deg)
    for fit in (fit_planes_ls(z, CELL, FOOT), fit_planes_lmeds(z, CELL, FOOT, np.random.default_rng(0))):
        assert fit.valid[INNER].all()
        assert np.abs(np.degrees(fit.slope_rad[INNER]) - s).max() < 0.1
        assert np.abs(fit.c_m - z)[INNER].max() < 1e-4      # the LS moments are float32
        assert fit.roughness_m[INNER].max() < 1e-4


def test_gridding_a_point_cloud_recovers_the_plane_slope():
    rng = np.random.default_rng(1)
    grid = GridSpec((0.0, 0.0), CELL, (48, 48))
    xy = rng.uniform(0, 24, (40_000, 2))
    g = np.tan(np.radians(6.0))
    pts = np.column_stack([xy, g * xy[:, 0] + 1.0])
    pts[::97] = np.nan  # dropouts
    elev, count = grid_points(pts, grid)
    assert count.sum() == np.isfinite(pts[:, 0]).sum()
    fit = fit_planes_ls(elev, CELL, FOOT)
    # Cell means of a plane are the plane at the mean xy of the samples: not exactly the
    # centre, so the slope is exact only to the sampling jitter (~4 mm of z per cell here).
    err = np.abs(np.degrees(fit.slope_rad[INNER]) - 6.0)
    assert err.max() < 0.2 and np.median(err) < 0.05
    empty, c0 = grid_points(np.zeros((0, 3)), grid)
    assert np.isnan(empty).all() and c0.sum() == 0


def test_lmeds_trial_count():
    assert lmeds_trials(0.99, 0.5) == 35
    assert lmeds_trials(0.99, 0.6) == 19
    with pytest.raises(ValueError, match="p_success"):
        lmeds_trials(1.0, 0.5)


def _outliers(z, mask, rng):
    out = z.copy()
    sign = np.where(rng.random(mask.sum()) < 0.5, -1.0, 1.0)
    out[mask] += sign * rng.uniform(0.3, 2.0, mask.sum())
    return out


def test_lmeds_ignores_40_percent_outliers():
    """Every footprint has 39-41 % outliers (a lattice pattern): LMedS recovers the plane."""
    z, s = _plane(slope_deg=7.0)
    rng = np.random.default_rng(2)
    i, j = np.mgrid[0:z.shape[0], 0:z.shape[1]]
    mask = ((i + 2 * j) % 5) < 2
    noisy = z + rng.normal(0.0, 0.002, z.shape)   # 2 mm range noise on the inliers
    zo = _outliers(noisy, mask, rng)
    robust = fit_planes_lmeds(zo, CELL, FOOT, np.random.default_rng(3))
    ls = fit_planes_ls(zo, CELL, FOOT)
    err_r = np.abs(np.degrees(robust.slope_rad[INNER]) - s)
    assert err_r.max() < 0.1
    assert np.abs(robust.c_m - z)[INNER].max() < 0.01
    # The comparison: least squares is dragged by the outliers by degrees.
    err_ls = np.abs(np.degrees(ls.slope_rad[INNER]) - s)
    assert np.median(err_ls) > 1.0
    # Outliers are excluded from the fit but reported as roughness.
    assert robust.roughness_m[INNER].min() > 0.3


def test_lmeds_vs_ls_on_random_outliers():
    """Random 40 % outliers: LMedS is exact wherever its footprint has < 45 % of them."""
    import cv2

    z, s = _plane(slope_deg=5.0)
    rng = np.random.default_rng(4)
    mask = rng.random(z.shape) < 0.4
    zo = _outliers(z, mask, rng)
    robust = fit_planes_lmeds(zo, CELL, FOOT, np.random.default_rng(5))
    ls = fit_planes_ls(zo, CELL, FOOT)
    k = disk_kernel(FOOT / CELL)
    frac = cv2.filter2D(mask.astype(float), -1, k / k.sum(), borderType=cv2.BORDER_CONSTANT)
    ok = frac[INNER] < 0.45
    err_r = np.abs(np.degrees(robust.slope_rad[INNER]) - s)
    err_ls = np.abs(np.degrees(ls.slope_rad[INNER]) - s)
    assert ok.mean() > 0.7
    assert err_r[ok].max() < 0.1
    assert np.median(err_r) < 0.1 * np.median(err_ls)


def test_rock_roughness_and_holes():
    """A 0.6 m rock on flat ground: roughness 0.6 m inside its footprint, ~0 outside; holes tolerated."""
    z = np.zeros((40, 40))
    z[20, 20] = 0.6
    z[5:8, 30:33] = np.nan  # a lidar shadow
    robust = fit_planes_lmeds(z, CELL, FOOT, np.random.default_rng(6))
    ls = fit_planes_ls(z, CELL, FOOT)
    ii, jj = np.mgrid[0:40, 0:40]
    near = (ii - 20) ** 2 + (jj - 20) ** 2 <= 16
    far = (ii - 20) ** 2 + (jj - 20) ** 2 > 64
    assert np.allclose(robust.roughness_m[near], 0.6)
    assert np.nanmax(robust.roughness_m[far & robust.valid]) < 1e-9
    assert np.allclose(robust.slope_rad[near], 0.0, atol=1e-12)   # the rock does not tilt the plane
    # Least squares: the rock pulls its own cell's plane up by ~0.6/49 and tilts its neighbours.
    assert ls.roughness_m[20, 20] == pytest.approx(0.6 * (1 - 1 / 49), rel=0.02)
    assert np.degrees(ls.slope_rad[near]).max() > 0.1
    # Holes: cells around the hole still get exact fits from the remaining points.
    assert robust.valid[6, 31] and ls.valid[6, 31]
    assert robust.slope_rad[6, 31] == pytest.approx(0.0, abs=1e-12)


def test_lmeds_max_positive_roughness_ignores_pits():
    z = np.zeros((30, 30))
    z[15, 15] = -0.5   # a pit
    pos = fit_planes_lmeds(z, CELL, FOOT, np.random.default_rng(0), roughness="max_positive")
    both = fit_planes_lmeds(z, CELL, FOOT, np.random.default_rng(0))
    assert pos.roughness_m[15, 15] == pytest.approx(0.0, abs=1e-12)
    assert both.roughness_m[15, 15] == pytest.approx(0.5)


def test_bad_inputs_raise_value_error():
    with pytest.raises(ValueError, match="elevation_m must be 2-D"):
        fit_planes_ls(np.zeros(10), CELL, FOOT)
    with pytest.raises(ValueError, match="footprint_radius_m"):
        fit_planes_ls(np.zeros((10, 10)), CELL, 0.1)
    with pytest.raises(ValueError, match="roughness"):
        fit_planes_lmeds(np.zeros((10, 10)), CELL, FOOT, np.random.default_rng(0), roughness="rms")
    with pytest.raises(ValueError, match=r"points_scene_m must have shape \(N, 3\)"):
        grid_points(np.zeros((5, 2)), GridSpec((0, 0), 1.0, (4, 4)))
    with pytest.raises(ValueError, match="cell_m"):
        GridSpec((0, 0), 0.0, (4, 4))
