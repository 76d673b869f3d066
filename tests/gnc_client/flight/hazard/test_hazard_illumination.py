"""Terrain horizon towards the sun (cast shadows of distant terrain) and its use by the camera HDA."""
from __future__ import annotations

import math

import numpy as np
import pytest
from _hazard_synth import render_blocks

from gnc_client.flight.hazard import HdaParams, LanderParams, assess, sun_visibility, terrain_horizon_rad
from gnc_client.flight.hazard.maps import GridSpec

DEM_GRID = GridSpec((-1000.0, -500.0), 4.0, (250, 500))   # x -1000..1000, y -500..500


def _wall_dem(height_m: float, x_wall_m: float = 200.0) -> np.ndarray:
    xs, ys = DEM_GRID.cell_centres_m()
    X, _ = np.meshgrid(xs, ys)
    return np.where(X >= x_wall_m, height_m, 0.0)


@pytest.mark.parametrize("sun_el_deg,height_m", [(12.0, 50.0), (25.0, 80.0)])
def test_wall_shadow_has_the_analytic_length(sun_el_deg, height_m):
    """A wall of height H lit from behind at elevation e shades the plain for H / tan(e) in front of it."""
    e = math.radians(sun_el_deg)
    sun = np.array([math.cos(e), 0.0, math.sin(e)])
    grid = GridSpec((-400.0, -20.0), 0.5, (80, 1190))          # x -400 .. 195, in front of the wall
    vis = sun_visibility(grid, _wall_dem(height_m), DEM_GRID, sun)
    xs, _ = grid.cell_centres_m()
    shade = ~vis.sunlit[40]
    # The DEM's step rises between cell centres 198 and 202 m: its top edge is at 202 m.
    expected_start_m = 202.0 - height_m / math.tan(e)
    assert shade[xs > expected_start_m + 4.0].all() and not shade[xs < expected_start_m - 4.0].any()
    first = xs[shade].min()
    assert first == pytest.approx(expected_start_m, abs=4.0)   # one DEM cell
    # Well inside the shadow the horizon is the wall's angular height.
    k = int(np.argmin(np.abs(xs - 100.0)))
    assert math.degrees(vis.horizon_rad[40, k]) == pytest.approx(math.degrees(math.atan(height_m / 102.0)), abs=1.5)
    assert vis.shadowed[40, k] and "sunlit" in vis.summary()


def test_open_plain_is_sunlit_and_a_set_sun_lights_nothing():
    flat = np.zeros(DEM_GRID.shape)
    grid = GridSpec.centred((0.0, 0.0), 1.0, (32, 32))
    lit = sun_visibility(grid, flat, DEM_GRID, [0.0, 1.0, 0.05])      # 3 deg sun over a plain
    assert lit.sunlit.all() and not lit.shadowed.any()
    dark = sun_visibility(grid, flat, DEM_GRID, [0.0, 1.0, -0.1])
    assert not dark.sunlit.any() and dark.shadowed.all()


def test_dem_error_widens_the_uncertain_band_and_off_dem_is_unknown():
    e = math.radians(12.0)
    sun = np.array([math.cos(e), 0.0, math.sin(e)])
    grid = GridSpec((-300.0, -10.0), 1.0, (20, 480))
    sharp = sun_visibility(grid, _wall_dem(50.0), DEM_GRID, sun)
    fuzzy = sun_visibility(grid, _wall_dem(50.0), DEM_GRID, sun, dem_sigma_m=5.0)
    unsure = ~fuzzy.sunlit & ~fuzzy.shadowed
    assert unsure.sum() > (~sharp.sunlit & ~sharp.shadowed).sum()
    assert not (fuzzy.sunlit & ~sharp.sunlit).any()          # DEM error never adds sunlit cells
    off = sun_visibility(GridSpec((5000.0, 0.0), 1.0, (4, 4)), _wall_dem(50.0), DEM_GRID, sun)
    assert np.isnan(off.horizon_rad).all() and not off.sunlit.any() and not off.shadowed.any()
    hor, dist = terrain_horizon_rad(np.array([[0.0, 0.0]]), _wall_dem(50.0), DEM_GRID, [1.0, 0.0],
                                    min_distance_m=8.0)
    assert math.degrees(hor[0]) == pytest.approx(math.degrees(math.atan(50.0 / 202.0)), abs=1.0)
    assert dist[0] == pytest.approx(202.0, abs=4.0)
    with pytest.raises(ValueError, match="min_distance_m"):
        terrain_horizon_rad(np.zeros((1, 2)), _wall_dem(1.0), DEM_GRID, [1.0, 0.0], min_distance_m=0.0)
    with pytest.raises(ValueError, match="azimuth_unit_xy"):
        terrain_horizon_rad(np.zeros((1, 2)), _wall_dem(1.0), DEM_GRID, [0.0, 0.0], min_distance_m=4.0)


def test_camera_finds_blocks_only_on_sunlit_cells():
    """In terrain shadow a dark patch is the terrain's: the camera's block density is unknown there
    (not "empty"), and its variance roughness is kept."""
    blocks = [(6.0, 6.0, 1.2), (-6.0, -5.0, 1.0)]
    cam, sun = render_blocks(blocks, 200.0, 25.0, n_px=480, gsd_m=0.1, altitude_m=150.0)
    grid = GridSpec.centred((0.0, 0.0), 0.5, (96, 96))
    lander = LanderParams(footprint_radius_m=2.0, tip_over_slope_rad=math.radians(12.0), clearance_m=0.4)
    common = dict(grid=grid, lander=lander, position_m=[0.0, 0.0, 150.0], velocity_m_per_s=[0.0, 0.0, -3.0],
                  current_target_m=[0.0, 0.0, 0.0], camera=cam, sun_dir_scene=sun, params=HdaParams())
    free, _ = assess(**common)
    xs, ys = grid.cell_centres_m()
    X, _ = np.meshgrid(xs, ys)
    east_lit = X > 0.0
    half, _ = assess(**common, camera_sunlit=east_lit)
    np.testing.assert_array_equal(half.camera_valid, free.camera_valid)
    np.testing.assert_array_equal(half.camera_variance, free.camera_variance)
    assert np.isnan(half.rock_density_camera[~east_lit]).all()
    np.testing.assert_array_equal(half.rock_density_camera[east_lit & half.camera_valid],
                                  free.rock_density_camera[east_lit & free.camera_valid])
    assert [b.centre_m[0] > 0 for b in half.blocks if b.sensor == "camera"] == [True]
    assert len([b for b in free.blocks if b.sensor == "camera"]) == 2
    assert half.info["camera_cells_sunlit"] < half.info["camera_cells_seen"]
    with pytest.raises(ValueError, match="camera_sunlit shape"):
        assess(**common, camera_sunlit=np.ones((3, 3), dtype=bool))
