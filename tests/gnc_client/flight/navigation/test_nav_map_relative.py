"""Map-relative localisation against a synthetic 4 m/px orbital map made at another illumination."""
import cv2
import numpy as np
import pytest

from gnc_client.flight.navigation import ekf_slam as E
from gnc_client.flight.navigation import fusion as FU
from gnc_client.flight.navigation import map_relative as MR
from gnc_client.flight.navigation import models as M
from gnc_client.flight.navigation.geometry import matrix_to_quat, transform

from . import synthetic as S

CELL_HI = 1.0
X0, Y0 = -800.0, 800.0


@pytest.fixture(scope="module")
def site():
    rng = np.random.default_rng(5)
    n = 1600
    dem = 6.0 * S.noise_texture(n, rng, ((4, 1.0), (12, 2.0), (30, 3.0)))
    albedo = 0.6 + 0.1 * S.noise_texture(n, rng, ((2, 1.0), (6, 1.0)))
    hi_map = S.shaded(dem, albedo, CELL_HI, np.radians(45), np.radians(30))      # orbital pass
    hi_desc = S.shaded(dem, albedo, CELL_HI, np.radians(80), np.radians(20))     # descent, other sun
    img = cv2.resize(cv2.GaussianBlur(hi_map, (0, 0), 2.0), (400, 400), interpolation=cv2.INTER_AREA)
    # pixel (0, 0) of the 4 m map averages hi-res cells 0..3: its centre is 1.5 m in
    omap = MR.OrbitalMap(img, X0 + 1.5, Y0 - 1.5, 4.0)
    return omap, hi_desc, rng


@pytest.mark.parametrize("offset", [(14.0, -9.0), (-22.0, 17.0), (3.0, 2.5)])
def test_known_offset_recovered_within_a_pixel(site, offset):
    omap, hi_desc, rng = site
    intr = M.CameraIntrinsics.from_fov(512, 512, np.radians(40))
    R = S.nadir_attitude(0.3)
    p_true = np.array([37.0, -52.0, 500.0])
    img = S.render_nadir(hi_desc, CELL_HI, X0, Y0, intr, transform(R, p_true))
    img = img + rng.normal(scale=0.01, size=img.shape).astype(np.float32)
    p_est = p_true + np.array([offset[0], offset[1], 0.0])
    fix = MR.localise(img, intr, transform(R, p_est), transform(R, p_est), omap, sigma_xy_m=15.0)
    assert fix.ok, fix.reason
    err = fix.position_xy_m - p_true[:2]
    assert np.linalg.norm(err) < 4.0, err                       # within one map pixel
    assert np.all(np.sqrt(np.diag(fix.covariance_xy)) < 8.0)
    assert fix.peak_ncc > 0.4


def test_featureless_map_refused(site):
    omap, hi_desc, rng = site
    flat = MR.OrbitalMap(np.full((400, 400), 0.5, np.float32), X0, Y0, 4.0)
    intr = M.CameraIntrinsics.from_fov(256, 256, np.radians(40))
    R = S.nadir_attitude(0.0)
    img = S.render_nadir(hi_desc, CELL_HI, X0, Y0, intr, transform(R, np.array([0.0, 0.0, 400.0])))
    fix = MR.localise(img, intr, transform(R, np.array([0.0, 0.0, 400.0])), np.eye(4), flat, 10.0)
    assert not fix.ok and fix.reason
    off = MR.localise(img, intr, transform(R, np.array([2000.0, 0.0, 400.0])), np.eye(4), omap, 10.0)
    assert not off.ok and "leaves" in off.reason


def test_map_fix_through_navigator(site):
    """The navigator turns the fix into a position update that removes most of the offset."""
    omap, hi_desc, rng = site
    intr = M.CameraIntrinsics.from_fov(512, 512, np.radians(40))
    R = S.nadir_attitude(0.3)
    p_true = np.array([37.0, -52.0, 500.0])
    img = S.render_nadir(hi_desc, CELL_HI, X0, Y0, intr, transform(R, p_true))
    st = E.initial_state(0.0, p_true + [18.0, -12.0, 0.0], [0, 0, 0], matrix_to_quat(R), sigma_position_m=15.0,
                         sigma_attitude_rad=1e-3)
    cam = FU.CameraMount("nav_cam", "optical", np.eye(4), intr)
    nav = FU.TerrainRelativeNavigator(st, S.gravity, [cam])
    fix = nav.map_fix("nav_cam", 0.0, img, omap, ground_height_m=0.0)
    assert fix.ok, fix.reason
    # the fix sigma (peak curvature) is 4-7 m here, against the prior's 15 m
    assert np.linalg.norm(nav.state.position_m[:2] - p_true[:2]) < 0.25 * np.hypot(18.0, 12.0)
    assert np.sqrt(nav.state.position_covariance[0, 0]) < 8.0


def test_cast_shadow_falls_away_from_the_sun():
    """A 40 m pillar on flat ground, sun in the east at 45 deg: shadow 40 m long to the west."""
    cell = 2.0
    dem = np.zeros((101, 101))
    dem[48:53, 48:53] = 40.0                              # pillar around col/row 50 (x = 100 m)
    sun = np.array([np.cos(np.radians(45)), 0.0, np.sin(np.radians(45))])    # toward +x (east)
    lit = MR.cast_shadow_lit(dem, cell, sun)
    row = lit[50]
    assert np.all(row[53:] == 1)                          # the sunward side is lit
    shadow = np.where(row[:48] == 0)[0]
    length_m = (48 - shadow.min()) * cell
    assert abs(length_m - 40.0) <= 2 * cell, length_m     # tan(45) = 1: as long as the pillar is high
    assert np.all(lit[:40] == 1) and np.all(lit[61:] == 1)   # nothing north or south of it
    assert MR.cast_shadow_lit(dem, cell, [0, 0, 1]).all()    # sun at the zenith
    assert not MR.cast_shadow_lit(dem, cell, [1, 0, -0.1]).any()   # sun below the horizon


def test_relit_map_looks_like_the_descent_sun():
    """A map made under one sun, relit to another, correlates with that sun's shading far better."""
    rng = np.random.default_rng(3)
    n = 300
    dem = 8.0 * S.noise_texture(n, rng, ((6, 1.0), (20, 2.0)))
    albedo = 0.6 + 0.1 * S.noise_texture(n, rng, ((2, 1.0),))
    def sun(az_deg, el_deg):                               # toward the sun; azimuth from north toward east
        az, el = np.radians(az_deg), np.radians(el_deg)
        return np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])
    s_map, s_desc = sun(120, 25), sun(200, 15)
    shade = lambda s: MR._shading(dem, 4.0, s, 0.5)
    image_map = albedo * (shade(s_map) + 0.01)
    truth = albedo * (shade(s_desc) + 0.01)
    omap = MR.OrbitalMap(image_map.astype(np.float32), 0.0, 0.0, 4.0, dem_m=dem.astype(np.float32))
    relit = np.asarray(MR.relit_map(omap, s_map, s_desc, 0.01).image, float)
    corr = lambda a, b: float(np.corrcoef(a.ravel(), b.ravel())[0, 1])
    assert corr(relit, truth) > 0.95
    assert corr(image_map, truth) < corr(relit, truth) - 0.2


def test_template_stays_near_nadir_when_the_camera_looks_far_off_it(site):
    """Camera 65 deg off nadir (a 45 deg braking tilt + 20 deg mount): the footprint runs to the
    horizon; the template uses only cells within 60 deg of nadir, all of them inside the image."""
    omap, hi_desc, rng = site
    intr = M.CameraIntrinsics.from_fov(512, 512, np.radians(40))
    from scipy.spatial.transform import Rotation
    R = Rotation.from_rotvec([np.radians(65), 0, 0]).as_matrix() @ S.nadir_attitude(0.0)
    c = np.array([0.0, 0.0, 500.0])
    T = transform(R, c)
    cells = MR.template_cells(intr, T, omap, 0.0, margin_cells=10)
    assert not isinstance(cells, str), cells
    rows, cols = cells
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    x, y = omap.xy_of(rr, cc)
    off_nadir = np.degrees(np.arctan2(np.hypot(x - c[0], y - c[1]), c[2]))
    assert off_nadir.max() <= 60.5
    patch, valid = MR.project_to_map_grid(np.ones((512, 512), np.float32), intr, T, omap, rows, cols)
    assert valid.all()
    assert len(rows) >= 40                                  # a usable template (160 m), not a sliver


def test_a_ridge_gives_a_fix_across_it_only():
    """Terrain that varies only across one direction (a canyon wall): the fix is kept, with its
    uncertainty long along the ridge and short across it, and right across it."""
    cell = 4.0
    n = 300
    rng = np.random.default_rng(8)
    across = np.array([np.cos(np.radians(30)), -np.sin(np.radians(30))])   # unit vector across the ridge (x, y)
    rows, cols = np.mgrid[0:n, 0:n]
    x, y = cols * cell, -rows * cell
    u = x * across[0] + y * across[1]
    texture = np.sin(u / 9.0) + 0.5 * np.sin(u / 23.0 + 1.0) + 0.01 * rng.normal(size=u.shape)
    omap = MR.OrbitalMap(texture.astype(np.float32), 0.0, 0.0, cell)
    hi = cv2.resize(texture.astype(np.float32), (n * 4, n * 4), interpolation=cv2.INTER_LINEAR)
    intr = M.CameraIntrinsics.from_fov(512, 512, np.radians(40))
    R = S.nadir_attitude(0.0)
    p_true = np.array([600.0, -600.0, 500.0])
    img = S.render_nadir(hi, 1.0, -1.5, 1.5, intr, transform(R, p_true))
    p_est = p_true + np.array([6.0, 7.0, 0.0])
    fix = MR.localise(img, intr, transform(R, p_est), transform(R, p_est), omap, sigma_xy_m=10.0)
    assert fix.ok, fix.reason
    w, V = np.linalg.eigh(fix.covariance_xy)
    assert np.sqrt(w[1] / w[0]) > 3.0                      # long along the ridge
    assert abs(abs(V[:, 0] @ across) - 1.0) < 0.05         # short across it
    err = fix.position_xy_m - p_true[:2]
    assert abs(err @ across) < 2.0                         # right across the ridge, to half a cell


def test_attitude_error_moves_the_fix_as_its_jacobian_says(site):
    """An attitude error alone (R_true = Exp(dtheta) R_est) shifts the fix by J_attitude dtheta,
    checked on rendered imagery, and against a finite difference of the ray geometry."""
    from gnc_client.flight.navigation.geometry import so3_exp

    omap, hi_desc, rng = site
    intr = M.CameraIntrinsics.from_fov(512, 512, np.radians(40))
    from scipy.spatial.transform import Rotation
    R_true = Rotation.from_rotvec([np.radians(15), 0, 0]).as_matrix() @ S.nadir_attitude(0.3)
    c = np.array([37.0, -52.0, 500.0])
    img = S.render_nadir(hi_desc, CELL_HI, X0, Y0, intr, transform(R_true, c))
    dtheta = np.array([0.008, -0.006, 0.003])              # ~5 mrad: ~3 m on the ground
    R_est = so3_exp(-dtheta) @ R_true
    fix = MR.localise(img, intr, transform(R_est, c), transform(R_est, c), omap, sigma_xy_m=10.0)
    assert fix.ok, fix.reason
    predicted = fix.J_attitude @ dtheta
    assert np.linalg.norm(predicted) > 2.0                 # the effect is real, not a rounding
    assert np.linalg.norm(fix.offset_m - predicted) < 1.0, (fix.offset_m, predicted)
    # the Jacobian itself against a finite difference of the ray's ground point
    g = np.array([80.0, 40.0, 3.0])
    J = MR.fix_attitude_jacobian(c, g)
    d0 = (g - c) / np.linalg.norm(g - c)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        d = so3_exp(e) @ d0
        hit = c + d * (g[2] - c[2]) / d[2]
        np.testing.assert_allclose((hit - g)[:2] / 1e-6, J[:, k], rtol=1e-4, atol=1e-3)


@pytest.fixture(scope="module")
def sharp_site():
    """A 2 m map imaged under the descent's own sun: the correlation peak is high and sharp."""
    rng = np.random.default_rng(5)
    n = 1600
    dem = 6.0 * S.noise_texture(n, rng, ((4, 1.0), (12, 2.0), (30, 3.0)))
    albedo = 0.6 + 0.1 * S.noise_texture(n, rng, ((2, 1.0), (6, 1.0)))
    hi = S.shaded(dem, albedo, CELL_HI, np.radians(45), np.radians(30))
    img = cv2.resize(cv2.GaussianBlur(hi, (0, 0), 1.0), (800, 800), interpolation=cv2.INTER_AREA)
    return MR.OrbitalMap(img, X0 + 0.5, Y0 - 0.5, 2.0), hi


@pytest.mark.parametrize("separation_cells", [6, 7])
def test_two_near_equal_peaks_are_never_a_sharp_fix(sharp_site, separation_cells):
    """A map whose every feature appears twice, ``separation_cells`` apart along x (a double
    exposure; on a canyon floor: ridges and domes that repeat along the axis). The correlation
    has two peaks of equal height, one lobe radius apart. Either could be the match, so the fix
    must be refused, or carry the ambiguity: its sigma along x at least half the separation (a
    50:50 pair has 0.71), with the true position inside its 99.7 % ellipse."""
    omap, hi = sharp_site
    img = np.asarray(omap.image, np.float32)
    twin = MR.OrbitalMap(0.5 * (img + np.roll(img, separation_cells, axis=1)), omap.x0_m, omap.y0_m, omap.cell_m)
    intr = M.CameraIntrinsics.from_fov(512, 512, np.radians(40))
    R = S.nadir_attitude(0.3)
    p_true = np.array([37.0, -52.0, 400.0])
    image = S.render_nadir(hi, CELL_HI, X0, Y0, intr, transform(R, p_true))
    p_est = p_true + np.array([6.0, -4.0, 0.0])
    fix = MR.localise(image, intr, transform(R, p_est), transform(R, p_est), twin, sigma_xy_m=10.0)
    if not fix.ok:
        assert "ambiguous" in fix.reason
        return
    sigma_x = float(np.sqrt(fix.covariance_xy[0, 0]))
    err = fix.position_xy_m - p_true[:2]
    assert sigma_x >= 0.5 * separation_cells * omap.cell_m, (sigma_x, err)
    assert err @ np.linalg.solve(fix.covariance_xy, err) < 11.8


def test_one_sharp_peak_stays_a_sharp_fix(sharp_site):
    """The same scene without the twin: the fix keeps the peak's own sub-metre sigma."""
    omap, hi = sharp_site
    intr = M.CameraIntrinsics.from_fov(512, 512, np.radians(40))
    R = S.nadir_attitude(0.3)
    p_true = np.array([37.0, -52.0, 400.0])
    image = S.render_nadir(hi, CELL_HI, X0, Y0, intr, transform(R, p_true))
    p_est = p_true + np.array([6.0, -4.0, 0.0])
    fix = MR.localise(image, intr, transform(R, p_est), transform(R, p_est), omap, sigma_xy_m=10.0)
    assert fix.ok, fix.reason
    assert np.all(np.sqrt(np.diag(fix.covariance_xy)) < 1.0)
    assert np.linalg.norm(fix.position_xy_m - p_true[:2]) < 1.0


def test_competing_peaks_weigh_by_their_height():
    """Two Gaussian peaks on a noisy floor: an equal twin takes half the likelihood and spreads
    the fix by its offset; a clearly lower one takes next to none."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:81, 0:81]
    floor = 0.05 * rng.standard_normal((81, 81))

    def bump(r, c, h):
        return h * np.exp(-((yy - r) ** 2 + (xx - c) ** 2) / (2 * 1.5 ** 2))

    twin = (floor + bump(40, 40, 0.7) + bump(40, 48, 0.7)).astype(np.float32)
    spread, p_other, best_other = MR.competing_peaks(twin, 40, 40)
    assert 0.3 < p_other < 0.75 and best_other == pytest.approx(0.7, abs=0.08)
    assert np.sqrt(spread[0, 0]) > 0.5 * 8 and spread[1, 1] < 2.0
    lower = (floor + bump(40, 40, 0.7) + bump(40, 48, 0.4)).astype(np.float32)
    spread, p_other, _ = MR.competing_peaks(lower, 40, 40)
    assert p_other < 1e-3 and np.all(np.abs(spread) < 0.1)


@pytest.mark.parametrize("offset", [(-120.0, 90.0), (135.0, 0.0)])
def test_initial_acquisition_searches_three_sigma_of_a_poor_estimate(site, offset):
    """A 50 m (1 sigma) initial estimate that is 2.7-3 sigma off: the search window spans three
    sigma, so the first fix still finds the terrain."""
    omap, hi_desc, rng = site
    intr = M.CameraIntrinsics.from_fov(512, 512, np.radians(40))
    R = S.nadir_attitude(0.3)
    p_true = np.array([37.0, -52.0, 900.0])
    img = S.render_nadir(hi_desc, CELL_HI, X0, Y0, intr, transform(R, p_true))
    p_est = p_true + np.array([offset[0], offset[1], 0.0])
    fix = MR.localise(img, intr, transform(R, p_est), transform(R, p_est), omap, sigma_xy_m=50.0)
    assert fix.ok, fix.reason
    err = fix.position_xy_m - p_true[:2]
    assert np.linalg.norm(err) < 8.0, err
    assert err @ np.linalg.solve(fix.covariance_xy, err) < 11.8
