"""Camera features: intensity variance (eq. 25), pixel/ground projection, shadow-based blocks."""
from __future__ import annotations

import numpy as np
import pytest
from _hazard_synth import nadir_camera, render_blocks

from gnc_client.flight.hazard.camera import (ImageObservation, camera_variance_map, detect_blocks_shadow, image_to_grid,
                                      intensity_variance, project_pixels_to_ground, project_points_to_pixels)
from gnc_client.flight.hazard.maps import GridSpec


def test_variance_of_checkerboard_is_exact():
    """A window of one full period of a 0/1 checkerboard holds half zeros, half ones: variance 1/4."""
    s = 4
    i, j = np.mgrid[0:64, 0:64]
    board = (((i // s) + (j // s)) % 2).astype(float) * 3.0  # contrast 3
    var = intensity_variance(board, 2 * s)
    inner = var[8:-8, 8:-8]
    np.testing.assert_allclose(inner, 0.25 * 9.0, atol=1e-9)
    assert intensity_variance(np.full((32, 32), 7.0), 5).max() < 1e-12


def test_variance_of_ramp_matches_discrete_uniform():
    """A ramp of gradient g over a W-wide window: variance g^2 (W^2 - 1) / 12."""
    g, W = 0.7, 9
    ramp = g * np.tile(np.arange(80.0), (40, 1))
    var = intensity_variance(ramp, W)
    np.testing.assert_allclose(var[10:-10, 10:-10], g * g * (W * W - 1) / 12.0, rtol=1e-9)


def _oblique_camera():
    """Camera at 120 m, tilted 25 deg from nadir about the scene x axis."""
    t = np.radians(25.0)
    R_nadir = np.diag([1.0, -1.0, -1.0])
    Rx = np.array([[1, 0, 0], [0, np.cos(t), -np.sin(t)], [0, np.sin(t), np.cos(t)]])
    T = np.eye(4)
    T[:3, :3] = Rx @ R_nadir
    T[:3, 3] = [3.0, -4.0, 120.0]
    return ImageObservation(np.zeros((200, 240)), fx=300.0, fy=310.0, cx=119.5, cy=99.5, T_scene_sensor=T)


def test_projection_round_trip_plane_and_elevation_map():
    cam = _oblique_camera()
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 239, 300), rng.uniform(0, 199, 300)
    p, hit = project_pixels_to_ground(u, v, cam, ground_z_m=-2.0)
    assert hit.all() and np.allclose(p[:, 2], -2.0)
    u2, v2, front = project_points_to_pixels(p, cam)
    assert front.all() and np.allclose(u2, u, atol=1e-9) and np.allclose(v2, v, atol=1e-9)
    # A tilted-plane elevation map: the ray march must land on the analytic plane.
    grid = GridSpec.centred((0.0, 30.0), 0.5, (400, 400))
    xs, ys = grid.cell_centres_m()
    X, Y = np.meshgrid(xs, ys)
    elev = 0.1 * X - 0.05 * Y + 1.0
    p, hit = project_pixels_to_ground(u, v, cam, elevation_m=elev, grid=grid)
    assert hit.mean() > 0.95
    np.testing.assert_allclose(p[hit, 2], 0.1 * p[hit, 0] - 0.05 * p[hit, 1] + 1.0, atol=0.01)
    u3, v3, _ = project_points_to_pixels(p[hit], cam)
    assert np.allclose(u3, u[hit], atol=1e-6) and np.allclose(v3, v[hit], atol=1e-6)


def test_opengl_convention_is_the_same_camera_turned():
    cam = nadir_camera(64, 0.5, 50.0)
    T_gl = cam.T_scene_sensor.copy()
    T_gl[:3, :3] = cam.T_scene_sensor[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    gl = ImageObservation(cam.image, cam.fx, cam.fy, cam.cx, cam.cy, T_gl, convention="opengl")
    a, _ = project_pixels_to_ground(np.array([3.0, 50.0]), np.array([7.0, 60.0]), cam)
    b, _ = project_pixels_to_ground(np.array([3.0, 50.0]), np.array([7.0, 60.0]), gl)
    assert np.allclose(a, b)


def test_image_features_land_on_the_right_cells():
    """A bright square in a nadir image ends up on the cells under it."""
    cam = nadir_camera(128, 0.25, 80.0)
    img = np.zeros((128, 128))
    img[20:40, 90:110] = 1.0  # columns 90..109 -> x > 0; rows 20..39 -> y > 0
    obs = ImageObservation(img, cam.fx, cam.fy, cam.cx, cam.cy, cam.T_scene_sensor)
    grid = GridSpec.centred((0.0, 0.0), 0.5, (64, 64))
    m, valid = image_to_grid(img, obs, grid)
    assert valid.all()
    xs, ys = grid.cell_centres_m()
    x_lo, x_hi = (90 - cam.cx) * 0.25, (109 - cam.cx) * 0.25
    y_lo, y_hi = -(39 - cam.cy) * 0.25, -(20 - cam.cy) * 0.25
    inside = ((xs[None, :] > x_lo + 0.3) & (xs[None, :] < x_hi - 0.3)
              & (ys[:, None] > y_lo + 0.3) & (ys[:, None] < y_hi - 0.3))
    outside = ((xs[None, :] < x_lo - 0.3) | (xs[None, :] > x_hi + 0.3)
               | (ys[:, None] < y_lo - 0.3) | (ys[:, None] > y_hi + 0.3))
    assert np.all(m[inside] == 1.0) and np.all(m[outside] == 0.0)
    # Camera roughness is high along the square's edges, zero on flat areas.
    var, _ = camera_variance_map(ImageObservation(img + 1.0, cam.fx, cam.fy, cam.cx, cam.cy, cam.T_scene_sensor),
                                 grid, footprint_radius_m=1.0)
    assert var[outside].min() == 0.0 and var.max() > 0.05


BLOCKS = [(-7.0, -6.0, 1.0), (5.0, -5.0, 1.5), (-5.0, 6.0, 2.0), (6.0, 6.0, 0.6)]


@pytest.mark.parametrize("sun_el_deg,sun_az_deg", [(15.0, 30.0), (30.0, 200.0), (45.0, 120.0)])
def test_shadow_detector_finds_planted_blocks(sun_el_deg, sun_az_deg):
    """Hemispheres on a plane, shaded and shadow-marched: all found, sizes within 30 %."""
    obs, sun = render_blocks(BLOCKS, sun_az_deg, sun_el_deg, dark_patches=[(0.0, 0.0, 1.0)],
                             noise=0.005, rng=np.random.default_rng(1))
    found = detect_blocks_shadow(obs, sun)
    assert len(found) == len(BLOCKS), [b.centre_m for b in found]
    for bx, by, r in BLOCKS:
        d = [np.hypot(b.centre_m[0] - bx, b.centre_m[1] - by) for b in found]
        k = int(np.argmin(d))
        assert d[k] < max(0.5 * r, 0.3), f"block at ({bx}, {by}) placed {d[k]:.2f} m off"
        assert found[k].diameter_m == pytest.approx(2 * r, rel=0.3)
        assert found[k].diameter_from_shadow_m == pytest.approx(2 * r, rel=0.3)
        assert found[k].diameter_from_width_m == pytest.approx(2 * r, rel=0.3)


def test_dark_patch_without_lit_face_is_not_a_block_and_no_sun_gives_nothing():
    obs, sun = render_blocks([], 30.0, 25.0, dark_patches=[(2.0, 1.0, 1.5)])
    assert detect_blocks_shadow(obs, sun) == ()
    obs, _ = render_blocks(BLOCKS, 30.0, 25.0)
    assert detect_blocks_shadow(obs, np.array([1.0, 0.0, -0.1])) == ()   # sun below the horizon
    with pytest.raises(ValueError, match="sun_dir_scene"):
        detect_blocks_shadow(obs, np.zeros(3))


def test_bad_observation_is_rejected():
    with pytest.raises(ValueError, match=r"ImageObservation\.fx"):
        ImageObservation(np.zeros((4, 4)), 0.0, 1.0, 1.0, 1.0, np.eye(4))
    with pytest.raises(ValueError, match=r"T_scene_sensor"):
        ImageObservation(np.zeros((4, 4)), 1.0, 1.0, 1.0, 1.0, np.eye(3))
    with pytest.raises(ValueError, match="2-D"):
        ImageObservation(np.zeros((4, 4, 3)), 1.0, 1.0, 1.0, 1.0, np.eye(4))


def test_camera_roughness_scale_follows_the_frame_so_dimmer_shading_flags_the_same_cells():
    """The default camera scale is a multiple of the frame's median variance (constant false-alarm
    rate): a rough patch on a mildly textured plain is flagged, and the same cells whether the
    shading contrast is full (sunlight) or a tenth of it (fill light, lamp). An absolute scale
    flags it in one case only."""
    from gnc_client.flight.hazard import HdaParams, LanderParams, assess

    rng = np.random.default_rng(4)
    cam = nadir_camera(256, 0.1, 100.0)
    u = np.arange(256)
    X, Y = np.meshgrid((u - cam.cx) * 0.1, -(u - cam.cy) * 0.1)
    texture = rng.normal(0.0, 1.0, X.shape)
    rough = np.hypot(X - 5.0, Y - 4.0) < 3.0
    grid = GridSpec.centred((0.0, 0.0), 0.5, (48, 48))
    lander = LanderParams(footprint_radius_m=1.0, tip_over_slope_rad=np.radians(12.0), clearance_m=0.4)
    xs, ys = grid.cell_centres_m()
    GX, GY = np.meshgrid(xs, ys)
    inside, far = np.hypot(GX - 5.0, GY - 4.0) < 1.5, np.hypot(GX - 5.0, GY - 4.0) > 6.0
    flags = {}
    for scale_name, params in (("frame", HdaParams()), ("absolute", HdaParams(camera_variance_max_x_median=0.0))):
        for contrast in (1.0, 0.1):
            img = 100.0 * (1.0 + contrast * 0.08 * texture * np.where(rough, 6.0, 1.0))
            obs = ImageObservation(img, cam.fx, cam.fy, cam.cx, cam.cy, cam.T_scene_sensor)
            maps, _ = assess(grid=grid, lander=lander, position_m=[0.0, 0.0, 100.0], velocity_m_per_s=[0, 0, -2.0],
                             current_target_m=[0.0, 0.0, 0.0], camera=obs, params=params)
            flags[scale_name, contrast] = maps.camera_valid & (maps.safety_camera < 0.55)
            if scale_name == "frame":
                assert maps.info["camera_variance_scale"] == pytest.approx(
                    params.camera_variance_max_x_median * np.median(intensity_variance(img / np.median(img), 20)),
                    rel=0.05)
    for contrast in (1.0, 0.1):
        f = flags["frame", contrast]
        assert f[inside].all() and not f[far].any(), contrast
    np.testing.assert_array_equal(flags["frame", 1.0], flags["frame", 0.1])
    assert flags["absolute", 1.0][inside].all() and not flags["absolute", 0.1][inside].any()
