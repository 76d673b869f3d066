"""Orbital prior-map products (sensor_server/orbital.py) against outside truth.

The image against the GL camera renderer on a flat analytic patch, shadows
against a brute-force ray march over analytic and real terrain, the DEM error
against a brute-force area average with NestedTerrain.height_m, determinism.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.errors import BAD_FIELD, POSE_INVALID, RequestError
from scenes.frames import sun_direction_scene
from scenes.schema import SCENES_DIR, load_scene
from sensor_server import orbital
from sensor_server.orbital import correlated_error, orbital_products, plan_prior_map, shadow_mask
from sensor_server.render.camera import CameraIntrinsics, CameraRenderer, OpticalShading
from sensor_server.render.synthetic import synthetic_terrain
from sensor_server.terrain import build_terrain

SCENE = load_scene(SCENES_DIR / "test_small.toml")
E_SUN = SCENE.illumination.solar_irradiance_W_per_m2
FILL = SCENE.illumination.fill_light_fraction
NADIR = np.diag([1.0, -1.0, -1.0])       # optical x east, y south, z down
LEVELS = [("coarse", 1024.0, 4.0, (0.0, 0.0)), ("fine", 256.0, 1.0, (0.0, 0.0))]


@pytest.fixture(scope="module")
def terrain():
    return build_terrain(SCENE)


def albedo_pattern(X, Y):
    return 0.7 + 0.2 * np.sin(2 * np.pi * X / 64.0) * np.cos(2 * np.pi * Y / 48.0)


def test_flat_patch_image_matches_the_camera_renderer_within_2_percent():
    flat = synthetic_terrain(LEVELS, lambda X, Y: 0.0 * X, albedo_fn=albedo_pattern)
    az, el = 120.0, 25.0
    prod = orbital_products(flat, SCENE, (0.0, 0.0), 128.0, 1.0, az, el, 3)
    s = sun_direction_scene(az, el)
    # The camera at 400 m, looking straight down with a narrow field (off-nadir <= 8.5 deg).
    intr = CameraIntrinsics.from_fov(96, 96, 12.0)
    r = CameraRenderer(flat, intr, OpticalShading(tuple(s), E_SUN, FILL, detail=False), shadows=True,
                       shadow_map_px=1024)
    T = np.eye(4)
    T[:3, :3] = NADIR
    T[:3, 3] = [0.0, 0.0, 400.0]
    cam, _ = r.render_radiance(T, 400.0)
    r.release()
    v, u = np.mgrid[0:96, 0:96]
    d = intr.rays_optical(u.ravel(), v.ravel()) @ NADIR.T
    ground = T[:3, 3] + d * (-400.0 / d[:, 2])[:, None]
    # Bilinear lookup in the ortho-image: cell (i, j) centred at origin + (j + .5, i + .5) * spacing.
    fx = (ground[:, 0] - prod["origin_m"][0]) / prod["spacing_m"] - 0.5
    fy = (ground[:, 1] - prod["origin_m"][1]) / prod["spacing_m"] - 0.5
    j, i = np.floor(fx).astype(int), np.floor(fy).astype(int)
    tx, ty = fx - j, fy - i
    img = prod["image"].astype(float)
    ortho = ((img[i, j] * (1 - tx) + img[i, j + 1] * tx) * (1 - ty)
             + (img[i + 1, j] * (1 - tx) + img[i + 1, j + 1] * tx) * ty)
    ratio = ortho / cam.ravel()
    assert abs(np.median(ratio) - 1.0) < 0.005
    assert np.quantile(np.abs(ratio - 1.0), 0.99) < 0.02
    assert np.corrcoef(ortho, cam.ravel())[0, 1] > 0.99
    assert prod["sun_direction_scene"] == pytest.approx(tuple(s), abs=1e-12)


def test_sun_below_the_horizon_leaves_the_fill_light_only():
    flat = synthetic_terrain(LEVELS, lambda X, Y: 0.0 * X, albedo_fn=albedo_pattern)
    prod = orbital_products(flat, SCENE, (10.0, -20.0), 64.0, 1.0, 200.0, -10.0, 1, noise=False)
    xc = prod["origin_m"][0] + (np.arange(64) + 0.5)
    yc = prod["origin_m"][1] + (np.arange(64) + 0.5)
    X, Y = np.meshgrid(xc, yc)
    want = FILL * E_SUN * albedo_pattern(X, Y) / math.pi     # n = z: the whole sky, (1 + n_z) / 2 = 1
    np.testing.assert_allclose(prod["image"], want, rtol=2e-3)


def ridge(X, Y):
    return 20.0 * np.exp(-0.5 * (X / 15.0) ** 2) + 0.0 * Y


def ridge_shadow_truth(x0, tan_el):
    """Brute-force march along +x (sun in the east) over the analytic ridge, 2 cm steps."""
    t = np.arange(0.02, 200.0, 0.02)
    z0 = ridge(x0, 0.0)
    return np.array([np.any(ridge(x + t, 0.0) - t * tan_el > z) for x, z in zip(x0, z0)])


def test_ridge_shadows_where_the_terrain_hides_the_sun():
    terr = synthetic_terrain(LEVELS, ridge, albedo_fn=lambda X, Y: 0.9 + 0.0 * X)
    el = 15.0
    prod = orbital_products(terr, SCENE, (0.0, 0.0), 200.0, 1.0, 90.0, el, 5)
    xc = prod["origin_m"][0] + (np.arange(prod["width"]) + 0.5) * prod["spacing_m"]
    truth = ridge_shadow_truth(xc, math.tan(math.radians(el)))          # per column (the ridge runs north)
    assert 0.25 < truth.mean() < 0.6                                     # a real shadow, cast and attached
    fill_level = FILL * E_SUN * 0.9 / math.pi
    dark = prod["image"] < 3.0 * fill_level
    agree = np.mean(dark == truth[None, :])
    assert agree > 0.95, agree
    # The sweep on its own, at the cell centres.
    X, Y = np.meshgrid(xc, xc[:8])
    agree_sweep = np.mean(shadow_mask(terr, X, Y, 90.0, el, 1.0) == truth[None, :])
    assert agree_sweep > 0.98, agree_sweep


def test_real_terrain_shadows_match_a_brute_force_ray_march(terrain):
    az, el = 90.0, 20.0
    rng = np.random.default_rng(4)
    xy = rng.uniform(-200.0, 200.0, size=(1500, 2))
    got = shadow_mask(terrain, xy[:, 0], xy[:, 1], az, el, 1.0)
    s = sun_direction_scene(az, el)
    e = s[:2] / np.linalg.norm(s[:2])
    tan_el = s[2] / np.linalg.norm(s[:2])
    z0 = terrain.height_m(xy[:, 0], xy[:, 1])
    t = np.concatenate([np.arange(0.05, 2.0, 0.05), np.arange(2.0, 300.0, 0.5)])   # up-sun, past the box
    px = xy[:, 0:1] + t[None, :] * e[0]
    py = xy[:, 1:2] + t[None, :] * e[1]
    zz = terrain.height_m(px, py)
    truth = np.any(np.nan_to_num(zz, nan=-1e9) - t[None, :] * tan_el > z0[:, None] + 1e-3, axis=1)
    assert 0.1 < truth.mean() < 0.7
    agree = np.mean(got == truth)
    assert agree > 0.97, agree


def test_dem_error_statistics_match_dem_sigma(terrain):
    spacing = 4.0
    prod = orbital_products(terrain, SCENE, (5.0, 10.0), 512.0, spacing, 90.0, 20.0, 11)
    n, k = prod["width"], prod["supersample"]
    assert prod["dem_sigma_m"] == pytest.approx(1.0)            # 1 m at 4 m posts
    # Brute-force area average with the terrain's own height_m on 8 x 8 points per cell.
    sub = (np.arange(n * 8) + 0.5) * spacing / 8
    X, Y = np.meshgrid(prod["origin_m"][0] + sub, prod["origin_m"][1] + sub)
    truth = terrain.height_m(X, Y).reshape(n, 8, n, 8).mean(axis=(1, 3))
    err = prod["dem_m"].astype(float) - truth
    sigma = prod["dem_sigma_m"]
    assert abs(err.std() / sigma - 1.0) < 0.2, err.std()
    assert abs(err.mean()) < 0.25 * sigma
    # Correlation: covariance sigma^2 exp(-r^2 / (4 rho^2)), rho = 2 cells.
    rho = orbital.DEM_ERROR_KERNEL_CELLS
    for lag in (1, 4):
        c = np.mean(err[:, lag:] * err[:, :-lag]) / err.var()
        assert abs(c - math.exp(-lag**2 / (4 * rho**2))) < 0.1, (lag, c)
    # The noise-free DEM is the area average (same sub-points when k = 8, up to float32).
    clean = orbital_products(terrain, SCENE, (5.0, 10.0), 512.0, spacing, 90.0, 20.0, 11, noise=False)
    assert k == 8 and clean["dem_sigma_m"] == 0.0
    np.testing.assert_allclose(clean["dem_m"], truth, atol=1e-3)


def test_correlated_error_field_has_the_documented_covariance():
    f = correlated_error(np.random.default_rng(2), (400, 400), 1.5, kernel_cells=2.0)
    assert abs(f.std() / 1.5 - 1.0) < 0.05
    for lag in (1, 2, 4):
        c = np.mean(f[lag:, :] * f[:-lag, :]) / f.var()
        assert abs(c - math.exp(-lag**2 / 16.0)) < 0.05


def test_another_sun_lights_other_slopes(terrain):
    east = orbital_products(terrain, SCENE, (0.0, 0.0), 480.0, 4.0, 90.0, 20.0, 2, noise=False)
    west = orbital_products(terrain, SCENE, (0.0, 0.0), 480.0, 4.0, 270.0, 20.0, 2, noise=False)
    assert np.mean(np.abs(east["image"] - west["image"])) > 0.3 * east["image"].mean()
    # Slopes facing the sun are bright: image vs the x component of the DEM normal.
    gx = np.gradient(east["dem_m"].astype(float), 4.0, axis=1)
    nx = -gx / np.sqrt(1 + gx**2)
    assert np.corrcoef(east["image"].ravel(), nx.ravel())[0, 1] > 0.5
    assert np.corrcoef(west["image"].ravel(), nx.ravel())[0, 1] < -0.5


def test_identical_requests_give_identical_bytes_and_ids_independent_noise(terrain):
    args = (terrain, SCENE, (5.0, 10.0), 256.0, 4.0, 45.0, 30.0)
    a, b = orbital_products(*args, 9), orbital_products(*args, 9)
    assert a["image"].tobytes() == b["image"].tobytes() and a["dem_m"].tobytes() == b["dem_m"].tobytes()
    c = orbital_products(*args, 10)
    clean = orbital_products(*args, 10, noise=False)
    assert c["dem_m"].tobytes() != a["dem_m"].tobytes()
    noise = c["image"].astype(float) - clean["image"]
    assert abs(noise.std() / c["image_noise_W_per_m2_sr"] - 1.0) < 0.1
    assert a["image"].dtype == np.float32 and a["dem_m"].dtype == np.float32 and a["image"].shape == (64, 64)


def test_grid_geometry_and_limits(terrain):
    plan = plan_prior_map(terrain, (5.0, 10.0), 101.0, 4.0)      # 25.25 cells -> 25
    assert plan.cells == 25 and plan.origin_m == (5.0 - 50.0, 10.0 - 50.0)
    x, y = plan.cell_centres_m()
    assert x[0] == pytest.approx(-45.0 + 2.0) and y[-1] == pytest.approx(10.0 + 50.0 - 2.0)
    with pytest.raises(RequestError) as e:
        orbital_products(terrain, SCENE, (0.0, 0.0), 100.0, 0.5, 90.0, 20.0, 1)
    assert e.value.code == BAD_FIELD and "prior_map.spacing_m" in e.value.message and "1 m" in e.value.message
    with pytest.raises(RequestError) as e:
        orbital_products(terrain, SCENE, (0.0, 0.0), 100.0, 4.0, 90.0, 91.0, 1)
    assert e.value.code == BAD_FIELD and "sun_elevation_deg" in e.value.message
    with pytest.raises(RequestError) as e:
        orbital_products(terrain, SCENE, (0.0, 0.0), 4096.0 * 4 + 4, 4.0, 90.0, 20.0, 1)
    assert e.value.code == BAD_FIELD and "extent_m" in e.value.message
    for centre, extent in (((600.0, 0.0), 100.0), ((480.0, 0.0), 100.0), ((0.0, 0.0), 1028.0)):
        with pytest.raises(RequestError) as e:
            orbital_products(terrain, SCENE, centre, extent, 4.0, 90.0, 20.0, 1)
        assert e.value.code == POSE_INVALID and "leaves the map" in e.value.message
    whole = plan_prior_map(terrain, (0.0, 0.0), 1024.0, 4.0)      # the whole map is allowed
    assert whole.cells == 256 and whole.supersample == 8           # 4 m over the 0.25 m site level: k = 8 (cap)
    fine = plan_prior_map(terrain, (0.0, 0.0), 1024.0, 1.0)
    assert fine.cells == 1024 and fine.supersample == 2            # 2^22 sub-point budget: 2 x 2 at 1024^2 cells
    edge = plan_prior_map(terrain, (-462.0, 0.0), 100.0, 4.0)      # 25 cells over the 4 m level only: k = 1
    assert edge.supersample == 1
