"""Retargeting on constructed maps, hysteresis, degenerate inputs, and the assess() facade end to end."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from _hazard_synth import nadir_camera, render_blocks

from gnc_client.flight.hazard import (GridSpec, HazardMaps, HdaParams, ImageObservation, LanderParams, ReachParams,
                               RetargetParams,
                               assess, select_target)
from gnc_client.flight.hazard.thermal import detect_blocks_thermal, thermal_variance_map

LANDER = LanderParams(footprint_radius_m=2.0, tip_over_slope_rad=np.radians(12.0), clearance_m=0.4)


def _maps(grid: GridSpec, safe: np.ndarray, goodness: float = 2.0) -> HazardMaps:
    shape = grid.shape
    ones = np.ones(shape, dtype=bool)
    nan = np.full(shape, np.nan)
    return HazardMaps(
        cell_m=grid.cell_m, origin_m=grid.origin_m, shape=shape, elevation_m=np.zeros(shape),
        slope_rad=np.zeros(shape), roughness_m=np.zeros(shape), lidar_valid=ones, camera_variance=nan,
        thermal_variance=nan, rock_density=nan, rock_density_camera=nan, rock_density_thermal=nan,
        camera_valid=~ones, thermal_valid=~ones, safety_lidar=np.where(safe, 0.95, 0.1), safety_camera=nan,
        safety_thermal=nan, safety=np.where(safe, 0.95, 0.1), safety_valid=ones, reach_distance=np.zeros(shape),
        reach_class=np.full(shape, 2, dtype=np.int8), science=np.zeros(shape), science_excluded=~ones,
        goodness=np.where(safe, goodness, 8.0))


def _disks(grid, disks):
    xs, ys = grid.cell_centres_m()
    X, Y = np.meshgrid(xs, ys)
    safe = np.zeros(grid.shape, dtype=bool)
    for cx, cy, r in disks:
        safe |= np.hypot(X - cx, Y - cy) <= r
    return safe


GRID = GridSpec.centred((0.0, 0.0), 0.5, (96, 96))


def test_picks_centre_of_largest_safe_disk():
    safe = _disks(GRID, [(-15.0, 10.0, 4.0), (12.0, -8.0, 7.0), (-10.0, -14.0, 5.5)])
    dec = select_target(_maps(GRID, safe), current_target_m=[20.0, 20.0, 0.0])  # current: unsafe
    assert dec.changed and dec.safe_site_known and "unsafe" in dec.reason
    assert np.hypot(dec.target_m[0] - 12.0, dec.target_m[1] + 8.0) <= GRID.cell_m
    assert dec.clearance_m == pytest.approx(7.0, abs=2 * GRID.cell_m)  # EDT to cell centres, minus half a cell


def test_divert_limit_keeps_the_choice_near_the_nominal_target():
    # the largest disk is 14 m from the nominal target (0, 0); a smaller one is 8 m from it
    safe = _disks(GRID, [(14.0, 0.0, 7.0), (-8.0, 0.0, 4.0)])
    m = _maps(GRID, safe)
    free = select_target(m, [0.0, 15.0, 0.0])
    assert np.hypot(free.target_m[0] - 14.0, free.target_m[1]) <= GRID.cell_m
    limited = RetargetParams(nominal_target_xy_m=(0.0, 0.0), max_divert_m=12.0)
    dec = select_target(m, [0.0, 15.0, 0.0], limited)
    assert dec.changed and np.hypot(*dec.target_m[:2]) <= 12.0
    assert np.hypot(dec.target_m[0] + 8.0, dec.target_m[1]) <= GRID.cell_m
    # a safe current target beyond the limit is left, and the reason says why
    wide = _maps(GRID, np.ones(GRID.shape, dtype=bool))
    dec = select_target(wide, [20.0, 0.0, 0.0], limited)
    assert dec.changed and "more than 12 m from the nominal target" in dec.reason
    assert np.hypot(*dec.target_m[:2]) <= 12.0
    # nothing within the limit: no safe site known, and the count of cells inside it is reported
    far = select_target(_maps(GRID, _disks(GRID, [(18.0, 0.0, 5.0)])), [18.0, 0.0, 0.0], limited)
    assert not far.safe_site_known and "within the divert limit" in far.reason
    with pytest.raises(ValueError, match="max_divert_m"):
        RetargetParams(max_divert_m=-1.0)
    with pytest.raises(ValueError, match="nominal_target_xy_m"):
        RetargetParams(nominal_target_xy_m=(0.0, float("nan")))


def test_hysteresis_keeps_a_safe_target_and_leaves_an_unsafe_one():
    safe = _disks(GRID, [(-12.0, 0.0, 6.0), (12.0, 0.0, 6.5)])
    m = _maps(GRID, safe)
    dec = select_target(m, [-12.0, 0.0, 0.0])
    assert not dec.changed and "still safe" in dec.reason   # 8 % better is inside the 25 % margin
    rng = np.random.default_rng(0)
    target = dec.target_m
    for _ in range(20):  # noisy HDA cycles: the choice must not flip
        g = np.where(safe, 2.0 + rng.uniform(-0.3, 0.3, safe.shape), 8.0)
        dec = select_target(replace(m, goodness=g), target)
        assert not dec.changed
        target = dec.target_m
    # The same target becomes unsafe (a block appears): retarget, with the reason.
    safe2 = safe & ~_disks(GRID, [(-12.0, 0.0, 1.0)])
    dec = select_target(_maps(GRID, safe2), target)
    assert dec.changed and "unsafe" in dec.reason
    assert np.hypot(dec.target_m[0] - 12.0, dec.target_m[1]) <= GRID.cell_m
    # A much better site (2x the room) replaces a safe but cramped target.
    safe3 = _disks(GRID, [(-12.0, 0.0, 3.0), (12.0, 0.0, 7.0)])
    dec = select_target(_maps(GRID, safe3), [-12.0, 0.0, 0.0])
    assert dec.changed and dec.reason.startswith("better site")


def _flat_cloud(grid, rng, slope_deg=0.0, n_per_cell=2):
    x0, x1, y0, y1 = grid.extent_m
    n = grid.shape[0] * grid.shape[1] * n_per_cell
    xy = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
    z = np.tan(np.radians(slope_deg)) * xy[:, 0] + rng.normal(0.0, 0.02, n)
    return np.column_stack([xy, z])


@pytest.mark.parametrize("case", ["empty", "all_nan", "too_steep", "no_sensors_but_camera"])
def test_degenerate_inputs_give_no_safe_site_known(case):
    rng = np.random.default_rng(1)
    grid = GridSpec.centred((0.0, 0.0), 0.5, (64, 64))
    kw = {}
    if case == "empty":
        kw["point_clouds_scene_m"] = [np.zeros((0, 3))]
    elif case == "all_nan":
        kw["point_clouds_scene_m"] = np.full((500, 3), np.nan)
        kw["camera"] = ImageObservation(np.full((64, 64), np.nan), 100.0, 100.0, 31.5, 31.5,
                                        nadir_camera(64, 0.5, 100.0).T_scene_sensor)
        kw["sun_dir_scene"] = np.array([0.5, 0.0, 0.5])
    elif case == "too_steep":
        kw["point_clouds_scene_m"] = _flat_cloud(grid, rng, slope_deg=30.0)
    else:
        obs, sun = render_blocks([], 0.0, 30.0, n_px=64, gsd_m=0.5)
        kw.update(camera=obs, sun_dir_scene=sun)  # no lidar: slope unknown
    maps, dec = assess(grid=grid, lander=LANDER, position_m=[0.0, 0.0, 200.0], velocity_m_per_s=[0.0, 0.0, -3.0],
                       current_target_m=[1.0, 2.0, 0.0], **kw)
    assert not dec.safe_site_known and not dec.changed
    assert dec.reason.startswith("no safe site known")
    np.testing.assert_allclose(dec.target_m[:2], [1.0, 2.0])
    assert maps.shape == (64, 64) and maps.frame == "scene"
    assert np.all(maps.goodness[~maps.safety_valid] == 8.0)


def test_assess_end_to_end_avoids_steep_ground_and_blocks():
    """Lidar sees a 20 deg ramp on the west half; the camera sees blocks near the current target."""
    rng = np.random.default_rng(2)
    grid = GridSpec.centred((0.0, 0.0), 0.5, (96, 96))
    cloud = _flat_cloud(grid, rng)
    west = cloud[:, 0] < -4.0
    cloud[west, 2] += np.tan(np.radians(20.0)) * (-4.0 - cloud[west, 0])
    blocks = [(6.0, 6.0, 1.2), (9.0, 4.0, 1.0), (5.0, 10.0, 1.1), (10.0, 9.0, 1.3)]
    cam, sun = render_blocks(blocks, 200.0, 25.0, n_px=480, gsd_m=0.1, altitude_m=150.0)
    maps, dec = assess(grid=grid, lander=LANDER, position_m=[5.0, 0.0, 150.0], velocity_m_per_s=[0.0, 0.0, -4.0],
                       current_target_m=[7.5, 7.0, 0.0], point_clouds_scene_m=cloud, camera=cam,
                       sun_dir_scene=sun, plume_sources_m=[[40.0, -40.0]], exclusion_radius_m=10.0,
                       params=HdaParams(reach=ReachParams(a_max_along_m_per_s2=0.5, a_max_cross_m_per_s2=0.5)))
    assert len([b for b in maps.blocks if b.sensor == "camera"]) == len(blocks)
    xs, ys = grid.cell_centres_m()
    X, Y = np.meshgrid(xs, ys)
    ramp = (X < -8.0) & maps.lidar_valid
    flat = (X > 0.0) & (np.hypot(X - 7.5, Y - 7.0) > 9.0) & maps.lidar_valid
    assert np.degrees(np.median(maps.slope_rad[ramp])) == pytest.approx(20.0, abs=0.5)
    assert np.nanmax(maps.safety_lidar[ramp]) < 0.2 and np.nanmedian(maps.safety_lidar[flat]) > 0.85
    near_block = np.hypot(X - 6.0, Y - 6.0) < 0.5
    no_block = np.min([np.hypot(X - bx, Y - by) - r for bx, by, r in blocks], axis=0) > 2.5
    assert maps.rock_density[near_block].min() > 0.1
    assert np.nanmax(maps.rock_density[no_block & maps.camera_valid]) == 0.0
    assert np.nanmax(maps.safety_camera) > 0.9 and np.nanmin(maps.safety_camera) < 0.3
    # The current target sits in the block field: HDA must move off it, onto flat, block-free ground.
    assert dec.changed and "unsafe" in dec.reason, dec.reason
    tx, ty = dec.target_m[:2]
    assert tx > -4.0 + LANDER.footprint_radius_m
    assert min(np.hypot(tx - bx, ty - by) - r for bx, by, r in blocks) > LANDER.footprint_radius_m
    assert dec.clearance_m > 0 and 0.0 <= dec.goodness <= 5.0


def test_thermal_blocks_and_roughness():
    """Warm blocks (80 K) on a 75 K plain with 50 mK noise: found, sized within 30 %."""
    cam = nadir_camera(256, 0.1, 100.0)
    u = np.arange(256)
    x = (u - cam.cx) * 0.1
    y = -(u - cam.cy) * 0.1
    X, Y = np.meshgrid(x, y)
    img = 75.0 + np.random.default_rng(3).normal(0.0, 0.05, X.shape)
    planted = [(-6.0, 5.0, 1.0), (5.0, -4.0, 1.5), (4.0, 7.0, 0.8)]
    for bx, by, r in planted:
        img[np.hypot(X - bx, Y - by) <= r] = 80.0
    obs = ImageObservation(img, cam.fx, cam.fy, cam.cx, cam.cy, cam.T_scene_sensor)
    found = detect_blocks_thermal(obs)
    assert len(found) == len(planted)
    for bx, by, r in planted:
        k = int(np.argmin([np.hypot(b.centre_m[0] - bx, b.centre_m[1] - by) for b in found]))
        assert np.hypot(found[k].centre_m[0] - bx, found[k].centre_m[1] - by) < 0.2
        assert found[k].diameter_m == pytest.approx(2 * r, rel=0.3) and found[k].sensor == "thermal_warm"
    grid = GridSpec.centred((0.0, 0.0), 0.5, (48, 48))
    var, valid = thermal_variance_map(obs, grid, footprint_radius_m=1.0)
    xs, ys = grid.cell_centres_m()
    GX, GY = np.meshgrid(xs, ys)
    edge = np.abs(np.hypot(GX - 5.0, GY + 4.0) - 1.5) < 0.3
    calm = np.min([np.hypot(GX - bx, GY - by) - r for bx, by, r in planted], axis=0) > 2.0
    assert valid.all() and var[edge].min() > 1.0 and var[calm & valid].max() < 0.01


def test_assess_with_robust_fit_and_bad_inputs():
    """The LMedS path through assess() ignores lidar spikes that fool the fast fit; bad inputs are named."""
    rng = np.random.default_rng(4)
    grid = GridSpec.centred((0.0, 0.0), 0.5, (48, 48))
    cloud = _flat_cloud(grid, rng, slope_deg=3.0, n_per_cell=1)
    spikes = rng.random(len(cloud)) < 0.2
    cloud[spikes, 2] += rng.choice([-1.0, 1.0], spikes.sum()) * rng.uniform(0.5, 2.0, spikes.sum())
    common = dict(grid=grid, lander=LANDER, position_m=[0.0, 0.0, 100.0], velocity_m_per_s=[0.0, 0.0, -2.0],
                  current_target_m=[0.0, 0.0, 0.0], point_clouds_scene_m=[cloud])
    robust, _ = assess(**common, params=HdaParams(plane_fit="lmeds"), rng=np.random.default_rng(5))
    fast, _ = assess(**common)
    inner = (slice(8, -8), slice(8, -8))
    err_r = np.abs(np.degrees(robust.slope_rad[inner]) - 3.0)
    err_f = np.abs(np.degrees(fast.slope_rad[inner]) - 3.0)
    assert robust.lidar_valid[inner].mean() > 0.9
    assert np.nanmedian(err_r) < 0.3 < np.nanmedian(err_f)
    with pytest.raises(ValueError, match="needs rng"):
        assess(**common, params=HdaParams(plane_fit="lmeds"))
    with pytest.raises(ValueError, match=r"point_clouds_scene_m\[0\] must have shape \(N, 3\)"):
        assess(**{**common, "point_clouds_scene_m": [np.zeros((10, 2))]})
    with pytest.raises(ValueError, match="current_target_m"):
        assess(**{**common, "current_target_m": [np.nan, 0.0]})
    with pytest.raises(ValueError, match="plane_fit"):
        HdaParams(plane_fit="ransac")
    with pytest.raises(ValueError, match="tip_over_slope_rad"):
        LanderParams(footprint_radius_m=2.0, tip_over_slope_rad=2.0, clearance_m=0.4)


def test_current_target_reachability_comes_from_guidance():
    """A safe target outside the (conservative) ellipse is kept: guidance has a plan to it."""
    safe = _disks(GRID, [(-12.0, 0.0, 6.0), (12.0, 0.0, 6.0)])
    m = _maps(GRID, safe)
    xs, _ = GRID.cell_centres_m()
    cls = np.where(xs[None, :] > 0.0, 2, 0).astype(np.int8) * np.ones((GRID.shape[0], 1), dtype=np.int8)
    m = replace(m, reach_class=cls, reach_distance=np.where(cls == 2, 0.3, 1.5),
                goodness=np.where(safe & (cls == 2), 2.0, 8.0), safety=np.where(safe, 0.95, 0.1))
    dec = select_target(m, [-12.0, 0.0, 0.0])
    assert not dec.changed and "still safe" in dec.reason, dec.reason
    strict = select_target(m, [-12.0, 0.0, 0.0], RetargetParams(current_reach_from_guidance=False))
    assert strict.changed and "reach class U" in strict.reason
    assert np.hypot(strict.target_m[0] - 12.0, strict.target_m[1]) <= GRID.cell_m


def test_hazard_margin_grows_every_flag_by_its_radius():
    from gnc_client.flight.hazard.maps import hazard_margin_safety
    s = np.full((21, 21), 0.95)
    s[10, 10] = 0.1                     # one flagged cell
    valid = np.ones_like(s, dtype=bool)
    valid[0, :] = False                 # an unseen row: stays NaN and does not spread
    out = hazard_margin_safety(s, valid, 2.0)
    i, j = np.mgrid[:21, :21]
    inside = (i - 10) ** 2 + (j - 10) ** 2 <= 4
    assert np.all(out[inside] == pytest.approx(0.1)) and np.all(out[~inside & valid] == pytest.approx(0.95))
    assert np.all(np.isnan(out[0]))
    np.testing.assert_array_equal(hazard_margin_safety(s, valid, 0.0)[valid], s[valid])
    # monotone: a margin never raises a cell's safety
    rnd = np.random.default_rng(0).uniform(size=(30, 30))
    assert np.all(hazard_margin_safety(rnd, np.ones_like(rnd, bool), 3.0) <= rnd + 1e-7)


def test_assess_keeps_the_margin_around_a_block():
    """A 0.8 m block on flat ground: with the default 1 m margin, the flagged area is the footprint-
    sized hazard grown by 1 m, and the chosen site keeps clear of it."""
    rng = np.random.default_rng(4)
    grid = GridSpec.centred((0.0, 0.0), 0.5, (96, 96))
    cloud = _flat_cloud(grid, rng)
    on_block = np.hypot(cloud[:, 0] - 3.0, cloud[:, 1] - 2.0) < 1.0
    cloud[on_block, 2] += 0.8
    kw = dict(grid=grid, lander=LANDER, position_m=[0.0, 0.0, 100.0], velocity_m_per_s=[0.0, 0.0, -3.0],
              current_target_m=[3.0, 2.0, 0.0], point_clouds_scene_m=cloud,
              plume_sources_m=[[40.0, -40.0]], exclusion_radius_m=10.0)
    reach = ReachParams(a_max_along_m_per_s2=0.5, a_max_cross_m_per_s2=0.5)
    plain, _ = assess(**kw, params=HdaParams(reach=reach, hazard_margin_m=0.0))
    kept, dec = assess(**kw, params=HdaParams(reach=reach))
    flagged = lambda m: m.safety_valid & (np.nan_to_num(m.safety, nan=1.0) < 0.55)
    assert flagged(plain).sum() > 0 and flagged(kept).sum() > flagged(plain).sum()
    assert np.all(flagged(kept)[flagged(plain)])
    # every flag of the margined map lies within 1 m (plus half a cell) of a flag of the plain one
    from scipy.ndimage import distance_transform_edt
    d = distance_transform_edt(~flagged(plain)) * grid.cell_m
    assert d[flagged(kept)].max() <= 1.0 + 0.5 * grid.cell_m
    assert dec.changed and "unsafe" in dec.reason


def test_slope_at_the_tip_over_limit_is_never_safe_and_two_thirds_of_it_on_smooth_ground_is():
    from gnc_client.flight.hazard import default_rules, evaluate
    rb = default_rules().rulebases["lidar"]
    assert evaluate(rb, 1.0, 0.0) < 0.2 and evaluate(rb, 0.97, 0.1) < 0.55
    assert evaluate(rb, 0.67, 0.1) > 0.55       # 8 deg under a 12 deg tip-over: safe
    # the Lidar's slope is accurate to a fraction of a degree (RULES.md), so 11 of 12 deg is still safe
    assert evaluate(rb, 0.92, 0.1) > 0.55
    with pytest.raises(ValueError, match="hazard_margin_m"):
        HdaParams(hazard_margin_m=-1.0)


def test_nominal_preference_lands_nearest_the_science_target_with_room_enough():
    """Two safe areas: a small one (4 m radius) 6 m from the nominal target, a large one (15 m)
    30 m away. "room" goes for the large one; "nominal" for the nearest point of the small one
    that still has the lander's room (min_clearance_m); with the nominal target itself safe it
    stays there, and it leaves a target that became unsafe for the nearest candidate."""
    grid = GridSpec.centred((0.0, 0.0), 0.5, (160, 160))
    safe = _disks(grid, [(6.0, 0.0, 4.0), (-30.0, 0.0, 15.0)])
    maps = _maps(grid, safe)
    base = RetargetParams(min_clearance_m=2.0, nominal_target_xy_m=(0.0, 0.0), max_divert_m=40.0)
    room = select_target(maps, (6.0, 20.0, 0.0), base)          # an unsafe current target
    assert room.target_m[0] < -15.0 and room.clearance_m >= 10.0     # in the large area, capped room
    near = select_target(maps, (6.0, 20.0, 0.0), replace(base, preference="nominal"))
    assert near.changed and near.safe_site_known
    # the small disk's nearest point with 2 m of room: its centre's distance 6 m, less 4 - 2 = 2 m
    assert np.hypot(*near.target_m[:2]) == pytest.approx(4.0, abs=0.6)
    assert near.clearance_m >= 2.0
    # the nominal target safe: kept
    safe_here = _disks(grid, [(0.0, 0.0, 5.0), (-30.0, 0.0, 15.0)])
    kept = select_target(_maps(grid, safe_here), (0.0, 0.0, 0.0), replace(base, preference="nominal"))
    assert not kept.changed and "still safe" in kept.reason
    # a safe target 2 m out gives way to one nearer the nominal target by more than closer_by_m
    moved = select_target(_maps(grid, safe_here), (2.0, 0.0, 0.0), replace(base, preference="nominal",
                                                                           closer_by_m=1.0))
    assert moved.changed and np.hypot(*moved.target_m[:2]) < 1.0
    stay = select_target(_maps(grid, safe_here), (2.0, 0.0, 0.0), replace(base, preference="nominal",
                                                                          closer_by_m=5.0))
    assert not stay.changed


def test_retarget_preference_is_checked():
    with pytest.raises(ValueError, match="preference"):
        RetargetParams(preference="closest")
    with pytest.raises(ValueError, match="nominal_target_xy_m"):
        RetargetParams(preference="nominal")
    with pytest.raises(ValueError, match="closer_by_m"):
        RetargetParams(preference="nominal", nominal_target_xy_m=(0.0, 0.0), closer_by_m=-1.0)
