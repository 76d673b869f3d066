"""Optical camera rendered for real through EGL (llvmpipe here), checked against analytic truth."""
import dataclasses
import math

import numpy as np
import pytest

from protocol.errors import POSE_INVALID, RequestError
from scenes.frames import axis_angle_to_quat, invert_transform, matrix_to_quat, quat_to_matrix, transform_points
from scenes.schema import SCENES_DIR, load_scene
from sensor_server.render import radiometry
from sensor_server.render.camera import (CameraBackend, CameraIntrinsics, CameraRenderer, OpticalShading,
                                         gl_projection_matrix, gl_rows_to_image)
from sensor_server.render.synthetic import synthetic_terrain

NADIR = np.diag([1.0, -1.0, -1.0])       # optical x east, y south, z down


def sun(az_deg, el_deg):
    az, el = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def pose(R, p):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def tilt(R, axis, deg):
    return R @ quat_to_matrix(axis_angle_to_quat(axis, math.radians(deg)))


def small_scene(**camera):
    sc = load_scene(SCENES_DIR / "test_small.toml")
    cam = dataclasses.replace(sc.sensors.camera, **camera)
    return dataclasses.replace(sc, sensors=dataclasses.replace(sc.sensors, camera=cam))


LEVELS = [("coarse", 512.0, 2.0, (0.0, 0.0)), ("fine", 128.0, 0.25, (4.0, -4.0))]


@pytest.fixture(scope="module")
def flat():
    return synthetic_terrain(LEVELS, lambda X, Y: 0.0 * X, albedo_fn=lambda X, Y: 0.8 + 0.0 * X)


def ray_plane_truth(intr, T, z0=0.0):
    v, u = np.mgrid[0:intr.height_px, 0:intr.width_px]
    d = intr.rays_optical(u.ravel(), v.ravel()) @ T[:3, :3].T
    t = (z0 - T[2, 3]) / d[:, 2]
    return d, T[:3, 3] + d * t[:, None]


def test_projection_matrix_reproduces_pinhole_pixels():
    intr = CameraIntrinsics.from_fov(160, 120, 60.0)
    P = gl_projection_matrix(intr, 0.5, 1000.0)
    p_opt = np.array([[3.0, -2.0, 20.0], [-7.0, 4.5, 33.0], [0.0, 0.0, 5.0]])
    p_gl = p_opt * [1, -1, -1]                      # the R_gl_optical flip
    clip = np.c_[p_gl, np.ones(3)] @ P.T
    ndc = clip[:, :2] / clip[:, 3:4]
    # NDC -> OpenCV pixels: x = -1 is u = -0.5; y = +1 is v = -0.5 (top row).
    u = (ndc[:, 0] + 1) / 2 * intr.width_px - 0.5
    v = (1 - ndc[:, 1]) / 2 * intr.height_px - 0.5
    np.testing.assert_allclose(np.c_[u, v], intr.project(p_opt), atol=1e-9)
    assert intr.cx_px == 79.5 and intr.cy_px == 59.5


def test_row_flip_puts_gl_bottom_row_last():
    gl_rows = np.arange(12).reshape(3, 4)       # GL row 0 = bottom of the picture
    img = gl_rows_to_image(gl_rows)
    np.testing.assert_array_equal(img[0], gl_rows[2])
    np.testing.assert_array_equal(img[-1], gl_rows[0])
    assert img.flags.c_contiguous


def test_flat_patch_matches_lunar_lambert_within_2_percent(flat):
    intr = CameraIntrinsics.from_fov(96, 64, 50.0)
    s = sun(120.0, 25.0)
    sh = OpticalShading(tuple(s), 14.9, 0.02, detail=False)
    r = CameraRenderer(flat, intr, sh, shadows=True, shadow_map_px=1024)
    T = pose(tilt(NADIR, [1, 0, 0], 20.0), [3.0, -5.0, 60.0])
    img, stats = r.render_radiance(T, 60.0)
    d, _ = ray_plane_truth(intr, T)
    n = np.tile([0.0, 0.0, 1.0], (d.shape[0], 1))
    truth = radiometry.reflected_radiance(14.9, 0.8, n, s, -d, fill_fraction=0.02).reshape(img.shape)
    assert np.max(np.abs(img / truth - 1.0)) < 0.02       # also: no shadow acne anywhere on the flat
    assert stats.triangles > 0 and stats.shadow_triangles > 0
    r.release()


BOX = (6.0, 14.0, -8.0, -2.0, 5.0)   # xmin, xmax, ymin, ymax, height


def box_height(X, Y):
    x0, x1, y0, y1, hb = BOX
    return np.where((X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1), hb, 0.0)


def analytic_box_shadow(points, s):
    """True where the ray from a visible point toward the sun enters the box (slab test)."""
    x0, x1, y0, y1, hb = BOX
    lo = np.array([x0, y0, -1.0])
    hi = np.array([x1, y1, hb])
    o = points + s * 1e-3
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / s
        t2 = (hi - o) / s
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    return (tmax >= np.maximum(tmin, 0.0))


def visible_points_box_scene(intr, T):
    """First hit of each pixel ray with box-on-plane (analytic)."""
    x0, x1, y0, y1, hb = BOX
    d, ground = ray_plane_truth(intr, T)
    o = T[:3, 3]
    lo, hi = np.array([x0, y0, 0.0]), np.array([x1, y1, hb])
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - o) / d
        t2 = (hi - o) / d
    tmin = np.max(np.minimum(t1, t2), axis=1)
    tmax = np.min(np.maximum(t1, t2), axis=1)
    hit = tmax >= np.maximum(tmin, 0)
    pts = ground.copy()
    pts[hit] = o + d[hit] * tmin[hit, None]
    return pts


def render_lit_and_shadowed(terr, intr, shading, T, clearance_m, shadow_map_px):
    """(image with cast shadows, the same without them): a pixel in shadow is under half the lit one."""
    lit_r = CameraRenderer(terr, intr, shading, shadows=False)
    lit, _ = lit_r.render_radiance(T, clearance_m)
    lit_r.release()
    r = CameraRenderer(terr, intr, shading, shadows=True, shadow_map_px=shadow_map_px)
    img, _ = r.render_radiance(T, clearance_m)
    r.release()
    return img, lit


def test_shadow_mask_matches_analytic_box_shadow():
    terr = synthetic_terrain(LEVELS, box_height, albedo_fn=lambda X, Y: 0.8 + 0.0 * X)
    intr = CameraIntrinsics.from_fov(128, 128, 45.0)
    s = sun(300.0, 20.0)                     # sun in the north-west: shadows to the south-east
    sh = OpticalShading(tuple(s), 14.9, 0.01, detail=False)
    T = pose(tilt(NADIR, [0, 1, 0], -8.0), [8.0, -6.0, 45.0])
    img, lit = render_lit_and_shadowed(terr, intr, sh, T, 45.0, shadow_map_px=2048)
    rendered = (img < 0.5 * lit).ravel()
    truth = analytic_box_shadow(visible_points_box_scene(intr, T), s)
    tm = truth.reshape(intr.height_px, intr.width_px)
    # Away from edges: pixels whose 5 x 5 neighbourhood has one truth value.
    from scipy.ndimage import maximum_filter, minimum_filter
    interior = (maximum_filter(tm, 5) == minimum_filter(tm, 5)).ravel()
    assert tm.mean() > 0.05, "the test scene must actually contain shadow"
    agree = np.mean(rendered[interior] == truth[interior])
    assert agree > 0.95, agree
    print("shadow agreement", agree, "shadowed fraction", tm.mean())


def test_low_sun_shadow_has_the_analytic_length_and_place():
    """Under a 12 deg sun a shadow is 4.7x as long as its caster is high, so any lift of the
    receiver (normal offset) or lowering of the caster (coarse casters) shows up 4.7x on the
    ground: the rendered shadow must cover the analytic one in area and place (map-relative
    navigation correlates shadow edges with an orbital map, so a shifted edge is a position bias)."""
    terr = synthetic_terrain(LEVELS, box_height, albedo_fn=lambda X, Y: 0.8 + 0.0 * X)
    intr = CameraIntrinsics.from_fov(160, 160, 60.0)
    s = sun(300.0, 12.0)                     # shadow 23.5 m long toward the south-east
    sh = OpticalShading(tuple(s), 14.9, 0.01, detail=False)
    T = pose(NADIR, [20.0, -12.0, 60.0])
    img, lit = render_lit_and_shadowed(terr, intr, sh, T, 60.0, shadow_map_px=1024)
    pts = visible_points_box_scene(intr, T)
    ground = pts[:, 2] < 1e-6
    rendered = (img < 0.5 * lit).ravel() & ground
    truth = analytic_box_shadow(pts, s) & ground
    assert truth.mean() > 0.03, "the test scene must actually contain shadow"
    area_ratio = rendered.sum() / truth.sum()
    shift_m = pts[rendered, :2].mean(axis=0) - pts[truth, :2].mean(axis=0)
    print("low-sun shadow: area ratio", area_ratio, "centroid shift m", shift_m)
    # Measured: 1.17 and 0.4 m (max-height casters, up to one stride coarser than the receivers:
    # the 5 m box's walls widen a coarse caster); box-averaged casters two strides coarser with a
    # one-texel normal offset gave 0.73 and 2.8 m toward the sun.
    assert 0.9 < area_ratio < 1.25, area_ratio
    assert np.linalg.norm(shift_m) < 0.8, shift_m


def test_bright_marker_lands_on_the_pinhole_pixel():
    x0, y0 = 7.25, -10.5                               # on a fine-grid vertex, so the marker is symmetric
    terr = synthetic_terrain(LEVELS, lambda X, Y: 0.0 * X,
                             albedo_fn=lambda X, Y: np.where((abs(X - x0) <= 0.5) & (abs(Y - y0) <= 0.5), 1.0, 0.1))
    intr = CameraIntrinsics.from_fov(160, 120, 60.0)
    sh = OpticalShading(tuple(sun(0.0, 60.0)), 14.9, 0.0, detail=False)
    R = tilt(tilt(NADIR, [1, 0, 0], 25.0), [0, 0, 1], 30.0)      # oblique and yawed
    # Put the camera so that the marker should appear left of and below the image centre.
    ray = R @ intr.rays_optical(41.3, 83.7)
    T = pose(R, np.array([x0, y0, 0.0]) - 30.0 * ray)
    r = CameraRenderer(terr, intr, sh, shadows=False)
    img, _ = r.render_radiance(T, T[2, 3])
    r.release()
    uv = intr.project(transform_points(invert_transform(T), [[x0, y0, 0.0]]))[0]
    assert 10 < uv[0] < 150 and 10 < uv[1] < 110
    bg = np.median(img)
    w = np.clip(img - 3 * bg, 0, None)
    vv, uu = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    c = np.array([(w * uu).sum() / w.sum(), (w * vv).sum() / w.sum()])
    assert np.linalg.norm(c - uv) < 1.0, (c, uv)
    print("marker centroid error px", np.linalg.norm(c - uv))


def test_detail_adds_texture_but_keeps_the_mean(flat):
    intr = CameraIntrinsics.from_fov(64, 64, 40.0)
    s = sun(90.0, 30.0)
    T = pose(NADIR, [0.0, 0.0, 30.0])
    out = {}
    for detail in (False, True):
        r = CameraRenderer(flat, intr, OpticalShading(tuple(s), 14.9, 0.01, detail=detail, seed=5), shadows=False)
        out[detail], _ = r.render_radiance(T, 30.0)
        r.release()
    assert out[False].std() / out[False].mean() < 0.01
    assert out[True].std() / out[True].mean() > 0.03
    assert abs(out[True].mean() / out[False].mean() - 1) < 0.05


def test_lamp_lights_a_dark_scene_with_inverse_square_falloff(flat):
    intr = CameraIntrinsics.from_fov(32, 32, 20.0)
    sh = OpticalShading(tuple(sun(0.0, -10.0)), 14.9, 0.0, illuminator_W=50.0, illuminator_beam_deg=60.0,
                        detail=False)
    r = CameraRenderer(flat, intr, sh, shadows=True)
    centre = []
    for h in (10.0, 20.0):
        img, _ = r.render_radiance(pose(NADIR, [0.0, 0.0, h]), h)
        centre.append(float(img[14:18, 14:18].mean()))
    r.release()
    assert centre[0] > 0
    assert abs(centre[0] / centre[1] / 4.0 - 1.0) < 0.03
    # Expected on axis: E = I / h^2 at normal incidence and emission, f = 1.
    I = 50.0 / (2 * math.pi * (1 - math.cos(math.radians(30.0))))
    assert abs(centre[0] / (I / 100.0 * 0.8 / math.pi) - 1.0) < 0.03


def test_backend_is_deterministic_across_instances_and_keyed_by_request(flat):
    sc = small_scene(width_px=48, height_px=40, supersample=2, shadow_map_px=512)
    q = matrix_to_quat(NADIR)
    a, b = CameraBackend(sc, flat), CameraBackend(sc, flat)
    f1 = a.capture(1.5, [1.0, 2.0, 40.0], q, request_id=11)
    f2 = b.capture(1.5, [1.0, 2.0, 40.0], q, request_id=11)
    f3 = a.capture(1.5, [1.0, 2.0, 40.0], q, request_id=12)
    # Another GL context made current on this thread in between must not disturb `a`.
    from sensor_server.render.thermal import ThermalBackend
    th = ThermalBackend(sc, flat)
    th.capture(0.0, [0.0, 0.0, 30.0], q, 1)
    f4 = a.capture(1.5, [1.0, 2.0, 40.0], q, request_id=11)
    th.close()
    assert f1["data"].tobytes() == f2["data"].tobytes() == f4["data"].tobytes()
    assert f1["data"].tobytes() != f3["data"].tobytes()
    assert f1["dtype"] == "uint8" and f1["data"].shape == (40, 48) and f1["exposure_s"] == f3["exposure_s"]
    m = a.model()
    for k in ("width", "height", "fx_px", "fy_px", "cx_px", "cy_px", "gain_e_per_DN", "read_noise_e"):
        assert k in m
    a.close()
    b.close()


def test_camera_noise_variance_matches_model_through_the_backend(flat):
    sc = small_scene(width_px=64, height_px=64, supersample=1, bits=12, read_noise_e=15.0, shadows=False)
    sc = dataclasses.replace(sc, illumination=dataclasses.replace(sc.illumination, sun_elevation_deg=70.0))
    cam = CameraBackend(sc, flat, detail=False)
    q = matrix_to_quat(NADIR)
    clean = cam.capture(0.0, [0.0, 0.0, 30.0], q, 1, noiseless=True)
    n1 = cam.capture(0.0, [0.0, 0.0, 30.0], q, 1)["data"].astype(float)
    n2 = cam.capture(0.0, [0.0, 0.0, 30.0], q, 2)["data"].astype(float)
    cam.close()
    g = clean["gain_e_per_DN"]
    mean_e = clean["data"].astype(float) * g
    var_model = (mean_e + 15.0**2) / g**2 + 1 / 12
    var_meas = np.var(n1 - n2) / 2
    assert abs(var_meas / var_model.mean() - 1) < 0.10
    assert abs(np.median(clean["data"]) * g / 20000.0 / 0.35 - 1) < 0.05     # auto-exposure target


def test_pose_under_terrain_or_off_map_is_rejected(flat):
    cam = CameraBackend(small_scene(width_px=16, height_px=16), flat)
    q = matrix_to_quat(NADIR)
    with pytest.raises(RequestError) as e:
        cam.capture(0.0, [0.0, 0.0, -1.0], q, 1)
    assert e.value.code == POSE_INVALID and "under the terrain" in str(e.value)
    with pytest.raises(RequestError) as e:
        cam.capture(0.0, [5000.0, 0.0, 10.0], q, 1)
    assert e.value.code == POSE_INVALID and "off the map" in str(e.value)


def test_caster_heights_are_window_maxima_and_culling_keeps_every_caster():
    """The coarse shadow-caster grid keeps each window's highest point, and the tiles that
    keep_shadow_casters drops are below every receiver's sun ray."""
    from sensor_server.render.terrain_gpu import TileSelection, box_prefilter, keep_shadow_casters, max_prefilter

    rng = np.random.default_rng(1)
    h = rng.normal(size=(33, 33)).astype(np.float32)
    for stride in (2, 4, 8):
        m = max_prefilter(h, stride)
        mean = box_prefilter(h[..., None], stride)[..., 0]
        assert m.shape == mean.shape
        for i, r in enumerate(range(0, 33, stride)):
            for j, c in enumerate(range(0, 33, stride)):
                win = h[max(r - stride // 2, 0):r + stride // 2 + 1, max(c - stride // 2, 0):c + stride // 2 + 1]
                assert m[i, j] == win.max()
        assert np.all(m >= mean - 1e-6)

    class Level:                                          # three 10 m tiles east of a receiver at the origin
        aabb_m = np.array([[10.0, 20.0, -5.0, 5.0, 0.0, 1.0],      # low, just beside it: under the rays
                           [100.0, 110.0, -5.0, 5.0, 0.0, 30.0],   # 30 m high 100 m away: casts
                           [400.0, 410.0, -5.0, 5.0, 0.0, 30.0]])  # 30 m high 400 m away: under the rays
    s = sun(90.0, 12.0)                                   # sun in the east, tan(12 deg) = 0.21
    sel = TileSelection((np.arange(3),), (np.zeros(3, int),))
    kept = keep_shadow_casters([Level], sel, s, np.array([[0.0, 0.0, 0.0]]), margin_m=0.0)
    assert kept.tiles[0].tolist() == [1]


def hills(X, Y):
    """Gentle hills (slopes below 0.45, under tan 30 deg = 0.58): no cast shadow under a 30 deg sun."""
    return 1.5 * np.sin(X / 4.0) * np.cos(Y / 5.0) + 0.8 * np.sin((X + Y) / 2.7)


def hills_normal(X, Y):
    gx = 1.5 / 4.0 * np.cos(X / 4.0) * np.cos(Y / 5.0) + 0.8 / 2.7 * np.cos((X + Y) / 2.7)
    gy = -1.5 / 5.0 * np.sin(X / 4.0) * np.sin(Y / 5.0) + 0.8 / 2.7 * np.cos((X + Y) / 2.7)
    n = np.stack([-gx, -gy, np.ones_like(X)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_shading_ranks_with_the_cosine_of_incidence_on_hills():
    """Truth shading: each pixel's ground point (ray through the analytic height field) and its
    analytic normal give cos(incidence); the rendered radiance must rank with it (Spearman)."""
    from scipy.stats import spearmanr

    from sensor_server.render.raycast import intersect_heightfield

    terr = synthetic_terrain(LEVELS, hills, albedo_fn=lambda X, Y: 0.8 + 0.0 * X)
    intr = CameraIntrinsics.from_fov(128, 128, 50.0)
    s = sun(135.0, 30.0)
    sh = OpticalShading(tuple(s), 14.9, 0.0, detail=False)
    T = pose(tilt(NADIR, [1, 0, 0], 15.0), [8.0, -12.0, 40.0])
    r = CameraRenderer(terr, intr, sh, shadows=True)
    img, _ = r.render_radiance(T, 40.0)
    r.release()
    v, u = np.mgrid[0:intr.height_px, 0:intr.width_px]
    d = intr.rays_optical(u.ravel(), v.ravel()) @ T[:3, :3].T
    t = intersect_heightfield(hills, T[:3, 3], d, 200.0, n_steps=400, refine=30)
    ok = np.isfinite(t)
    p = T[:3, 3] + d[ok] * t[ok, None]
    assert np.all(np.abs(p[:, 0] - 20.0) < 60.0) and np.all(np.abs(p[:, 1] + 4.0) < 60.0)   # on the fine level
    cos_i = hills_normal(p[:, 0], p[:, 1]) @ s
    rho = spearmanr(img.ravel()[ok], cos_i).correlation
    print("rank correlation radiance vs cos(incidence):", rho)
    assert ok.mean() > 0.99 and cos_i.std() > 0.1
    assert rho > 0.80, rho
