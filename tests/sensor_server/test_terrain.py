"""Terrain generation: statistics against the laws, canyon numbers, seams, determinism, queries."""
from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest
from scipy import integrate

from scenes.schema import SceneError, SceneWarning, load_scene
from sensor_server.terrain import MATERIAL_BLOCK, build_terrain, terrain_digest
from sensor_server.terrain import blocks as B
from sensor_server.terrain import layers
from sensor_server.terrain.canyon import across_axis_m, canyon_features, canyon_height_grid, canyon_height_m, canyon_profile_m
from sensor_server.terrain.erosion import thermal_erosion
from sensor_server.terrain.fractal import (HURST_MAX_EFFECTIVE, diamond_square, ds_parameters, increment_sigma_m,
                                          value_noise, value_noise_grid, variogram)
from sensor_server.terrain.groundtruth import ground_truth
from sensor_server.terrain.levels import BLEND_CELLS


@pytest.fixture(scope="module")
def small():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        return load_scene("scenes/test_small.toml")


@pytest.fixture(scope="module")
def small_terrain(small):
    return build_terrain(small)


def with_terrain(scene, **kw):
    sub = {k: kw.pop(k) for k in list(kw) if k in ("canyon", "blocks", "materials", "temperature", "dem")}
    t = scene.terrain
    for k, changes in sub.items():
        kw[k] = dataclasses.replace(getattr(t, k), **changes)
    return dataclasses.replace(scene, terrain=dataclasses.replace(t, **kw))


# ---------------------------------------------------------------------------
# Fractal


@pytest.mark.parametrize("hurst", [0.3, 0.5, 0.8])
def test_variogram_slope_tracks_hurst(hurst):
    lags = np.array([2, 4, 8, 16, 32, 64])
    slopes = []
    h_in, s_in = ds_parameters(hurst, 1.0, 100.0, 1.0)
    for seed in range(2):
        h = diamond_square(1025, 1.0, np.random.default_rng(seed), h_in, s_in, 100.0)
        v = variogram(h, lags)
        slopes.append(np.polyfit(np.log(lags), np.log(v), 1)[0])
    assert abs(np.mean(slopes) - hurst) < 0.1, (hurst, slopes)
    # uncalibrated, diamond-square's own exponent falls short of H as H grows
    raw = np.polyfit(np.log(lags), np.log(variogram(diamond_square(1025, 1.0, np.random.default_rng(0), hurst, 1.0, 100.0), lags)), 1)[0]
    assert raw < hurst + 0.02


@pytest.mark.parametrize("hurst", [0.5, 0.75])
def test_increment_std_follows_the_law_at_every_lag(hurst):
    # std of increments = fractal_sigma_m * (L / reference) ** H, within 12 % from 2 m to 256 m
    spacing, ref, sigma = 2.0, 128.0, 3.0
    h_in, s_in = ds_parameters(hurst, sigma, ref, spacing)
    lags = np.array([1, 4, 16, 64, 128])
    v = np.mean([variogram(diamond_square(1025, spacing, np.random.default_rng(s), h_in, s_in, ref), lags)
                 for s in range(3)], axis=0)
    np.testing.assert_allclose(v / increment_sigma_m(lags * spacing, hurst, sigma, ref), 1.0, atol=0.12)
    assert ds_parameters(0.99, sigma, ref, spacing)[0] == pytest.approx(0.99)   # clamped
    assert 0.85 < HURST_MAX_EFFECTIVE < 0.9


@pytest.mark.parametrize("hurst", [0.5, 0.75])
def test_built_terrain_variogram_tracks_hurst(small, hurst):
    # flat base, no erosion, no blocks: the nested levels' relief is the fractal alone
    scene = with_terrain(small, base="flat", hurst=hurst, erosion_iterations=0, blocks=dict(placement_extent_m=0.0))
    t = build_terrain(scene)
    lags = np.array([1, 2, 4, 8, 16, 32])
    for L in (t.levels[0], t.levels[-1]):
        v = variogram(L.height_m[16:-16, 16:-16].astype(np.float64), lags)
        assert abs(np.polyfit(np.log(lags), np.log(v), 1)[0] - hurst) < 0.1, L.name
        ratio = v / increment_sigma_m(lags * L.spacing_m, hurst, scene.terrain.fractal_sigma_m,
                                      scene.terrain.fractal_reference_length_m)
        assert np.all((ratio > 0.7) & (ratio < 1.3)), (L.name, ratio)


def test_diamond_square_seeded_stride_keeps_coarse_vertices_and_adds_only_fine_octaves():
    h = diamond_square(257, 0.25, np.random.default_rng(3), 0.75, 4.0, 500.0, seed_stride=4)
    assert np.all(h[::4, ::4] == 0.0)
    assert h.dtype == np.float32 and np.std(h) > 0
    # the added octaves are those of step 2 and 1 cells: their std follows the law
    assert np.std(h) < 3 * increment_sigma_m(1.0, 0.75, 4.0, 500.0)


def test_value_noise_grid_equals_pointwise_noise():
    x = np.linspace(-30.0, 30.0, 61)
    y = np.linspace(100.0, 140.0, 41)
    g = value_noise_grid(x, y, 12345, [16.0, 8.0, 2.0])
    p = value_noise(x[None, :], y[:, None], 12345, [16.0, 8.0, 2.0])
    np.testing.assert_allclose(g, p, atol=1e-5)


# ---------------------------------------------------------------------------
# Erosion


def test_erosion_lowers_p99_slope_monotonically_and_conserves_mass():
    z = diamond_square(257, 1.0, np.random.default_rng(5), 0.6, 8.0, 100.0).astype(np.float32)
    p99, steepest = [], []
    for it in (0, 5, 20, 50):
        e = thermal_erosion(z, it, 1.0, math.radians(30.0), 0.5)
        gy, gx = np.gradient(e.astype(np.float64), 1.0)
        p99.append(np.degrees(np.arctan(np.percentile(np.hypot(gx, gy), 99))))
        drops = np.concatenate([np.abs(np.diff(e, axis=0)).ravel(), np.abs(np.diff(e, axis=1)).ravel()])
        steepest.append(np.degrees(np.arctan(drops.max())))
        assert e.sum(dtype=np.float64) == pytest.approx(z.sum(dtype=np.float64), rel=0, abs=1e-3 * z.size)
    assert all(a > b for a, b in zip(p99, p99[1:])), p99
    assert all(a > b for a, b in zip(steepest, steepest[1:])), steepest
    # the steep tail is cut back, and after 50 passes no neighbour drop exceeds the talus angle by 1 deg
    assert p99[0] > 40 and p99[-1] < 36, p99
    assert steepest[0] > 60 and steepest[-1] < 31.0, steepest


def test_erosion_tiles_and_skipping_are_exact():
    # whole-array Jacobi pass written independently, as the reference
    def ref_pass(h, T, c):
        p = np.pad(h.astype(np.float64), 1, mode="edge")
        nb = [p[1:-1, 2:], p[1:-1, :-2], p[2:, 1:-1], p[:-2, 1:-1]]
        mask = [np.ones_like(h, bool) for _ in range(4)]
        mask[0][:, -1] = mask[1][:, 0] = mask[2][-1, :] = mask[3][0, :] = False
        e = [np.where(m, np.maximum(h - q - T, 0), 0) for q, m in zip(nb, mask)]
        emax, esum = np.max(e, axis=0), np.sum(e, axis=0)
        share = np.divide(c * emax, esum, out=np.zeros_like(esum), where=esum > 0)
        out = h - c * emax
        out[:, 1:] += (share * e[0])[:, :-1]
        out[:, :-1] += (share * e[1])[:, 1:]
        out[1:, :] += (share * e[2])[:-1, :]
        out[:-1, :] += (share * e[3])[1:, :]
        return out
    rng = np.random.default_rng(2)
    z = np.cumsum(rng.standard_normal((90, 120)), axis=1) * 0.4
    z[40:, :] *= 0.01
    T = 1.0 * math.tan(math.radians(30.0))
    ref = z.copy()
    for _ in range(12):
        ref = ref_pass(ref, T, 0.5)
    got = thermal_erosion(z.astype(np.float32), 12, 1.0, math.radians(30.0), 0.5, tile_rows=8, tile_cols=16)
    np.testing.assert_allclose(got, ref, atol=2e-4)


# ---------------------------------------------------------------------------
# Canyon


def _measure_profile(d, z, floor_tol_m=1.0):
    """(depth, ridge height, floor width) from a profile z(d) across the axis."""
    crest = np.max(z)
    plains = np.median(z[np.abs(d) > 0.9 * np.max(np.abs(d))])
    floor = np.median(z[np.abs(d) < 5.0])
    on_floor = d[(z < floor + floor_tol_m) & (np.abs(d) < np.max(np.abs(d)) / 2)]
    return crest - floor, crest - plains, on_floor.max() - on_floor.min()


def test_canyon_profile_matches_scene_numbers(small):
    c = dataclasses.replace(small.terrain.canyon, floor_ridge_count=0, dome_count=0)
    d = np.linspace(-500, 500, 20001)
    depth, ridge, floor = _measure_profile(d, canyon_profile_m(c, d), floor_tol_m=0.5)
    assert depth == pytest.approx(c.trough_depth_m, abs=1.0)
    assert ridge == pytest.approx(c.ridge_height_m, abs=1.0)
    assert floor == pytest.approx(c.floor_width_m, abs=5.0)
    # the upper inner flank is steeper than the lower one, the outer rise gentle
    s = np.degrees(np.arctan(np.abs(np.gradient(canyon_profile_m(c, d), d))))
    t0, t2 = c.floor_width_m / 2, c.crest_spacing_m / 2
    lower = s[(d > t0 + 0.1 * (t2 - t0)) & (d < t0 + 0.5 * (t2 - t0))].mean()
    upper = s[(d > t0 + 0.75 * (t2 - t0)) & (d < t2 - 0.05 * (t2 - t0))].mean()
    outer = s[(d > t2 + 20) & (d < c.total_width_m / 2 - 20)].mean()
    assert upper > lower + 3 and outer < lower


def test_built_canyon_matches_scene_numbers(small):
    # Tolerances: 5 m on depth and ridge height, 15 m on the floor width, measured on
    # the regional level (4 m cells) across the axis, median over 200 profiles.
    scene = with_terrain(small, fractal_sigma_m=0.0, canyon=dict(floor_ridge_count=0, dome_count=0))
    t = build_terrain(scene)
    L = t.levels[0]
    c = scene.terrain.canyon
    assert c.azimuth_deg == 0.0   # the test scene's axis runs north: profiles are grid rows
    d = L.x_m - c.axis_offset_m
    meas = np.array([_measure_profile(d, L.height_m[r].astype(np.float64), 1.0) for r in range(28, 228)])
    depth, ridge, floor = np.median(meas, axis=0)
    assert depth == pytest.approx(c.trough_depth_m, abs=5.0)
    assert ridge == pytest.approx(c.ridge_height_m, abs=5.0)
    assert floor == pytest.approx(c.floor_width_m, abs=15.0)


def test_floor_features_raise_the_floor_by_their_heights(small):
    c = dataclasses.replace(small.terrain.canyon, floor_ridge_count=2, floor_ridge_height_m=3.0, dome_count=2,
                            dome_height_m=5.0, azimuth_deg=30.0)
    f = canyon_features(c, np.random.default_rng(1), 0.0, 100.0)
    x = np.linspace(-200, 200, 801)
    X, Y = np.meshgrid(x, x)
    z = canyon_height_m(c, f, X, Y)
    bare = canyon_profile_m(c, across_axis_m(c, X, Y))
    extra = z - bare
    assert extra.max() <= 1.2 * 5.0 + 1.25 * 3.0 + 1e-9 and extra.max() > 3.0
    assert np.all(extra[np.abs(across_axis_m(c, X, Y)) > c.floor_width_m / 2 + 0.5] == 0.0)
    g = canyon_height_grid(c, f, x, x, 0.5)
    np.testing.assert_allclose(g, z, atol=0.01)


def test_canyon_cross_rules_raise_scene_errors(small):
    bad = with_terrain(small, canyon=dict(floor_width_m=500.0))
    with pytest.raises(SceneError, match="floor_width_m"):
        build_terrain(bad)


# ---------------------------------------------------------------------------
# Blocks


def _poisson_ok(n, lam):
    return abs(n - lam) <= 3 * math.sqrt(lam)


def test_golombek_expectation_and_counts(small):
    b = dataclasses.replace(small.terrain.blocks, law="golombek", rock_area_fraction=0.1, diameter_min_m=0.3,
                            diameter_max_m=5.0, placement_extent_m=200.0)
    k, q = 0.1, 1.79 + 0.152 / 0.1
    truth, _ = integrate.quad(lambda D: 4 * k * q * math.exp(-q * D) / (math.pi * D * D), 0.3, 5.0)
    lam = B.expected_block_count(b, 200.0 ** 2)
    assert lam == pytest.approx(truth * 200.0 ** 2, rel=1e-4)
    pop = B.sample_block_population(b, (0.0, 0.0), np.random.default_rng(11))
    assert _poisson_ok(len(pop), lam)
    # the diameters follow the law: blocks >= 1 m, binomial 3 sigma
    p1 = integrate.quad(lambda D: 4 * k * q * math.exp(-q * D) / (math.pi * D * D), 1.0, 5.0)[0] / truth
    n1 = np.count_nonzero(pop[:, 2] >= 1.0)
    assert abs(n1 - p1 * len(pop)) <= 3 * math.sqrt(len(pop) * p1 * (1 - p1))
    # and the area they cover matches F(D) = k exp(-qD) (the law's definition), 10 %
    area = np.sum(math.pi * pop[:, 2] ** 2 / 4) / 200.0 ** 2
    assert area == pytest.approx(B.golombek_area_fraction(0.3, k) - B.golombek_area_fraction(5.0, k), rel=0.1)
    assert np.all(np.abs(pop[:, :2]) <= 100.0)


def test_power_law_expectation_and_counts(small):
    b = dataclasses.replace(small.terrain.blocks, law="power", density_per_km2=1500.0, power_exponent=3.0,
                            reference_diameter_m=10.0, diameter_min_m=2.0, diameter_max_m=40.0,
                            placement_extent_m=300.0)
    lam = B.expected_block_count(b, 300.0 ** 2)
    assert lam == pytest.approx(1500.0 * 0.09 * ((0.2) ** -3 - 4.0 ** -3), rel=1e-9)
    pop = B.sample_block_population(b, (5.0, 10.0), np.random.default_rng(4))
    assert _poisson_ok(len(pop), lam)
    n10 = np.count_nonzero(pop[:, 2] >= 10.0)
    lam10 = 1500.0 * 0.09 * (1.0 - 4.0 ** -3)
    assert _poisson_ok(n10, lam10)


def test_blocks_in_terrain_are_coherent_across_levels_and_listed(small):
    scene = with_terrain(small, blocks=dict(rock_area_fraction=0.15, diameter_min_m=0.6, diameter_max_m=6.0,
                                            placement_extent_m=200.0, planted=(_planted(10.0, 5.0, 3.0),)))
    t = build_terrain(scene)
    ba = t.blocks_array
    assert len(ba) > 10
    assert np.any((np.abs(ba[:, 0] - 10.0) < 1e-9) & (np.abs(ba[:, 1] - 5.0) < 1e-9) & (ba[:, 3] == 3.0))
    # every block's top shows on every level that holds and resolves it, at the same height
    for x, y, zb, D, H in ba:
        for L in t.levels:
            if D >= B.RESOLVE_CELLS * L.spacing_m and L.contains(x, y) and \
                    L.contains(x - D / 2, y - D / 2) and L.contains(x + D / 2, y + D / 2):
                top = L.sample(L.height_m, x, y)
                ix = int(round((x - L.origin_m[0]) / L.spacing_m))
                iy = int(round((y - L.origin_m[1]) / L.spacing_m))
                r = math.hypot(L.x_m[ix] - x, L.y_m[iy] - y)
                expect = zb + H * (1 - min(r / (D / 2), 1) ** B.SUPERQUADRIC_P) ** (1 / B.SUPERQUADRIC_P)
                assert L.height_m[iy, ix] >= expect - 1e-3
                assert top >= zb
    site = t.levels[-1]
    assert np.any(site.material == MATERIAL_BLOCK)


def _planted(x, y, d):
    from scenes.schema import PlantedBlock
    return PlantedBlock(position_m=(x, y), diameter_m=d)


def test_planted_block_straddling_a_level_border_is_rejected(small):
    site = small.terrain.levels[-1]
    edge = site.centre_m[0] + site.extent_m / 2
    scene = with_terrain(small, blocks=dict(planted=(_planted(edge, 0.0, 2.0),)))
    with pytest.raises(SceneError, match=r"planted\[0\].*straddle"):
        build_terrain(scene)


# ---------------------------------------------------------------------------
# Nested levels, seams, determinism, queries


def _border_samples(t, i, n=1201, eps=1e-6):
    x0, x1, y0, y1 = t.levels[i].bounds_m
    s = np.linspace(x0, x1, n)
    o = np.full_like(s, 1.0)
    pairs = [((o * x0 + eps, s), (o * x0 - eps, s)), ((o * x1 - eps, s), (o * x1 + eps, s)),
             ((s, o * y0 + eps), (s, o * y0 - eps)), ((s, o * y1 - eps), (s, o * y1 + eps))]
    return pairs


@pytest.mark.parametrize("variant", ["test_small", "rough"])
def test_no_seam_above_5cm_at_any_level_border(small, variant):
    scene = small if variant == "test_small" else with_terrain(
        small, fractal_sigma_m=20.0, hurst=0.5, erosion_iterations=3,
        blocks=dict(rock_area_fraction=0.2, diameter_max_m=8.0, placement_extent_m=300.0))
    t = build_terrain(scene)
    for i in range(1, len(t.levels)):
        for (xa, ya), (xb, yb) in _border_samples(t, i):
            assert np.all(t.level_index(xa, ya) == i) and np.all(t.level_index(xb, yb) == i - 1)
            step = np.abs(t.height_m(xa, ya) - t.height_m(xb, yb))
            assert np.max(step) < 0.05, (t.levels[i].name, float(np.max(step)))
    # the detail really is there inside the fine levels (not a copy of the parent)
    fine, parent = t.levels[-1], t.levels[-2]
    inner = fine.height_m[40:-40, 40:-40]
    par = parent.sample(parent.height_m, *np.meshgrid(fine.x_m[40:-40], fine.y_m[40:-40]))
    assert np.std(inner - par) > 0.01


def test_same_seed_same_digest_other_seed_other_digest(small, small_terrain):
    again = build_terrain(small)
    assert terrain_digest(again) == terrain_digest(small_terrain)
    for a, b in zip(again.levels, small_terrain.levels):
        assert np.array_equal(a.height_m, b.height_m) and np.array_equal(a.albedo, b.albedo)
    other = build_terrain(dataclasses.replace(small, scene=dataclasses.replace(small.scene, seed=8)))
    assert terrain_digest(other) != terrain_digest(small_terrain)
    assert not np.array_equal(other.levels[0].height_m, small_terrain.levels[0].height_m)


def test_height_and_normal_agree_with_arrays(small_terrain):
    t = small_terrain
    rng = np.random.default_rng(0)
    for i, L in enumerate(t.levels):
        # at vertices not covered by a finer level, height_m returns the array value
        iy, ix = rng.integers(0, L.n, 400), rng.integers(0, L.n, 400)
        x, y = L.x_m[ix], L.y_m[iy]
        own = t.level_index(x, y) == i
        np.testing.assert_allclose(t.height_m(x[own], y[own]), L.height_m[iy[own], ix[own]], atol=1e-5)
        # the normal matches the finite-difference slope of the array inside a cell
        iy, ix = rng.integers(1, L.n - 2, 200), rng.integers(1, L.n - 2, 200)
        xc, yc = L.x_m[ix] + 0.5 * L.spacing_m, L.y_m[iy] + 0.5 * L.spacing_m
        own = t.level_index(xc, yc) == i
        h = L.height_m.astype(np.float64)
        gx = 0.5 * (h[iy, ix + 1] - h[iy, ix] + h[iy + 1, ix + 1] - h[iy + 1, ix]) / L.spacing_m
        gy = 0.5 * (h[iy + 1, ix] - h[iy, ix] + h[iy + 1, ix + 1] - h[iy, ix + 1]) / L.spacing_m
        ref = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
        ref /= np.linalg.norm(ref, axis=-1, keepdims=True)
        np.testing.assert_allclose(t.normal(xc[own], yc[own]), ref[own], atol=1e-6)
    x0, x1, y0, y1 = t.bounds_m
    assert np.isnan(t.height_m(np.array([x1 + 1.0]), np.array([0.0]))).all()
    assert np.isnan(t.normal(np.array([x0 - 1.0]), np.array([0.0]))).all()
    assert t.level_index(np.array([x1 + 1.0]), np.array([0.0]))[0] == -1
    assert t.layer_at("material", np.array([x1 + 1.0]), np.array([0.0]))[0] == -1


def test_level_meshes_cover_the_extent_once_with_upward_triangles(small_terrain):
    t = small_terrain
    total = 0.0
    for i in range(len(t.levels)):
        V, F = t.level_mesh(i, hole=True, stride=2 if i == 0 else 1)
        assert V.dtype == np.float32 and F.dtype == np.int32
        a, b, c = V[F[:, 0]].astype(np.float64), V[F[:, 1]].astype(np.float64), V[F[:, 2]].astype(np.float64)
        nz = np.cross(b - a, c - a)[:, 2]
        surface = nz > 1e-12
        skirt = np.abs(nz) <= 1e-12        # vertical skirt strips
        assert np.all(surface | skirt)
        total += 0.5 * nz[surface].sum()
    x0, x1, y0, y1 = t.bounds_m
    assert total == pytest.approx((x1 - x0) * (y1 - y0), rel=1e-9)


def test_layers_materials_albedo_temperature(small, small_terrain):
    t = small_terrain
    M, Tc = small.terrain.materials, small.terrain.temperature
    for L in t.levels:
        gy, gx = np.gradient(L.height_m.astype(np.float64), L.spacing_m)
        s = np.degrees(np.arctan(np.hypot(gx, gy)))
        not_block = L.material != MATERIAL_BLOCK
        assert np.all(L.material[not_block & (s < M.ice_slope_deg - 0.01)] == 0)
        assert np.all(L.material[not_block & (s > M.ice_slope_deg + 0.01)] == 1)
        snow = L.albedo[L.material == 0]
        assert abs(np.mean(snow) / M.snow_albedo - 1) < 0.02 and 0.005 < np.std(snow) / M.snow_albedo < 0.1
    vent = small.plumes[0]
    hw = Tc.stripe_half_width_m
    T_at = t.layer_at("temperature_K", np.array([vent.position_m[0], hw, 500.0]),
                      np.array([vent.position_m[1], 400.0, 0.0]))
    assert T_at[0] == pytest.approx(vent.temperature_K, abs=0.5)
    # half the stripe's excess at its half width (far from the vent), background far off the axis
    assert T_at[1] == pytest.approx(Tc.background_K + 0.5 * (Tc.stripe_K - Tc.background_K), abs=0.5)
    assert T_at[2] == pytest.approx(Tc.background_K, abs=0.1)
    axis = t.layer_at("temperature_K", np.array([0.0]), np.array([400.0]))[0]
    assert axis == pytest.approx(Tc.stripe_K, abs=0.5)
    assert t.plume_sources_m[0, 2] == pytest.approx(t.height_m(*vent.position_m), abs=1e-9)


def test_solar_heating_is_the_radiative_balance_of_a_tilted_plane(small):
    # a plane facing the sun, checked against eps sigma T^4 = eps sigma T_endo^4 + (1 - A) S cos i
    scene = dataclasses.replace(with_terrain(small, base="flat", temperature={"solar_heating": True,
                                                                          "fissure_contrast": 0.0}), plumes=())
    Tc, ill = scene.terrain.temperature, scene.illumination
    az, el = math.radians(ill.sun_azimuth_deg), math.radians(ill.sun_elevation_deg)
    sun = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    x = np.arange(0.0, 50.0, 0.5)
    y = np.arange(0.0, 40.0, 0.5)
    X, Y = np.meshgrid(x, y)
    for tilt_deg, albedo in [(0.0, 0.95), (20.0, 0.95), (35.0, 0.6), (70.0, 0.8)]:
        # downhill away from the sun: the plane's normal leans toward it
        g = -math.tan(math.radians(tilt_deg)) * sun[:2] / np.linalg.norm(sun[:2])
        h = (g[0] * X + g[1] * Y).astype(np.float32)
        A = np.full(h.shape, albedo, np.float32)
        T = layers.temperature_layer(scene, x, y, height_m=h, spacing_m=0.5, albedo=A)
        n = np.array([-g[0], -g[1], 1.0]) / math.sqrt(1.0 + g @ g)
        cos_i = max(float(n @ sun), 0.0)
        eps = scene.sensors.thermal.emissivity
        expect = (Tc.background_K**4 + (1 - albedo) * ill.solar_irradiance_W_per_m2 * cos_i
                  / (eps * layers.STEFAN_BOLTZMANN_W_PER_M2_K4)) ** 0.25
        inner = T[2:-2, 2:-2]
        np.testing.assert_allclose(inner, expect, atol=0.01)    # kelvin
    assert expect > Tc.background_K + 10.0      # a dark 70 deg wall facing the sun is warm
    # the sun below the 70 deg wall's own horizon (cos i = 0.24 - 0.33 < 0): no heating at all
    dark = dataclasses.replace(scene, illumination=dataclasses.replace(ill, sun_elevation_deg=-75.0))
    T = layers.temperature_layer(dark, x, y, height_m=h, spacing_m=0.5, albedo=A)
    np.testing.assert_allclose(T, Tc.background_K, atol=1e-4)
    with pytest.raises(ValueError, match="solar_heating needs"):
        layers.temperature_layer(scene, x, y)


def test_fissure_contrast_textures_the_warm_excess_only(small):
    off = small.terrain.temperature
    scene = with_terrain(small, temperature={"fissure_contrast": 0.25, "solar_heating": False,
                                             "vent_K": 400.0})
    x = np.arange(-200.0, 200.0, 2.0)
    y = np.arange(-3000.0, 3000.0, 2.0)   # 6 km along the stripe: a hundred of the 64 m octave's lattice cells
    smooth = layers.temperature_layer(small, x, y)
    tex = layers.temperature_layer(scene, x, y, spacing_m=2.0, noise_key=7)
    ex0 = smooth.astype(np.float64) - off.background_K
    ex1 = tex.astype(np.float64) - off.background_K
    warm = ex0 > 0.5 * (off.stripe_K - off.background_K)
    ratio = ex1[warm] / ex0[warm]
    assert abs(np.mean(ratio) - 1.0) < 0.05
    assert 0.15 < np.std(ratio) < 0.35                 # the relative std asked for, give or take the noise's
    cold = ex0 < 1e-3
    np.testing.assert_allclose(ex1[cold], ex0[cold], atol=1e-3)
    # a function of position: a finer grid over the same ground has the same values at shared nodes
    part = layers.temperature_layer(scene, x[:150], y[1400:1600], spacing_m=2.0, noise_key=7)
    np.testing.assert_array_equal(part, tex[1400:1600, :150])
    other = layers.temperature_layer(scene, x, y, spacing_m=2.0, noise_key=8)
    assert np.max(np.abs(other - tex)) > 5.0                          # kelvin: the key matters
    with pytest.raises(ValueError, match="fissure_contrast needs spacing_m"):
        layers.temperature_layer(scene, x, y)


def test_default_scene_thermal_texture_is_trackable():
    # the default scene's warm zone carries texture well above the thermal camera's NETD
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        scene = load_scene("scenes/baghdad_sulcus.toml")
    Tc = scene.terrain.temperature
    assert Tc.fissure_contrast > 0 and Tc.solar_heating
    x = np.arange(-100.0, 100.0, 0.25)
    y = np.arange(-100.0, 100.0, 0.25)
    T = layers.temperature_layer(scene, x, y, height_m=np.zeros((len(y), len(x)), np.float32), spacing_m=0.25,
                            albedo=np.full((len(y), len(x)), 0.95, np.float32), noise_key=1)
    assert np.std(T) > 20 * scene.sensors.thermal.netd_K


def test_ground_truth_slope_roughness_hazard_against_brute_force(small):
    L = small.lander
    s = 0.25
    y, x = np.mgrid[0:161, 0:161] * s
    z = (np.tan(np.radians(8.0)) * x + 1.0).astype(np.float32)
    z[100:104, 40:44] += 0.6          # a 1 m rock, taller than the 0.4 m clearance
    z[:, 120:] += (np.tan(np.radians(20.0)) - np.tan(np.radians(8.0))) * (x[:, 120:] - x[0, 120])
    g = ground_truth("t", z, s, L, tile_rows=24)      # several row tiles: their seams must not show
    k = int(round(L.footprint_radius_m / s))
    for (i, j) in [(30, 30), (101, 45), (60, 140), (80, 118), (96, 40), (72, 119)]:
        win = z[i - k:i + k + 1, j - k:j + k + 1].astype(np.float64)
        dy, dx = np.mgrid[-k:k + 1, -k:k + 1] * s
        A = np.column_stack([np.ones(win.size), dx.ravel(), dy.ravel()])
        coef, *_ = np.linalg.lstsq(A, win.ravel(), rcond=None)
        assert g.slope_rad[i, j] == pytest.approx(math.atan(math.hypot(coef[1], coef[2])), abs=1e-4)
        assert g.roughness_m[i, j] == pytest.approx(np.abs(win.ravel() - A @ coef).max(), abs=1e-4)
    assert not g.hazard_mask[30, 30]        # 8 deg, smooth
    assert g.hazard_mask[101, 42]           # the rock
    assert g.hazard_mask[60, 150]           # 20 deg > 12 deg tip-over


def test_ground_truth_on_the_two_finest_levels(small, small_terrain):
    names = [g.level_name for g in small_terrain.ground_truth]
    assert names == [L.name for L in small_terrain.levels[-2:]]
    for g, L in zip(small_terrain.ground_truth, small_terrain.levels[-2:]):
        assert g.slope_rad.shape == L.height_m.shape and g.hazard_mask.dtype == bool
        assert 0.0 < g.hazard_mask.mean() < 1.0


def test_blend_band_is_a_few_coarse_cells():
    assert 2 <= BLEND_CELLS <= 8


def test_detail_spacing_stops_the_fractal_below_it(small):
    # with detail_spacing_m = 2 m the 0.25 m site level adds no octaves of its own: inside
    # its blend band it is exactly the cubic interpolation of the 1 m level
    from sensor_server.terrain import levels as lv
    scene = with_terrain(small, base="flat", erosion_iterations=0, detail_spacing_m=2.0,
                         blocks=dict(placement_extent_m=0.0))
    t = build_terrain(scene)
    geoms = lv._geometries(scene)
    cubic = lv._upsample(t.levels[-2].height_m, geoms[-2], geoms[-1], order=3)
    band = BLEND_CELLS * 4
    np.testing.assert_allclose(t.levels[-1].height_m[band:-band, band:-band], cubic[band:-band, band:-band], atol=1e-5)
    full = build_terrain(with_terrain(scene, detail_spacing_m=0.0)).levels[-1].height_m
    assert np.abs(full - cubic)[band:-band, band:-band].max() > 0.01


def test_hybrid_law_exponential_debris_with_power_law_tail(small):
    b = dataclasses.replace(small.terrain.blocks, law="golombek", power_tail_from_m=5.0, rock_area_fraction=0.05,
                            density_per_km2=300.0, power_exponent=2.5, reference_diameter_m=5.0,
                            diameter_min_m=0.5, diameter_max_m=30.0, placement_extent_m=400.0)
    area = 400.0 ** 2
    k, q = 0.05, 1.79 + 0.152 / 0.05
    small_part = integrate.quad(lambda D: 4 * k * q * math.exp(-q * D) / (math.pi * D * D), 0.5, 5.0)[0] * area
    tail = 300.0 * (1.0 - 6.0 ** -2.5) * area * 1e-6
    assert B.expected_block_count(b, area) == pytest.approx(small_part + tail, rel=1e-4)
    pop = B.sample_block_population(b, (0.0, 0.0), np.random.default_rng(9))
    assert _poisson_ok(np.count_nonzero(pop[:, 2] < 5.0), small_part)
    assert _poisson_ok(np.count_nonzero(pop[:, 2] >= 5.0), tail)
    assert pop[:, 2].max() > 10.0      # the exponential alone would give none above 5 m


def test_meandering_axis_carries_the_whole_section_and_the_stripe(small):
    from sensor_server.terrain.canyon import axis_shift_m, meander_phase
    scene = with_terrain(small, fractal_sigma_m=0.0, erosion_iterations=0,
                         canyon=dict(axis_meander_m=30.0, axis_meander_wavelength_m=600.0,
                                     floor_ridge_count=0, dome_count=0))
    t = build_terrain(scene)
    L = t.levels[0]
    c = scene.terrain.canyon
    shift = axis_shift_m(c, L.y_m, meander_phase(scene.seed))     # axis strikes north: along = y
    assert np.ptp(shift) > 30.0
    floor_z = c.ridge_height_m - c.trough_depth_m
    centre = []
    for r in range(L.n):
        on = L.x_m[np.abs(L.height_m[r] - floor_z) < 0.5]
        centre.append(0.5 * (on.min() + on.max()))
    np.testing.assert_allclose(centre, shift, atol=4.0)           # the floor follows the axis (4 m cells)
    hot = L.x_m[np.argmax(L.temperature_K[200:], axis=1)]         # rows far from the vent at y = -20
    np.testing.assert_allclose(hot, shift[200:], atol=4.0)
    depth = np.max(L.height_m, axis=1) - np.min(L.height_m, axis=1)
    assert np.median(depth) == pytest.approx(c.trough_depth_m, abs=5.0)
